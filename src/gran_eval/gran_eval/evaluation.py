"""Evaluation of a closed-loop run from its bag: the paper's Table I and Fig. 4, and more.

No ROS runtime: bags are read with `gran_common.bagio.read_messages` (rosbags).

Shapes (paper, Fig. 4 and Table I; all [n, 2] in the box frame, metres, particles matched by
index):
- A: the target in full space (`Target.positions`);
- B: A reconstructed through the PCA subspace, ``B = reconstruct(project(A))``;
- C: the model's reconstructed terminal state: the planned (nominal) state of the terminal
  frame, i.e. the newest block of the plan's stacked nominal state X_bar at that frame,
  reconstructed with the PCA basis;
- D: the simulator's terminal state, the /gran/cloud of the terminal frame.
PCA (paper eqs. PCA projection / reconstruction): ``z = W^T (q - mu)`` per coordinate and
``q = W z + mu`` with mu [n], W [n, m].

Terminal frame T: given, else the first plan's ``start_step + horizon`` (the task's last
frame; for the default episode 5 + 90 = 95), else the last recorded cloud. The plan used for
C is the last plan (bag order) whose nominal trajectory covers T (``start_step <= T <=
start_step + horizon``): the open-loop plan, or the newest re-plan of an MPC run.
The "plan in effect" at frame k (for tracking errors) is, likewise, the last plan covering k.
A plan's `start_step` is the frame of its first state X_bar_0 (the newest frame of that
stacked state, see docs/ARCHITECTURE.md), so X_bar_j describes frame start_step + j.

Metrics for the pairs A-D and B-C (Table I) and A-B (PCA error of the target), C-D (model vs
simulator at T), Drec-C (D reconstructed through the subspace vs C): RMSE, MSE and
per-coordinate RMSE (correspondence by index), Chamfer and EMD (see gran_eval.metrics).
Per step k: tracking error = RMS over reduced particles of ||z_k - z_bar_k|| [m] between the
measured /gran/subspace_state and the plan in effect, and box x error [m] (/gran/box_state
minus the plan's box x); one-step prediction error = RMS over reduced particles of
||z_pred_k - z_k|| [m] between /gran/subspace_prediction of frame k (made at k-1) and the
projection of frame k.
"""
from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gran_common import topics
from gran_common.bagio import cloud_positions, read_messages
from gran_eval import metrics
from gran_model.pca import PCABasis
from gran_model.stacked_state import StackedLayout, box_coordinate

MODE_NAMES = {0: "open_loop", 1: "feedback", 2: "mpc", 3: "safe", 4: "scripted"}
PAIRS = {"A_D": ("A", "D"), "B_C": ("B", "C"), "A_B": ("A", "B"), "C_D": ("C", "D"),
         "Drec_C": ("Drec", "C")}
RUN_TOPICS = (topics.CLOUD, topics.BOX_STATE, topics.SUBSPACE_STATE, topics.SUBSPACE_PREDICTION,
              topics.BOX_COMMAND, topics.PLAN, topics.EPISODE_INFO, topics.WALLS)


class EvaluationError(ValueError):
    """Input that cannot be evaluated (the message names the problem)."""


# --------------------------------------------------------------------------------------------
# PCA basis and target

# The one PCA projection of the project is gran_model.pca.PCABasis (numpy only: importing it
# does not import torch); ``Basis`` is its name here.
Basis = PCABasis


def _basis(mean: Any, W: Any, eigenvalues: Any = None) -> PCABasis:
    try:
        return PCABasis(mean, W, eigenvalues)
    except ValueError as exc:
        raise EvaluationError(f"PCA basis: {exc}") from exc


def as_basis(obj: Any) -> PCABasis | None:
    """PCABasis from None, a PCABasis, an object with `mean` and `W`, or a mapping with keys
    "mean" and "W" (optional "eigenvalues")."""
    if obj is None or isinstance(obj, PCABasis):
        return obj
    if isinstance(obj, Mapping):
        if "mean" in obj and "W" in obj:
            return _basis(obj["mean"], obj["W"], obj.get("eigenvalues"))
        raise EvaluationError(f"a PCA mapping needs keys 'mean' and 'W', got {sorted(obj)}")
    if hasattr(obj, "mean") and hasattr(obj, "W"):
        return _basis(obj.mean, obj.W, getattr(obj, "eigenvalues", None))
    raise EvaluationError(f"cannot use {type(obj).__name__} as a PCA basis (needs mean and W)")


