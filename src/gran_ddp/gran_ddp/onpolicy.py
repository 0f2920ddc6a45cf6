"""On-policy data aggregation: train the model where the planner goes (issue 12, item 5).

The paper notes that DDP commands motions absent from the training design, where the learned
model is weak. This loop (in the spirit of DAgger, Ross et al. 2011, applied to model
learning) closes that gap on the TUNING targets only (gran_ddp.target_suite.TUNING_SET):

Round k = 0 .. R, with model M_0 = the given model and M_k = OUT/models/rKK (k >= 1):

1. *plan* (in-process, the planner core gran_ddp.planner, no ROS) on every tuning target
   with M_k: horizon = the target's controlled steps, so the final frame is the target's;
2. *execute* each plan in the simulator (gran_sim.solver.Simulator, the target's config,
   width and seed), once per mode: ``open_loop`` (u = U_bar) and ``feedback``
   (u = U_bar + K (X - X_bar) on the stacked projection of the simulator state), executed
   as the deployed controller executes them (the executor and box guard that
   gran_ddp.controller builds: |u| <= u_max, the mode's feedback bound, the hard box
   constraints on the exact box kinematics; until 21 Dec 2026 the executions had neither
   the bound nor the guard, and ended up to 0.022 m/s); each execution is one task of a
   gran_common.engine TaskEngine (local pool or Ray) and is written as an episode bag through
   the atomic staging of gran_common.bagio: ``OUT/data/episodes/onpolicy-rKK-<target>-<mode>``
   (ids that no design episode can have: design ids never start with "onpolicy-", and a
   collision with a base id is refused), with the seed, plan file, target file and hashes
   in the episode info (``info["onpolicy"]``);
3. *aggregate*: OUT/data/manifest.json lists the base dataset's finished episodes (by
   absolute path; nothing of the base is read-modified-written) and every on-policy episode
   collected so far;
4. *report* row k: A-D on the tuning targets (RMSE target vs simulator final frame, full
   space, mm) per mode, final box speed and box range, and the rollout error of M_k on the
   planner's own executed trajectories (open-loop model prediction from the executed
   episode's first C+1 frames under its commands vs the simulator, full space, mean over the
   controlled frames and final frame, mm);
5. *fine-tune* (k < R): M_{k+1} = M_k trained ``fine_tune_epochs`` more epochs on base +
   aggregated episodes (its PCA basis and normalisation kept, gran_model.training.train with
   ``init_model``; the best epoch by validation rollout error is kept, epoch 0 being M_k
   itself), or with ``retrain`` trained from scratch with M_0's training configuration.

OUT/rounds.json and OUT/rounds.md (the table) are rewritten after every phase. Resumable:
each phase of a round ends by writing its marker (OUT/rounds/rKK/collect.json,
OUT/rounds/rKK/train.json) atomically; a killed run, started again with the same arguments,
skips finished phases, reuses the plans written (OUT/rounds/rKK/plans/<target>.npz), keeps
finished episode bags and resumes an interrupted training from its checkpoint. A run with
more ``rounds`` than before continues from the last finished phase; changed settings
(model, data, targets, modes, epochs, ...) are refused. Deterministic for seeds: the plans,
the simulator and the training are deterministic (training seed = ``seed + k``).
"""
from __future__ import annotations

import dataclasses
import json
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gran_ddp.targets import PRESETS, Target, TargetError, expand_target_items, load_target
from gran_model.data import file_sha256

__all__ = [
    "MODES",
    "ExecutionTask",
    "OnPolicyConfig",
    "OnPolicyError",
    "execute_plan",
    "load_tuning_targets",
    "markdown_table",
    "plan_target",
    "run_onpolicy",
]

MODES = ("open_loop", "feedback")
EPISODE_PREFIX = "onpolicy-"
RUN_FILE = "onpolicy.json"
ROUNDS_FILE = "rounds.json"
TABLE_FILE = "rounds.md"


class OnPolicyError(ValueError):
    """A bad input of the on-policy loop (the message names the value and what is allowed)."""


