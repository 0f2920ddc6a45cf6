"""The closed loop of the node graph in one process, without ROS (pure; for tuning).

The same pieces the nodes run, wired by function calls instead of topics:
:class:`gran_sim.solver.Simulator` (the plant, the target's config, box width and seed), the
PCA projection of every frame (gran_model_node), and the planner core
:class:`gran_ddp.controller.ClosedLoopController` (ddp_node: the first plan from the
target's initial frames, installed at step C, then one command per frame in ``mode``, with
the real-time iteration of MPC and the box guard). The lock-step order is the graph's:
frame k is projected, the controller commands step k, the simulator advances with it.

What differs from the graph: no DDS, no bag, no watchdog (a frame is never late). The
numbers are therefore those of the graph up to float rounding of the model's threads, and a
weight sweep over the tuning targets (gran_ddp.tuning) runs in minutes instead of hours.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from gran_ddp.planner import PlannerConfig, config_for_mode, plan
from gran_ddp.targets import Target, TargetError, load_target

__all__ = ["LoopResult", "Scene", "run_closed_loop", "start_scene"]


@dataclass(frozen=True)
class LoopResult:
    """Outcome of one in-process closed loop.

    A_D_mm: RMSE target vs the simulator's final frame, full space [mm]; final_box_speed
    [m/s]; box_x_min / box_x_max: box x range over the episode [m] (world); peak_u [m/s^2];
    plan_cost: the first plan's final cost; seconds: wall time of the episode [s];
    safe_commands: steps that got the safe command (0 in a healthy loop); accel [F-1]
    the commands [m/s^2]; final_positions [n, 2] the final frame (box frame, m).
    """

    target: str
    mode: str
    A_D_mm: float
    final_box_speed: float
    box_x_min: float
    box_x_max: float
    peak_u: float
    plan_cost: float
    seconds: float
    safe_commands: int
    accel: np.ndarray
    final_positions: np.ndarray

    def summary(self) -> dict[str, Any]:
        """The scalar fields (JSON-ready)."""
        return {k: getattr(self, k) for k in (
            "target", "mode", "A_D_mm", "final_box_speed", "box_x_min", "box_x_max",
            "peak_u", "plan_cost", "seconds", "safe_commands")}


def run_closed_loop(model: Any, target: Target | str | Path, cfg: PlannerConfig,
                    mode: str = "mpc", threads: int = 1, steps: int | None = None,
                    controller: dict[str, Any] | None = None) -> LoopResult:
    """One closed loop of ``mode`` ("open_loop", "feedback" or "mpc") toward ``target`` (a
    Target or a target file with its simulator config and seed in ``meta``), planned with
    ``cfg`` on ``model`` (horizon: the target's controlled steps, so that the final frame is
    the target's; ``steps``: fewer controlled steps, as ``closed_loop --steps``);
    ``threads``: Taichi CPU threads; ``controller``: options of ClosedLoopController (e.g.
    ``rti_pipeline``). Raises TargetError when the target
    records no simulator config or the simulator does not reproduce its initial frames."""
    from gran_ddp.controller import ClosedLoopController
    from gran_model.stacked_state import box_coordinate

    t0 = time.perf_counter()
    target = target if isinstance(target, Target) else load_target(target)
    C = int(model.history)
    scene = start_scene(target, C, threads)
    frames, dt = scene.frames, scene.dt
    cfg = config_for_mode(cfg, mode)  # as ddp_node: the mode's control weight
    if steps is not None:
        if steps < 1:
            raise ValueError(f"steps = {steps} must be >= 1")
        cfg = replace(cfg, horizon=int(steps))
    elif target.reference_accels is not None and len(target.reference_accels) != cfg.horizon:
        cfg = replace(cfg, horizon=int(len(target.reference_accels)))  # ends at its frame
    result, _, _ = plan(model, target, cfg)
    ctrl = ClosedLoopController(model, cfg, mode=mode, **(controller or {}))
    ctrl.install(result, C, target)

    def observe(step: int) -> None:
        f = frames[step]
        ctrl.add_state(step, model.pca.project(f.positions),
                       box_coordinate(f.box_pos, f.box_vel, dt))

    for step in range(C + 1):
        observe(step)
    accel = [0.0] * C
    safe = 0
    step = C
    while ctrl.wants(step):
        cmd = ctrl.command(step)
        safe += cmd.source != "plan"
        u = float(cmd.u[0])
        accel.append(u)
        frames.append(scene.sim.step(u))
        step += 1
        observe(step)
    final = frames[-1]
    box_x = np.array([f.box_pos[0] for f in frames])
    err = np.sqrt(np.mean(np.sum((target.positions - final.positions) ** 2, axis=-1)))
    return LoopResult(
        target=target.name, mode=mode, A_D_mm=1e3 * float(err),
        final_box_speed=float(abs(final.box_vel[0])), box_x_min=float(box_x.min()),
        box_x_max=float(box_x.max()), peak_u=float(np.max(np.abs(accel[C:]), initial=0.0)),
        plan_cost=float(result.cost), seconds=time.perf_counter() - t0, safe_commands=safe,
        accel=np.asarray(accel), final_positions=np.asarray(final.positions))


@dataclass
class Scene:
    """A target's scene started in the simulator: ``sim`` (gran_sim.solver.Simulator, batch
    1), ``frames`` (gran_sim Frames 0..start, the target's initial frames), ``config``
    (its SimConfig), ``dt`` frame time [s]."""

    sim: Any
    frames: list
    config: Any
    dt: float


def start_scene(target: Target, history: int, threads: int = 1,
                start: int | None = None) -> Scene:
    """Start ``target``'s scene (its recorded config, box width and seed) and advance it
    ``start`` (default C = ``history``) zero commands; ``threads``: Taichi CPU threads.
    Raises TargetError when the target records no config or seed, its settle_frames is not
    the model's C+1, or the simulator does not reproduce its initial frames (another config,
    seed or simulator)."""
    from gran_sim.config import SimConfig
    from gran_sim.solver import Simulator
    from gran_sim.ti_backend import ensure_taichi

    if "config" not in target.meta or "seed" not in target.meta:
        raise TargetError(f"target {target.name!r} records no simulator config and seed "
                          "(made by `ros2 run gran_ddp make_targets`?)")
    cfg = SimConfig.from_dict(target.meta["config"])
    C = int(history)
    if cfg.settle_frames != C + 1:
        raise TargetError(f"target {target.name!r}: settle_frames = {cfg.settle_frames}, "
                          f"the model needs C+1 = {C + 1}")
    ensure_taichi("cpu", threads)
    sim = Simulator(cfg, arch="cpu", batch=1, widths=[target.box_width])
    frames = [sim.reset(int(target.meta["seed"]))]
    for _ in range(C if start is None else int(start)):
        frames.append(sim.step(0.0))
    init = np.stack([f.positions for f in frames])
    if target.initial_positions is None or init.shape != target.initial_positions.shape or \
            np.max(np.abs(init - target.initial_positions)) > 1e-6:
        raise TargetError(f"target {target.name!r}: the simulator does not reproduce its "
                          "initial frames (config or seed differ from the target's)")
    return Scene(sim, frames, cfg, float(cfg.solver.frame_dt))
