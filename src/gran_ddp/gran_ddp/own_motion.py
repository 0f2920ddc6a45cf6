"""The learned model on the targets' own motions: how far the model's prediction of the very
motion that made a target ends from that target.

A target is made by the simulator from a recorded box motion, so re-simulating that motion
lands on the target exactly (gran_eval.target_baselines, "own motion"). Rolling the learned
model out from the target's initial frames with the same commands measures what the planner
can at best expect from its model on that target: a plan that the model says reaches the
target is off by about this much in the simulator, and a model that mispredicts the own
motion leaves the planner searching for a different one. Per target (full space, particles
matched by index, frame N = the target frame)::

    model_vs_target   RMSE between the model's reconstructed frame N and the target cloud A
    model_vs_floor    the same against A reconstructed through the PCA basis (B), i.e. the
                      model's error in the subspace without the reconstruction floor

:func:`own_motion_trajectory` re-simulates the motion and gives the same error per frame
against the simulator (where along the motion the model departs from it).

:func:`rest_creep` is a known answer instead: the target cloud (sand that settled, box at
rest) held as a resting history, zero command; sand at rest in a box at rest stays at rest
(the simulator's settled layers move < 1 mm/s), so whatever the model's cloud moves is error.

Lengths in m.  The output document ``{"format": FORMAT, "model": id, "targets": {name:
{"model_vs_target", "model_vs_floor", "steps", "split"}}}`` is read by gran_eval.results.
"""
from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from gran_ddp.granular_system import GranularSystem
from gran_ddp.planner import initial_state
from gran_ddp.targets import Target, TargetError, episode_accels, recorded_config

FORMAT = "gran_ddp.own_motion/1"

__all__ = ["FORMAT", "own_motion_error", "own_motion_errors", "own_motion_trajectory",
           "rest_creep"]


def _rmse(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """RMS particle distance of clouds [..., P, 2] -> [...] (m)."""
    return np.sqrt(np.mean(np.sum((a - b) ** 2, axis=-1), axis=-1))


def _model_rollout(model: Any, target: Target, system: GranularSystem) -> np.ndarray:
    """Stacked states [N + 1, n] of the model driven by the target's own commands [N]."""
    if target.reference_accels is None:
        raise TargetError(f"target {target.name!r} records no motion (reference_accels)")
    target.check(model.pca.num_particles)
    U = np.asarray(target.reference_accels, dtype=np.float64).reshape(-1, 1)
    if U.shape[0] < 1 or not np.all(np.isfinite(U)):
        raise TargetError(f"target {target.name!r}: reference_accels must be finite and "
                          f"non-empty, got shape {U.shape}")
    return _rollout(system, initial_state(model, target), U)


def _rollout(system: GranularSystem, x0: np.ndarray, U: np.ndarray) -> np.ndarray:
    """Stacked states [N + 1, n] (float64) of the fast rollout from x0 [n] under U [N, 1]."""
    X = system.fast.rollout(x0[None], U[None])
    return np.asarray(X.detach().cpu().numpy() if hasattr(X, "detach") else X,
                      dtype=np.float64)[0]


def own_motion_trajectory(model: Any, target: Target, system: GranularSystem | None = None,
                          ) -> dict[str, np.ndarray]:
    """Per frame k = 0..N of the controlled motion: {"model_vs_sim" [N + 1], "floor" [N + 1]}
    (m), the model's reconstructed cloud vs the simulator's re-simulation of the target's own
    motion (its recorded config and seed), and that frame's PCA reconstruction floor; and
    "accel" [N] (m/s^2). Raises TargetError when the target records no motion or config."""
    from gran_sim.episodes import run_episodes

    system = GranularSystem(model) if system is None else system
    X = _model_rollout(model, target, system)
    cfg = recorded_config(target)
    C1 = int(cfg.settle_frames)
    U = np.asarray(target.reference_accels, dtype=np.float64).reshape(-1)
    ep = run_episodes(cfg, episode_accels(U, C1)[None], [int(target.meta.get("seed", 0))],
                      widths=[float(target.box_width or cfg.scene.box_width)], batch_size=1)[0]
    sim = np.asarray(ep.positions[C1 - 1:C1 + len(U)], dtype=np.float64)  # [N + 1, P, 2]
    pred = model.pca.reconstruct(np.stack([system.layout.unstack(x)[0][-1] for x in X]))
    floor = model.pca.reconstruct(model.pca.project(sim))
    return {"model_vs_sim": _rmse(pred, sim), "floor": _rmse(floor, sim), "accel": U}


def own_motion_error(model: Any, target: Target, system: GranularSystem | None = None,
                     ) -> dict[str, float]:
    """Model rollout of ``target.reference_accels`` [N] (m/s^2) from the target's initial
    frames; returns {"model_vs_target", "model_vs_floor"} in m and "steps" N. Raises
    TargetError when the target records no motion or does not fit the model."""
    system = GranularSystem(model) if system is None else system
    X = _model_rollout(model, target, system)
    layout = system.layout
    predicted = model.pca.reconstruct(layout.unstack(X[-1])[0][-1])   # [P, 2]
    floor = model.pca.reconstruct(model.pca.project(target.positions))
    return {"model_vs_target": float(_rmse(predicted, target.positions)),
            "model_vs_floor": float(_rmse(predicted, floor)), "steps": int(X.shape[0] - 1)}


def own_motion_errors(model: Any, targets: Sequence[Target],
                      system: GranularSystem | None = None) -> dict[str, Any]:
    """The document of the module docstring for ``targets``."""
    system = GranularSystem(model) if system is None else system
    out: dict[str, Any] = {}
    for target in targets:
        row = own_motion_error(model, target, system)
        row["split"] = target.meta.get("split")
        out[target.name] = row
    return {"format": FORMAT, "model": model.model_id, "targets": out}


def rest_creep(model: Any, target: Target, seconds: float = 1.0,
               system: GranularSystem | None = None) -> float:
    """RMS particle displacement [m] of the model's reconstructed cloud over ``seconds`` of
    zero command from rest: the history is ``target.positions`` [P, 2] repeated over the C+1
    frames (zero velocity), the box at rest at the target's ``meta["final_box"]`` [2] (m).
    The physical answer is ~0. Raises TargetError when the target records no final box or
    ``seconds`` is not positive, ValueError from a model that does not fit the target."""
    if not (np.isfinite(seconds) and seconds > 0):
        raise TargetError(f"rest_creep: seconds must be > 0, got {seconds}")
    if "final_box" not in target.meta:
        raise TargetError(f"target {target.name!r} records no final_box (where the box rests)")
    target.check(model.pca.num_particles)
    system = GranularSystem(model) if system is None else system
    C1 = model.history + 1
    box = np.asarray(target.meta["final_box"], dtype=np.float64).reshape(2)
    rest = Target(name=f"{target.name}_at_rest", positions=target.positions,
                  initial_positions=np.repeat(target.positions[None], C1, axis=0),
                  initial_box=np.tile(box, (C1, 1)), box_width=target.box_width)
    steps = max(1, int(round(seconds / float(model.dt))))
    X = _rollout(system, initial_state(model, rest), np.zeros((steps, 1)))
    first = model.pca.reconstruct(system.layout.unstack(X[0])[0][-1])
    last = model.pca.reconstruct(system.layout.unstack(X[-1])[0][-1])
    return float(_rmse(last, first))