@dataclass(frozen=True)
class OnPolicyConfig:
    """Settings of the loop (everything but ``rounds`` must stay the same on a resume).

    rounds: R >= 1 fine-tuning rounds (R + 1 plan/execute rows, the last one unused for
        training but written to the dataset);
    modes: executions per plan, a subset of MODES;
    fine_tune_epochs: epochs of each fine-tuning (or of each retraining with ``retrain``);
    lr: fine-tuning learning rate (None: a tenth of the model's training lr); lr_final is
        then min(lr, model's lr_final);
    max_iterations: planner iteration cap; u_max [m/s^2]: |u| bound of plans and executions;
    seed: training seed of round k is seed + k; threads: torch / Taichi CPU threads.
    """

    rounds: int = 2
    modes: tuple[str, ...] = MODES
    fine_tune_epochs: int = 10
    retrain: bool = False
    lr: float | None = None
    max_iterations: int = 20
    u_max: float = 8.0
    seed: int = 0
    threads: int = 1

    def __post_init__(self) -> None:
        if self.rounds < 1:
            raise OnPolicyError(f"rounds = {self.rounds} must be >= 1")
        bad = [m for m in self.modes if m not in MODES]
        if bad or not self.modes or len(set(self.modes)) != len(self.modes):
            raise OnPolicyError(f"modes {list(self.modes)} must be distinct values of "
                                f"{list(MODES)}")
        if self.fine_tune_epochs < 1:
            raise OnPolicyError(f"fine_tune_epochs = {self.fine_tune_epochs} must be >= 1")
        if self.lr is not None and not self.lr > 0:
            raise OnPolicyError(f"lr = {self.lr} must be > 0 or None")
        if self.max_iterations < 0 or not self.u_max > 0 or self.threads < 1:
            raise OnPolicyError(f"max_iterations = {self.max_iterations} must be >= 0, "
                                f"u_max = {self.u_max} > 0, threads = {self.threads} >= 1")

    def settings(self) -> dict[str, Any]:
        """Everything a resume must agree on (all fields but ``rounds``)."""
        d = dataclasses.asdict(self)
        d.pop("rounds")
        d["modes"] = list(self.modes)
        return d


# ---------------------------------------------------------------------------- targets
def _expand(items: Sequence[str | Path]) -> list[Path]:
    """Directories -> their *.npz (a suite root -> its tuning/ folder); files stay; presets
    are refused (they are evaluation targets)."""
    for item in items:
        if str(item) in PRESETS:
            raise OnPolicyError(f"target {str(item)!r} is an evaluation preset: the on-policy "
                                "loop uses tuning targets only (make_targets --suite --split "
                                "tuning)")
    try:
        return [Path(f) for f in expand_target_items(items, presets=False,
                                                      suite_split="tuning", what="target")]
    except TargetError as err:
        raise OnPolicyError(str(err)) from err


def load_tuning_targets(items: Sequence[str | Path]) -> list[tuple[Path, Target]]:
    """Load the targets of files / directories, refusing every target whose recorded split
    (``meta["split"]``, written by gran_ddp.target_suite) is not "tuning", and every name of
    the evaluation suite or a preset whatever its file says. Returns (path, target) pairs in
    the given order (directories sorted)."""
    from gran_ddp.target_suite import EVAL_SUITE

    eval_names = {s.name for s in EVAL_SUITE} | set(PRESETS)
    pairs = []
    for path in _expand(items):
        try:
            target = load_target(path)
        except TargetError as err:
            raise OnPolicyError(str(err)) from err
        split = target.meta.get("split")
        if split != "tuning":
            raise OnPolicyError(
                f"target {target.name!r} ({path}) has split {split!r}: the on-policy loop "
                "trains on tuning targets only (split 'tuning'); evaluation targets must "
                "never be planned on, executed or trained on here")
        if target.name in eval_names:
            raise OnPolicyError(f"target {target.name!r} ({path}) is named like an "
                                "evaluation target; refusing it")
        if target.initial_positions is None or target.reference_accels is None \
                or "config" not in target.meta or "seed" not in target.meta:
            raise OnPolicyError(f"target {target.name!r} ({path}) lacks initial frames, "
                                "reference motion, config or seed (write it with "
                                "make_targets --suite)")
        pairs.append((path, target))
    if not pairs:
        raise OnPolicyError("no tuning targets given")
    names = [t.name for _, t in pairs]
    if len(set(names)) != len(names):
        raise OnPolicyError(f"target names repeat: {names}")
    return pairs


