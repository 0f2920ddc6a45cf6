"""Costs for iLQR (the :class:`gran_ddp.ilqr.Cost` protocol).

The paper's quadratic costs over the stacked state ``X`` [n] and control ``u`` [m_u]::

    l(X, u)  = 0.5 u' R u + 0.5 (X - X_g)' P (X - X_g)
    Phi(X_N) = 0.5 (X_N - X_g)' Q (X_N - X_g)

plus optional soft state terms for the box (each a function of the state only; the box
entries of X are box coordinates p, so box velocity and position are exact linear read-outs,
see gran_model.stacked_state):

- box velocity of the newest frame, ``v_x = (p_C - p_{C-1}) / dt`` [m/s], penalised as
  ``0.5 w_v v_x^2`` (running and/or terminal). This only makes speed expensive: it trades
  speed against the shape terms and does NOT make the box end at rest (planned final speeds
  of 0.2-0.5 m/s were measured with it alone). For a task that ends at rest use the hard
  constraint of gran_ddp.constraints through gran_ddp.al_ilqr (the planner's default,
  ``PlannerConfig.terminal_speed``);
- box position of the newest frame, ``b_x = (p_C + p_{C-1}) / 2``, toward ``box_goal_x``
  [m] (terminal);
- a workspace hinge ``0.5 w_ws (max(0, b_x - x_max)^2 + max(0, x_min - b_x)^2)`` on the box
  position of the newest frame (running and terminal). It is a soft penalty (the box can
  still leave the workspace when the shape terms pay for it; the hard bound is
  ``PlannerConfig.workspace_constraint``). It is once continuously differentiable with a
  piecewise-constant second derivative (exact everywhere except on the bounds).

The penalty on control changes is not a function of (x_k, u_k); its weight is handed to the
solver (``ILQROptions.control_change_weight``), see :func:`build_cost`.
Costs are dimensionless: weights on positions are in 1/m^2, on velocities in s^2/m^2, on
controls (R, W) in s^4/m^2.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gran_ddp.ilqr import RunningDerivatives
from gran_model.stacked_state import StackedLayout

__all__ = [
    "CostWeights",
    "GranularCost",
    "HingeTerm",
    "LinearResidualTerm",
    "box_velocity_term",
    "build_cost",
    "newest_frame_particle_weights",
]


def _psd_matrix(value: np.ndarray | float, dim: int, name: str) -> np.ndarray:
    """A [dim, dim] symmetric PSD matrix from a scalar, a diagonal [dim] or a matrix."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 0:
        arr = float(arr) * np.eye(dim)
    elif arr.ndim == 1:
        if arr.shape != (dim,):
            raise ValueError(f"{name} diagonal must have shape ({dim},), got {arr.shape}")
        arr = np.diag(arr)
    if arr.shape != (dim, dim):
        raise ValueError(f"{name} must be scalar, [{dim}] or [{dim}, {dim}], got {arr.shape}")
    if not np.all(np.isfinite(arr)) or not np.allclose(arr, arr.T, atol=1e-12):
        raise ValueError(f"{name} must be finite and symmetric")
    if np.linalg.eigvalsh(arr).min() < -1e-10 * max(1.0, np.abs(arr).max()):
        raise ValueError(f"{name} must be positive semi-definite")
    return arr


