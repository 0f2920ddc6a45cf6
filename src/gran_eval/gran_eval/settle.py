"""`ros2 run gran_eval settle`: the settled score of a closed-loop run (issue 12, item 3),
offline and deterministic (no ROS).

The simulator is bitwise deterministic for a config and seed, so a run can be continued after
the fact: from its bag, take the episode's configuration, seed and box width (/gran/episode_info
``config_json``, ``seed``, ``box_width``) and the accelerations the simulator applied
(/gran/box_state ``ax`` of frame k+1 is the command held over frame k -> k+1, safe holds and
clipping included), re-simulate frames 0..T (T the terminal frame, as in gran_eval.evaluation)
and check that the re-simulated cloud of frame T equals the bag's (``resim.max_dev_final``,
largest coordinate difference [m]; ``resim.verified`` when <= ``tolerance``). Then brake the
box to rest with a uniform deceleration of at most ``u_max`` (``brake_frames`` frames, none
when it is at rest) and hold it at rest for ``hold_frames`` frames (30 = 0.5 s at 60 Hz): D
settled is the final cloud, scored against the target A (RMSE by index and Chamfer [m]).

Also from the bag, over frames 0..T: final box speed |v_T| [m/s], box x range and the largest
|x - centre| [m] (centre of the workspace [0.2, 0.8] m), and the largest applied |u| [m/s^2].

Output: <run>/report/settled.json (``FORMAT``). ``--suite OUT`` scores every successful case
of OUT/suite_results.json (a settled.json newer than the bag, made with the same hold, u_max
and tolerance, is kept) and adds each document to its case row as "settled".

  ros2 run gran_eval settle --run runs/suite/runs/example1__mpc
  ros2 run gran_eval settle --suite runs/suite
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np

from gran_common import topics
from gran_common.bagio import read_messages
from gran_common.files import write_json_atomic
from gran_eval import metrics

FORMAT = "gran_eval.settle/1"
HOLD_FRAMES = 30  # 0.5 s at 60 Hz
U_MAX = 8.0  # [m/s^2] gran_ddp.planner.PlannerConfig.u_max
WORKSPACE = (0.2, 0.8)  # [m] gran_ddp.costs.CostWeights workspace_min_x / workspace_max_x
TOLERANCE_M = 1e-6  # [m] re-simulated vs recorded cloud of the terminal frame
SETTLED_FILE = "settled.json"


class SettleError(ValueError):
    """A run that cannot be settled (the message says why)."""


def brake_commands(v0: float, dt: float, u_max: float = U_MAX) -> np.ndarray:
    """Commands [n_b] [m/s^2] that bring a box moving at v0 [m/s] to rest in the fewest
    frames with |a| <= u_max: n_b = ceil(|v0| / (u_max dt)) frames of a = -v0 / (n_b dt)
    (none when v0 = 0)."""
    if not (u_max > 0 and dt > 0 and math.isfinite(v0)):
        raise SettleError(f"brake needs u_max > 0, dt > 0 and a finite speed; got u_max = "
                          f"{u_max}, dt = {dt}, v0 = {v0}")
    if v0 == 0.0:
        return np.zeros(0)
    n = max(1, math.ceil(abs(v0) / (u_max * dt) - 1e-12))
    return np.full(n, -v0 / (n * dt))


def read_bag(bag: str | Path) -> dict[str, Any]:
    """Episode info (config dict, seed, width, frame_dt), clouds {k: [n, 2]} and box states
    {k: (x, vx, ax)} of a closed-loop bag, plus the first plan's end step (or None)."""
    from gran_eval.evaluation import read_run

    info = None
    for _topic, _t, _ns, msg in read_messages(bag, [topics.EPISODE_INFO]):
        info = msg
    if info is None:
        raise SettleError(f"{bag}: no /gran/episode_info message (config, seed, width)")
    try:
        config = json.loads(info.config_json)
    except json.JSONDecodeError as err:
        raise SettleError(f"{bag}: episode_info.config_json is not JSON ({err})") from err
    run = read_run(bag)
    return {"config": config, "seed": int(info.seed), "width": float(info.box_width),
            "frame_dt": float(info.frame_dt) or topics.FRAME_DT, "clouds": run.clouds,
            "box": run.box, "plan_end": run.plans[0].end_step if run.plans else None}


def applied_commands(box: dict[int, np.ndarray], T: int) -> np.ndarray:
    """Applied accelerations [T] [m/s^2] of steps 0..T-1: BoxState ax of frames 1..T."""
    missing = [k for k in range(1, T + 1) if k not in box]
    if missing:
        raise SettleError(f"the bag has no /gran/box_state of frame(s) {missing[:10]} (needed "
                          f"for the applied commands up to frame {T})")
    return np.array([box[k][2] for k in range(1, T + 1)], dtype=np.float64)


