"""Iterative LQR (first-order DDP) with box-constrained controls, numpy float64.

Notation (fixed for the whole package)
--------------------------------------
- state ``x`` of shape [n], control ``u`` of shape [m], horizon ``N`` steps, step index k.
- dynamics ``x_{k+1} = f(x_k, u_k, k)``; batched Jacobians over the horizon
  ``A_k = df/dx`` [N, n, n] and ``B_k = df/du`` [N, n, m].
- cost ``J = sum_{k=0}^{N-1} l(x_k, u_k, k) + Phi(x_N)`` with derivatives
  ``l_x`` [n], ``l_u`` [m], ``l_xx`` [n, n], ``l_uu`` [m, m], ``l_ux`` [m, n] and
  ``Phi_x`` [n], ``Phi_xx`` [n, n].
- nominal trajectory ``X_bar`` [N+1, n], ``U_bar`` [N, m].

Algorithm (paper, section "Differential Dynamics Programming"; Li and Todorov 2004)
--------------------------------------------------------------------------------
Backward pass with the first-order expansion of the dynamics::

    Q_x  = l_x  + A' V_x'          Q_u  = l_u  + B' V_x'
    Q_xx = l_xx + A' V_xx' A       Q_uu = l_uu + B' V_xx' B      Q_ux = l_ux + B' V_xx' A
    k = -(Q_uu + mu I)^-1 Q_u      K = -(Q_uu + mu I)^-1 Q_ux
    V_x  = Q_x  + K' Q_uu k + K' Q_u  + Q_ux' k
    V_xx = Q_xx + K' Q_uu K + K' Q_ux + Q_ux' K        (V_x' = V_x,k+1, V_N = Phi)

With control bounds ``lower <= u <= upper`` (box-constrained DDP, Tassa, Mansard and Todorov
2014) ``k`` is the solution of the box QP ``min_dk 0.5 dk' Q_uu_reg dk + Q_u' dk`` subject to
``lower - u_bar <= dk <= upper - u_bar``, found by the projected-Newton solver
:func:`box_qp`; the rows of ``K`` of clamped controls are zero and the free rows are
``-H_ff^-1 Q_ux,f``.

Sign convention. During the line search the new trajectory is rolled out with::

    u_k = u_bar_k + alpha k_k + K_k (x_k - x_bar_k),  x_{k+1} = f(x_k, u_k, k),  x_0 given.

After convergence the feed-forward terms are folded into the nominal controls, and a
controller executes::

    u_k = u_bar_k + K_k (x_k - x_bar_k)

(the paper prints the feedback term with the opposite sign; its derivation, with
``delta x = x_new - x_nominal`` and ``K = -Q_uu^-1 Q_ux``, gives the form above).

Regularisation (Tassa, Erez and Todorov 2012, applied to Q_uu as in the paper): ``mu``
starts at ``mu_init``; on a failed backward pass (Q_uu + mu I, or the free block of the box
QP, not positive definite) or a failed line search ``delta = max(delta_0, delta delta_0)``,
``mu = max(mu_min, mu delta)``; after an accepted step ``delta = min(1/delta_0,
delta/delta_0)``, ``mu = mu delta`` if that is above ``mu_min``, else 0.

Line search: ``alpha = 1, 1/2, 1/4, ...`` (``ILQROptions.alphas``). The step is accepted when
the actual reduction is at least ``armijo`` times the expected reduction
``-(alpha dV_1 + alpha^2 dV_2)`` with ``dV_1 = sum k' Q_u`` and ``dV_2 = sum 0.5 k' Q_uu k``.
The first (largest) accepted alpha is taken. With ``line_search_batch = b > 1`` and dynamics
that provide ``f_batch(X [B, n], U [B, m], k) -> [B, n]``, b step sizes are rolled out
together in one batched rollout (same choice of alpha; fewer sequential model calls).
Dynamics that provide ``rollout_policy(X_bar [N+1, n], U_bar [N, m], k [N, m], K [N, m, n],
alphas [S], lower, upper) -> (X [S, N+1, n], U [S, N, m])`` (or None to decline) roll out the
b step sizes of a chunk, and every open-loop rollout, in one call with the policy above
(gran_ddp.granular_system with a fused model: no Python per step); a cost with
``trajectory_costs(X [S, N+1, n], U [S, N, m]) -> [S]`` is then evaluated vectorised. For the
control-change augmentation the state carries the previous control as its last m columns and
``rollout_policy`` sets it to ``u_t``. For m = 1 the box QP is solved in closed form.

Termination (``ILQRResult.termination``), checked after each backward pass, in this order:

- ``"gradient"``: ``mean_k max_i |k_k,i| / (max_i |u_bar_k,i| + 1) < grad_tol`` and
  ``mu < 1e-5`` (the Newton step is negligible; Tassa 2012). Converged.
- ``"cost_change"``: the last accepted step reduced J by less than
  ``rel_cost_tol * max(|J|, 1e-12)``. Converged.
- ``"cancelled"``: the progress callback returned True.
- ``"max_iterations"``: ``max_iterations`` line searches were done.
- ``"regularisation_limit"`` (any time): ``mu`` exceeded ``mu_max``.

Whatever the reason, the returned ``k`` and ``K`` come from a backward pass about the
returned nominal ``X``, ``U`` (so feedback execution is consistent), except when no backward
pass about that nominal succeeded (``regularisation_limit`` raised in the backward pass):
then ``k`` and ``K`` are zero. ``iterations`` counts completed line searches (accepted or
not); the final, certifying backward pass is not counted, so a linear-quadratic problem
converges with ``iterations == 1``.

MPC re-plans (real-time iteration). Two options trade exactness for one Jacobian
evaluation each (the dominant cost with a learned model): ``solve(..., jacobians0=(A, B))``
uses the given Jacobians (e.g. the previous plan's, shifted with :func:`shift_jacobians`) for
the first backward pass instead of evaluating them at the warm start (the line search still
demands an actual decrease of the true cost), and ``ILQROptions.exact_final_gains=False``
stops on ``cost_change``, ``cancelled`` or ``max_iterations`` without the certifying backward
pass: ``k`` and ``K`` then come from the last backward pass, about the nominal before the
last accepted step. ``ILQRResult.A``, ``ILQRResult.B`` hold the Jacobians of the last
evaluation (about the returned nominal when ``ILQRResult.gains_at_nominal``).

Lazy re-linearisation (``ILQROptions.relinearise_every = r > 1``): the Jacobians are
evaluated after every r-th accepted step only; after the other accepted steps the last ones
are kept, corrected by :func:`broyden_update` (``jacobian_update="broyden"``) so that the
linear model is exact along the step just taken. The line search still demands an actual
decrease of the true cost, so J decreases monotonically; the certifying backward pass then
uses these Jacobians (``ILQRResult.jacobians_exact`` says whether A, B were evaluated at the
returned trajectory). r = 1 (default) is plain iLQR.

Penalty on control changes: ``0.5 (u_k - u_{k-1})' W (u_k - u_{k-1})`` for k = 0..N-1 with
``u_{-1} = ILQROptions.u_prev``. It is implemented exactly by augmenting the state with the
previous control (``x~ = [x, u_prev]``, ``f~(x~, u) = [f(x, u), u]``; see
:class:`ControlChangeDynamics`, :class:`ControlChangeCost`); the result is reported in the
original state, with the gain on the previous control in ``ILQRResult.K_uprev`` so a
controller executes ``u_k = u_bar_k + K_k (x_k - x_bar_k) + K_uprev_k (u_{k-1} - u_bar_{k-1})``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import NamedTuple, Protocol

import numpy as np
import scipy.linalg
import scipy.sparse

__all__ = [
    "BoxQPResult",
    "ControlChangeCost",
    "ControlChangeDynamics",
    "Cost",
    "Dynamics",
    "ILQROptions",
    "ILQRResult",
    "RunningDerivatives",
    "box_qp",
    "broyden_update",
    "cost_gradient",
    "rollout",
    "shift_jacobians",
    "shift_plan",
    "solve",
    "total_cost",
    "trajectory_costs",
]


class RunningDerivatives(NamedTuple):
    """Derivatives of the running cost along a horizon of N steps."""

    l_x: np.ndarray  # [N, n]
    l_u: np.ndarray  # [N, m]
    l_xx: np.ndarray  # [N, n, n]
    l_uu: np.ndarray  # [N, m, m]
    l_ux: np.ndarray  # [N, m, n]


class Dynamics(Protocol):
    """Discrete-time dynamics ``x_{k+1} = f(x_k, u_k, k)``."""

    state_dim: int  # n
    control_dim: int  # m

    def f(self, x: np.ndarray, u: np.ndarray, k: int) -> np.ndarray:
        """Next state [n] from state ``x`` [n] and control ``u`` [m] at step ``k``."""
        ...

    def jacobians(self, X: np.ndarray, U: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(A [N, n, n], B [N, n, m])`` at ``X`` [N, n], ``U`` [N, m], steps k = 0..N-1."""
        ...