class LinearResidualTerm:
    """``0.5 * ||C x - d||_W^2`` for a linear residual (C [r, n], d [r], W [r, r] PSD)."""

    def __init__(self, C: np.ndarray, d: np.ndarray, W: np.ndarray | float) -> None:
        self.C = np.atleast_2d(np.asarray(C, dtype=np.float64))
        self.d = np.asarray(d, dtype=np.float64).reshape(self.C.shape[0])
        self.W = _psd_matrix(W, self.C.shape[0], "W")
        self._H = self.C.T @ self.W @ self.C

    def value(self, x: np.ndarray) -> float:
        r = self.C @ x - self.d
        return 0.5 * float(r @ self.W @ r)

    def values(self, X: np.ndarray) -> np.ndarray:
        """Values [...] at states ``X`` [..., n] (vectorised :meth:`value`)."""
        R = X @ self.C.T - self.d
        return 0.5 * np.einsum("...r,rs,...s->...", R, self.W, R)

    def derivatives(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Gradient [N, n] and Hessian [N, n, n] at states ``X`` [N, n]."""
        R = X @ self.C.T - self.d
        g = R @ self.W @ self.C
        return g, np.broadcast_to(self._H, (X.shape[0], *self._H.shape))


class HingeTerm:
    """``0.5 w sum_i (max(0, c_i'x - hi_i)^2 + max(0, lo_i - c_i'x)^2)`` (C [r, n])."""

    def __init__(self, C: np.ndarray, lo: np.ndarray, hi: np.ndarray, weight: float) -> None:
        self.C = np.atleast_2d(np.asarray(C, dtype=np.float64))
        r = self.C.shape[0]
        self.lo = np.broadcast_to(np.asarray(lo, dtype=np.float64), (r,)).copy()
        self.hi = np.broadcast_to(np.asarray(hi, dtype=np.float64), (r,)).copy()
        if np.any(self.lo > self.hi):
            raise ValueError(f"hinge bounds need lo <= hi, got lo={self.lo}, hi={self.hi}")
        if weight < 0:
            raise ValueError(f"hinge weight must be >= 0, got {weight}")
        self.weight = float(weight)

    def _violation(self, s: np.ndarray) -> np.ndarray:
        return np.maximum(s - self.hi, 0.0) - np.maximum(self.lo - s, 0.0)

    def value(self, x: np.ndarray) -> float:
        v = self._violation(self.C @ x)
        return 0.5 * self.weight * float(v @ v)

    def values(self, X: np.ndarray) -> np.ndarray:
        """Values [...] at states ``X`` [..., n] (vectorised :meth:`value`)."""
        V = self._violation(X @ self.C.T)
        return 0.5 * self.weight * np.sum(V * V, axis=-1)

    def derivatives(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        S = X @ self.C.T  # [N, r]
        V = self._violation(S)
        active = (V != 0.0).astype(np.float64)  # [N, r]
        g = self.weight * V @ self.C
        H = self.weight * np.einsum("kr,ri,rj->kij", active, self.C, self.C)
        return g, H


StateTerm = LinearResidualTerm | HingeTerm


class GranularCost:
    """Quadratic running/terminal cost (P, Q, R, X_g) plus extra state terms.

    ``P``, ``Q``: [n, n], [n] (diagonal) or scalar; ``R``: [m, m], [m] or scalar;
    ``x_goal`` [n]; ``running_terms`` are added to every l(x_k, u_k, k) (k = 0..N-1),
    ``terminal_terms`` to Phi(x_N).
    """

    def __init__(
        self,
        P: np.ndarray | float,
        Q: np.ndarray | float,
        R: np.ndarray | float,
        x_goal: np.ndarray,
        *,
        control_dim: int = 1,
        running_terms: tuple[StateTerm, ...] = (),
        terminal_terms: tuple[StateTerm, ...] = (),
    ) -> None:
        self.x_goal = np.asarray(x_goal, dtype=np.float64)
        if self.x_goal.ndim != 1 or not np.all(np.isfinite(self.x_goal)):
            raise ValueError(f"x_goal must be a finite [n] vector, got shape {self.x_goal.shape}")
        n = self.x_goal.shape[0]
        self.P = _psd_matrix(P, n, "P")
        self.Q = _psd_matrix(Q, n, "Q")
        self.R = _psd_matrix(R, control_dim, "R")
        self.running_terms = tuple(running_terms)
        self.terminal_terms = tuple(terminal_terms)

    def running(self, x: np.ndarray, u: np.ndarray, k: int) -> float:
        e = x - self.x_goal
        val = 0.5 * float(u @ self.R @ u) + 0.5 * float(e @ self.P @ e)
        return val + sum(t.value(x) for t in self.running_terms)

    def terminal(self, x: np.ndarray) -> float:
        e = x - self.x_goal
        return 0.5 * float(e @ self.Q @ e) + sum(t.value(x) for t in self.terminal_terms)

    def trajectory_costs(self, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        """Total costs [S] of trajectories ``X`` [S, N+1, n], ``U`` [S, N, m] (vectorised
        sum of :meth:`running` over k = 0..N-1 plus :meth:`terminal`; gran_ddp.ilqr's line
        search)."""
        E = X - self.x_goal
        Er = E[:, :-1]
        J = 0.5 * np.sum((Er @ self.P) * Er, axis=(1, 2))
        J += 0.5 * np.sum((U @ self.R) * U, axis=(1, 2))
        for term in self.running_terms:
            J += term.values(X[:, :-1]).sum(axis=1)
        J += 0.5 * np.sum((E[:, -1] @ self.Q) * E[:, -1], axis=1)
        for term in self.terminal_terms:
            J += term.values(X[:, -1])
        return J

    def running_derivatives(self, X: np.ndarray, U: np.ndarray) -> RunningDerivatives:
        N, n = X.shape
        m = U.shape[1]
        l_x = (X - self.x_goal) @ self.P
        l_xx = np.repeat(self.P[None], N, axis=0)
        for term in self.running_terms:
            g, H = term.derivatives(X)
            l_x = l_x + g
            l_xx = l_xx + H
        l_u = U @ self.R
        l_uu = np.repeat(self.R[None], N, axis=0)
        return RunningDerivatives(l_x, l_u, l_xx, l_uu, np.zeros((N, m, n)))

    def terminal_derivatives(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        g = self.Q @ (x - self.x_goal)
        H = self.Q.copy()
        for term in self.terminal_terms:
            gt, Ht = term.derivatives(x[None])
            g = g + gt[0]
            H = H + Ht[0]
        return g, H


def newest_frame_particle_weights(layout: StackedLayout, weight: float | np.ndarray) -> np.ndarray:
    """Diagonal [n] with ``weight`` on the 2m reduced coordinates of the newest frame only.

    ``weight`` is a scalar, [m] (per mode, both coordinates) or [m, 2] [1/m^2].
    """
    w = np.asarray(weight, dtype=np.float64)
    m = layout.num_modes
    if w.ndim == 0:
        w = np.full((m, 2), float(w))
    elif w.shape == (m,):
        w = np.repeat(w[:, None], 2, axis=1)
    if w.shape != (m, 2) or np.any(w < 0) or not np.all(np.isfinite(w)):
        raise ValueError(f"weight must be a scalar, [{m}] or [{m}, 2] of finite values >= 0")
    diag = np.zeros(layout.n)
    diag[layout.reduced_slice(-1)] = w.reshape(-1)
    return diag


def box_velocity_term(layout: StackedLayout, dt: float, weight: float) -> LinearResidualTerm:
    """``0.5 weight v_x^2`` with ``v_x = (p_x[C] - p_x[C-1]) / dt`` [m/s] (exact box velocity
    of the newest frame; a soft penalty, see the module docstring)."""
    if dt <= 0:
        raise ValueError(f"dt must be > 0, got {dt}")
    C = np.zeros((1, layout.n))
    C[0, layout.box_x_index(-1)] = 1.0 / dt
    C[0, layout.box_x_index(-2)] = -1.0 / dt
    return LinearResidualTerm(C, np.zeros(1), weight)


def _box_position_row(layout: StackedLayout) -> np.ndarray:
    """[1, n] row of ``b_x = (p_x[C] + p_x[C-1]) / 2`` (gran_model.stacked_state)."""
    C = np.zeros((1, layout.n))
    C[0, layout.box_x_index(-1)] = 0.5
    C[0, layout.box_x_index(-2)] = 0.5
    return C


@dataclass(frozen=True)
class CostWeights:
    """Weights of the granular cost (all >= 0; 0 switches a term off)."""

    particle_running: float = 0.0  # P on newest-frame reduced coords [1/m^2]
    particle_terminal: float = 1.0e3  # Q on newest-frame reduced coords [1/m^2]
    control: float = 1.0e-4  # R [s^4/m^2]
    control_change: float = 0.0  # W on (u_k - u_{k-1})^2 [s^4/m^2], handed to the solver
    box_velocity_running: float = 0.0  # soft penalty on v_x of the newest frame [s^2/m^2]
    box_velocity_terminal: float = 1.0  # soft penalty on the final v_x (not rest) [s^2/m^2]
    box_position_terminal: float = 0.0  # toward box_goal_x [1/m^2]
    box_goal_x: float | None = None  # [m] world; None: the box x of the initial state
    workspace_min_x: float = 0.2  # [m] world, allowed box x range (hinge; also the bounds of
    workspace_max_x: float = 0.8  # [m]  the planner's hard workspace constraint)
    workspace_weight: float = 1.0e3  # [1/m^2] soft hinge, running and terminal

    def __post_init__(self) -> None:
        for name in (
            "particle_running",
            "particle_terminal",
            "control",
            "control_change",
            "box_velocity_running",
            "box_velocity_terminal",
            "box_position_terminal",
            "workspace_weight",
        ):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0:
                raise ValueError(f"CostWeights.{name} must be finite and >= 0, got {v}")
        if not self.workspace_min_x < self.workspace_max_x:
            raise ValueError(
                f"workspace_min_x ({self.workspace_min_x}) must be < workspace_max_x "
                f"({self.workspace_max_x})"
            )


def build_cost(
    layout: StackedLayout,
    weights: CostWeights,
    X_goal: np.ndarray,
    dt: float,
    x0: np.ndarray | None = None,
) -> tuple[GranularCost, float]:
    """The granular cost and the control-change weight for ``ILQROptions``.

    ``X_goal`` [n] is the stacked target state (only its newest-frame reduced coordinates
    enter with these weights); ``x0`` [n] gives the default ``box_goal_x``; ``dt`` [s] is the
    frame time used for the box velocity.
    """
    X_goal = np.asarray(X_goal, dtype=np.float64)
    if X_goal.shape != (layout.n,):
        raise ValueError(f"X_goal must have shape ({layout.n},), got {X_goal.shape}")
    P = newest_frame_particle_weights(layout, weights.particle_running)
    Q = newest_frame_particle_weights(layout, weights.particle_terminal)
    running: list[StateTerm] = []
    terminal: list[StateTerm] = []
    if weights.box_velocity_running > 0:
        running.append(box_velocity_term(layout, dt, weights.box_velocity_running))
    if weights.box_velocity_terminal > 0:
        terminal.append(box_velocity_term(layout, dt, weights.box_velocity_terminal))
    if weights.box_position_terminal > 0:
        goal = weights.box_goal_x
        if goal is None:
            if x0 is None:
                raise ValueError("box_position_terminal > 0 needs box_goal_x or x0")
            goal = float(layout.box_position(np.asarray(x0, dtype=np.float64))[0])
        C = _box_position_row(layout)
        terminal.append(LinearResidualTerm(C, np.array([goal]), weights.box_position_terminal))
    if weights.workspace_weight > 0:
        C = _box_position_row(layout)
        hinge = HingeTerm(C, weights.workspace_min_x, weights.workspace_max_x,
                          weights.workspace_weight)
        running.append(hinge)
        terminal.append(hinge)
    cost = GranularCost(
        np.diag(P), np.diag(Q), weights.control, X_goal,
        control_dim=1, running_terms=tuple(running), terminal_terms=tuple(terminal),
    )
    return cost, weights.control_change