def settle(bag_data: dict[str, Any], A: np.ndarray, T: int, hold_frames: int = HOLD_FRAMES,
           u_max: float = U_MAX, tolerance: float = TOLERANCE_M,
           workspace: tuple[float, float] = WORKSPACE) -> dict[str, Any]:
    """Settled score (module docstring) of a run read by read_bag; A [n, 2] target [m], T
    terminal frame. Returns the JSON-able document."""
    from gran_sim.config import ConfigError, SimConfig
    from gran_sim.episodes import run_episodes

    if hold_frames < 0:
        raise SettleError(f"hold_frames must be >= 0, got {hold_frames}")
    clouds, box = bag_data["clouds"], bag_data["box"]
    if T not in clouds or T not in box:
        raise SettleError(f"the bag has no cloud / box state of the terminal frame {T}")
    try:
        cfg = SimConfig.from_dict(bag_data["config"])
    except ConfigError as err:
        raise SettleError(f"episode config refused: {err}") from err
    dt = float(cfg.solver.frame_dt)
    A = np.asarray(A, dtype=np.float64)
    if A.shape != clouds[T].shape:
        raise SettleError(f"target has shape {A.shape}, the run's clouds {clouds[T].shape}")
    u = applied_commands(box, T)
    x = np.array([box[k][0] for k in range(T + 1) if k in box])
    vT = float(box[T][1])
    brake = brake_commands(vT, dt, u_max)
    acc = np.concatenate([u, brake, np.zeros(hold_frames)])
    ep = run_episodes(cfg, acc[None], [bag_data["seed"]], widths=[bag_data["width"]],
                      batch_size=1)[0]
    recorded = [k for k in range(T + 1) if k in clouds]
    dev_all = max(float(np.max(np.abs(ep.positions[k] - clouds[k]))) for k in recorded)
    dev_T = float(np.max(np.abs(ep.positions[T] - clouds[T])))
    D_T, D_s = clouds[T], ep.positions[-1]
    centre = 0.5 * (workspace[0] + workspace[1])
    return {
        "format": FORMAT, "terminal_frame": T, "hold_frames": int(hold_frames),
        "brake_frames": int(brake.size), "u_max": u_max,
        "resim": {"max_dev_final": dev_T, "max_dev_all": dev_all, "frames": len(recorded),
                  "box_dev_final": float(abs(ep.box_pos[T][0] - box[T][0])),
                  "tolerance": tolerance, "verified": dev_T <= tolerance},
        "A_D_final": {"rmse": metrics.rmse(A, D_T), "chamfer": metrics.chamfer(A, D_T)},
        "A_D_settled": {"rmse": metrics.rmse(A, D_s), "chamfer": metrics.chamfer(A, D_s)},
        "D_final_vs_settled_rmse": metrics.rmse(D_T, D_s),
        "box": {"final_speed": abs(vT), "final_x": float(box[T][0]),
                "min_x": float(x.min()), "max_x": float(x.max()),
                "max_abs_offset": float(np.max(np.abs(x - centre))), "centre": centre,
                "workspace": list(workspace),
                "in_workspace": bool(workspace[0] <= x.min() and x.max() <= workspace[1]),
                "max_abs_u": float(np.max(np.abs(u), initial=0.0)),
                "settled_x": float(ep.box_pos[-1][0]),
                "settled_speed": float(abs(ep.box_vel[-1][0]))},
    }


def _target_positions(target: str) -> np.ndarray:
    from gran_ddp.targets import TargetError, load_target

    try:
        return load_target(target).positions
    except TargetError as err:
        raise SettleError(str(err)) from err


def settle_run(run_dir: str | Path, target: str | None = None, hold_frames: int = HOLD_FRAMES,
               u_max: float = U_MAX, tolerance: float = TOLERANCE_M,
               write: bool = True) -> dict[str, Any]:
    """Settle one closed_loop run directory (bag/, summary.json, report/metrics.json):
    target from ``target`` or summary.json, T from metrics.json (else the first plan's end,
    else the last cloud). Writes <run>/report/settled.json when ``write``."""
    run_dir = Path(run_dir)
    bag = run_dir / "bag"
    if not bag.exists():
        raise SettleError(f"{run_dir}: no bag/ (not a closed_loop run directory?)")
    summary_path = run_dir / "summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.is_file() else {}
    target = target or summary.get("target")
    if not target:
        raise SettleError(f"{run_dir}: no --target given and summary.json names none")
    data = read_bag(bag)
    metrics_path = run_dir / "report" / "metrics.json"
    T = None
    if metrics_path.is_file():
        T = json.loads(metrics_path.read_text()).get("terminal_frame")
    if T is None:
        T = data["plan_end"] if data["plan_end"] is not None else max(data["clouds"])
    doc = settle(data, _target_positions(target), int(T), hold_frames, u_max, tolerance)
    doc["target"] = str(target)
    if write:
        out = run_dir / "report" / SETTLED_FILE
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(doc, indent=1))
        os.replace(tmp, out)
    return doc