def load_basis(path: str | Path) -> PCABasis:
    """PCA basis from a model directory (metadata.json, key "pca"), a JSON file (the "pca"
    dict or one with "mean" and "W") or an .npz with arrays mean and W."""
    path = Path(path)
    if path.is_dir():
        path = path / "metadata.json"
    if not path.is_file():
        raise EvaluationError(f"PCA basis source {path} does not exist (expected a model "
                              f"directory with metadata.json, a .json or an .npz file)")
    if path.suffix == ".npz":
        with np.load(path, allow_pickle=False) as data:
            if "mean" not in data or "W" not in data:
                raise EvaluationError(f"{path}: needs arrays 'mean' and 'W', has {data.files}")
            eig = data["eigenvalues"] if "eigenvalues" in data else None
            return _basis(data["mean"], data["W"], eig if eig is not None and eig.size else None)
    try:
        meta = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise EvaluationError(f"{path}: not valid JSON ({exc})") from exc
    src = meta.get("pca", meta) if isinstance(meta, dict) else None
    if not isinstance(src, dict) or "mean" not in src or "W" not in src:
        raise EvaluationError(f"{path}: no PCA basis (a 'pca' entry or keys 'mean' and 'W')")
    return _basis(src["mean"], src["W"], src.get("eigenvalues"))


@dataclass
class Target:
    """A target shape: positions [n, 2] (box frame, m), a name, optionally its PCA basis."""

    positions: np.ndarray
    name: str = ""
    basis: PCABasis | None = None

    def __post_init__(self) -> None:
        self.positions = np.asarray(self.positions, dtype=np.float64)
        if self.positions.ndim != 2 or self.positions.shape[1] != 2 or not len(self.positions):
            raise EvaluationError(f"target positions must have shape [n >= 1, 2], got "
                                  f"{self.positions.shape}")
        if not np.all(np.isfinite(self.positions)):
            raise EvaluationError("target positions contain NaN or infinite values")
        self.basis = as_basis(self.basis)


def load_target(path: str | Path) -> Target:
    """Target from .npz (array "positions" [n, 2]; optional "mean", "W", and the name in
    "name" or in "meta_json" as gran_ddp.targets writes it), .json (keys "positions", optional
    "name", "mean", "W" or "pca"), .npy ([n, 2]), or a gran_ddp preset name ("example1")."""
    path = Path(path)
    if not path.is_file() and not path.suffix:
        try:
            from gran_ddp import targets as ddp_targets
        except ImportError:
            ddp_targets = None
        if ddp_targets is not None and str(path) in ddp_targets.PRESETS:
            t = ddp_targets.load_target(str(path))
            return Target(t.positions, name=t.name)
    if not path.is_file():
        raise EvaluationError(f"target file {path} does not exist")
    if path.suffix == ".npy":
        return Target(np.load(path, allow_pickle=False), name=path.stem)
    if path.suffix == ".npz":
        with np.load(path, allow_pickle=False) as data:
            if "positions" not in data:
                raise EvaluationError(f"{path}: needs an array 'positions' [n, 2], has "
                                      f"{data.files}")
            basis = _basis(data["mean"], data["W"]) if "mean" in data and "W" in data else None
            name = str(data["name"]) if "name" in data else path.stem
            if "meta_json" in data:
                try:
                    name = str(json.loads(str(data["meta_json"])).get("name", name))
                except (json.JSONDecodeError, AttributeError):
                    pass
            return Target(data["positions"], name=name, basis=basis)
    if path.suffix == ".json":
        try:
            d = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise EvaluationError(f"{path}: not valid JSON ({exc})") from exc
        if not isinstance(d, dict) or "positions" not in d:
            raise EvaluationError(f"{path}: needs a key 'positions' ([[x, y], ...])")
        pca = d.get("pca") or ({"mean": d["mean"], "W": d["W"]} if "mean" in d and "W" in d
                               else None)
        return Target(d["positions"], name=str(d.get("name", path.stem)), basis=as_basis(pca))
    raise EvaluationError(f"target file {path}: suffix {path.suffix!r} is not one of .npz, "
                          f".json, .npy")


