"""Augmented-Lagrangian iLQR for hard state constraints (in the style of ALTRO).

Notation as in :mod:`gran_ddp.ilqr`; constraints as in :mod:`gran_ddp.constraints` (stage
constraints on x_1..x_N, terminal constraints on x_N; the |u| box bound stays with the inner
solver's box QP, where it is exact). Howell, Jackson and Manchester, "ALTRO: a fast solver
for constrained trajectory optimization" (IROS 2019), with the smooth Powell-Hestenes-
Rockafellar form of the inequality term (Bertsekas 1982; Nocedal and Wright, ch. 17.4).

Augmented cost (one multiplier ``lambda`` per constraint row and step, one penalty ``mu``)::

    L_A = J + sum_{k=1}^{N} P(c_k(x_k), lambda_k) + P_N(c_N(x_N), lambda_N)
    eq:   P(c, lambda) = lambda' c + mu/2 |c|^2
    ineq: P(c, lambda) = sum_i (max(0, lambda_i + mu c_i)^2 - lambda_i^2) / (2 mu)

Both are once continuously differentiable; the inner solver gets the gradient
``(dc/dx)' psi`` with ``psi = lambda + mu c`` (eq) or ``max(0, lambda + mu c)`` (ineq) and the
Gauss-Newton Hessian ``mu (dc/dx)' D (dc/dx)`` with D the rows where psi > 0 (all rows for eq).

Outer loop (:func:`solve`), from the warm start U0 with lambda = 0 and mu = mu_0 (or the
multipliers and penalty of a previous solve, e.g. shifted for an MPC re-plan with
:func:`shift_multipliers`):

1. minimise L_A with :func:`gran_ddp.ilqr.solve` (at most ``inner.max_iterations`` line
   searches, warm-started from the last controls and, after the first outer iteration,
   from the Jacobians of the last solve when they are about its nominal);
2. ``v = max`` violation of every constraint row over x_1..x_N (units of the constraint);
3. stop (``termination``, checked in this order):

   - ``"converged"``: ``v <= constraint_tol`` and the inner solve converged
     (``"gradient"`` or ``"cost_change"``);
   - ``"cancelled"``: the progress callback returned True;
   - ``"inner_failure"``: the inner solve ended with ``"regularisation_limit"``;
   - ``"iteration_budget"``: ``max_total_iterations`` inner line searches were spent;
   - ``"penalty_limit"``: ``v > constraint_tol`` after a solve with ``mu = penalty_max``;
   - ``"max_outer_iterations"``: ``max_outer_iterations`` outer iterations were done;

4. otherwise update the multipliers, ``lambda <- lambda + mu c`` (eq) or
   ``max(0, lambda + mu c)`` (ineq), and, when ``v`` fell by less than the factor
   ``violation_decrease`` since the last outer iteration (or on the first), the penalty
   ``mu <- min(penalty_scaling mu, penalty_max)``; go to 1.

``converged`` is True only for ``"converged"``; a result with another termination may still
satisfy the constraints (check ``ALResult.violation``). The returned nominal, gains and
Jacobians are those of the last inner solve, about its augmented cost (with the multipliers
``ALResult.multipliers_*`` and the penalty ``ALResult.penalty`` that solve used), so feedback
execution with K keeps the curvature of the active constraints. The task cost J reported
includes the control-change term of ``inner.control_change_weight`` (as the plain solver's
cost does).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from gran_ddp.constraints import StateConstraint, TaskConstraints, violation
from gran_ddp.ilqr import (
    Cost,
    Dynamics,
    ILQROptions,
    ILQRResult,
    RunningDerivatives,
    rollout,
    total_cost,
)
from gran_ddp.ilqr import solve as ilqr_solve

__all__ = ["ALOptions", "ALResult", "AugmentedCost", "shift_multipliers", "solve"]

TERMINATIONS = ("converged", "cancelled", "inner_failure", "iteration_budget",
                "penalty_limit", "max_outer_iterations")


@dataclass(frozen=True)
class ALOptions:
    """Outer-loop options (meaning in the module docstring); ``inner`` are the options of
    every inner iLQR solve (bounds, tolerances, iteration cap per solve, control-change
    weight). ``inner.callback`` is ignored: pass ``callback`` here."""

    max_outer_iterations: int = 10
    constraint_tol: float = 1e-4  # [units of c] largest violation accepted
    penalty_init: float = 1.0  # mu_0
    penalty_scaling: float = 10.0  # phi > 1
    penalty_max: float = 1e8
    violation_decrease: float = 0.25  # mu grows unless v_new <= violation_decrease v_old
    max_total_iterations: int | None = None  # cap on inner line searches over all solves
    inner: ILQROptions = field(default_factory=ILQROptions)
    callback: Callable[[int, float, float, float], bool | None] | None = None

    def __post_init__(self) -> None:
        if self.max_outer_iterations < 1:
            raise ValueError(f"max_outer_iterations must be >= 1, got "
                             f"{self.max_outer_iterations}")
        if not self.constraint_tol > 0:
            raise ValueError(f"constraint_tol must be > 0, got {self.constraint_tol}")
        if not 0 < self.penalty_init <= self.penalty_max:
            raise ValueError(f"need 0 < penalty_init <= penalty_max, got {self.penalty_init}, "
                             f"{self.penalty_max}")
        if not self.penalty_scaling > 1:
            raise ValueError(f"penalty_scaling must be > 1, got {self.penalty_scaling}")
        if not 0 < self.violation_decrease < 1:
            raise ValueError(f"violation_decrease must be in (0, 1), got "
                             f"{self.violation_decrease}")
        if self.max_total_iterations is not None and self.max_total_iterations < 0:
            raise ValueError(f"max_total_iterations must be >= 0 or None, got "
                             f"{self.max_total_iterations}")


@dataclass
class ALResult(ILQRResult):
    """An :class:`~gran_ddp.ilqr.ILQRResult` of the last inner solve, with the outer loop's
    account. Differences to a plain result: ``cost`` is the task cost J (without the
    constraint terms) at the returned nominal, ``cost_history`` [outer+1] is J at the warm
    start and after each outer iteration, ``iterations`` counts the inner line searches of
    all solves, ``regulariser_history`` / ``alpha_history`` are concatenated over them, and
    ``termination`` / ``converged`` are the outer loop's."""

    multipliers_stage: tuple[np.ndarray, ...] = ()  # per stage constraint [N+1, r] (row 0: 0)
    multipliers_terminal: tuple[np.ndarray, ...] = ()  # per terminal constraint [r]
    penalty: float = 0.0  # mu of the last inner solve
    violation: float = 0.0  # largest violation at the returned nominal [units of c]
    violations: dict[str, float] = field(default_factory=dict)  # per constraint name
    violation_history: np.ndarray = field(default_factory=lambda: np.zeros(0))  # [outer]
    penalty_history: np.ndarray = field(default_factory=lambda: np.zeros(0))  # [outer]
    outer_iterations: int = 0
    inner_terminations: tuple[str, ...] = ()
    augmented_cost: float = 0.0  # L_A of the last inner solve at the returned nominal