def _fresh(run_dir: Path) -> bool:
    """settled.json exists and is newer than every file of the bag."""
    out = run_dir / "report" / SETTLED_FILE
    if not out.is_file():
        return False
    bag_files = [f for f in (run_dir / "bag").rglob("*") if f.is_file()]
    return all(f.stat().st_mtime <= out.stat().st_mtime for f in bag_files)


def settle_suite(suite_dir: str | Path, hold_frames: int = HOLD_FRAMES, u_max: float = U_MAX,
                 tolerance: float = TOLERANCE_M, log=print) -> dict[str, Any]:
    """Settle every successful case of <suite>/suite_results.json (cached by _fresh) and
    write each document into its row as "settled" (a failure as "settle_error")."""
    from gran_eval.suite import RESULTS_FILE

    path = Path(suite_dir) / RESULTS_FILE
    if not path.is_file():
        raise SettleError(f"{suite_dir}: no {RESULTS_FILE}")
    doc = json.loads(path.read_text())
    for row in doc.get("cases", []):
        if not row.get("success") or not row.get("run_dir"):
            continue
        run_dir = Path(row["run_dir"])
        try:
            cached = (json.loads((run_dir / "report" / SETTLED_FILE).read_text())
                      if _fresh(run_dir) else {})
            if (cached.get("hold_frames") == hold_frames and cached.get("u_max") == u_max
                    and cached.get("resim", {}).get("tolerance") == tolerance):
                row["settled"] = cached
            else:
                row["settled"] = settle_run(run_dir, row.get("target"), hold_frames, u_max,
                                            tolerance)
            row.pop("settle_error", None)
            s = row["settled"]
            log(f"settle: {row['case']}: A-D final {s['A_D_final']['rmse'] * 1e3:.3f} mm, "
                f"settled {s['A_D_settled']['rmse'] * 1e3:.3f} mm, resim dev "
                f"{s['resim']['max_dev_final']:.2e} m")
        except (SettleError, OSError, ValueError) as err:
            row["settle_error"] = str(err)
            log(f"settle: {row['case']}: {err}")
    write_json_atomic(path, doc)
    return doc


def main(argv: list[str] | None = None) -> int:
    """Entry point: 0 when every run was settled and verified, 1 otherwise, 2 on bad input."""
    from gran_common.threads import apply_thread_policy
    apply_thread_policy()
    p = argparse.ArgumentParser(prog="settle", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--run", help="closed_loop run directory")
    where.add_argument("--suite", help="suite directory (suite_results.json)")
    p.add_argument("--target", default=None, help="target (default: the run's summary.json)")
    p.add_argument("--hold-frames", type=int, default=HOLD_FRAMES, help="frames held at rest")
    p.add_argument("--u-max", type=float, default=U_MAX, help="[m/s^2] brake bound")
    p.add_argument("--tolerance", type=float, default=TOLERANCE_M,
                   help="[m] largest re-simulation deviation of the terminal cloud")
    args = p.parse_args(argv)
    try:
        if args.suite:
            doc = settle_suite(args.suite, args.hold_frames, args.u_max, args.tolerance)
            rows = [r for r in doc["cases"] if r.get("success")]
            bad = [r["case"] for r in rows
                   if "settled" not in r or not r["settled"]["resim"]["verified"]]
            print(json.dumps({"settled": len(rows) - len(bad), "not_verified": bad}))
            return 1 if bad else 0
        s = settle_run(args.run, args.target, args.hold_frames, args.u_max, args.tolerance)
    except (SettleError, OSError, ValueError) as err:
        print(f"settle: {err}", file=sys.stderr)
        return 2
    print(json.dumps({"A_D_final": s["A_D_final"]["rmse"],
                      "A_D_settled": s["A_D_settled"]["rmse"], "resim": s["resim"],
                      "brake_frames": s["brake_frames"], "box": s["box"]}))
    if not s["resim"]["verified"]:
        print(f"settle: re-simulated terminal cloud differs from the bag's by "
              f"{s['resim']['max_dev_final']:.3g} m (> {args.tolerance} m)", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