class Cost(Protocol):
    """Running cost ``l(x, u, k)`` and terminal cost ``Phi(x)``, twice differentiable."""

    def running(self, x: np.ndarray, u: np.ndarray, k: int) -> float:
        """Running cost of state [n] and control [m] at step k."""
        ...

    def terminal(self, x: np.ndarray) -> float:
        """Terminal cost of the final state [n]."""
        ...

    def running_derivatives(self, X: np.ndarray, U: np.ndarray) -> RunningDerivatives:
        """Derivatives at ``X`` [N, n], ``U`` [N, m] for steps k = 0..N-1."""
        ...

    def terminal_derivatives(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(Phi_x [n], Phi_xx [n, n])`` at the final state ``x`` [n]."""
        ...


ProgressCallback = Callable[[int, float, float, float], "bool | None"]
"""``callback(iteration, cost, regulariser, alpha)`` after every line search; ``alpha`` is 0
when the step was rejected. Returning True asks the solver to stop (``"cancelled"``)."""


@dataclass(frozen=True)
class ILQROptions:
    """Solver options; see the module docstring for their meaning."""

    max_iterations: int = 100
    rel_cost_tol: float = 1e-7
    grad_tol: float = 1e-6
    mu_init: float = 0.0
    mu_min: float = 1e-6
    mu_max: float = 1e10
    delta_0: float = 2.0
    alphas: tuple[float, ...] = tuple(0.5**i for i in range(12))
    armijo: float = 1e-4
    u_lower: np.ndarray | float | None = None  # [m] or scalar, None = unbounded
    u_upper: np.ndarray | float | None = None
    control_change_weight: np.ndarray | float = 0.0  # W, scalar or [m, m]
    u_prev: np.ndarray | float = 0.0  # u_{-1} for the control-change penalty
    max_state_norm: float = 1e8  # a rollout beyond this max-abs state is rejected
    exact_final_gains: bool = True  # False: skip the certifying backward pass (MPC)
    line_search_batch: int = 1  # step sizes rolled out together (needs dynamics.f_batch)
    relinearise_every: int = 1  # evaluate Jacobians every r-th accepted step (1 = exact)
    jacobian_update: str = "broyden"  # between evaluations: "broyden" secant update, "none"
    callback: ProgressCallback | None = None

    def validated(self, m: int) -> ILQROptions:
        """Copy with bounds as [m] arrays (or None), checked for consistency."""
        if self.max_iterations < 0:
            raise ValueError(f"max_iterations must be >= 0, got {self.max_iterations}")
        if not self.delta_0 > 1.0:
            raise ValueError(f"delta_0 must be > 1, got {self.delta_0}")
        if not 0.0 <= self.mu_init <= self.mu_max or self.mu_min <= 0.0:
            raise ValueError(
                f"need 0 <= mu_init <= mu_max and mu_min > 0, got mu_init={self.mu_init}, "
                f"mu_min={self.mu_min}, mu_max={self.mu_max}"
            )
        if self.relinearise_every < 1:
            raise ValueError(f"relinearise_every must be >= 1, got {self.relinearise_every}")
        if self.jacobian_update not in ("broyden", "none"):
            raise ValueError(f"jacobian_update must be 'broyden' or 'none', got "
                             f"{self.jacobian_update!r}")
        if self.line_search_batch < 1:
            raise ValueError(f"line_search_batch must be >= 1, got {self.line_search_batch}")
        if not self.alphas or any(not 0.0 < a <= 1.0 for a in self.alphas):
            raise ValueError(f"alphas must be a non-empty sequence in (0, 1], got {self.alphas}")
        lower = None if self.u_lower is None else _vec(self.u_lower, m, "u_lower")
        upper = None if self.u_upper is None else _vec(self.u_upper, m, "u_upper")
        if lower is not None or upper is not None:
            lower = np.full(m, -np.inf) if lower is None else lower
            upper = np.full(m, np.inf) if upper is None else upper
            if np.any(lower > upper):
                raise ValueError(f"u_lower {lower} must be <= u_upper {upper}")
        return replace(self, u_lower=lower, u_upper=upper)


def _vec(value: np.ndarray | float, m: int, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 0:
        arr = np.full(m, float(arr))
    if arr.shape != (m,) or np.any(np.isnan(arr)):
        raise ValueError(f"{name} must be a scalar or shape ({m},) without NaN, got {value!r}")
    return arr


def _weight_matrix(value: np.ndarray | float, m: int) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 0:
        arr = float(arr) * np.eye(m)
    elif arr.ndim == 1 and arr.shape == (m,):
        arr = np.diag(arr)
    if arr.shape != (m, m) or not np.allclose(arr, arr.T):
        raise ValueError(
            f"control_change_weight must be a scalar, [m] or symmetric [m, m] with m={m}, "
            f"got shape {arr.shape}"
        )
    if np.linalg.eigvalsh(arr).min() < -1e-12:
        raise ValueError("control_change_weight must be positive semi-definite")
    return arr


@dataclass
class ILQRResult:
    """What :func:`solve` returns. ``U`` already contains the accepted feed-forward terms."""

    U: np.ndarray  # [N, m] nominal controls u_bar
    X: np.ndarray  # [N+1, n] nominal states x_bar (X[0] = x0)
    k: np.ndarray  # [N, m] feed-forward of the last backward pass (about X, U)
    K: np.ndarray  # [N, m, n] feedback gains, u = u_bar + K (x - x_bar)
    cost: float  # J(X, U)
    cost_history: np.ndarray  # [iterations+1], element 0 = initial rollout
    regulariser_history: np.ndarray  # [iterations] mu of each iteration's backward pass
    alpha_history: np.ndarray  # [iterations] accepted alpha, 0 if rejected
    iterations: int
    converged: bool
    termination: str
    timings: dict[str, float] = field(default_factory=dict)  # seconds per phase
    K_uprev: np.ndarray | None = None  # [N, m, m] gain on u_{k-1} - u_bar_{k-1}, if penalised
    u_prev: np.ndarray | None = None  # [m] u_{-1} used for the control-change penalty
    A: np.ndarray | None = None  # [N, n, n] Jacobians of the last evaluation
    B: np.ndarray | None = None  # [N, n, m]
    gains_at_nominal: bool = True  # k, K (and A, B) are about the returned X, U
    jacobian_evaluations: int = 0  # calls of dynamics.jacobians (jacobians0 not counted)
    jacobians_exact: bool = True  # A, B were evaluated at the trajectory they belong to
    start: str = ""  # the start plan() chose among several (gran_ddp.plan_starts): "zero" or
                     # a library name; "" when it had one start

    @property
    def horizon(self) -> int:
        return int(self.U.shape[0])


# --------------------------------------------------------------------------------------
# Control-change penalty by state augmentation


class ControlChangeDynamics:
    """``x~ = [x, u_prev]`` [n+m]; ``f~(x~, u, k) = [f(x, u, k), u]``."""

    def __init__(self, base: Dynamics) -> None:
        self.base = base
        self.n0 = int(base.state_dim)
        self.control_dim = int(base.control_dim)
        self.state_dim = self.n0 + self.control_dim

    def f(self, x: np.ndarray, u: np.ndarray, k: int) -> np.ndarray:
        return np.concatenate([self.base.f(x[: self.n0], u, k), u])

    def __getattr__(self, name: str):  # f_batch, rollout_policy where the base has them
        if name == "f_batch" and hasattr(self.base, "f_batch"):
            return self._f_batch
        if name == "rollout_policy" and hasattr(self.base, "rollout_policy"):
            # the base handles the extra previous-control column (see Dynamics docs)
            return self.base.rollout_policy
        raise AttributeError(name)

    def _f_batch(self, X: np.ndarray, U: np.ndarray, k: int) -> np.ndarray:
        return np.concatenate([self.base.f_batch(X[:, : self.n0], U, k), U], axis=1)

    def jacobians(self, X: np.ndarray, U: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.augment(*self.base.jacobians(X[:, : self.n0], U))

    @staticmethod
    def augment(A0: np.ndarray, B0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Augmented Jacobians [N, n+m, n+m], [N, n+m, m] from the base ones."""
        N, n0, m = B0.shape
        A = np.zeros((N, n0 + m, n0 + m))
        B = np.zeros((N, n0 + m, m))
        A[:, :n0, :n0] = A0
        B[:, :n0] = B0
        B[:, n0:] = np.eye(m)
        return A, B


class ControlChangeCost:
    """``l~(x~, u, k) = l(x, u, k) + 0.5 (u - u_prev)' W (u - u_prev)``; ``Phi~ = Phi(x)``."""

    def __init__(self, base: Cost, n0: int, W: np.ndarray) -> None:
        self.base = base
        self.n0 = int(n0)
        self.W = np.asarray(W, dtype=np.float64)

    def running(self, x: np.ndarray, u: np.ndarray, k: int) -> float:
        d = u - x[self.n0 :]
        return float(self.base.running(x[: self.n0], u, k) + 0.5 * d @ self.W @ d)

    def terminal(self, x: np.ndarray) -> float:
        return float(self.base.terminal(x[: self.n0]))

    def running_derivatives(self, X: np.ndarray, U: np.ndarray) -> RunningDerivatives:
        n0 = self.n0
        d0 = self.base.running_derivatives(X[:, :n0], U)
        N, m = U.shape
        n = n0 + m
        Wd = (U - X[:, n0:]) @ self.W  # W symmetric: [N, m]
        l_x = np.zeros((N, n))
        l_x[:, :n0] = d0.l_x
        l_x[:, n0:] = -Wd
        l_xx = np.zeros((N, n, n))
        l_xx[:, :n0, :n0] = d0.l_xx
        l_xx[:, n0:, n0:] = self.W
        l_ux = np.zeros((N, m, n))
        l_ux[:, :, :n0] = d0.l_ux
        l_ux[:, :, n0:] = -self.W
        return RunningDerivatives(l_x, d0.l_u + Wd, l_xx, d0.l_uu + self.W, l_ux)

    def __getattr__(self, name: str):  # trajectory_costs where the base cost has it
        if name == "trajectory_costs" and hasattr(self.base, "trajectory_costs"):
            return self._trajectory_costs
        raise AttributeError(name)

    def _trajectory_costs(self, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        D = U - X[:, :-1, self.n0:]  # [S, N, m]
        change = 0.5 * np.einsum("snu,uv,snv->s", D, self.W, D)
        return self.base.trajectory_costs(X[:, :, : self.n0], U) + change

    def terminal_derivatives(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        px, pxx = self.base.terminal_derivatives(x[: self.n0])
        n = x.shape[0]
        Px = np.zeros(n)
        Px[: self.n0] = px
        Pxx = np.zeros((n, n))
        Pxx[: self.n0, : self.n0] = pxx
        return Px, Pxx


# --------------------------------------------------------------------------------------
# Box QP (projected Newton, Tassa, Mansard and Todorov 2014)


class BoxQPResult(NamedTuple):
    x: np.ndarray  # [m] minimiser
    free: np.ndarray  # [m] bool, controls not clamped at a bound
    chol_free: np.ndarray | None  # lower Cholesky factor of H[free][:, free] (None: none free)
    status: str  # "converged", "all_clamped", "max_iterations", "not_positive_definite"
    iterations: int


def box_qp(
    H: np.ndarray,
    g: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    x0: np.ndarray | None = None,
    *,
    max_iterations: int = 100,
    grad_tol: float = 1e-12,
    step_decrease: float = 0.6,
    min_step: float = 1e-22,
    armijo: float = 0.1,
) -> BoxQPResult:
    """Minimise ``0.5 x' H x + g' x`` subject to ``lower <= x <= upper`` (projected Newton).

    ``H`` [m, m] symmetric, ``g``, ``lower``, ``upper``, ``x0`` [m]. Each iteration fixes the
    clamped set (at a bound with the gradient pointing outwards), takes a Newton step on the
    free variables and does a projected Armijo backtracking search. For a QP a step with the
    correct active set is exact, so the loop ends after a few iterations with the solution to
    rounding. ``status == "not_positive_definite"`` when the free block of ``H`` has no
    Cholesky factor (the caller must regularise).
    """
    m = g.shape[0]
    x = np.zeros(m) if x0 is None else np.clip(np.asarray(x0, dtype=np.float64), lower, upper)
    x = np.where(np.isfinite(x), x, 0.0)
    x = np.clip(x, lower, upper)
    value = float(x @ g + 0.5 * x @ H @ x)
    free = np.ones(m, dtype=bool)
    chol: np.ndarray | None = None
    old_free: np.ndarray | None = None
    status = "max_iterations"
    it = 0
    for it in range(1, max_iterations + 1):
        grad = g + H @ x
        clamped = ((x <= lower) & (grad > 0)) | ((x >= upper) & (grad < 0))
        free = ~clamped
        if not free.any():
            chol = None
            status = "all_clamped"
            break
        if old_free is None or np.any(old_free != free):
            try:
                chol = np.linalg.cholesky(H[np.ix_(free, free)])
            except np.linalg.LinAlgError:
                return BoxQPResult(x, free, None, "not_positive_definite", it)
            old_free = free
        gfree = grad[free]
        if np.linalg.norm(gfree) < grad_tol * (1.0 + np.linalg.norm(g)):
            status = "converged"
            break
        # Newton step on the free variables with the clamped ones held where they are.
        grad_clamped = g + H @ (x * clamped)
        search = np.zeros(m)
        search[free] = -scipy.linalg.cho_solve((chol, True), grad_clamped[free]) - x[free]
        sdotg = float(search @ grad)
        if sdotg >= 0.0:  # no descent left (rounding level)
            status = "converged"
            break
        step = 1.0
        while True:
            xc = np.clip(x + step * search, lower, upper)
            vc = float(xc @ g + 0.5 * xc @ H @ xc)
            if (vc - value) / (step * sdotg) > armijo:
                break
            step *= step_decrease
            if step < min_step:
                status = "converged"  # no further decrease possible
                break
        if status == "converged":
            break
        x, value = xc, vc
    return BoxQPResult(x, free, chol, status, it)


# --------------------------------------------------------------------------------------
# Rollouts, costs, gradient


def rollout(dynamics: Dynamics, x0: np.ndarray, U: np.ndarray) -> np.ndarray:
    """Open-loop states ``X`` [N+1, n] from ``x0`` [n] and controls ``U`` [N, m].

    Dynamics with ``rollout_policy`` (see :func:`solve`) roll out in one call."""
    N = U.shape[0]
    batched = _policy_rollouts(dynamics, np.repeat(x0[None], N + 1, 0), U, np.zeros_like(U),
                               np.zeros((N, U.shape[1], x0.shape[0])), (1.0,), None, None)
    if batched is not None:
        return batched[0][0]
    X = np.empty((N + 1, x0.shape[0]))
    X[0] = x0
    for k in range(N):
        X[k + 1] = dynamics.f(X[k], U[k], k)
    return X


def _policy_rollouts(dynamics: Dynamics, X: np.ndarray, U: np.ndarray, k_ff: np.ndarray,
                     K_fb: np.ndarray, alphas: tuple[float, ...], lower: np.ndarray | None,
                     upper: np.ndarray | None, speed_clip: tuple | None = None,
                     ) -> tuple[np.ndarray, np.ndarray] | None:
    """``dynamics.rollout_policy`` if it has one (and it answers), else None; ``speed_clip``
    (gran_ddp.granular_system.GranularSystem.rollout_policy) is passed on when given."""
    fn = getattr(dynamics, "rollout_policy", None)
    if fn is None:
        return None
    a = np.asarray(alphas, dtype=np.float64)
    out = (fn(X, U, k_ff, K_fb, a, lower, upper) if speed_clip is None
           else fn(X, U, k_ff, K_fb, a, lower, upper, speed_clip=speed_clip))
    if out is None:
        return None
    Xs, Us = out
    Xs[:, 0] = X[0]  # the exact initial state
    return Xs, Us


def trajectory_costs(cost: Cost, X: np.ndarray, U: np.ndarray) -> np.ndarray:
    """Total costs [S] of S trajectories ``X`` [S, N+1, n], ``U`` [S, N, m]: vectorised by
    ``cost.trajectory_costs`` where the cost has it, else :func:`total_cost` per trajectory."""
    fn = getattr(cost, "trajectory_costs", None)
    if fn is not None:
        return np.asarray(fn(X, U), dtype=np.float64)
    return np.array([total_cost(cost, X[i], U[i]) for i in range(X.shape[0])])


def total_cost(cost: Cost, X: np.ndarray, U: np.ndarray) -> float:
    """``J = sum_k l(X[k], U[k], k) + Phi(X[N])`` for ``X`` [N+1, n], ``U`` [N, m]."""
    J = sum(float(cost.running(X[k], U[k], k)) for k in range(U.shape[0]))
    return float(J + cost.terminal(X[-1]))


def cost_gradient(
    dynamics: Dynamics, cost: Cost, x0: np.ndarray, U: np.ndarray
) -> tuple[np.ndarray, float]:
    """Gradient ``dJ/dU`` [N, m] of the open-loop total cost, and J.

    It is the ``Q_u`` of a backward pass with zero policy (``V_x = Q_x``, the adjoint
    recursion): ``lambda_N = Phi_x``, ``Q_u,k = l_u + B_k' lambda_{k+1}``,
    ``lambda_k = l_x + A_k' lambda_{k+1}``.
    """
    U = np.asarray(U, dtype=np.float64)
    X = rollout(dynamics, np.asarray(x0, dtype=np.float64), U)
    A, B = dynamics.jacobians(X[:-1], U)
    d = cost.running_derivatives(X[:-1], U)
    lam, _ = cost.terminal_derivatives(X[-1])
    grad = np.empty_like(U)
    for k in range(U.shape[0] - 1, -1, -1):
        grad[k] = d.l_u[k] + B[k].T @ lam
        lam = d.l_x[k] + A[k].T @ lam
    return grad, total_cost(cost, X, U)


def shift_plan(U: np.ndarray, s: int, pad: str = "last") -> np.ndarray:
    """Shift controls ``U`` [N, m] by ``s`` >= 0 steps for an MPC warm start.

    Returns [N, m] with ``out[i] = U[i + s]``; the last ``s`` rows are the last control of
    ``U`` (``pad="last"``) or zero (``pad="zero"``).
    """
    U = np.asarray(U, dtype=np.float64)
    if U.ndim != 2:
        raise ValueError(f"U must have shape [N, m], got {U.shape}")
    if s < 0:
        raise ValueError(f"shift s must be >= 0, got {s}")
    if pad not in ("last", "zero"):
        raise ValueError(f"pad must be 'last' or 'zero', got {pad!r}")
    N = U.shape[0]
    out = np.empty_like(U)
    keep = max(N - s, 0)
    out[:keep] = U[s:]
    out[keep:] = U[-1] if pad == "last" and N > 0 else 0.0
    return out


# --------------------------------------------------------------------------------------
# Solver


class _Backward(NamedTuple):
    ok: bool
    k: np.ndarray  # [N, m]
    K: np.ndarray  # [N, m, n]
    expected: tuple[float, float]  # (dV_1 = sum k'Q_u, sum 0.5 k'Q_uu k)


def _backward_pass(
    A: np.ndarray,
    B: np.ndarray,
    d: RunningDerivatives,
    Phi_x: np.ndarray,
    Phi_xx: np.ndarray,
    U: np.ndarray,
    mu: float,
    lower: np.ndarray | None,
    upper: np.ndarray | None,
    k_warm: np.ndarray,
    structured: bool | None = None,
) -> _Backward:
    """One backward pass (module docstring). ``structured``: split ``A_t = A_c + E_R D_t``
    into the rows R that vary over the horizon (D_t [N, r, n], e.g. the 2m learned rows) and a
    constant sparse rest A_c (shift, integrators), so that ``Vxx A_t`` and ``A_t' (Vxx A_t)``
    cost O(n^2 r) instead of O(n^3); same result to rounding. None: when it pays (r <= n/4
    and A_c has <= 4 n non-zeros)."""
    N, m = U.shape
    n = Phi_x.shape[0]
    k_ff = np.zeros((N, m))
    K_fb = np.zeros((N, m, n))
    Vx = Phi_x.copy()
    Vxx = Phi_xx.copy()
    dV1 = 0.0
    dV2 = 0.0
    reg = mu * np.eye(m)
    split = None
    if structured is None or structured:
        rows = np.flatnonzero(np.any(A != A[:1], axis=(0, 2)))
        Ac = A[0].copy()
        Ac[rows] = 0.0
        if structured or (N > 1 and len(rows) <= n // 4 and np.count_nonzero(Ac) <= 4 * n):
            AcT = scipy.sparse.csr_matrix(Ac.T)
            split = (rows, AcT, np.ascontiguousarray(A[:, rows, :]))
    for t in range(N - 1, -1, -1):
        At, Bt = A[t], B[t]
        VxxB = Vxx @ Bt
        if split is None:
            VxxA = Vxx @ At
            Qx = d.l_x[t] + At.T @ Vx
            Qxx = d.l_xx[t] + At.T @ VxxA
        else:
            rows, AcT, D = split
            Dt = D[t]
            VxxA = (AcT @ Vxx).T + Vxx[:, rows] @ Dt  # Vxx symmetric: Vxx A_c = (A_c' Vxx)'
            Qx = d.l_x[t] + AcT @ Vx + Dt.T @ Vx[rows]
            Qxx = d.l_xx[t] + AcT @ VxxA + Dt.T @ VxxA[rows]
        Qu = d.l_u[t] + Bt.T @ Vx
        Quu = d.l_uu[t] + Bt.T @ VxxB
        Qux = d.l_ux[t] + Bt.T @ VxxA
        Quu_reg = Quu + reg
        if m == 1:  # scalar control: the box QP in closed form (same answer as box_qp)
            h = float(Quu_reg[0, 0])
            if not h > 0.0 or not np.isfinite(h):
                return _Backward(False, k_ff, K_fb, (0.0, 0.0))
            k0 = -float(Qu[0]) / h
            Kt = -Qux / h
            if lower is not None:
                lo, hi = float(lower[0] - U[t, 0]), float(upper[0] - U[t, 0])
                if k0 < lo or k0 > hi:  # clamped: no feedback on this step
                    k0 = lo if k0 < lo else hi
                    Kt = np.zeros((1, n))
            kt = np.array([k0])
        elif lower is None:
            try:
                c = scipy.linalg.cho_factor(Quu_reg, lower=True, check_finite=False)
            except np.linalg.LinAlgError:
                return _Backward(False, k_ff, K_fb, (0.0, 0.0))
            if not np.all(np.isfinite(c[0])):
                return _Backward(False, k_ff, K_fb, (0.0, 0.0))
            kt = -scipy.linalg.cho_solve(c, Qu, check_finite=False)
            Kt = -scipy.linalg.cho_solve(c, Qux, check_finite=False)
        else:
            qp = box_qp(Quu_reg, Qu, lower - U[t], upper - U[t], k_warm[t])
            if qp.status == "not_positive_definite":
                return _Backward(False, k_ff, K_fb, (0.0, 0.0))
            kt = qp.x
            Kt = np.zeros((m, n))
            if qp.chol_free is not None:
                Kt[qp.free] = -scipy.linalg.cho_solve((qp.chol_free, True), Qux[qp.free])
        k_ff[t] = kt
        K_fb[t] = Kt
        dV1 += float(kt @ Qu)
        dV2 += 0.5 * float(kt @ Quu @ kt)
        KtQuu = Kt.T @ Quu
        Vx = Qx + KtQuu @ kt + Kt.T @ Qu + Qux.T @ kt
        Vxx = Qxx + KtQuu @ Kt + Kt.T @ Qux + Qux.T @ Kt
        Vxx = 0.5 * (Vxx + Vxx.T)
    return _Backward(True, k_ff, K_fb, (dV1, dV2))


def _forward_pass(
    dynamics: Dynamics,
    cost: Cost,
    X: np.ndarray,
    U: np.ndarray,
    k_ff: np.ndarray,
    K_fb: np.ndarray,
    alpha: float,
    lower: np.ndarray | None,
    upper: np.ndarray | None,
    max_state_norm: float,
) -> tuple[np.ndarray, np.ndarray, float]:
    N = U.shape[0]
    Xn = np.empty_like(X)
    Un = np.empty_like(U)
    Xn[0] = X[0]
    J = 0.0
    for t in range(N):
        u = U[t] + alpha * k_ff[t] + K_fb[t] @ (Xn[t] - X[t])
        if lower is not None:
            u = np.clip(u, lower, upper)
        Un[t] = u
        J += float(cost.running(Xn[t], u, t))
        Xn[t + 1] = dynamics.f(Xn[t], u, t)
        if not np.all(np.isfinite(Xn[t + 1])) or np.max(np.abs(Xn[t + 1])) > max_state_norm:
            return Xn, Un, np.inf
    J += float(cost.terminal(Xn[N]))
    return Xn, Un, J


def _forward_pass_batch(
    dynamics: Dynamics,
    cost: Cost,
    X: np.ndarray,
    U: np.ndarray,
    k_ff: np.ndarray,
    K_fb: np.ndarray,
    alphas: tuple[float, ...],
    lower: np.ndarray | None,
    upper: np.ndarray | None,
    max_state_norm: float,
) -> list[tuple[np.ndarray, np.ndarray, float]]:
    """The rollouts of several step sizes at once through ``dynamics.f_batch``."""
    N = U.shape[0]
    a = np.asarray(alphas, dtype=np.float64)[:, None]
    S = a.shape[0]
    Xn = np.empty((S, *X.shape))
    Un = np.empty((S, *U.shape))
    Xn[:, 0] = X[0]
    J = np.zeros(S)
    alive = np.ones(S, dtype=bool)
    for t in range(N):
        u = U[t] + a * k_ff[t] + (Xn[:, t] - X[t]) @ K_fb[t].T
        if lower is not None:
            u = np.clip(u, lower, upper)
        Un[:, t] = u
        J += [float(cost.running(Xn[i, t], u[i], t)) if alive[i] else 0.0 for i in range(S)]
        Xn[:, t + 1] = dynamics.f_batch(Xn[:, t], u, t)
        bad = ~np.all(np.isfinite(Xn[:, t + 1]), axis=1)
        bad |= np.max(np.abs(np.nan_to_num(Xn[:, t + 1], nan=np.inf)), axis=1) > max_state_norm
        alive &= ~bad
        Xn[~alive, t + 1] = X[t + 1]  # keep dead rows finite; their cost is discarded
        if not alive.any():
            break
    out = []
    for i in range(S):
        Ji = J[i] + float(cost.terminal(Xn[i, N])) if alive[i] else np.inf
        out.append((Xn[i], Un[i], Ji))
    return out


def _increase(mu: float, delta: float, o: ILQROptions) -> tuple[float, float]:
    delta = max(o.delta_0, delta * o.delta_0)
    return max(o.mu_min, mu * delta), delta


def _decrease(mu: float, delta: float, o: ILQROptions) -> tuple[float, float]:
    delta = min(1.0 / o.delta_0, delta / o.delta_0)
    mu = mu * delta
    return (mu if mu > o.mu_min else 0.0), delta


def _prepare(
    dynamics: Dynamics, cost: Cost, x0: np.ndarray, U0: np.ndarray, options: ILQROptions | None
) -> tuple[Dynamics, Cost, np.ndarray, np.ndarray, ILQROptions, np.ndarray | None, int]:
    """Validate inputs; wrap for the control-change penalty. Returns the problem to solve."""
    o = options or ILQROptions()
    n = int(dynamics.state_dim)
    m = int(dynamics.control_dim)
    x0 = np.asarray(x0, dtype=np.float64)
    U0 = np.array(U0, dtype=np.float64)
    if U0.ndim == 1 and m == 1:
        U0 = U0[:, None]
    if x0.shape != (n,) or not np.all(np.isfinite(x0)):
        raise ValueError(f"x0 must be finite with shape ({n},), got shape {x0.shape}")
    if U0.ndim != 2 or U0.shape[1] != m or U0.shape[0] < 1 or not np.all(np.isfinite(U0)):
        raise ValueError(f"U0 must be finite with shape [N >= 1, {m}], got {U0.shape}")
    o = o.validated(m)
    if o.u_lower is not None:
        U0 = np.clip(U0, o.u_lower, o.u_upper)
    W = _weight_matrix(o.control_change_weight, m)
    u_prev = None
    if np.any(W != 0.0):
        u_prev = _vec(o.u_prev, m, "u_prev")
        dynamics = ControlChangeDynamics(dynamics)
        cost = ControlChangeCost(cost, n, W)
        x0 = np.concatenate([x0, u_prev])
    return dynamics, cost, x0, U0, o, u_prev, n


def shift_jacobians(A: np.ndarray, B: np.ndarray, s: int) -> tuple[np.ndarray, np.ndarray]:
    """Jacobians [N, n, n], [N, n, m] shifted by ``s`` >= 0 steps, padded with the last."""
    if s < 0:
        raise ValueError(f"shift s must be >= 0, got {s}")
    idx = np.minimum(np.arange(A.shape[0]) + s, A.shape[0] - 1)
    return A[idx], B[idx]


def broyden_update(A: np.ndarray, B: np.ndarray, X_old: np.ndarray, U_old: np.ndarray,
                   X_new: np.ndarray, U_new: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Secant (Broyden) correction of the Jacobians along a step of the trajectory.

    ``A`` [N, n, n], ``B`` [N, n, m] about ``(X_old [N+1, n], U_old [N, m])``; both
    trajectories are rollouts of the dynamics, so ``f(x_new_k, u_new_k) - f(x_old_k, u_old_k)
    = X_new[k+1] - X_old[k+1]``. Per step, with ``w = [dx; du]`` and the residual
    ``r = X_new[k+1] - X_old[k+1] - A dx - B du``: ``[A, B] += r w' / (w' w)`` (the smallest
    change of [A, B] that makes the linear model exact along w). Returns new arrays.
    """
    dX = X_new[:-1] - X_old[:-1]
    dU = U_new - U_old
    df = X_new[1:] - X_old[1:]
    r = df - np.einsum("kij,kj->ki", A, dX) - np.einsum("kij,kj->ki", B, dU)
    ww = np.sum(dX * dX, axis=1) + np.sum(dU * dU, axis=1)
    scale = np.where(ww > 1e-300, 1.0 / np.maximum(ww, 1e-300), 0.0)[:, None]
    r = r * scale
    return A + r[:, :, None] * dX[:, None, :], B + r[:, :, None] * dU[:, None, :]


def _finish(res: ILQRResult, n0: int, u_prev: np.ndarray | None) -> ILQRResult:
    """Strip the control-change augmentation from a result."""
    if u_prev is None:
        return res
    if res.A is not None:
        res.A = res.A[:, :n0, :n0].copy()
        res.B = res.B[:, :n0].copy()
    res.K_uprev = res.K[:, :, n0:].copy()
    res.K = res.K[:, :, :n0].copy()
    res.X = res.X[:, :n0].copy()
    res.u_prev = u_prev
    return res


def solve(
    dynamics: Dynamics,
    cost: Cost,
    x0: np.ndarray,
    U0: np.ndarray,
    options: ILQROptions | None = None,
    jacobians0: tuple[np.ndarray, np.ndarray] | None = None,
) -> ILQRResult:
    """Minimise ``J`` over controls from the warm start ``U0`` [N, m] (see module docstring).

    ``x0`` [n] is the fixed initial state. ``jacobians0`` = ``(A [N, n, n], B [N, n, m])``
    replaces the first Jacobian evaluation (MPC). Raises ValueError for malformed inputs.
    """
    t_start = time.perf_counter()
    dyn, cst, x0, U, o, u_prev, n0 = _prepare(dynamics, cost, x0, U0, options)
    N, m = U.shape
    n = x0.shape[0]
    if jacobians0 is not None:
        A0 = np.asarray(jacobians0[0], dtype=np.float64)
        B0 = np.asarray(jacobians0[1], dtype=np.float64)
        if A0.shape != (N, n0, n0) or B0.shape != (N, n0, m):
            raise ValueError(
                f"jacobians0 must have shapes ({N}, {n0}, {n0}) and ({N}, {n0}, {m}), got "
                f"{A0.shape} and {B0.shape}"
            )
        if u_prev is not None:
            A0, B0 = ControlChangeDynamics.augment(A0, B0)
        jacobians0 = (A0, B0)
    lower, upper = o.u_lower, o.u_upper
    timings = {"derivatives": 0.0, "backward": 0.0, "forward": 0.0}

    t0 = time.perf_counter()
    X = rollout(dyn, x0, U)
    J = total_cost(cst, X, U)
    timings["forward"] += time.perf_counter() - t0
    if not np.isfinite(J):
        raise ValueError("the initial rollout of U0 gives a non-finite cost")

    mu, delta = float(o.mu_init), 1.0
    cost_hist = [J]
    mu_hist: list[float] = []
    alpha_hist: list[float] = []
    k_ff = np.zeros((N, m))
    K_fb = np.zeros((N, m, n))
    last_rel_change = np.inf
    cancelled = False
    need_derivs = True
    it = 0
    termination = "max_iterations"
    A = B = None
    X_lin = U_lin = None
    jac_evals, since_eval, jac_exact = 0, 0, True
    d = None
    Phi_x = Phi_xx = None
    gains_at_nominal = True
    while True:
        if need_derivs and it > 0 and not o.exact_final_gains:
            # Stop without a new linearisation; the gains are those of the last pass.
            stop = ("cost_change" if last_rel_change < o.rel_cost_tol else
                    "cancelled" if cancelled else
                    "max_iterations" if it >= o.max_iterations else None)
            if stop is not None:
                termination = stop
                gains_at_nominal = False
                break
        if need_derivs:
            t0 = time.perf_counter()
            if jacobians0 is not None:
                A, B = jacobians0
                jacobians0 = None
                X_lin, U_lin = X, U
                since_eval = 0
                jac_exact = False
            elif A is not None and since_eval + 1 < o.relinearise_every:
                # lazy re-linearisation: keep the last Jacobians, corrected by the secant
                # condition along the accepted step (exact along it for linear rows)
                since_eval += 1
                if o.jacobian_update == "broyden":
                    A, B = broyden_update(A, B, X_lin, U_lin, X, U)
                X_lin, U_lin = X, U
                jac_exact = False
            else:
                A, B = dyn.jacobians(X[:-1], U)
                jac_evals += 1
                since_eval = 0
                X_lin, U_lin = X, U
                jac_exact = True
            d = cst.running_derivatives(X[:-1], U)
            Phi_x, Phi_xx = cst.terminal_derivatives(X[-1])
            timings["derivatives"] += time.perf_counter() - t0
            need_derivs = False
        t0 = time.perf_counter()
        while True:
            bw = _backward_pass(A, B, d, Phi_x, Phi_xx, U, mu, lower, upper, k_ff)
            if bw.ok:
                break
            mu, delta = _increase(mu, delta, o)
            if mu > o.mu_max:
                break
        timings["backward"] += time.perf_counter() - t0
        if not bw.ok:
            termination = "regularisation_limit"
            k_ff = np.zeros((N, m))
            K_fb = np.zeros((N, m, n))
            break
        k_ff, K_fb = bw.k, bw.K
        g_norm = float(np.mean(np.max(np.abs(k_ff), axis=1) / (np.max(np.abs(U), axis=1) + 1)))
        if g_norm < o.grad_tol and mu < 1e-5:
            termination = "gradient"
            break
        if last_rel_change < o.rel_cost_tol:
            termination = "cost_change"
            break
        if cancelled:
            termination = "cancelled"
            break
        if it >= o.max_iterations:
            termination = "max_iterations"
            break

        t0 = time.perf_counter()
        dV1, dV2 = bw.expected
        accepted = 0.0
        batch = (o.line_search_batch if hasattr(dyn, "f_batch")
                 or hasattr(dyn, "rollout_policy") else 1)
        for c0 in range(0, len(o.alphas), batch):
            chunk = o.alphas[c0 : c0 + batch]
            fast = _policy_rollouts(dyn, X, U, k_ff, K_fb, chunk, lower, upper)
            if fast is not None:
                Xs, Us = fast
                Js = trajectory_costs(cst, Xs, Us)
                bad = ~np.all(np.isfinite(Xs), axis=(1, 2))
                bad |= np.max(np.abs(np.nan_to_num(Xs, nan=np.inf)), axis=(1, 2)) \
                    > o.max_state_norm
                Js[bad] = np.inf
                trials = [(Xs[i], Us[i], float(Js[i])) for i in range(len(chunk))]
            elif batch == 1:
                trials = [_forward_pass(dyn, cst, X, U, k_ff, K_fb, chunk[0], lower, upper,
                                        o.max_state_norm)]
            else:
                trials = _forward_pass_batch(dyn, cst, X, U, k_ff, K_fb, chunk, lower, upper,
                                             o.max_state_norm)
            for alpha, trial in zip(chunk, trials):
                Jn = trial[2]
                expected = -(alpha * dV1 + alpha * alpha * dV2)
                actual = J - Jn
                if not np.isfinite(Jn):
                    continue
                z = actual / expected if expected > 0 else np.sign(actual)
                if z > o.armijo:
                    accepted = alpha
                    best = trial
                    break
            if accepted > 0.0:
                break
        timings["forward"] += time.perf_counter() - t0
        it += 1
        mu_hist.append(mu)
        if accepted > 0.0:
            Xn, Un, Jn = best
            last_rel_change = (J - Jn) / max(abs(J), 1e-12)
            X, U, J = Xn, Un, Jn
            mu, delta = _decrease(mu, delta, o)
            need_derivs = True
        else:
            mu, delta = _increase(mu, delta, o)
        cost_hist.append(J)
        alpha_hist.append(accepted)
        if o.callback is not None and o.callback(it, J, mu_hist[-1], accepted):
            cancelled = True
        if mu > o.mu_max:
            termination = "regularisation_limit"
            break

    timings["total"] = time.perf_counter() - t_start
    res = ILQRResult(
        U=U,
        X=X,
        k=k_ff,
        K=K_fb,
        cost=J,
        cost_history=np.asarray(cost_hist),
        regulariser_history=np.asarray(mu_hist),
        alpha_history=np.asarray(alpha_hist),
        iterations=it,
        converged=termination in ("gradient", "cost_change"),
        termination=termination,
        timings=timings,
        A=A,
        B=B,
        gains_at_nominal=gains_at_nominal,
        jacobian_evaluations=jac_evals,
        jacobians_exact=jac_exact,
    )
    return _finish(res, n0, u_prev)