# --------------------------------------------------------------------------------------------
# Run data from a bag

def newest_block(X: np.ndarray, num_modes: int, history: int) -> tuple[np.ndarray, np.ndarray]:
    """Split the newest frame of stacked states X [..., n] (n = (C+1)(2m+2), oldest block
    first; layout of gran_model.stacked_state) into reduced coordinates [..., m, 2] and the
    box coordinate p [..., 2] (= the box position for a box at rest)."""
    X = np.asarray(X, dtype=np.float64)
    try:
        z, box = StackedLayout(num_modes, history).unstack(X)
    except ValueError as exc:
        raise EvaluationError(f"stacked state has length {X.shape[-1]}; (C+1)(2m+2) = "
                              f"{(history + 1) * (2 * num_modes + 2)} for C={history}, "
                              f"m={num_modes} ({exc})") from exc
    return z[..., -1, :, :], box[..., -1, :]


@dataclass
class PlanRecord:
    """One /gran/plan message as arrays (see gran_msgs/msg/Plan.msg)."""

    index: int
    start_step: int
    horizon: int
    num_modes: int
    history: int
    nominal_states: np.ndarray    # [N+1, n]
    nominal_controls: np.ndarray  # [N, m_u] m/s^2
    cost_per_iteration: np.ndarray
    final_cost: float
    iterations: int
    converged: bool
    termination: str
    target_name: str
    model_id: str

    @property
    def end_step(self) -> int:
        return self.start_step + self.horizon

    def covers(self, k: int) -> bool:
        return self.start_step <= k <= self.end_step

    def nominal_at(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Nominal reduced coordinates [m, 2] and box position [2] of frame k."""
        if not self.covers(k):
            raise EvaluationError(f"plan {self.index} covers frames {self.start_step}.."
                                  f"{self.end_step}, not {k}")
        return newest_block(self.nominal_states[k - self.start_step], self.num_modes,
                            self.history)

    def nominal_box_x(self) -> np.ndarray:
        """[N+1] nominal box position x (m) of frames start_step .. end_step (exact read-out
        b = (p_C + p_{C-1}) / 2 of the box coordinates, gran_model.stacked_state)."""
        L = StackedLayout(self.num_modes, self.history)
        return L.box_position(np.asarray(self.nominal_states, dtype=np.float64))[:, 0]


@dataclass
class RunData:
    """What a closed-loop bag holds, by frame index."""

    clouds: dict[int, np.ndarray] = field(default_factory=dict)        # [n, 2]
    box: dict[int, np.ndarray] = field(default_factory=dict)           # [x, vx, ax]
    states: dict[int, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    predictions: dict[int, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    commands: dict[int, dict[str, Any]] = field(default_factory=dict)
    plans: list[PlanRecord] = field(default_factory=list)
    walls: np.ndarray | None = None
    info: dict[str, Any] = field(default_factory=dict)
    frame_dt: float = topics.FRAME_DT
    notes: list[str] = field(default_factory=list)

    def plan_for(self, k: int) -> PlanRecord | None:
        """The last plan whose nominal trajectory covers frame k."""
        for p in reversed(self.plans):
            if p.covers(k):
                return p
        return None


def _stamp(msg: Any) -> float:
    return msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9


def _reduced(msg: Any) -> tuple[np.ndarray, np.ndarray]:
    m = int(msg.num_modes)
    coords = np.asarray(msg.coords, dtype=np.float64)
    if coords.size != 2 * m:
        raise EvaluationError(f"SubspaceState step {msg.step}: {coords.size} coords for "
                              f"num_modes={m} (expected {2 * m})")
    return coords.reshape(m, 2), np.array([msg.box_x, msg.box_y], dtype=np.float64)


def read_run(path: str | Path) -> RunData:
    """Read the run topics of a bag (a cut-off bag is recovered first)."""
    run = RunData()
    msgs = list(read_messages(path, RUN_TOPICS))
    for topic, _t, _ns, msg in msgs:
        if topic == topics.EPISODE_INFO:
            run.info = {k: getattr(msg, k) for k in ("episode_id", "material", "num_particles",
                                                     "num_frames", "settle_frames", "frame_dt",
                                                     "box_width", "box_height")}
            run.frame_dt = float(msg.frame_dt) or run.frame_dt
    dups = 0
    for topic, _t, _ns, msg in msgs:
        if topic == topics.CLOUD:
            k = int(round(_stamp(msg) / run.frame_dt))
            dups += k in run.clouds
            run.clouds[k] = cloud_positions(msg)
        elif topic == topics.WALLS:
            run.walls = cloud_positions(msg)
        elif topic == topics.BOX_STATE:
            run.box[int(msg.step)] = np.array([msg.x, msg.vx, msg.ax], dtype=np.float64)
        elif topic == topics.SUBSPACE_STATE:
            run.states[int(msg.step)] = _reduced(msg)
        elif topic == topics.SUBSPACE_PREDICTION:
            run.predictions[int(msg.step)] = _reduced(msg)
        elif topic == topics.BOX_COMMAND:
            run.commands[int(msg.step)] = {
                "accel": float(msg.accel_x), "feedforward": float(msg.feedforward),
                "feedback": float(msg.feedback), "clipped": bool(msg.clipped),
                "mode": int(msg.mode)}
        elif topic == topics.PLAN:
            N, n, mu = int(msg.horizon), int(msg.state_dim), int(msg.control_dim)
            xs = np.asarray(msg.nominal_states, dtype=np.float64)
            us = np.asarray(msg.nominal_controls, dtype=np.float64)
            if xs.size != (N + 1) * n or us.size != N * mu:
                raise EvaluationError(f"plan {len(run.plans)}: nominal_states has {xs.size} "
                                      f"values (expected (N+1)*n = {(N + 1) * n}), "
                                      f"nominal_controls {us.size} (expected {N * mu})")
            run.plans.append(PlanRecord(
                index=len(run.plans), start_step=int(msg.start_step), horizon=N,
                num_modes=int(msg.num_modes), history=int(msg.history),
                nominal_states=xs.reshape(N + 1, n), nominal_controls=us.reshape(N, mu),
                cost_per_iteration=np.asarray(msg.cost_per_iteration, dtype=np.float64),
                final_cost=float(msg.final_cost), iterations=int(msg.iterations),
                converged=bool(msg.converged), termination=str(msg.termination),
                target_name=str(msg.target_name), model_id=str(msg.model_id)))
    if dups:
        run.notes.append(f"{dups} frames had more than one cloud; the last one was used")
    return run


# --------------------------------------------------------------------------------------------
# Evaluation

@dataclass
class EvalResult:
    """Metrics (JSON-able), per-step series and the four shapes for the report."""

    metrics: dict[str, Any]
    shapes: dict[str, np.ndarray]
    series: dict[str, np.ndarray]
    run: RunData


def _f(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def pair_metrics(a: np.ndarray, b: np.ndarray, with_emd: bool = True) -> dict[str, Any]:
    """RMSE, MSE, per-coordinate RMSE, Chamfer and EMD (W1) between two clouds [n, 2]."""
    out: dict[str, Any] = {"chamfer": metrics.chamfer(a, b)}
    if len(a) == len(b):
        per = metrics.rmse_per_coordinate(a, b)
        out.update(rmse=metrics.rmse(a, b), mse=metrics.mse(a, b), rmse_x=float(per[0]),
                   rmse_y=float(per[1]))
        if with_emd:
            out["emd"] = metrics.emd(a, b)
    return out


def _rms_rows(e: np.ndarray) -> float:
    """sqrt(mean_i ||e_i||^2) for e [m, 2]."""
    return float(np.sqrt(np.mean(np.sum(e ** 2, axis=-1))))


def evaluate_run(run: RunData, target: Target | None = None, basis: Any = None,
                 terminal_frame: int | None = None, with_emd: bool = True) -> EvalResult:
    """Evaluate one run (see module docstring). `basis` overrides the target's basis."""
    basis = as_basis(basis) if basis is not None else (target.basis if target else None)
    notes = list(run.notes)
    m: dict[str, Any] = {"num_plans": len(run.plans), "frames": len(run.clouds),
                         "episode_id": run.info.get("episode_id", "")}
    if not run.clouds:
        raise EvaluationError("the bag has no /gran/cloud messages: nothing to evaluate")
    first_plan = run.plans[0] if run.plans else None
    if terminal_frame is None:
        terminal_frame = first_plan.end_step if first_plan else max(run.clouds)
    T = int(terminal_frame)
    if T not in run.clouds:  # a cut-off run is not scored on another frame without asking
        raise EvaluationError(f"the bag has no cloud of the terminal frame {T} (last cloud: "
                              f"frame {max(run.clouds)}; was the run cut off?); pass "
                              f"--terminal-frame {max(run.clouds)} to score that frame")
    if not np.all(np.isfinite(run.clouds[T])):
        raise EvaluationError(f"the cloud of the terminal frame {T} holds NaN or inf")
    m["terminal_frame"] = T
    shapes: dict[str, np.ndarray] = {"D": run.clouds[T]}
    if target is not None:
        shapes["A"] = target.positions
        m["target_name"] = target.name
    plan_T = run.plan_for(T)
    if basis is not None:
        if basis.num_particles != len(run.clouds[T]):
            raise EvaluationError(f"PCA basis has {basis.num_particles} particles, the clouds "
                                  f"have {len(run.clouds[T])}")
        shapes["Drec"] = basis.reconstruct(basis.project(run.clouds[T]))
        if target is not None:
            shapes["B"] = basis.reconstruct(basis.project(target.positions))
        if plan_T is not None:
            z_c, _box = plan_T.nominal_at(T)
            if z_c.shape[0] != basis.num_modes:
                raise EvaluationError(f"plan has {z_c.shape[0]} modes, PCA basis "
                                      f"{basis.num_modes}")
            shapes["C"] = basis.reconstruct(z_c)
            m["plan_for_C"] = plan_T.index
    else:
        notes.append("no PCA basis (--model or a target with mean and W): B, C not computed")
    if plan_T is None:
        notes.append(f"no plan covers the terminal frame {T}: C not computed")
    if target is None:
        notes.append("no target given: A, B not computed")
    for name, (p, q) in PAIRS.items():
        if p in shapes and q in shapes:
            m[name] = pair_metrics(shapes[p], shapes[q], with_emd)
            bad = [k for k, v in m[name].items() if isinstance(v, float) and not
                   math.isfinite(v)]
            if bad:
                raise EvaluationError(f"metric {name} ({p} vs {q}) is not finite in {bad}: "
                                      "the bag holds non-finite states or plans")
    # ----- per-step tracking and prediction errors
    steps, trk, box_err = [], [], []
    for k in sorted(run.states):
        p = run.plan_for(k)
        if p is None:
            continue
        z_nom, b_nom = p.nominal_at(k)
        z, b = run.states[k]
        if z.shape != z_nom.shape:
            raise EvaluationError(f"frame {k}: measured state has {z.shape[0]} modes, plan "
                                  f"{z_nom.shape[0]}")
        steps.append(k)
        trk.append(_rms_rows(z - z_nom))
        # box coordinates p = x + (T/2) vx on both sides (gran_model.stacked_state): the box
        # entries the feedback compares; the measured one from BoxState when it was recorded
        if k in run.box:
            x, vx = run.box[k][0], run.box[k][1]
            bx = float(box_coordinate([x, 0.0], [vx, 0.0], run.frame_dt)[0])
        else:
            bx = b[0]
        box_err.append(bx - b_nom[0])
    series: dict[str, np.ndarray] = {"track_steps": np.array(steps, dtype=int),
                                     "track_err": np.array(trk), "box_err": np.array(box_err)}
    if trk:
        m["tracking"] = {"rms": float(np.sqrt(np.mean(np.square(trk)))), "max": max(trk),
                         "final": trk[-1], "box_x_rms": float(np.sqrt(np.mean(
                             np.square(box_err)))), "box_x_final": float(box_err[-1]),
                         "steps": len(trk)}
    pk = [k for k in sorted(run.predictions) if k in run.states]
    pred = [_rms_rows(run.predictions[k][0] - run.states[k][0]) for k in pk]
    series["pred_steps"] = np.array(pk, dtype=int)
    series["pred_err"] = np.array(pred)
    if pred:
        m["prediction"] = {"rms": float(np.sqrt(np.mean(np.square(pred)))),
                           "mean": float(np.mean(pred)), "max": float(np.max(pred)),
                           "steps": len(pred)}
    # ----- commands and plans
    if run.commands:
        cmds = [run.commands[k] for k in sorted(run.commands)]
        modes = [c["mode"] for c in cmds]
        mode = max(set(modes), key=modes.count)
        m["mode"] = MODE_NAMES.get(mode, str(mode))
        m["commands"] = {"count": len(cmds), "clipped": sum(c["clipped"] for c in cmds),
                         "safe": sum(c["mode"] == 3 for c in cmds),
                         "feedback_rms": float(np.sqrt(np.mean([c["feedback"] ** 2
                                                                for c in cmds]))),
                         "accel_max_abs": float(max(abs(c["accel"]) for c in cmds))}
    if first_plan is not None:
        m["plan"] = {"initial_cost": _f(float(first_plan.cost_per_iteration[0]))
                     if first_plan.cost_per_iteration.size else None,
                     "final_cost": _f(first_plan.final_cost),
                     "iterations": first_plan.iterations, "converged": first_plan.converged,
                     "termination": first_plan.termination, "horizon": first_plan.horizon,
                     "start_step": first_plan.start_step, "target_name": first_plan.target_name,
                     "model_id": first_plan.model_id}
    m["notes"] = notes
    return EvalResult(metrics=m, shapes=shapes, series=series, run=run)


def evaluate_bag(path: str | Path, target: Target | None = None, basis: Any = None,
                 terminal_frame: int | None = None) -> EvalResult:
    """read_run + evaluate_run."""
    return evaluate_run(read_run(path), target, basis, terminal_frame)


# --------------------------------------------------------------------------------------------
# Report

def _fmt(x: Any, scale: float = 1.0, digits: int = 3) -> str:
    if x is None:
        return "-"
    if isinstance(x, float):
        return f"{x * scale:.{digits}f}" if math.isfinite(x) else str(x)
    return str(x)


def _get(m: Mapping[str, Any], *keys: str) -> Any:
    for k in keys:
        if not isinstance(m, Mapping) or k not in m:
            return None
        m = m[k]
    return m


def markdown_report(result: EvalResult, title: str = "Closed-loop run") -> str:
    """The report text (markdown) of one run; figures are referenced by file name."""
    m = result.metrics
    lines = [f"# {title}", "",
             f"- episode: `{m.get('episode_id', '')}`, mode: {m.get('mode', '-')}, "
             f"terminal frame: {m['terminal_frame']}, plans: {m['num_plans']}",
             f"- target: {m.get('target_name', '-')}", "",
             "## Target vs terminal state (paper Table I)", "",
             "Particles matched by index; RMSE = sqrt(mean_i |a_i - b_i|^2). "
             "Chamfer: mean of both nearest-neighbour directions; EMD: Wasserstein-1.", "",
             "| pair | RMSE [1e-3 m] | MSE [1e-3 m^2] | RMSE x | RMSE y | Chamfer [1e-3 m] "
             "| EMD [1e-3 m] |", "|---|---|---|---|---|---|---|"]
    labels = {"A_D": "A-D full space", "B_C": "B-C reconstructed", "A_B": "A-B (PCA of target)",
              "C_D": "C-D (model vs simulator)", "Drec_C": "Drec-C (subspace)"}
    for key, label in labels.items():
        if key in m:
            p = m[key]
            lines.append(f"| {label} | {_fmt(p.get('rmse'), 1e3)} | {_fmt(p.get('mse'), 1e3)} "
                         f"| {_fmt(p.get('rmse_x'), 1e3)} | {_fmt(p.get('rmse_y'), 1e3)} "
                         f"| {_fmt(p.get('chamfer'), 1e3)} | {_fmt(p.get('emd'), 1e3)} |")
    lines += ["", "## Tracking and prediction", ""]
    t, pr = m.get("tracking"), m.get("prediction")
    if t:
        lines.append(f"- tracking error (subspace, RMS over reduced particles): RMS "
                     f"{t['rms'] * 1e3:.3f} mm, max {t['max'] * 1e3:.3f} mm, final "
                     f"{t['final'] * 1e3:.3f} mm over {t['steps']} frames; box x error RMS "
                     f"{t['box_x_rms'] * 1e3:.3f} mm, final {t['box_x_final'] * 1e3:.3f} mm")
    if pr:
        lines.append(f"- one-step prediction error: RMS {pr['rms'] * 1e3:.3f} mm, max "
                     f"{pr['max'] * 1e3:.3f} mm over {pr['steps']} frames")
    if m.get("commands"):
        c = m["commands"]
        lines.append(f"- commands: {c['count']}, clipped {c['clipped']}, safe holds "
                     f"{c['safe']}, feedback RMS {c['feedback_rms']:.4f} m/s^2, max |a| "
                     f"{c['accel_max_abs']:.3f} m/s^2")
    if m.get("plan"):
        p = m["plan"]
        lines.append(f"- first plan: cost {_fmt(p['initial_cost'])} -> {_fmt(p['final_cost'])}"
                     f" in {p['iterations']} iterations ({p['termination'] or '-'}), horizon "
                     f"{p['horizon']} from frame {p['start_step']}")
    lines += ["", "## Figures", "", "![shapes](shapes.png)", "", "![cost](cost.png)", "",
              "![box x](box_x.png)", "", "![controls](controls.png)", "",
              "![errors](errors.png)", "",
              "![episode in the world frame, target outline dashed](episode.gif)", ""]
    if m.get("notes"):
        lines += ["## Notes", ""] + [f"- {n}" for n in m["notes"]] + [""]
    return "\n".join(lines)


def write_figures(result: EvalResult, out: Path) -> list[Path]:
    """cost.png, box_x.png, shapes.png (Fig. 4 style 2x2), controls.png, errors.png; returns
    the paths."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run, files = result.run, []
    # cost per iteration
    fig, ax = plt.subplots(figsize=(5, 3.5))
    for p in run.plans:
        if p.cost_per_iteration.size:
            ax.plot(np.arange(p.cost_per_iteration.size), p.cost_per_iteration,
                    marker="." if p.index == 0 else None, alpha=1.0 if p.index == 0 else 0.35,
                    label=f"plan {p.index} (frame {p.start_step})" if p.index < 3 else None)
    ax.set_xlabel("iteration")
    ax.set_ylabel("cost J")
    ax.set_title("Cost per iteration")
    if run.plans:
        ax.legend(fontsize=7)
    fig.tight_layout()
    files.append(out / "cost.png")
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)
    # box x over time
    fig, ax = plt.subplots(figsize=(5, 3.5))
    if run.box:
        ks = np.array(sorted(run.box))
        ax.plot(ks * run.frame_dt, [run.box[k][0] for k in ks], "k-", label="measured")
    for p in run.plans[:1] + run.plans[-1:] if len(run.plans) > 1 else run.plans:
        ks = np.arange(p.start_step, p.end_step + 1)
        ax.plot(ks * run.frame_dt, p.nominal_box_x(), "--", label=f"plan {p.index} nominal")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("box x [m]")
    ax.set_title("Box x position")
    ax.legend(fontsize=7)
    fig.tight_layout()
    files.append(out / "box_x.png")
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)
    # shapes A, B, C, D
    fig, axes = plt.subplots(2, 2, figsize=(7, 6), sharex=True, sharey=True)
    panels = [("A", "target (full space)", "#7b2d8e"), ("B", "target reconstructed", "#1f5fbf"),
              ("C", "model terminal, reconstructed", "#1f5fbf"),
              ("D", "simulator terminal", "#7b2d8e")]
    for ax, (key, label, color) in zip(axes.ravel(), panels):
        if run.walls is not None and len(run.walls):
            ax.scatter(run.walls[:, 0], run.walls[:, 1], s=2, c="0.55", marker="s")
        if key in result.shapes:
            q = result.shapes[key]
            ax.scatter(q[:, 0], q[:, 1], s=3, c=color)
        else:
            ax.text(0.5, 0.5, "not available", ha="center", transform=ax.transAxes)
        ax.set_title(f"({key}) {label}", fontsize=9)
        ax.set_aspect("equal", adjustable="box")
    for ax in axes[-1]:
        ax.set_xlabel("x [m] (box frame)")
    for ax in axes[:, 0]:
        ax.set_ylabel("y [m]")
    fig.tight_layout()
    files.append(out / "shapes.png")
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)
    # controls: commanded vs nominal
    fig, ax = plt.subplots(figsize=(5, 3.5))
    if run.commands:
        ks = np.array(sorted(run.commands))
        ax.step(ks, [run.commands[k]["accel"] for k in ks], where="post", color="k",
                label="commanded")
        ax.step(ks, [run.commands[k]["feedforward"] for k in ks], where="post", color="0.6",
                linestyle=":", label="feed-forward")
    for p in run.plans[:1]:
        ks = np.arange(p.start_step, p.end_step)
        ax.step(ks, p.nominal_controls[:, 0], where="post", linestyle="--",
                label=f"plan {p.index} nominal")
    ax.set_xlabel("step k")
    ax.set_ylabel("box acceleration [m/s^2]")
    ax.set_title("Controls")
    if run.commands or run.plans:
        ax.legend(fontsize=7)
    fig.tight_layout()
    files.append(out / "controls.png")
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)
    # per-step errors
    fig, ax = plt.subplots(figsize=(5, 3.5))
    s = result.series
    if s["track_err"].size:
        ax.plot(s["track_steps"], s["track_err"] * 1e3, label="tracking |z - z_nominal|")
    if s["pred_err"].size:
        ax.plot(s["pred_steps"], s["pred_err"] * 1e3, label="one-step prediction")
    ax.set_xlabel("frame")
    ax.set_ylabel("RMS error [mm]")
    ax.set_title("Subspace errors per frame")
    if s["track_err"].size or s["pred_err"].size:
        ax.legend(fontsize=7)
    fig.tight_layout()
    files.append(out / "errors.png")
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)
    return files


def write_report(result: EvalResult, out: str | Path, title: str = "Closed-loop run",
                 figures: bool = True) -> dict[str, Path]:
    """Write out/metrics.json, out/report.md and (figures=True) the PNG figures."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"metrics": out / "metrics.json", "report": out / "report.md"}
    paths["metrics"].write_text(json.dumps(result.metrics, indent=2, sort_keys=True,
                                           default=_json_default) + "\n")
    paths["report"].write_text(markdown_report(result, title))
    if figures:
        for p in write_figures(result, out):
            paths[p.stem] = p
        from gran_eval.animation import write_episode_gif
        gif = write_episode_gif(result.run, out, result.shapes.get("A"))
        if gif is not None:
            paths["episode"] = gif
    return paths


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


COMPARE_COLUMNS = (
    ("mode", ("mode",), None), ("RMSE A-D [1e-3 m]", ("A_D", "rmse"), 1e3),
    ("MSE A-D [1e-3 m^2]", ("A_D", "mse"), 1e3), ("RMSE B-C [1e-3 m]", ("B_C", "rmse"), 1e3),
    ("MSE B-C [1e-3 m^2]", ("B_C", "mse"), 1e3), ("Chamfer A-D [1e-3 m]", ("A_D", "chamfer"), 1e3),
    ("EMD A-D [1e-3 m]", ("A_D", "emd"), 1e3), ("tracking RMS [mm]", ("tracking", "rms"), 1e3),
    ("prediction RMS [mm]", ("prediction", "rms"), 1e3), ("final cost", ("plan", "final_cost"),
                                                          1.0),
    ("plans", ("num_plans",), None))


def compare_runs(runs: Mapping[str, Mapping[str, Any]] | Sequence[tuple[str, Mapping]]) -> str:
    """One markdown table comparing runs: {label: metrics dict (EvalResult.metrics or a
    metrics.json)}, e.g. open-loop vs feedback vs MPC."""
    items = list(runs.items()) if isinstance(runs, Mapping) else list(runs)
    if not items:
        raise EvaluationError("compare_runs needs at least one run")
    head = "| run | " + " | ".join(c[0] for c in COMPARE_COLUMNS) + " |"
    lines = [head, "|" + "---|" * (len(COMPARE_COLUMNS) + 1)]
    for label, m in items:
        cells = []
        for _name, keys, scale in COMPARE_COLUMNS:
            v = _get(m, *keys)
            cells.append(_fmt(v, scale) if scale is not None and isinstance(v, float)
                         else ("-" if v is None else str(v)))
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