# ---------------------------------------------------------------------------- files
def _atomic_json(path: Path, data: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name("." + path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=1, sort_keys=True))
    os.replace(tmp, path)


def _atomic_npz(path: Path, **arrays: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name("." + path.stem + ".tmp.npz")
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, path)


def episode_id(round_index: int, target_name: str, mode: str) -> str:
    """Id of an on-policy episode: ``onpolicy-rKK-<target>-<mode>``."""
    return f"{EPISODE_PREFIX}r{round_index:02d}-{target_name}-{mode}"


# ---------------------------------------------------------------------------- execution
def planner_config(horizon: int, u_max: float, max_iterations: int | None = None) -> Any:
    """The PlannerConfig of the loop's plans (defaults but horizon, iteration cap and |u|
    bound); their executions use its execution settings too. ``max_iterations``: the plans'
    cap (OnPolicyConfig.max_iterations); None keeps PlannerConfig's (executions plan
    nothing)."""
    from gran_ddp.planner import PlannerConfig

    caps = {} if max_iterations is None else {"max_iterations": int(max_iterations)}
    return PlannerConfig(horizon=horizon, u_max=u_max, **caps)


@dataclass(frozen=True)
class ExecutionTask:
    """One execution of a plan in the simulator (an engine task; picklable).

    episode_dir: bag directory to write; target_file / plan_file: .npz paths; mode: one of
    MODES; pca: the planning model's PCA basis (feedback projects the simulator state with
    it); history: C; u_max [m/s^2]; info: extra episode info (round, hashes, model id);
    threads: Taichi CPU threads; model_dt: the planning model's frame time [s], which the
    deployed controller's executor and box guard use (None: the simulator's).
    """

    episode_dir: str
    target_file: str
    plan_file: str
    mode: str
    pca: Any
    history: int
    u_max: float
    info: dict = field(default_factory=dict)
    threads: int = 1
    model_dt: float | None = None


def _rmse(a: np.ndarray, b: np.ndarray) -> float:
    """sqrt(mean_i ||a_i - b_i||^2) [m] (the metric of gran_eval.metrics.rmse)."""
    return float(np.sqrt(np.mean(np.sum((np.asarray(a) - np.asarray(b)) ** 2, axis=-1))))


