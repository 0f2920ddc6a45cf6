"""Closed-loop execution of a plan on measured subspace states (pure; wrapped by ddp_node).

Keeps the projected states by step, stacks X_k from frames k-C..k, and for every step of
the plan's range returns the command of gran_ddp.execution.PlanExecutor (open_loop,
feedback, or mpc with a warm-started re-plan every `replan_interval` steps from the measured
state). A step whose C+1 frames are incomplete gets the safe command with the reason.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np

from gran_ddp.box_guard import BoxGuard
from gran_ddp.execution import Command, ExecutionMode, PlanExecutor, StoredPlan
from gran_ddp.ilqr import ILQRResult
from gran_ddp.planner import PlannerConfig, plan
from gran_ddp.targets import Target


@dataclass
class ReplanInfo:
    step: int
    iterations: int
    cost: float
    seconds: float


class ClosedLoopController:
    def __init__(self, model: object, cfg: PlannerConfig, mode: str = "feedback",
                 replan_interval: int = 1, brake_time: float = 0.25,
                 mpc_scheme: str = "rti", box_guard: bool = True) -> None:
        """``mpc_scheme``: "rti" (default; one real-time iteration of gran_ddp.rti every
        ``replan_interval`` steps, 1 = every step) or "replan" (a warm-started plan of
        ``cfg.mpc_iterations`` iterations every ``replan_interval`` steps). ``box_guard``:
        project every planned command onto the accelerations that keep the task's hard box
        constraints satisfiable (gran_ddp.box_guard; counts in ``guard_counts``)."""
        from gran_ddp.granular_system import GranularSystem
        if mpc_scheme not in ("rti", "replan"):
            raise ValueError(f"mpc_scheme must be 'rti' or 'replan', got {mpc_scheme!r}")
        self.model = model
        self.cfg = cfg
        self.mpc_scheme = mpc_scheme
        self.rti = None  # gran_ddp.rti.RealTimeIteration while a plan is installed (rti)
        self.layout = GranularSystem(model).layout
        self.dt = float(model.dt)
        self.use_guard = box_guard
        self.guard = self._make_guard()
        self.guard_counts: dict[str, int] = {}
        self.executor = PlanExecutor(mode, control_dim=1, u_lower=-cfg.u_max,
                                     u_upper=cfg.u_max, layout=self.layout, dt=self.dt,
                                     brake_time=brake_time, replan_interval=replan_interval,
                                     feedback_gain=cfg.feedback_gain)
        self.states: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        # the installed or last re-planned result and its start step (MPC warm start)
        self.last_result: tuple[ILQRResult | None, int] = (None, 0)
        self.target: Target | None = None
        self.start_step = 0
        self.end_step = -1            # last step with a planned command
        self.commanded: set[int] = set()
        self.replans: list[ReplanInfo] = []
        # the newest MPC re-plan and its start step (ddp_node publishes it on /gran/plan)
        self.last_replan: tuple[ILQRResult, int] | None = None

    def _make_guard(self) -> BoxGuard | None:
        if not self.use_guard:
            return None
        cfg, w = self.cfg, self.cfg.weights
        return BoxGuard(T=self.dt, u_max=cfg.u_max,
                        x_min=w.workspace_min_x if cfg.workspace_constraint else None,
                        x_max=w.workspace_max_x if cfg.workspace_constraint else None,
                        terminal_speed=cfg.terminal_speed)

    @property
    def mode(self) -> ExecutionMode:
        return self.executor.mode

    def set_mode(self, mode: str) -> None:
        self.executor.mode = ExecutionMode(mode)

    @property
    def engaged(self) -> bool:
        return self.executor.plan is not None

    def install(self, result: ILQRResult, start_step: int, target: Target) -> None:
        """Install a plan whose X_bar[0] stacks frames start_step-C..start_step."""
        self.executor.set_plan(StoredPlan.from_result(result, start_step))
        self.last_result = (result, start_step)  # warm start of MPC re-plans (multipliers)
        self.rti = None
        if self.mode is ExecutionMode.MPC and self.mpc_scheme == "rti":
            from gran_ddp.granular_system import GranularSystem
            from gran_ddp.ilqr import ILQROptions
            from gran_ddp.planner import mpc_cost_factory
            from gran_ddp.rti import RealTimeIteration

            self.rti = RealTimeIteration(
                GranularSystem(self.model), mpc_cost_factory(self.model, target, self.cfg,
                                                             result),
                ILQROptions(u_lower=-self.cfg.u_max, u_upper=self.cfg.u_max))
            self.rti.reset(result, start_step)
        self.guard = self._make_guard()  # from the cfg of this plan
        self.guard_counts.clear()
        self.target = target
        self.start_step = start_step
        self.end_step = start_step + result.horizon - 1
        self.commanded.clear()
        self.replans.clear()
        self.last_replan = None

    def disengage(self) -> None:
        self.executor.clear_plan()

    def reset_states(self) -> None:
        self.states.clear()
        self.commanded.clear()

    def add_state(self, step: int, z: np.ndarray, box: np.ndarray) -> None:
        if step == 0:
            self.reset_states()
        self.states[step] = (np.asarray(z, float), np.asarray(box, float))
        for old in [s for s in self.states if s < step - 4 * (self.layout.history + 1)]:
            del self.states[old]

    def stacked(self, step: int) -> np.ndarray | None:
        C = self.layout.history
        frames = [self.states.get(j) for j in range(step - C, step + 1)]
        if step - C < 0 or any(f is None for f in frames):
            return None
        return self.layout.stack(np.stack([f[0] for f in frames]),
                                 np.stack([f[1] for f in frames]))

    def wants(self, step: int) -> bool:
        """True if `step` is in the plan's range and not commanded yet."""
        return self.engaged and self.start_step <= step <= self.end_step \
            and step not in self.commanded

    def command(self, step: int) -> Command:
        """Command of `step` (call when wants(step)); re-plans first in MPC mode."""
        X = self.stacked(step)
        if X is None:
            cmd = self.executor.safe_command(step, None, f"frames {step - self.layout.history}"
                                             f"..{step} are not all projected",
                                             velocity=self.last_velocity(step + 1))
        else:
            if (self.mode is ExecutionMode.MPC and step > self.start_step
                    and self.executor.due_for_replan(step)):
                self._replan(step, X)
            cmd = self._guarded(self.executor.command(step, X))
        self.commanded.add(step)
        return cmd

    def _guarded(self, cmd: Command) -> Command:
        """cmd projected by the box guard (from the exact box position and velocity of the
        step's frame: b = (p_k + p_{k-1}) / 2, v = (p_k - p_{k-1}) / T)."""
        if self.guard is None or cmd.step - 1 not in self.states or cmd.step not in self.states:
            return cmd
        p1, p0 = self.states[cmd.step][1][0], self.states[cmd.step - 1][1][0]
        res = self.guard.apply(float(cmd.u[0]), 0.5 * (p1 + p0), (p1 - p0) / self.dt,
                               self.end_step - cmd.step + 1)
        if not res.changed:
            return cmd
        self.guard_counts[res.active] = self.guard_counts.get(res.active, 0) + 1
        u = cmd.u.copy()
        u[0] = res.a
        self.executor.last_u = u.copy()  # what was applied (MPC's previous control)
        return replace(cmd, u=u, clipped=True, guarded=True,
                       reason=f"box guard ({res.active}): {float(cmd.u[0]):.3f} -> "
                              f"{res.a:.3f} m/s^2")

    def last_velocity(self, before: int) -> float | None:
        """Box x velocity (m/s) from the two newest consecutive known frames < `before`."""
        for j in sorted((s for s in self.states if s < before), reverse=True):
            if j - 1 in self.states:
                return float(self.states[j][1][0] - self.states[j - 1][1][0]) / self.dt
        return None

    def safe(self, step: int, reason: str) -> Command:
        """Safe (braking) command of `step`: from the stacked state of step - 1 if complete,
        else from the last known box velocity, else u = 0."""
        X = self.stacked(step - 1)
        cmd = self.executor.safe_command(step, X, reason, velocity=self.last_velocity(step))
        self.commanded.add(step)
        return cmd

    def _replan(self, step: int, X: np.ndarray) -> None:
        remaining = self.end_step - step + 1
        if remaining < 2 or self.target is None:
            return
        if self.rti is not None:  # real-time iteration: one Gauss-Newton step
            t0 = time.perf_counter()
            u_prev = self.executor.last_u if self.executor.last_u is not None else np.zeros(1)
            result = self.rti.tick(step, X, u_prev)
            if result is None:
                return
            end = self.end_step
            self.executor.set_plan(StoredPlan.from_result(result, step))
            self.end_step = end
            self.replans.append(ReplanInfo(step, result.iterations, result.cost,
                                           time.perf_counter() - t0))
            self.last_replan = (result, step)
            return
        U0 = self.executor.warm_start(step, remaining)
        t0 = time.perf_counter()
        prev, prev_start = self.last_result
        result, _, _ = plan(self.model, self.target, self.cfg, x0=X, U0=U0,
                            max_iterations=self.cfg.mpc_iterations, warm=prev,
                            shift=step - prev_start)
        end = self.end_step
        self.executor.set_plan(StoredPlan.from_result(result, step))
        self.last_result = (result, step)
        self.end_step = end
        self.replans.append(ReplanInfo(step, result.iterations, result.cost,
                                       time.perf_counter() - t0))
        self.last_replan = (result, step)
