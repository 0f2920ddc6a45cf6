"""Execution-time guard of the hard box constraints on the exactly known box kinematics.

The planner (gran_ddp.al_ilqr) treats the final box speed |v_N| <= v_tol and the workspace
x_min <= b_k <= x_max as hard constraints, but a plan that stopped at its iteration cap, a
real-time MPC iteration (gran_ddp.rti, one Gauss-Newton step) or feedback on a measured state
can still violate them by a little: the suite measured final speeds up to 0.033 m/s and
boxes at 0.807 m. The box, unlike the sand, is not learned: under a piecewise-constant
acceleration ``a`` over a frame of length T the simulator integrates it exactly
(gran_model.stacked_state)::

    b' = b + T v + T^2 a / 2,     v' = v + T a.

So the set of commands that keep both constraints *satisfiable* is known exactly, and the
guard projects each command onto it (the closest admissible acceleration, |a| <= u_max):

- **workspace (viability):** after the frame, the braking manoeuvre (a = -sign(v) min(u_max,
  |v| / T) per frame until rest) must keep the box inside [x_min + margin, x_max - margin],
  and so must the frame itself (its extremum when v changes sign within it). Admissible ``a``
  form an interval: the right bound is monotone decreasing in a, the left one increasing; both
  ends are found by bisection.
- **terminal speed (reachability):** with r commands left including this one,
  |v'| <= v_tol' + (r - 1) T u_max (v_tol' = v_tol minus a margin), i.e. the box can still be
  at rest within tolerance after the last command; at the last command |v'| <= v_tol'.

Priority when the two cannot both hold (a box already outside, or too fast to stop): |a| <=
u_max always, then the workspace, then the terminal speed. A box that is viable but not with
the full margin (the guard aimed at the margin and the plant's rounding left it 1e-14 m
past, or an earlier frame used up part of it) is guarded on the workspace shrunk by the
largest margin in [0, margin_x] that is still viable (bisection), so the margin left is never
given away: a fixed fallback margin let the guard aim at that smaller margin, rounding then
left the box past it too, and the box at rest was pushed at u_max on the last command (0.133
m/s; test_box_guard's wall-seeking runs with rounding noise). Only a box that is not viable
even on the bare workspace is pushed back at u_max. Plain Python floats; the
controller applies it to every planned command (open loop, feedback, MPC) and reports how
often it acted.

:class:`RolloutSpeedClip` is the terminal-speed part of the guard on batched stacked states:
the MPC re-plans (gran_ddp.rti, ``PlannerConfig.mpc_guarded_rollouts``) clip their rollouts
with it, so that a plan predicts the braking that execution will apply.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["BoxGuard", "GuardResult", "RolloutSpeedClip", "braking_extent", "reachable_speed"]


def _frame_extent(b: float, v: float, a: float, T: float) -> tuple[float, float, float, float]:
    """(b', v', lowest, highest box position within the frame) under constant ``a``."""
    b1 = b + T * v + 0.5 * T * T * a
    v1 = v + T * a
    lo, hi = min(b, b1), max(b, b1)
    if a != 0.0:
        t = -v / a  # velocity zero inside the frame: position extremum
        if 0.0 < t < T:
            bt = b + v * t + 0.5 * a * t * t
            lo, hi = min(lo, bt), max(hi, bt)
    return b1, v1, lo, hi


def braking_extent(b: float, v: float, u_max: float, T: float,
                   max_frames: int = 10_000) -> tuple[float, float]:
    """Lowest and highest box position [m] while braking from (b [m], v [m/s]) to rest with
    |a| <= u_max [m/s^2], frame by frame (a = -sign(v) min(u_max, |v| / T), the fastest stop
    a piecewise-constant command can make; the last frame ends exactly at rest)."""
    lo = hi = b
    for _ in range(max_frames):
        if v == 0.0:
            break
        a = -math.copysign(min(u_max, abs(v) / T), v)
        b, v, flo, fhi = _frame_extent(b, v, a, T)
        if abs(v) < 1e-15:
            v = 0.0
        lo, hi = min(lo, flo), max(hi, fhi)
    return lo, hi


def reachable_speed(terminal_speed: float, margin_v: float, remaining: np.ndarray | int,
                    T: float, u_max: float) -> np.ndarray:
    """The largest |v'| [m/s] after this command from which the box can still end within
    ``terminal_speed - margin_v`` with ``remaining`` >= 1 commands left, this one included:
    ``terminal_speed - margin_v + (remaining - 1) T u_max`` (elementwise)."""
    return terminal_speed - margin_v + (np.asarray(remaining, dtype=np.float64) - 1) * T * u_max


@dataclass(frozen=True)
class GuardResult:
    """What the guard made of one command: ``a`` [m/s^2] (applied), ``changed``, and which
    constraint moved it ("workspace", "terminal_speed" or "")."""

    a: float
    changed: bool
    active: str


@dataclass(frozen=True)
class BoxGuard:
    """Hard box limits of an episode. ``T`` [s] frame time; ``u_max`` [m/s^2]; ``x_min``,
    ``x_max`` [m] workspace of the box position (None: unbounded side); ``terminal_speed``
    [m/s] (None: none); ``margin_x`` [m] and ``margin_v`` [m/s] keep the guard strictly
    inside the limits (floating point, the settling tolerance of the scores); where
    ``margin_x`` cannot be kept, the largest viable margin is (see the module docstring)."""

    T: float
    u_max: float
    x_min: float | None = None
    x_max: float | None = None
    terminal_speed: float | None = None
    margin_x: float = 1e-3
    margin_v: float = 2e-3

    def __post_init__(self) -> None:
        if not (self.T > 0 and self.u_max > 0):
            raise ValueError(f"T = {self.T} s and u_max = {self.u_max} m/s^2 must be > 0")
        if (self.x_min is not None and self.x_max is not None
                and not self.x_max - self.x_min > 2 * self.margin_x):
            raise ValueError(f"workspace [{self.x_min}, {self.x_max}] m must be wider than "
                             f"2 margin_x = {2 * self.margin_x} m")
        if self.terminal_speed is not None and not self.terminal_speed > self.margin_v:
            raise ValueError(f"terminal_speed = {self.terminal_speed} m/s must exceed "
                             f"margin_v = {self.margin_v} m/s")

    # -- the admissible sets -------------------------------------------------------------
    def _right_ok(self, b: float, v: float, a: float, margin: float) -> bool:
        b1, v1, _, hi = _frame_extent(b, v, a, self.T)
        return max(hi, braking_extent(b1, v1, self.u_max, self.T)[1]) <= self.x_max - margin

    def _left_ok(self, b: float, v: float, a: float, margin: float) -> bool:
        b1, v1, lo, _ = _frame_extent(b, v, a, self.T)
        return min(lo, braking_extent(b1, v1, self.u_max, self.T)[0]) >= self.x_min + margin

    def _bisect(self, ok, lo: float, hi: float, want_high: bool, iters: int = 40) -> float:
        """Boundary of a monotone predicate on [lo, hi]: the largest ok a (want_high, ok(lo)
        true) or the smallest ok a (ok(hi) true)."""
        for _ in range(iters):
            mid = 0.5 * (lo + hi)
            if ok(mid) == want_high:
                lo = mid
            else:
                hi = mid
        return lo if want_high else hi

    def workspace_interval(self, b: float, v: float, margin: float | None = None
                           ) -> tuple[float, float] | None:
        """Admissible accelerations [a_lo, a_hi] for the workspace shrunk by ``margin`` [m]
        (default margin_x) from box position b [m] and velocity v [m/s]; None if no
        |a| <= u_max keeps the box viable."""
        m = self.margin_x if margin is None else margin
        u = self.u_max
        lo, hi = -u, u
        if self.x_max is not None:
            right = lambda a: self._right_ok(b, v, a, m)  # noqa: E731
            if not right(-u):
                return None
            hi = u if right(u) else self._bisect(right, -u, u, want_high=True)
        if self.x_min is not None:
            left = lambda a: self._left_ok(b, v, a, m)  # noqa: E731
            if not left(u):
                return None
            lo = -u if left(-u) else self._bisect(left, -u, u, want_high=False)
        return (lo, hi) if lo <= hi else None

    def largest_viable_margin(self, b: float, v: float, iters: int = 40) -> float | None:
        """The largest margin m in [0, margin_x] [m] for which workspace_interval(b, v, m)
        exists (viability is monotone in m; bisection to margin_x / 2^iters), None if the box
        is not viable on the bare workspace."""
        if self.workspace_interval(b, v, margin=0.0) is None:
            return None
        lo, hi = 0.0, self.margin_x
        if self.workspace_interval(b, v, margin=hi) is not None:
            return hi
        for _ in range(iters):
            mid = 0.5 * (lo + hi)
            if self.workspace_interval(b, v, margin=mid) is not None:
                lo = mid
            else:
                hi = mid
        return lo

    def terminal_interval(self, v: float, remaining: int) -> tuple[float, float] | None:
        """Admissible accelerations for the terminal speed with ``remaining`` >= 1 commands
        left including this one; None if there is no terminal constraint."""
        if self.terminal_speed is None:
            return None
        c = float(reachable_speed(self.terminal_speed, self.margin_v, remaining, self.T,
                                  self.u_max))
        return ((-c - v) / self.T, (c - v) / self.T)

    def speed_clip(self, newest: int, previous: int) -> RolloutSpeedClip | None:
        """This guard's terminal-speed interval for batched rollouts of stacked states whose
        box coordinates p_x of the newest and the previous frame sit at indices ``newest``
        and ``previous`` (gran_model.stacked_state); None without a terminal speed."""
        if self.terminal_speed is None:
            return None
        return RolloutSpeedClip(newest, previous, self.T, self.u_max, self.terminal_speed,
                                self.margin_v)

    # -- the projection ------------------------------------------------------------------
    def apply(self, a: float, b: float, v: float, remaining: int) -> GuardResult:
        """The admissible acceleration closest to ``a`` [m/s^2] for a box at ``b`` [m] with
        velocity ``v`` [m/s] and ``remaining`` commands left (this one included)."""
        if remaining < 1:
            raise ValueError(f"remaining = {remaining} must be >= 1")
        u = self.u_max
        a0 = min(max(float(a), -u), u)
        out, active = a0, ""
        lo, hi = -u, u
        if self.x_min is not None or self.x_max is not None:
            # the margin is the guard's own buffer: a box viable only with less of it keeps
            # the largest margin it can (and so the terminal speed) instead of being pushed
            ws = self.workspace_interval(b, v)
            if ws is None:
                m = self.largest_viable_margin(b, v)
                ws = None if m is None else self.workspace_interval(b, v, margin=m)
            if ws is None:
                # not viable: brake toward the inside as hard as allowed
                mid = 0.5 * ((self.x_min if self.x_min is not None else b)
                             + (self.x_max if self.x_max is not None else b))
                out, active = (u if b + v * self.T < mid else -u), "workspace"
                return GuardResult(out, out != float(a), active)
            lo, hi = ws
        if not lo <= out <= hi:
            out, active = min(max(out, lo), hi), "workspace"
        term = self.terminal_interval(v, remaining)
        if term is not None:
            tlo, thi = max(term[0], lo), min(term[1], hi)
            if tlo <= thi:
                if not tlo <= out <= thi:
                    out, active = min(max(out, tlo), thi), "terminal_speed"
            else:  # cannot reach the terminal speed inside the workspace: closest to it
                target = min(max(-v / self.T, lo), hi)
                if target != out:
                    out, active = target, "terminal_speed"
        return GuardResult(out, out != float(a), active)


@dataclass(frozen=True)
class RolloutSpeedClip:
    """The guard's terminal-speed interval (:meth:`BoxGuard.terminal_interval`) on batched
    stacked states, for the planner's policy rollouts (gran_ddp.rti): a rollout then predicts
    the braking the guard will apply at execution instead of a final speed the executed
    commands never reach. Command t of an N-step rollout is clipped to
    ``[(-c_t - v_t) / T, (c_t - v_t) / T]`` with ``c_t`` = :func:`reachable_speed` of the
    ``N - t`` commands left and ``v_t = (x[newest] - x[previous]) / T`` (exact for the box
    coordinate, gran_model.stacked_state), and then to |u| <= ``u_max`` (the guard's
    priority). The workspace part of the guard is not included (its bisections are per
    sample); the planner's workspace constraint stays in the cost."""

    newest: int  # index of p_x of the newest frame in the stacked state
    previous: int  # index of p_x of the frame before it
    T: float  # frame time [s]
    u_max: float  # [m/s^2]
    terminal_speed: float  # [m/s]
    margin_v: float = 2e-3  # [m/s]

    def __post_init__(self) -> None:
        if not (self.T > 0 and self.u_max > 0):
            raise ValueError(f"T = {self.T} s and u_max = {self.u_max} m/s^2 must be > 0")
        if not self.terminal_speed > self.margin_v:
            raise ValueError(f"terminal_speed = {self.terminal_speed} m/s must exceed "
                             f"margin_v = {self.margin_v} m/s")
        if self.newest < 0 or self.previous < 0 or self.newest == self.previous:
            raise ValueError(f"newest = {self.newest} and previous = {self.previous} must be "
                             f"two different state indices >= 0")

    def reach(self, N: int) -> np.ndarray:
        """``c_t`` [N] (m/s) of the commands t = 0..N-1 of an N-step rollout."""
        if N < 1:
            raise ValueError(f"N = {N} must be >= 1")
        return reachable_speed(self.terminal_speed, self.margin_v, np.arange(N, 0, -1),
                               self.T, self.u_max)

    def clip(self, u: np.ndarray, x: np.ndarray, c: float) -> np.ndarray:
        """Commands ``u`` [S, 1] (m/s^2) of states ``x`` [S, n] clipped for reach ``c``."""
        v = (x[:, self.newest] - x[:, self.previous]) / self.T
        lo = ((-c - v) / self.T)[:, None]
        hi = ((c - v) / self.T)[:, None]
        return np.clip(np.minimum(np.maximum(u, lo), hi), -self.u_max, self.u_max)