def _penalty_terms(c: np.ndarray, lam: np.ndarray, mu: float, kind: str
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(value [B], psi [B, r], active [B, r]) of P for values ``c`` [B, r], ``lam`` [B, r]."""
    if kind == "eq":
        psi = lam + mu * c
        return np.sum(lam * c + 0.5 * mu * c * c, axis=-1), psi, np.ones_like(c)
    s = lam + mu * c
    pos = np.maximum(s, 0.0)
    return (np.sum(pos * pos - lam * lam, axis=-1) / (2.0 * mu), pos,
            (s > 0.0).astype(np.float64))


class AugmentedCost:
    """``L_A`` of a base :class:`~gran_ddp.ilqr.Cost` (the :class:`Cost` protocol).

    ``stage_multipliers``: one [N+1, r] array per stage constraint (row k for x_k; row 0 is
    ignored, x_0 is given); ``terminal_multipliers``: one [r] per terminal constraint;
    ``mu`` > 0 the penalty.
    """

    def __init__(self, base: Cost, constraints: TaskConstraints,
                 stage_multipliers: tuple[np.ndarray, ...],
                 terminal_multipliers: tuple[np.ndarray, ...], mu: float) -> None:
        self.base = base
        self.constraints = constraints
        self.lam_stage = stage_multipliers
        self.lam_terminal = terminal_multipliers
        self.mu = float(mu)

    def _stage_value(self, x: np.ndarray, k: int) -> float:
        val = 0.0
        for con, lam in zip(self.constraints.stage, self.lam_stage):
            v, _, _ = _penalty_terms(con.value(x[None]), lam[k][None], self.mu, con.kind)
            val += float(v[0])
        return val

    def running(self, x: np.ndarray, u: np.ndarray, k: int) -> float:
        val = float(self.base.running(x, u, k))
        return val + (self._stage_value(x, k) if k >= 1 else 0.0)

    def terminal(self, x: np.ndarray) -> float:
        N = self.lam_stage[0].shape[0] - 1 if self.lam_stage else 0
        val = float(self.base.terminal(x)) + (self._stage_value(x, N) if self.lam_stage else 0.0)
        for con, lam in zip(self.constraints.terminal, self.lam_terminal):
            v, _, _ = _penalty_terms(con.value(x[None]), lam[None], self.mu, con.kind)
            val += float(v[0])
        return val

    def trajectory_costs(self, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        """``L_A`` [S] of trajectories ``X`` [S, N+1, n], ``U`` [S, N, m] (vectorised; the
        base cost's ``trajectory_costs`` when it has one)."""
        X = np.asarray(X, dtype=np.float64)
        S, N1, n = X.shape
        base = getattr(self.base, "trajectory_costs", None)
        J = (np.asarray(base(X, U), dtype=np.float64) if base is not None else
             np.array([total_cost(self.base, X[i], U[i]) for i in range(S)]))
        for con, lam in zip(self.constraints.stage, self.lam_stage):
            c = con.value(X[:, 1:].reshape(-1, n)).reshape(S, N1 - 1, con.dim)
            lam_b = np.broadcast_to(lam[1:N1], c.shape).reshape(-1, con.dim)
            v, _, _ = _penalty_terms(c.reshape(-1, con.dim), lam_b, self.mu, con.kind)
            J = J + v.reshape(S, N1 - 1).sum(axis=1)
        for con, lam in zip(self.constraints.terminal, self.lam_terminal):
            c = con.value(X[:, -1])
            v, _, _ = _penalty_terms(c, np.broadcast_to(lam, c.shape), self.mu, con.kind)
            J = J + v
        return J

    def _add(self, con: StateConstraint, X: np.ndarray, lam: np.ndarray, g: np.ndarray,
             H: np.ndarray, mask: np.ndarray | None = None) -> None:
        c = con.value(X)
        J = con.jacobian(X)  # [B, r, n]
        _, psi, active = _penalty_terms(c, lam, self.mu, con.kind)
        if mask is not None:
            psi = psi * mask[:, None]
            active = active * mask[:, None]
        g += np.einsum("br,brn->bn", psi, J)
        H += self.mu * np.einsum("br,bri,brj->bij", active, J, J)

    def running_derivatives(self, X: np.ndarray, U: np.ndarray) -> RunningDerivatives:
        d = self.base.running_derivatives(X, U)
        if not self.constraints.stage:
            return d
        N = X.shape[0]
        l_x = np.array(d.l_x, dtype=np.float64)
        l_xx = np.array(d.l_xx, dtype=np.float64)
        mask = np.ones(N)
        mask[0] = 0.0  # x_0 is given
        for con, lam in zip(self.constraints.stage, self.lam_stage):
            self._add(con, X, lam[:N], l_x, l_xx, mask)
        return RunningDerivatives(l_x, d.l_u, l_xx, d.l_uu, d.l_ux)

    def terminal_derivatives(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        g, H = self.base.terminal_derivatives(x)
        g = np.array(g, dtype=np.float64)[None]
        H = np.array(H, dtype=np.float64)[None]
        for con, lam in zip(self.constraints.stage, self.lam_stage):
            self._add(con, x[None], lam[-1:], g, H)
        for con, lam in zip(self.constraints.terminal, self.lam_terminal):
            self._add(con, x[None], lam[None], g, H)
        return g[0], H[0]


def _update_multipliers(constraints: TaskConstraints, X: np.ndarray,
                        lam_stage: tuple[np.ndarray, ...], lam_terminal: tuple[np.ndarray, ...],
                        mu: float) -> tuple[tuple[np.ndarray, ...], tuple[np.ndarray, ...]]:
    new_stage = []
    for con, lam in zip(constraints.stage, lam_stage):
        s = lam[1:] + mu * con.value(X[1:])
        out = np.zeros_like(lam)
        out[1:] = s if con.kind == "eq" else np.maximum(s, 0.0)
        new_stage.append(out)
    new_terminal = []
    for con, lam in zip(constraints.terminal, lam_terminal):
        s = lam + mu * con.value(X[-1:])[0]
        new_terminal.append(s if con.kind == "eq" else np.maximum(s, 0.0))
    return tuple(new_stage), tuple(new_terminal)


def _max_violation(constraints: TaskConstraints, X: np.ndarray) -> float:
    v = 0.0
    for con in constraints.stage:
        v = max(v, float(np.max(violation(con.value(X[1:]), con.kind), initial=0.0)))
    for con in constraints.terminal:
        v = max(v, float(np.max(violation(con.value(X[-1:]), con.kind), initial=0.0)))
    return v


def shift_multipliers(result: ALResult, s: int, horizon: int
                      ) -> tuple[tuple[np.ndarray, ...], tuple[np.ndarray, ...]]:
    """Multipliers of ``result`` for a re-plan ``s`` >= 0 steps later over ``horizon`` steps:
    stage rows ``k + s`` (padded with the last row), terminal multipliers unchanged."""
    if s < 0 or horizon < 1:
        raise ValueError(f"need s >= 0 and horizon >= 1, got s={s}, horizon={horizon}")
    stage = []
    for lam in result.multipliers_stage:
        idx = np.minimum(np.arange(horizon + 1) + s, lam.shape[0] - 1)
        out = lam[idx].copy()
        out[0] = 0.0
        stage.append(out)
    return tuple(stage), tuple(lam.copy() for lam in result.multipliers_terminal)


def solve(dynamics: Dynamics, cost: Cost, constraints: TaskConstraints, x0: np.ndarray,
          U0: np.ndarray, options: ALOptions | None = None,
          multipliers0: tuple[tuple[np.ndarray, ...], tuple[np.ndarray, ...]] | None = None,
          penalty0: float | None = None) -> ALResult:
    """Minimise J subject to ``constraints`` and the inner options' |u| bounds, from the warm
    start ``U0`` [N, m]; ``x0`` [n] is fixed. ``multipliers0`` = (one [N+1, r] per stage
    constraint, one [r] per terminal constraint) and ``penalty0`` (> 0) warm-start the outer
    loop (default zeros and ``options.penalty_init``). See the module docstring for the
    algorithm and every termination condition. Raises ValueError for malformed inputs (as
    :func:`gran_ddp.ilqr.solve`)."""
    o = options or ALOptions()
    U = np.array(U0, dtype=np.float64)
    if U.ndim == 1:
        U = U[:, None]
    N = U.shape[0]
    x0 = np.asarray(x0, dtype=np.float64)
    lam_stage = tuple(np.zeros((N + 1, c.dim)) for c in constraints.stage)
    lam_terminal = tuple(np.zeros(c.dim) for c in constraints.terminal)
    if multipliers0 is not None:
        st, te = multipliers0
        if (len(st) != len(lam_stage) or len(te) != len(lam_terminal)
                or any(np.shape(a) != b.shape for a, b in zip(st, lam_stage))
                or any(np.shape(a) != b.shape for a, b in zip(te, lam_terminal))):
            raise ValueError(f"multipliers0 must be ({[b.shape for b in lam_stage]}, "
                             f"{[b.shape for b in lam_terminal]}), got "
                             f"({[np.shape(a) for a in st]}, {[np.shape(a) for a in te]})")
        lam_stage = tuple(np.array(a, dtype=np.float64) for a in st)
        lam_terminal = tuple(np.array(a, dtype=np.float64) for a in te)
    mu = float(o.penalty_init if penalty0 is None else penalty0)
    if not 0 < mu <= o.penalty_max:
        raise ValueError(f"penalty0 must be in (0, penalty_max={o.penalty_max}], got {mu}")
    total_it = 0
    cancelled = False
    reg_hist: list[np.ndarray] = []
    alpha_hist: list[np.ndarray] = []
    viol_hist: list[float] = []
    mu_hist: list[float] = []
    inner_terms: list[str] = []
    inner0 = o.inner.validated(U.shape[1] if U.ndim == 2 else 1)
    if inner0.u_lower is not None and U.ndim == 2 and U.shape[1] == inner0.u_lower.shape[0]:
        U = np.clip(U, inner0.u_lower, inner0.u_upper)
    J_hist: list[float] = [_task_cost(dynamics, cost, x0, U, o.inner)]
    jac0 = None
    res: ILQRResult | None = None
    aug: AugmentedCost | None = None
    termination = "max_outer_iterations"
    v_prev = np.inf

    def progress(it: int, J: float, reg: float, alpha: float) -> bool | None:
        nonlocal cancelled
        if o.callback is not None and o.callback(total_it + it, J, reg, alpha):
            cancelled = True
            return True
        return None

    for outer in range(o.max_outer_iterations):
        cap = o.inner.max_iterations
        if o.max_total_iterations is not None:
            cap = min(cap, o.max_total_iterations - total_it)
        aug = AugmentedCost(cost, constraints, lam_stage, lam_terminal, mu)
        inner = replace(o.inner, max_iterations=max(cap, 0), callback=progress)
        res = ilqr_solve(dynamics, aug, x0, U, inner, jacobians0=jac0)
        total_it += res.iterations
        reg_hist.append(res.regulariser_history)
        alpha_hist.append(res.alpha_history)
        inner_terms.append(res.termination)
        U = res.U
        X = res.X
        J_hist.append(_task_cost(dynamics, cost, x0, U, o.inner, X))
        v = _max_violation(constraints, X)
        viol_hist.append(v)
        mu_hist.append(mu)
        jac0 = (res.A, res.B) if (res.gains_at_nominal and res.A is not None) else None
        if v <= o.constraint_tol and res.termination in ("gradient", "cost_change"):
            termination = "converged"
            break
        if cancelled:
            termination = "cancelled"
            break
        if res.termination == "regularisation_limit":
            termination = "inner_failure"
            break
        if o.max_total_iterations is not None and total_it >= o.max_total_iterations:
            termination = "iteration_budget"
            break
        if v > o.constraint_tol and mu >= o.penalty_max:
            termination = "penalty_limit"
            break
        if outer == o.max_outer_iterations - 1:
            break
        lam_stage, lam_terminal = _update_multipliers(constraints, X, lam_stage,
                                                      lam_terminal, mu)
        if v > o.constraint_tol and (outer == 0 or v > o.violation_decrease * v_prev):
            mu = min(o.penalty_scaling * mu, o.penalty_max)
        v_prev = v

    assert res is not None and aug is not None
    return ALResult(
        U=res.U, X=res.X, k=res.k, K=res.K, cost=float(J_hist[-1]),
        cost_history=np.asarray(J_hist),
        regulariser_history=np.concatenate(reg_hist) if reg_hist else np.zeros(0),
        alpha_history=np.concatenate(alpha_hist) if alpha_hist else np.zeros(0),
        iterations=total_it, converged=termination == "converged", termination=termination,
        timings=res.timings, K_uprev=res.K_uprev, u_prev=res.u_prev, A=res.A, B=res.B,
        gains_at_nominal=res.gains_at_nominal,
        multipliers_stage=aug.lam_stage, multipliers_terminal=aug.lam_terminal,
        penalty=aug.mu, violation=viol_hist[-1], violations=constraints.violations(res.X),
        violation_history=np.asarray(viol_hist), penalty_history=np.asarray(mu_hist),
        outer_iterations=len(viol_hist), inner_terminations=tuple(inner_terms),
        augmented_cost=float(total_cost(aug, res.X, res.U)),
    )


def _task_cost(dynamics: Dynamics, cost: Cost, x0: np.ndarray, U: np.ndarray,
               inner: ILQROptions, X: np.ndarray | None = None) -> float:
    """J of controls ``U`` [N, m] (rolled out from x0 unless ``X`` [N+1, n] is given), with
    the control-change term ``0.5 sum_k (u_k - u_{k-1})' W (u_k - u_{k-1})`` of ``inner``."""
    if X is None:
        X = rollout(dynamics, x0, U)
    J = total_cost(cost, X, U)
    W = np.asarray(inner.control_change_weight, dtype=np.float64)
    if np.any(W != 0.0):
        m = U.shape[1]
        W = float(W) * np.eye(m) if W.ndim == 0 else (np.diag(W) if W.ndim == 1 else W)
        prev = np.broadcast_to(np.asarray(inner.u_prev, dtype=np.float64), (m,))
        D = np.diff(np.concatenate([prev[None], U]), axis=0)
        J += 0.5 * float(np.einsum("ki,ij,kj->", D, W, D))
    return float(J)