def _load_plan(path: str | Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as f:
        return {k: f[k] for k in f.files}


def simulate_plan(task: ExecutionTask) -> dict[str, np.ndarray]:
    """Run the plan of ``task`` in the simulator: C zero commands (frames 0..C, the target's
    initial frames), then the plan's N commands in ``task.mode``, executed as the deployed
    controller executes them (gran_ddp.controller: the feedback bound of the mode and the
    box guard on the exact box kinematics, from the planner configuration the plan was made
    with). Returns the episode arrays (positions [F, n, 2] box frame m, box_pos / box_vel
    [F, 2], accel [F-1], walls [n_w, 2], feedback [N] the feedback part of each command
    [m/s^2], guarded [N] whether the box guard moved it). Raises OnPolicyError when the
    simulator does not reproduce the target's initial frames (another config or seed)."""
    from gran_ddp.controller import guard_command, make_box_guard, make_executor
    from gran_ddp.execution import StoredPlan
    from gran_ddp.inprocess_loop import start_scene
    from gran_model.stacked_state import StackedLayout, box_coordinate
    from gran_sim.solver import wall_points

    target = load_target(task.target_file)
    p = _load_plan(task.plan_file)
    C = int(task.history)
    start = int(p["start_step"])
    try:
        scene = start_scene(target, C, task.threads, start)
    except TargetError as err:
        raise OnPolicyError(str(err)) from None
    sim, frames, cfg, dt = scene.sim, scene.frames, scene.config, scene.dt
    K_uprev = p["K_uprev"] if "K_uprev" in p else None
    u_prev = p["u_prev"] if "u_prev" in p else None
    plan = StoredPlan(U=p["U"], X=p["X"], K=p["K"], start_step=start, K_uprev=K_uprev,
                      u_prev=u_prev)
    layout = StackedLayout(task.pca.num_modes, C)
    pcfg = planner_config(plan.horizon, task.u_max)
    T = dt if task.model_dt is None else float(task.model_dt)  # as the controller's
    ex = make_executor(pcfg, task.mode, layout, T)
    guard = make_box_guard(pcfg, T)
    ex.set_plan(plan)
    accel: list[float] = [0.0] * start
    z_of: dict[int, np.ndarray] = {}
    fb, guarded = [], []
    end = start + plan.horizon - 1
    for s in range(start, end + 1):
        bp = np.stack([frames[j].box_pos for j in range(s - C, s + 1)])
        bv = np.stack([frames[j].box_vel for j in range(s - C, s + 1)])
        box = box_coordinate(bp, bv, dt)  # [C+1, 2] frames s-C..s
        X = None
        if task.mode != "open_loop":
            for j in range(s - C, s + 1):
                if j not in z_of:
                    z_of[j] = task.pca.project(frames[j].positions)
            X = layout.stack(np.stack([z_of[j] for j in range(s - C, s + 1)]), box)
        cmd = ex.command(s, X)
        if cmd.source != "plan":
            raise OnPolicyError(f"target {target.name!r}: step {s} fell back to the safe "
                                f"command ({cmd.reason})")
        cmd, _ = guard_command(guard, ex, cmd, float(box[-2, 0]), float(box[-1, 0]), T,
                               end - s + 1)
        u = float(cmd.u[0])
        fb.append(float(cmd.feedback[0]))
        guarded.append(cmd.guarded)
        accel.append(u)
        frames.append(sim.step(u))
    return {"positions": np.stack([f.positions for f in frames]),
            "box_pos": np.stack([f.box_pos for f in frames]),
            "box_vel": np.stack([f.box_vel for f in frames]),
            "accel": np.asarray(accel), "walls": wall_points(cfg, float(target.box_width)),
            "feedback": np.asarray(fb), "guarded": np.asarray(guarded, dtype=bool),
            "config": cfg.to_dict(), "dt": dt}


def execute_plan(task: ExecutionTask) -> dict[str, Any]:
    """Engine task: simulate (:func:`simulate_plan`), write the episode bag (atomic; a bag
    already complete from an earlier attempt is kept, the simulation being deterministic)
    and return the execution's metrics: A-D [mm] (target vs final frame), final box speed
    [m/s], box x range [m], peak |u| [m/s^2], peak |feedback| [m/s^2], the number of
    commands the box guard moved."""
    from gran_common.bagio import BagError, EpisodeData, is_complete, write_episode

    target = load_target(task.target_file)
    ep = simulate_plan(task)
    cfg = ep["config"]
    info = {"episode_id": Path(task.episode_dir).name, "material": cfg.get("material", ""),
            "settle_frames": int(task.history) + 1, "frame_dt": ep["dt"],
            "box_width": float(target.box_width),
            "box_height": float(cfg["scene"]["wall_height"]),
            "seed": int(target.meta["seed"]), "config": cfg,
            "onpolicy": {**task.info, "mode": task.mode, "target": target.name,
                         "target_split": target.meta.get("split")}}
    path = Path(task.episode_dir)
    if not is_complete(path):
        try:
            write_episode(path, EpisodeData(positions=ep["positions"], box_pos=ep["box_pos"],
                                            box_vel=ep["box_vel"], accel=ep["accel"],
                                            walls=ep["walls"], info=info))
        except (BagError, OSError):
            if not is_complete(path):  # not a concurrent attempt that finished first
                raise
    N = len(ep["feedback"])
    return {"episode_id": info["episode_id"], "target": target.name, "mode": task.mode,
            "seed": info["seed"],
            "A_D_mm": 1e3 * _rmse(target.positions, ep["positions"][-1]),
            "final_box_speed": float(abs(ep["box_vel"][-1, 0])),
            "box_x_min": float(ep["box_pos"][:, 0].min()),
            "box_x_max": float(ep["box_pos"][:, 0].max()),
            "peak_u": float(np.max(np.abs(ep["accel"][-N:]), initial=0.0)),
            "peak_feedback": float(np.max(np.abs(ep["feedback"]), initial=0.0)),
            "guarded_steps": int(np.count_nonzero(ep["guarded"]))}


# ---------------------------------------------------------------------------- the loop
def _train_config(model: Any) -> Any:
    from gran_model.training import TrainConfig

    cfg = (model.metadata.get("training") or {}).get("config")
    if not isinstance(cfg, dict):
        raise OnPolicyError(f"model {model.model_id} has no training configuration in its "
                            "metadata (training.config): the loop fine-tunes with the "
                            "model's own configuration; train it with gran_model train")
    return TrainConfig.from_dict(cfg)


def _base_entries(data: Path) -> tuple[list[dict], dict]:
    """Finished episodes of the base dataset as manifest entries with absolute paths."""
    mpath = data / "manifest.json"
    if not mpath.is_file():
        raise OnPolicyError(f"base dataset {data}: manifest.json not found")
    manifest = json.loads(mpath.read_text())
    from gran_model.data import _manifest_entries  # the one reader of manifest entries

    entries = []
    for e in _manifest_entries(manifest):
        eid = e["episode_id"]
        if eid.startswith(EPISODE_PREFIX):
            raise OnPolicyError(f"base dataset {data} already holds on-policy episode {eid!r}; "
                                "give the original base dataset")
        npz = data / "episodes" / f"{eid}.npz"
        path = npz if npz.is_file() else data / str(e.get("path", f"episodes/{eid}"))
        entries.append({"episode_id": eid, "status": "done", "source": "base",
                        "path": str(path.resolve())})
    if not entries:
        raise OnPolicyError(f"base dataset {data} lists no finished episodes")
    return entries, manifest


def _write_dataset_manifest(out: Path, base_entries: list[dict], base_manifest: dict,
                            data: Path, collected: list[dict]) -> Path:
    entries = list(base_entries) + [
        {"episode_id": c["episode_id"], "status": "done", "source": "onpolicy",
         "round": c["round"], "target": c["target"], "mode": c["mode"], "seed": c["seed"],
         "path": f"episodes/{c['episode_id']}"} for c in collected]
    ids = [e["episode_id"] for e in entries]
    if len(set(ids)) != len(ids):
        raise OnPolicyError("episode ids of base and on-policy episodes collide")
    manifest = {"format_version": base_manifest.get("format_version", 1),
                "design": "onpolicy", "num_episodes": len(entries),
                "num_done": len(entries), "num_particles": base_manifest.get("num_particles"),
                "frame_dt": base_manifest.get("frame_dt"),
                "settle_frames": base_manifest.get("settle_frames"),
                "base": {"directory": str(data.resolve()),
                         "manifest_sha256": file_sha256(data / "manifest.json"),
                         "design": base_manifest.get("design"),
                         "num_episodes": len(base_entries)},
                "num_onpolicy": len(collected), "episodes": entries}
    path = out / "data" / "manifest.json"
    _atomic_json(path, manifest)
    return path


def _rollout_errors(model: Any, episode_dirs: Sequence[Path]) -> list[dict[str, float]]:
    """Full-space rollout error [mm] (mean over controlled frames, final frame) of ``model``
    on the executed episodes (frames 0..C from the episode, then predicted)."""
    from gran_common.bagio import read_episode
    from gran_model.data import reduce_episode
    from gran_model.evaluation import frame_errors, rollout_batch

    c = model.config
    red = [reduce_episode(read_episode(d), model.pca, c.num_box_particles,
                          wall_sampling=c.wall_sampling) for d in episode_dirs]
    preds = rollout_batch(model, red, model.history)
    out = []
    for pred, ep in zip(preds, red):
        full = frame_errors(pred, ep, model.pca, model.history)["full"]
        out.append({"rollout_full_mean_mm": 1e3 * float(np.mean(full)),
                    "rollout_full_final_mm": 1e3 * float(full[-1])})
    return out


def plan_target(model: Any, target: Target, path: Path, ocfg: OnPolicyConfig
                 ) -> dict[str, Any]:
    """Plan on ``target`` (horizon = its controlled steps) and write the plan .npz (kept on a
    resume: an existing plan file is reused). Returns its summary."""
    from gran_ddp.planner import plan

    if path.is_file():
        p = _load_plan(path)
        return json.loads(str(p["summary_json"]))
    pcfg = planner_config(int(len(target.reference_accels)), ocfg.u_max, ocfg.max_iterations)
    t0 = time.perf_counter()
    result, system, X_goal = plan(model, target, pcfg)
    wall = time.perf_counter() - t0
    L = system.layout
    summary = {"target": target.name, "horizon": pcfg.horizon,
               "iterations": int(result.iterations),
               "cost": float(result.cost), "termination": str(result.termination),
               "wall_s": wall, "model_id": model.model_id,
               "planned_final_box_speed": float(abs(L.box_velocity(result.X[-1],
                                                                     system.dt)[0])),
               "planned_box_x_range": [float(v) for v in (L.box_position(result.X)[:, 0].min(),
                                                          L.box_position(result.X)[:, 0].max())],
               "constraint_violation": float(getattr(result, "violation", 0.0)),
               "sign_convention": "u_k = u_bar_k + K_k (X_k - X_bar_k)"}
    arrays = {"U": np.asarray(result.U), "X": np.asarray(result.X),
              "K": np.asarray(result.K), "X_goal": np.asarray(X_goal),
              "start_step": np.int64(model.history),
              "cost_history": np.asarray(result.cost_history),
              "summary_json": np.array(json.dumps(summary))}
    if result.K_uprev is not None:
        arrays["K_uprev"] = np.asarray(result.K_uprev)
    if result.u_prev is not None:
        arrays["u_prev"] = np.asarray(result.u_prev)
    _atomic_npz(path, **arrays)
    return summary


def _summarise(rows: list[dict], modes: Sequence[str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for m in modes:
        r = [x for x in rows if x["mode"] == m]
        ad = [x["A_D_mm"] for x in r]
        out[m] = {"A_D_median_mm": float(np.median(ad)), "A_D_mean_mm": float(np.mean(ad)),
                  "A_D_worst_mm": float(np.max(ad)),
                  "rollout_full_mean_mm": float(np.mean([x["rollout_full_mean_mm"]
                                                         for x in r])),
                  "rollout_full_final_mm": float(np.mean([x["rollout_full_final_mm"]
                                                          for x in r])),
                  "final_box_speed_max": float(np.max([x["final_box_speed"] for x in r]))}
    return out


def markdown_table(rounds: list[dict]) -> str:
    """The per-round table (one line per round and mode) of OUT/rounds.md."""
    lines = ["| round | model | mode | episodes (base + on-policy) | rollout error mean / "
             "final (mm) | A-D median / worst (mm) | max final box speed (m/s) |",
             "|---|---|---|---|---|---|---|"]
    for r in rounds:
        for mode, s in r["summary"].items():
            lines.append(
                f"| {r['round']} | {r['model_id'][:12]} | {mode} | "
                f"{r['dataset']['base']} + {r['dataset']['onpolicy']} | "
                f"{s['rollout_full_mean_mm']:.2f} / {s['rollout_full_final_mm']:.2f} | "
                f"{s['A_D_median_mm']:.2f} / {s['A_D_worst_mm']:.2f} | "
                f"{s['final_box_speed_max']:.3f} |")
    lines += ["", "Rollout error: the round's model predicting the planner's own executed "
              "trajectories from their first C+1 frames (full space, mean over the controlled "
              "frames / final frame). A-D: tuning target vs simulator final frame (full "
              "space). Row k's model plans; it is then fine-tuned on base + episodes of rows "
              "0..k into row k+1's model."]
    per_target = ["", "| round | target | mode | A-D (mm) | rollout mean (mm) | final box "
                  "speed (m/s) | box x range (m) |", "|---|---|---|---|---|---|---|"]
    for r in rounds:
        for x in r["executions"]:
            per_target.append(f"| {r['round']} | {x['target']} | {x['mode']} | "
                              f"{x['A_D_mm']:.2f} | {x['rollout_full_mean_mm']:.2f} | "
                              f"{x['final_box_speed']:.3f} | {x['box_x_min']:.3f} .. "
                              f"{x['box_x_max']:.3f} |")
    return "\n".join(lines + per_target) + "\n"


def _write_report(out: Path) -> list[dict]:
    rows = []
    for d in sorted((out / "rounds").glob("r[0-9][0-9]")):
        c = d / "collect.json"
        if not c.is_file():
            continue
        row = json.loads(c.read_text())
        t = d / "train.json"
        row["training"] = json.loads(t.read_text()) if t.is_file() else None
        rows.append(row)
    _atomic_json(out / ROUNDS_FILE, {"format": "gran_ddp.onpolicy/1",
                                     "run": json.loads((out / RUN_FILE).read_text()),
                                     "rounds": rows})
    tmp = out / ("." + TABLE_FILE + ".tmp")
    tmp.write_text("# On-policy aggregation rounds\n\n" + markdown_table(rows))
    os.replace(tmp, out / TABLE_FILE)
    return rows


def _check_run(out: Path, run: dict) -> None:
    path = out / RUN_FILE
    if path.is_file():
        def flat(d: dict) -> dict:
            return {**{k: v for k, v in d.items() if k != "settings"},
                    **dict(d.get("settings", {}))}

        old, new = flat(json.loads(path.read_text())), flat(run)
        changed = sorted(k for k in set(old) | set(new) if k not in ("rounds", "command")
                         and old.get(k) != new.get(k))
        if changed:
            raise OnPolicyError(f"{out} holds an on-policy run with other settings "
                                f"({', '.join(changed)} differ); use another --out or the "
                                "same arguments")
    _atomic_json(path, run)


def run_onpolicy(model_dir: str | Path, data: str | Path, targets: Sequence[str | Path],
                 out: str | Path, ocfg: OnPolicyConfig, engine: Any = None,
                 command: str = "", log: Callable[[str], None] | None = None,
                 stop_after: str | None = None) -> list[dict]:
    """Run (or resume) the loop of the module docstring; returns the rows of rounds.json.

    model_dir: the initial model (with its training config in the metadata); data: the base
    dataset directory; targets: tuning target files or directories; engine: a
    gran_common.engine TaskEngine for the executions (default: in this process).
    ``stop_after``: "plan:K", "collect:K" or "train:K" returns after that phase of round K
    (for tests of resume).
    """
    from gran_common.engine import LocalEngine
    from gran_model.data import load_dataset
    from gran_model.model_io import load_model
    from gran_model.training import train

    say = log or (lambda _msg: None)
    out, data, model_dir = Path(out), Path(data), Path(model_dir)
    pairs = load_tuning_targets(targets)
    base_entries, base_manifest = _base_entries(data)
    model0 = load_model(model_dir)
    tcfg0 = _train_config(model0)
    run = {"model_dir": str(model_dir.resolve()), "model_id": model0.model_id,
           "data": str(data.resolve()),
           "data_manifest_sha256": file_sha256(data / "manifest.json"),
           "targets": [{"name": t.name, "file": str(p.resolve()), "sha256": file_sha256(p),
                        "split": t.meta.get("split"), "seed": t.meta.get("seed")}
                       for p, t in pairs],
           "settings": ocfg.settings(), "rounds": ocfg.rounds, "command": command}
    out.mkdir(parents=True, exist_ok=True)
    _check_run(out, run)
    base_ids = {e["episode_id"] for e in base_entries}
    eng = engine if engine is not None else LocalEngine(1)
    collected: list[dict] = []
    try:
        for k in range(ocfg.rounds + 1):
            rdir = out / "rounds" / f"r{k:02d}"
            mdir = model_dir if k == 0 else out / "models" / f"r{k:02d}"
            model = load_model(mdir)
            # ---- collect: plan, execute, aggregate, report
            if (rdir / "collect.json").is_file():
                row = json.loads((rdir / "collect.json").read_text())
                collected += row["executions"]
            else:
                say(f"round {k}: planning on {len(pairs)} tuning targets with model "
                    f"{model.model_id[:12]}")
                t0 = time.perf_counter()
                plans = {t.name: plan_target(model, t, rdir / "plans" / f"{t.name}.npz", ocfg)
                         for p, t in pairs}
                t_plan = time.perf_counter() - t0
                if stop_after == f"plan:{k}":
                    return _write_report(out)
                tasks = []
                for p, t in pairs:
                    for mode in ocfg.modes:
                        eid = episode_id(k, t.name, mode)
                        if eid in base_ids:
                            raise OnPolicyError(f"episode id {eid!r} exists in the base "
                                                "dataset")
                        pf = rdir / "plans" / f"{t.name}.npz"
                        tasks.append(ExecutionTask(
                            str(out / "data" / "episodes" / eid), str(p.resolve()),
                            str(pf.resolve()), mode, model.pca, model.history, ocfg.u_max,
                            {"round": k, "model_id": model.model_id,
                             "target_file": str(p.resolve()), "target_sha256": file_sha256(p),
                             "plan_file": str(pf.resolve()), "plan_sha256": file_sha256(pf),
                             "plan_iterations": plans[t.name]["iterations"],
                             "plan_cost": plans[t.name]["cost"]}, ocfg.threads,
                            float(model.dt)))
                say(f"round {k}: {len(tasks)} executions on the {eng.name} engine")
                t0 = time.perf_counter()
                results = eng.map(execute_plan, tasks)
                t_exec = time.perf_counter() - t0
                errs = _rollout_errors(model, [Path(x.episode_dir) for x in tasks])
                execs = [{**r, **e, "round": k} for r, e in zip(results, errs)]
                collected += execs
                manifest = _write_dataset_manifest(out, base_entries, base_manifest, data,
                                                   collected)
                row = {"round": k, "model_id": model.model_id, "model_dir": str(mdir),
                       "plans": list(plans.values()), "executions": execs,
                       "summary": _summarise(execs, ocfg.modes),
                       "dataset": {"base": len(base_entries), "onpolicy": len(collected),
                                   "manifest_sha256": file_sha256(manifest)},
                       "seconds": {"plan": t_plan, "execute": t_exec}}
                _atomic_json(rdir / "collect.json", row)
                _write_report(out)
                say(f"round {k}: " + ", ".join(
                    f"{m} A-D median {s['A_D_median_mm']:.2f} mm, rollout "
                    f"{s['rollout_full_mean_mm']:.2f} mm" for m, s in row["summary"].items()))
            if stop_after == f"collect:{k}":
                return _write_report(out)
            if k == ocfg.rounds:
                break
            # ---- train M_{k+1} on base + rounds 0..k
            if not (rdir / "train.json").is_file():
                episodes, info = load_dataset(out / "data")
                n_on = sum(e.episode_id.startswith(EPISODE_PREFIX) for e in episodes)
                if n_on != len(collected):
                    raise OnPolicyError(f"{out / 'data'} lists {n_on} on-policy episodes, "
                                        f"rounds 0..{k} collected {len(collected)}")
                lr = ocfg.lr if ocfg.lr is not None else tcfg0.lr / 10.0
                cfg = dataclasses.replace(
                    tcfg0, epochs=ocfg.fine_tune_epochs, seed=ocfg.seed + k,
                    threads=ocfg.threads, device="cpu",
                    lr=tcfg0.lr if ocfg.retrain else lr,
                    lr_final=tcfg0.lr_final if ocfg.retrain else min(lr, tcfg0.lr_final))
                nxt = out / "models" / f"r{k + 1:02d}"
                say(f"round {k}: {'retraining' if ocfg.retrain else 'fine-tuning'} on "
                    f"{len(episodes)} episodes ({n_on} on-policy) into {nxt}")
                t0 = time.perf_counter()
                res = train(episodes, cfg, nxt, resume=True, dataset_info=info,
                            command_line=command, progress=False,
                            init_model=None if ocfg.retrain else model)
                t_train = time.perf_counter() - t0
                _atomic_json(rdir / "train.json", {
                    "model_dir": str(nxt), "model_id": res.model_id,
                    "init_model": None if ocfg.retrain else model.model_id,
                    "best_epoch": res.best_epoch,
                    "best_val_rollout_rmse_mm": 1e3 * res.best_val_rollout_rmse,
                    "epochs": cfg.epochs, "lr": cfg.lr, "seed": cfg.seed,
                    "episodes": len(episodes), "onpolicy_episodes": n_on,
                    "seconds": t_train})
                _write_report(out)
            if stop_after == f"train:{k}":
                return _write_report(out)
    finally:
        if engine is None:
            eng.close()
    return _write_report(out)
