"""Executing an iLQR plan on the measured stacked state (pure; used by the planner node).

A plan holds ``U_bar`` [N, m], ``X_bar`` [N+1, n], ``K`` [N, m, n] and the global step
``start_step`` of ``X_bar[0]`` (the simulator frame index of the newest frame of X_bar_0;
the command of global step s uses plan index ``i = s - start_step``). Modes:

- ``open_loop``: ``u = U_bar[i]``.
- ``feedback``:  ``u = U_bar[i] + K[i] (X_meas - X_bar[i])`` (the solver's sign convention;
  with a control-change penalty also ``+ K_uprev[i] (u_{s-1} - U_bar[i-1])``).
- ``mpc``: the feedback law on the latest plan; the caller re-plans every
  ``replan_interval`` steps (:meth:`PlanExecutor.due_for_replan`) from the warm start
  :meth:`PlanExecutor.warm_start` and installs the new plan with :meth:`set_plan`.

Every command is clipped to ``[u_lower, u_upper]``. Against model mismatch the feedback term
can be scaled by ``feedback_gain`` (1: the plan's gains) and then limited to ``max_feedback``
(elementwise magnitude).

Safe command policy: without a usable plan (none set, step outside its horizon, measured
state of the wrong shape or not finite, or a non-finite result), the executor returns the
safe command that brakes the box toward rest, ``u = -v_x / brake_time`` clipped to the
bounds, with the box velocity ``v_x`` from the last two frames of the measured state; zero
if the state is unusable. ``Command.source`` says which policy produced the command.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from gran_ddp.ilqr import ILQRResult, shift_plan
from gran_model.stacked_state import StackedLayout

__all__ = ["Command", "ExecutionMode", "PlanExecutor", "StoredPlan"]


class ExecutionMode(StrEnum):
    OPEN_LOOP = "open_loop"
    FEEDBACK = "feedback"
    MPC = "mpc"


@dataclass(frozen=True)
class Command:
    """One command. ``u`` = clip(feedforward + feedback) [m/s^2], shape [m]."""

    u: np.ndarray
    feedforward: np.ndarray  # U_bar[i], zeros for the safe command
    feedback: np.ndarray  # K (X - X_bar) (+ the previous-control term), zeros if unused
    clipped: bool  # True if clipping to the bounds changed the command
    step: int
    source: str  # "plan" or "safe"
    reason: str = ""  # why the safe command was used, or how the box guard moved it
    guarded: bool = False  # the box guard (gran_ddp.box_guard) moved u


@dataclass(frozen=True)
class StoredPlan:
    """The arrays of a plan the executor needs (see module docstring)."""

    U: np.ndarray  # [N, m]
    X: np.ndarray  # [N+1, n]
    K: np.ndarray  # [N, m, n]
    start_step: int
    K_uprev: np.ndarray | None = None  # [N, m, m]
    u_prev: np.ndarray | None = None  # [m] u_{-1} the plan was optimised with

    def __post_init__(self) -> None:
        N, m = self.U.shape
        n = self.X.shape[1]
        if self.X.shape != (N + 1, n) or self.K.shape != (N, m, n):
            raise ValueError(
                f"inconsistent plan shapes U {self.U.shape}, X {self.X.shape}, K {self.K.shape}"
            )
        if self.K_uprev is not None and self.K_uprev.shape != (N, m, m):
            raise ValueError(f"K_uprev must be [{N}, {m}, {m}], got {self.K_uprev.shape}")

    @classmethod
    def from_result(cls, result: ILQRResult, start_step: int) -> StoredPlan:
        return cls(
            U=np.array(result.U, dtype=np.float64),
            X=np.array(result.X, dtype=np.float64),
            K=np.array(result.K, dtype=np.float64),
            start_step=int(start_step),
            K_uprev=None if result.K_uprev is None else np.array(result.K_uprev),
            u_prev=None if result.u_prev is None else np.array(result.u_prev),
        )

    @property
    def horizon(self) -> int:
        return int(self.U.shape[0])


class PlanExecutor:
    """Turns a plan and the measured state of step s into the command of step s."""

    def __init__(
        self,
        mode: ExecutionMode | str = ExecutionMode.FEEDBACK,
        *,
        control_dim: int = 1,
        u_lower: float | np.ndarray = -np.inf,
        u_upper: float | np.ndarray = np.inf,
        layout: StackedLayout | None = None,
        dt: float = 1.0 / 60.0,
        brake_time: float = 0.1,
        max_feedback: float | None = None,
        replan_interval: int = 1,
        feedback_gain: float = 1.0,
    ) -> None:
        try:
            self.mode = ExecutionMode(mode)
        except ValueError:
            allowed = [e.value for e in ExecutionMode]
            raise ValueError(f"mode must be one of {allowed}, got {mode!r}") from None
        self.m = int(control_dim)
        self.u_lower = np.broadcast_to(np.asarray(u_lower, dtype=np.float64), (self.m,)).copy()
        self.u_upper = np.broadcast_to(np.asarray(u_upper, dtype=np.float64), (self.m,)).copy()
        bad = np.isnan(self.u_lower) | np.isnan(self.u_upper) | (self.u_lower > self.u_upper)
        if np.any(bad):
            raise ValueError(f"need u_lower <= u_upper, got {self.u_lower}, {self.u_upper}")
        if dt <= 0 or brake_time <= 0:
            raise ValueError(f"dt and brake_time must be > 0, got {dt}, {brake_time}")
        if max_feedback is not None and not max_feedback >= 0:
            raise ValueError(f"max_feedback must be >= 0 or None, got {max_feedback}")
        if replan_interval < 1:
            raise ValueError(f"replan_interval must be >= 1, got {replan_interval}")
        if not (np.isfinite(feedback_gain) and feedback_gain >= 0):
            raise ValueError(f"feedback_gain must be finite and >= 0, got {feedback_gain}")
        self.layout = layout
        self.dt = float(dt)
        self.brake_time = float(brake_time)
        self.max_feedback = max_feedback
        self.feedback_gain = float(feedback_gain)
        self.replan_interval = int(replan_interval)
        self.plan: StoredPlan | None = None
        self.last_u: np.ndarray | None = None  # command returned for the previous step
        self.last_step: int | None = None

    # ------------------------------------------------------------------ plans
    def set_plan(self, plan: StoredPlan | ILQRResult, start_step: int | None = None) -> None:
        """Install a plan (an :class:`ILQRResult` needs ``start_step``)."""
        if isinstance(plan, ILQRResult):
            if start_step is None:
                raise ValueError("start_step is needed to install an ILQRResult")
            plan = StoredPlan.from_result(plan, start_step)
        if plan.U.shape[1] != self.m:
            raise ValueError(f"plan control dimension {plan.U.shape[1]} != {self.m}")
        self.plan = plan

    def clear_plan(self) -> None:
        self.plan = None

    def plan_index(self, step: int) -> int | None:
        """Plan index of global ``step``, or None when outside the plan."""
        if self.plan is None:
            return None
        i = step - self.plan.start_step
        return i if 0 <= i < self.plan.horizon else None

    def due_for_replan(self, step: int) -> bool:
        """MPC: True when no plan covers ``step`` or ``replan_interval`` steps have passed."""
        if self.mode is not ExecutionMode.MPC:
            return False
        i = self.plan_index(step)
        return i is None or i >= self.replan_interval

    def warm_start(self, step: int, horizon: int | None = None, pad: str = "last") -> np.ndarray:
        """Controls [horizon, m] for a re-plan at ``step``: the plan shifted to ``step``."""
        if self.plan is None:
            raise ValueError("no plan to warm-start from")
        s = step - self.plan.start_step
        if s < 0:
            raise ValueError(f"step {step} is before the plan start {self.plan.start_step}")
        U = shift_plan(self.plan.U, min(s, self.plan.horizon), pad=pad)
        H = self.plan.horizon if horizon is None else int(horizon)
        if H < 1:
            raise ValueError(f"horizon must be >= 1, got {H}")
        if H <= U.shape[0]:
            return U[:H].copy()
        extra = np.repeat(U[-1:] if pad == "last" else np.zeros((1, self.m)), H - U.shape[0], 0)
        return np.concatenate([U, extra])

    # ------------------------------------------------------------------ commands
    def _clip(self, u: np.ndarray) -> tuple[np.ndarray, bool]:
        uc = np.clip(u, self.u_lower, self.u_upper)
        return uc, bool(np.any(uc != u))

    def _remember(self, cmd: Command) -> Command:
        self.last_u = cmd.u.copy()
        self.last_step = cmd.step
        return cmd

    def safe_command(self, step: int, X_meas: np.ndarray | None, reason: str = "",
                     velocity: float | None = None) -> Command:
        """Brake the box toward rest: ``u_x = -v_x / brake_time`` clipped (see module doc).

        v_x comes from X_meas if it is a usable stacked state, else from `velocity` (m/s,
        the last known box velocity); with neither, u = 0."""
        u = np.zeros(self.m)
        X = None if X_meas is None else np.asarray(X_meas, dtype=np.float64)
        L = self.layout
        if X is not None and L is not None and X.shape == (L.n,) and np.all(np.isfinite(X)):
            v_x = (X[L.box_x_index(-1)] - X[L.box_x_index(-2)]) / self.dt
            u[0] = -v_x / self.brake_time
        elif velocity is not None and np.isfinite(velocity):
            u[0] = -float(velocity) / self.brake_time
        uc, clipped = self._clip(u)
        zero = np.zeros(self.m)
        return self._remember(Command(uc, zero, zero.copy(), clipped, int(step), "safe", reason))

    def command(self, step: int, X_meas: np.ndarray | None) -> Command:
        """Command of global ``step`` from the measured stacked state ``X_meas`` [n]."""
        i = self.plan_index(step)
        if i is None:
            why = "no plan" if self.plan is None else f"step {step} outside the plan"
            return self.safe_command(step, X_meas, why)
        plan = self.plan
        assert plan is not None
        ff = plan.U[i].copy()
        fb = np.zeros(self.m)
        if self.mode is not ExecutionMode.OPEN_LOOP:
            X = None if X_meas is None else np.asarray(X_meas, dtype=np.float64)
            if X is None or X.shape != (plan.X.shape[1],) or not np.all(np.isfinite(X)):
                shape = None if X is None else X.shape
                return self.safe_command(step, X_meas, f"unusable measured state {shape}")
            fb = plan.K[i] @ (X - plan.X[i])
            if plan.K_uprev is not None:
                u_bar_prev = plan.U[i - 1] if i > 0 else plan.u_prev
                if u_bar_prev is None:
                    u_bar_prev = np.zeros(self.m)
                u_prev = self.last_u if (self.last_u is not None
                                         and self.last_step == step - 1) else u_bar_prev
                fb = fb + plan.K_uprev[i] @ (u_prev - u_bar_prev)
            if self.feedback_gain != 1.0:
                fb = self.feedback_gain * fb
            if self.max_feedback is not None:
                fb = np.clip(fb, -self.max_feedback, self.max_feedback)
        u = ff + fb
        if not np.all(np.isfinite(u)):
            return self.safe_command(step, X_meas, "non-finite command")
        uc, clipped = self._clip(u)
        return self._remember(Command(uc, ff, fb, clipped, int(step), "plan"))
