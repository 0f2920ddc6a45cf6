"""`ros2 run gran_eval target_baselines`: what each target costs without control (issue 12,
item 2), from the simulator alone (no ROS).

Per target file (gran_ddp.targets format, loaded with ``allow_pickle=False``), with the
simulator configuration, seed and box width the file records (``meta.config``, ``meta.seed``,
``box_width``):

- ``do_nothing``: the target's initial scene simulated with zero box acceleration for the
  same frames (settle_frames + controlled_steps); A vs its final frame;
- ``A_B`` (the PCA floor): A vs A reconstructed through the model's PCA basis,
  ``B = W W^T (A - mu) + mu`` (what a perfect planner in the subspace could reach);
- ``own_motion``: the target's recorded motion (``reference_accels``) re-simulated; A vs its
  final frame. The simulator is deterministic for a config and seed, so this is ~0: a target
  whose own motion lands farther than ``tolerance`` (0.1 mm) is flagged (``reachable``
  false) and the CLI exits with 1.

Every pair gets RMSE (correspondence by index, gran_eval.metrics.rmse) and Chamfer [m]; the
own motion also the largest particle deviation [m]. Output JSON (``FORMAT``)::

  {"format", "model", "tolerance_m", "targets": {name: {"file", "split", "width", "seed",
   "family", "do_nothing": {...}, "A_B": {...}, "own_motion": {...}, "reachable"}}}

  ros2 run gran_eval target_baselines --targets targets/suite/eval --model models/reference \\
      --out results/baselines.json
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from gran_eval import metrics

FORMAT = "gran_eval.target_baselines/1"
TOLERANCE_M = 1e-4  # [m] own motion re-simulated must land within 0.1 mm


class BaselineError(ValueError):
    """A target or model that cannot be scored (the message says why)."""


def pair(a: np.ndarray, b: np.ndarray) -> dict[str, float]:
    """RMSE and Chamfer [m] between clouds a, b [n, 2] (matched by index)."""
    return {"rmse": metrics.rmse(a, b), "chamfer": metrics.chamfer(a, b)}


def target_config(target: Any) -> Any:
    """The SimConfig the target file records (``meta.config``); BaselineError without one."""
    from gran_ddp.targets import TargetError, recorded_config

    try:
        return recorded_config(target)
    except TargetError as err:
        raise BaselineError(str(err)) from err


def episode_commands(target: Any, cfg: Any, zero: bool) -> np.ndarray:
    """Commands [settle_frames - 1 + controlled_steps] [m/s^2] of the target's episode: zero
    over the settling steps, then the recorded motion (or zeros when ``zero``)."""
    from gran_ddp.targets import episode_accels

    C1 = int(cfg.settle_frames)
    ref = target.reference_accels
    if ref is None:
        raise BaselineError(f"target {target.name!r} records no motion (reference_accels)")
    ref = np.asarray(ref, dtype=np.float64).reshape(-1)
    if ref.size != cfg.controlled_steps:
        raise BaselineError(f"target {target.name!r}: {ref.size} recorded commands, its config "
                            f"has controlled_steps = {cfg.controlled_steps}")
    return episode_accels(np.zeros_like(ref) if zero else ref, C1)


def simulate_baselines(targets: Sequence[Any], batch_size: int = 8,
                       tolerance: float = TOLERANCE_M) -> dict[str, dict[str, Any]]:
    """Do-nothing and own-motion baselines of ``targets`` (gran_ddp.targets.Target), batched
    per recorded config (2 episodes per target). Returns {name: {...}} (module docstring)."""
    from gran_sim.episodes import run_episodes

    groups: dict[str, list[Any]] = {}
    cfgs: dict[str, Any] = {}
    for t in targets:
        cfg = target_config(t)
        if t.initial_positions is not None and t.initial_positions.shape[0] != cfg.settle_frames:
            raise BaselineError(f"target {t.name!r}: {t.initial_positions.shape[0]} initial "
                                f"frames, its config has settle_frames = {cfg.settle_frames}")
        if cfg.scene.n_particles != t.num_particles:
            raise BaselineError(f"target {t.name!r}: {t.num_particles} particles, its config "
                                f"has n_particles = {cfg.scene.n_particles}")
        key = json.dumps(cfg.to_dict(), sort_keys=True)
        groups.setdefault(key, []).append(t)
        cfgs[key] = cfg
    out: dict[str, dict[str, Any]] = {}
    for key, group in groups.items():
        cfg = cfgs[key]
        acc = np.stack([episode_commands(t, cfg, zero) for t in group for zero in (True, False)])
        seeds = [int(t.meta.get("seed", 0)) for t in group for _ in range(2)]
        widths = [float(t.box_width or cfg.scene.box_width) for t in group for _ in range(2)]
        eps = run_episodes(cfg, acc, seeds, widths=widths, batch_size=batch_size)
        for i, t in enumerate(group):
            idle, own = eps[2 * i], eps[2 * i + 1]
            A = np.asarray(t.positions, dtype=np.float64)
            dev = float(np.max(np.abs(own.positions[-1] - A)))
            res: dict[str, Any] = {
                "do_nothing": pair(A, idle.positions[-1]),
                "own_motion": {**pair(A, own.positions[-1]), "max_dev": dev},
                "reachable": dev <= tolerance,
                "frames": int(acc.shape[1] + 1),
            }
            if t.initial_positions is not None:
                res["initial_frames_max_dev"] = float(np.max(np.abs(
                    own.positions[:cfg.settle_frames] - t.initial_positions)))
            out[t.name] = res
    return out


def target_baselines(files: Sequence[str | Path], basis: Any | None = None,
                     batch_size: int = 8, tolerance: float = TOLERANCE_M) -> dict[str, Any]:
    """Baselines of every target file (module docstring); ``basis`` a gran_model.pca
    PCABasis (or None: no A-B). Returns the JSON document."""
    from gran_ddp.targets import TargetError, load_target

    targets = []
    for f in files:
        try:
            targets.append(load_target(f))
        except TargetError as err:
            raise BaselineError(str(err)) from err
    names = [t.name for t in targets]
    if len(set(names)) != len(names):
        raise BaselineError(f"targets with the same name: {sorted(names)}")
    sims = simulate_baselines(targets, batch_size, tolerance)
    doc: dict[str, Any] = {"format": FORMAT, "tolerance_m": tolerance, "targets": {}}
    for f, t in zip(files, targets):
        row: dict[str, Any] = {"file": str(f), "split": t.meta.get("split", ""),
                               "width": float(t.box_width), "seed": t.meta.get("seed"),
                               "family": (t.meta.get("motion") or {}).get("family", "preset"),
                               **sims[t.name]}
        if basis is not None:
            if basis.num_particles != t.num_particles:
                raise BaselineError(f"target {t.name!r} has {t.num_particles} particles, the "
                                    f"PCA basis {basis.num_particles}")
            A = np.asarray(t.positions, dtype=np.float64)
            row["A_B"] = pair(A, basis.reconstruct(basis.project(A)))
        doc["targets"][t.name] = row
    return doc


def expand(items: Sequence[str]) -> list[Path]:
    """Directories -> their *.npz (sorted), files as they are (no presets: a baseline needs
    the target's own motion); BaselineError names a bad item."""
    from gran_ddp.targets import TargetError, expand_target_items
    try:
        return [Path(f) for f in expand_target_items(items, presets=False)]
    except TargetError as err:
        raise BaselineError(str(err)) from err


def main(argv: list[str] | None = None) -> int:
    """Entry point: 0 on success, 1 when a target's own motion misses it, 2 on bad input."""
    from gran_common.threads import apply_thread_policy
    apply_thread_policy()
    p = argparse.ArgumentParser(prog="target_baselines", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--targets", nargs="+", required=True, help="target .npz files or dirs")
    p.add_argument("--model", default=None, help="model directory (its PCA gives A-B)")
    p.add_argument("--out", required=True, help="output JSON file")
    p.add_argument("--batch-size", type=int, default=8, help="episodes simulated together")
    p.add_argument("--tolerance", type=float, default=TOLERANCE_M,
                   help="[m] largest own-motion deviation of a reachable target")
    args = p.parse_args(argv)
    from gran_eval.evaluation import EvaluationError, load_basis
    t0 = time.monotonic()
    try:
        if args.batch_size < 1 or not args.tolerance > 0:
            raise BaselineError(f"--batch-size ({args.batch_size}) must be >= 1 and "
                                f"--tolerance ({args.tolerance}) > 0")
        basis = load_basis(args.model) if args.model else None
        doc = target_baselines(expand(args.targets), basis, args.batch_size, args.tolerance)
    except (BaselineError, EvaluationError) as err:
        print(f"target_baselines: {err}", file=sys.stderr)
        return 2
    doc["model"] = str(Path(args.model).resolve()) if args.model else None
    doc["wall_time_s"] = round(time.monotonic() - t0, 1)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, indent=1, sort_keys=True))
    bad = [n for n, r in doc["targets"].items() if not r["reachable"]]
    for name, r in doc["targets"].items():
        ab = f"{r['A_B']['rmse'] * 1e3:.2f}" if "A_B" in r else "-"
        print(f"{name}: do nothing {r['do_nothing']['rmse'] * 1e3:.2f} mm, A-B {ab} mm, own "
              f"motion {r['own_motion']['rmse'] * 1e3:.4f} mm")
    if bad:
        print(f"target_baselines: own motion misses {bad} by more than {args.tolerance} m "
              "(simulator changed since the targets were made?)", file=sys.stderr)
        return 1
    print(json.dumps({"out": str(out), "targets": len(doc["targets"])}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
