"""State constraints for the augmented-Lagrangian iLQR (:mod:`gran_ddp.al_ilqr`).

Notation as in :mod:`gran_ddp.ilqr`: state ``x`` [n], horizon N, states x_0..x_N (x_0 is
given, so state constraints apply to x_1..x_N only). A constraint is a function
``c(x)`` [r] of the state with its Jacobian ``dc/dx`` [r, n] and a kind:

- ``"eq"``:   ``c(x) = 0``;
- ``"ineq"``: ``c(x) <= 0`` (every row).

Its violation is ``|c|`` (eq) or ``max(c, 0)`` (ineq), elementwise, in the units of ``c``.
Controls are not constrained here: the |u| box bound is enforced exactly by the inner
solver's box QP (``ILQROptions.u_lower`` / ``u_upper``).

:class:`TaskConstraints` groups *stage* constraints (on every x_k, k = 1..N) and *terminal*
constraints (on x_N only). The granular task's constraints are linear in the stacked state
because its box entries are box coordinates p (gran_model.stacked_state): the terminal box
speed ``v_N = (p_N - p_{N-1}) / T`` and the box position ``b_k = (p_k + p_{k-1}) / 2`` are
exact linear read-outs, see :func:`terminal_speed_constraint` and
:func:`workspace_constraint`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from gran_model.stacked_state import StackedLayout

__all__ = [
    "KINDS",
    "LinearConstraint",
    "StateConstraint",
    "TaskConstraints",
    "granular_task_constraints",
    "terminal_speed_constraint",
    "violation",
    "workspace_constraint",
]

KINDS = ("eq", "ineq")


class StateConstraint(Protocol):
    """``c(x)`` [r] on states; ``kind`` is "eq" or "ineq" (c <= 0)."""

    kind: str
    dim: int  # r
    name: str

    def value(self, X: np.ndarray) -> np.ndarray:
        """``c`` [B, r] at states ``X`` [B, n]."""
        ...

    def jacobian(self, X: np.ndarray) -> np.ndarray:
        """``dc/dx`` [B, r, n] at states ``X`` [B, n]."""
        ...


def violation(c: np.ndarray, kind: str) -> np.ndarray:
    """Elementwise violation of constraint values ``c`` [..., r]: |c| (eq), max(c, 0) (ineq)."""
    if kind == "eq":
        return np.abs(c)
    if kind == "ineq":
        return np.maximum(c, 0.0)
    raise ValueError(f"constraint kind must be one of {KINDS}, got {kind!r}")


class LinearConstraint:
    """``c(x) = C x - d`` with ``C`` [r, n], ``d`` [r]; ``kind`` "eq" or "ineq"."""

    def __init__(self, C: np.ndarray, d: np.ndarray | float, kind: str, name: str = "") -> None:
        self.C = np.atleast_2d(np.asarray(C, dtype=np.float64))
        r = self.C.shape[0]
        self.d = np.broadcast_to(np.asarray(d, dtype=np.float64), (r,)).copy()
        if kind not in KINDS:
            raise ValueError(f"constraint kind must be one of {KINDS}, got {kind!r}")
        if not (np.all(np.isfinite(self.C)) and np.all(np.isfinite(self.d))):
            raise ValueError(f"constraint {name!r}: C and d must be finite")
        self.kind = kind
        self.dim = r
        self.name = name or f"linear_{kind}"

    def value(self, X: np.ndarray) -> np.ndarray:
        return np.asarray(X, dtype=np.float64) @ self.C.T - self.d

    def jacobian(self, X: np.ndarray) -> np.ndarray:
        return np.broadcast_to(self.C, (np.asarray(X).shape[0], *self.C.shape))


@dataclass(frozen=True)
class TaskConstraints:
    """Stage constraints (on x_1..x_N) and terminal constraints (on x_N)."""

    stage: tuple[StateConstraint, ...] = ()
    terminal: tuple[StateConstraint, ...] = ()

    def __post_init__(self) -> None:
        for c in (*self.stage, *self.terminal):
            if getattr(c, "kind", None) not in KINDS:
                raise ValueError(f"constraint {getattr(c, 'name', c)!r} has kind "
                                 f"{getattr(c, 'kind', None)!r}; allowed: {KINDS}")

    @property
    def empty(self) -> bool:
        return not self.stage and not self.terminal

    def max_violation(self, X: np.ndarray) -> float:
        """Largest violation over a trajectory ``X`` [N+1, n] (x_0 excluded)."""
        return max(self.violations(X).values(), default=0.0)

    def violations(self, X: np.ndarray) -> dict[str, float]:
        """Largest violation of each constraint over ``X`` [N+1, n] (x_0 excluded)."""
        X = np.asarray(X, dtype=np.float64)
        out: dict[str, float] = {}
        for c in self.stage:
            out[c.name] = max(out.get(c.name, 0.0),
                              float(np.max(violation(c.value(X[1:]), c.kind), initial=0.0)))
        for c in self.terminal:
            out[c.name] = max(out.get(c.name, 0.0),
                              float(np.max(violation(c.value(X[-1:]), c.kind), initial=0.0)))
        return out


def terminal_speed_constraint(layout: StackedLayout, dt: float, v_max: float
                              ) -> LinearConstraint:
    """``|v_x| <= v_max`` [m/s] of the newest frame, ``v_x = (p_x[C] - p_x[C-1]) / dt``:
    two rows ``v_x - v_max <= 0`` and ``-v_x - v_max <= 0`` (units m/s)."""
    if not dt > 0:
        raise ValueError(f"dt must be > 0 s, got {dt}")
    if not v_max >= 0:
        raise ValueError(f"v_max must be >= 0 m/s, got {v_max}")
    row = np.zeros(layout.n)
    row[layout.box_x_index(-1)] = 1.0 / dt
    row[layout.box_x_index(-2)] = -1.0 / dt
    return LinearConstraint(np.stack([row, -row]), [v_max, v_max], "ineq", "terminal_speed")


def workspace_constraint(layout: StackedLayout, x_min: float, x_max: float
                         ) -> LinearConstraint:
    """``x_min <= b_x <= x_max`` [m] for the box position of the newest frame,
    ``b_x = (p_x[C] + p_x[C-1]) / 2``: rows ``b_x - x_max <= 0``, ``x_min - b_x <= 0`` (m)."""
    if not x_min < x_max:
        raise ValueError(f"workspace needs x_min < x_max, got x_min={x_min}, x_max={x_max}")
    row = np.zeros(layout.n)
    row[layout.box_x_index(-1)] = 0.5
    row[layout.box_x_index(-2)] = 0.5
    return LinearConstraint(np.stack([row, -row]), [x_max, -x_min], "ineq", "workspace")


def granular_task_constraints(layout: StackedLayout, dt: float, terminal_speed: float | None,
                              x_min: float | None, x_max: float | None) -> TaskConstraints:
    """The task that ends at rest: ``|v_N| <= terminal_speed`` (None: off) and the box inside
    ``[x_min, x_max]`` at every step 1..N (None: off)."""
    terminal = () if terminal_speed is None else (
        terminal_speed_constraint(layout, dt, terminal_speed),)
    if (x_min is None) != (x_max is None):
        raise ValueError(f"give both workspace bounds or neither, got x_min={x_min}, "
                         f"x_max={x_max}")
    stage = () if x_min is None else (workspace_constraint(layout, x_min, x_max),)
    return TaskConstraints(stage=stage, terminal=terminal)
