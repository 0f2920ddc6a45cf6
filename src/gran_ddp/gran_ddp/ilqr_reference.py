"""Slow, readable reference iLQR used to check :mod:`gran_ddp.ilqr` (same notation).

Everything is written as plain loops over the horizon with the formulas of the paper's
section "Differential Dynamics Programming", one step at a time: Q-function derivatives from
the first-order dynamics expansion, gains from ``np.linalg.solve``, positive definiteness
tested with eigenvalues, the value recursion written term by term. Control bounds use an
exact box QP that enumerates all 3^m active sets (:func:`box_qp_enumerate`; fine for the
small m of the tests). The algorithmic choices (regularisation schedule, line search,
termination tests, what ``iterations`` counts) are the ones documented in
:mod:`gran_ddp.ilqr`, so both solvers must return the same result to rounding.
The control-change penalty uses the same state augmentation classes as the fast solver.
"""

from __future__ import annotations

import itertools

import numpy as np

from gran_ddp.ilqr import (
    ControlChangeCost,
    ControlChangeDynamics,
    Cost,
    Dynamics,
    ILQROptions,
    ILQRResult,
)


def box_qp_enumerate(
    H: np.ndarray, g: np.ndarray, lower: np.ndarray, upper: np.ndarray
) -> tuple[np.ndarray, np.ndarray] | None:
    """Exact minimiser of ``0.5 x'Hx + g'x`` on a box by trying every active set.

    Returns ``(x [m], free [m] bool)`` or None when H is not positive definite. The best
    feasible candidate among the stationary points of all faces is the global minimum of the
    strictly convex QP; ``free`` marks the variables not held at a bound.
    """
    if np.linalg.eigvalsh(H).min() <= 0.0:
        return None
    m = g.shape[0]
    best = None
    best_value = np.inf
    for pattern in itertools.product((0, -1, 1), repeat=m):  # 0 free, -1 lower, +1 upper
        x = np.zeros(m)
        ok = True
        for i in range(m):
            if pattern[i] == -1:
                x[i] = lower[i]
            elif pattern[i] == 1:
                x[i] = upper[i]
            if not np.isfinite(x[i]):
                ok = False
        if not ok:
            continue
        free = np.array([p == 0 for p in pattern])
        if free.any():
            Hff = H[np.ix_(free, free)]
            rhs = -(g[free] + H[np.ix_(free, ~free)] @ x[~free])
            x[free] = np.linalg.solve(Hff, rhs)
        if np.any(x < lower - 1e-12) or np.any(x > upper + 1e-12):
            continue
        value = 0.5 * x @ H @ x + g @ x
        if best is None or value < best_value:
            best_value = value
            best = (x, free)
    return best


def _solve_reference(
    dynamics: Dynamics, cost: Cost, x0: np.ndarray, U: np.ndarray, o: ILQROptions
) -> ILQRResult:
    N, m = U.shape
    n = x0.shape[0]
    bounded = o.u_lower is not None
    lower, upper = o.u_lower, o.u_upper

    def simulate(U_in: np.ndarray) -> tuple[np.ndarray, float]:
        X_out = [x0.copy()]
        J_out = 0.0
        for t in range(N):
            J_out += cost.running(X_out[t], U_in[t], t)
            X_out.append(dynamics.f(X_out[t], U_in[t], t))
        J_out += cost.terminal(X_out[N])
        return np.array(X_out), float(J_out)

    X, J = simulate(U)
    mu = o.mu_init
    delta = 1.0
    cost_hist = [J]
    mu_hist = []
    alpha_hist = []
    k_ff = np.zeros((N, m))
    K_fb = np.zeros((N, m, n))
    last_rel_change = np.inf
    cancelled = False
    it = 0
    termination = "max_iterations"
    while True:
        # Derivatives about the nominal (recomputed every time; the nominal may be unchanged).
        A, B = dynamics.jacobians(X[:-1], U)
        d = cost.running_derivatives(X[:-1], U)
        Phi_x, Phi_xx = cost.terminal_derivatives(X[N])

        # Backward pass, raising mu until it succeeds.
        while True:
            ok = True
            new_k = np.zeros((N, m))
            new_K = np.zeros((N, m, n))
            dV1 = 0.0
            dV2 = 0.0
            Vx = Phi_x
            Vxx = Phi_xx
            for t in reversed(range(N)):
                Qx = d.l_x[t] + A[t].T @ Vx
                Qu = d.l_u[t] + B[t].T @ Vx
                Qxx = d.l_xx[t] + A[t].T @ Vxx @ A[t]
                Quu = d.l_uu[t] + B[t].T @ Vxx @ B[t]
                Qux = d.l_ux[t] + B[t].T @ Vxx @ A[t]
                Quu_reg = Quu + mu * np.eye(m)
                if not bounded:
                    if np.linalg.eigvalsh(Quu_reg).min() <= 0.0:
                        ok = False
                        break
                    kt = -np.linalg.solve(Quu_reg, Qu)
                    Kt = -np.linalg.solve(Quu_reg, Qux)
                else:
                    sol = box_qp_enumerate(Quu_reg, Qu, lower - U[t], upper - U[t])
                    if sol is None:
                        ok = False
                        break
                    kt, free = sol
                    Kt = np.zeros((m, n))
                    if free.any():
                        Kt[free] = -np.linalg.solve(Quu_reg[np.ix_(free, free)], Qux[free])
                new_k[t] = kt
                new_K[t] = Kt
                dV1 += kt @ Qu
                dV2 += 0.5 * kt @ Quu @ kt
                Vx = Qx + Kt.T @ Quu @ kt + Kt.T @ Qu + Qux.T @ kt
                Vxx = Qxx + Kt.T @ Quu @ Kt + Kt.T @ Qux + Qux.T @ Kt
                Vxx = 0.5 * (Vxx + Vxx.T)
            if ok:
                break
            delta = max(o.delta_0, delta * o.delta_0)
            mu = max(o.mu_min, mu * delta)
            if mu > o.mu_max:
                break
        if not ok:
            termination = "regularisation_limit"
            k_ff = np.zeros((N, m))
            K_fb = np.zeros((N, m, n))
            break
        k_ff, K_fb = new_k, new_K

        ratios = [np.max(np.abs(k_ff[t])) / (np.max(np.abs(U[t])) + 1) for t in range(N)]
        if np.mean(ratios) < o.grad_tol and mu < 1e-5:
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

        # Backtracking line search: u = u_bar + alpha k + K (x - x_bar).
        accepted = 0.0
        for alpha in o.alphas:
            Xn = [x0.copy()]
            Un = []
            Jn = 0.0
            diverged = False
            for t in range(N):
                u = U[t] + alpha * k_ff[t] + K_fb[t] @ (Xn[t] - X[t])
                if bounded:
                    u = np.minimum(np.maximum(u, lower), upper)
                Un.append(u)
                Jn += cost.running(Xn[t], u, t)
                Xn.append(dynamics.f(Xn[t], u, t))
                if not np.all(np.isfinite(Xn[-1])) or np.max(np.abs(Xn[-1])) > o.max_state_norm:
                    diverged = True
                    break
            if diverged:
                continue
            Jn += cost.terminal(Xn[N])
            expected = -(alpha * dV1 + alpha**2 * dV2)
            actual = J - Jn
            z = actual / expected if expected > 0 else np.sign(actual)
            if z > o.armijo:
                accepted = alpha
                break
        it += 1
        mu_hist.append(mu)
        if accepted > 0.0:
            last_rel_change = (J - Jn) / max(abs(J), 1e-12)
            X, U, J = np.array(Xn), np.array(Un), float(Jn)
            delta = min(1.0 / o.delta_0, delta / o.delta_0)
            mu = mu * delta if mu * delta > o.mu_min else 0.0
        else:
            delta = max(o.delta_0, delta * o.delta_0)
            mu = max(o.mu_min, mu * delta)
        cost_hist.append(J)
        alpha_hist.append(accepted)
        if o.callback is not None and o.callback(it, J, mu_hist[-1], accepted):
            cancelled = True
        if mu > o.mu_max:
            termination = "regularisation_limit"
            break

    return ILQRResult(
        U=U,
        X=X,
        k=k_ff,
        K=K_fb,
        cost=J,
        cost_history=np.array(cost_hist),
        regulariser_history=np.array(mu_hist),
        alpha_history=np.array(alpha_hist),
        iterations=it,
        converged=termination in ("gradient", "cost_change"),
        termination=termination,
    )


def solve_reference(
    dynamics: Dynamics,
    cost: Cost,
    x0: np.ndarray,
    U0: np.ndarray,
    options: ILQROptions | None = None,
) -> ILQRResult:
    """Reference counterpart of :func:`gran_ddp.ilqr.solve` (same arguments and result)."""
    o = (options or ILQROptions()).validated(int(dynamics.control_dim))
    x0 = np.asarray(x0, dtype=np.float64)
    U = np.array(U0, dtype=np.float64).reshape(-1, int(dynamics.control_dim))
    if o.u_lower is not None:
        U = np.minimum(np.maximum(U, o.u_lower), o.u_upper)
    n0 = x0.shape[0]
    W = np.asarray(o.control_change_weight, dtype=np.float64)
    m = U.shape[1]
    W = W * np.eye(m) if W.ndim == 0 else (np.diag(W) if W.ndim == 1 else W)
    if np.any(W != 0.0):
        u_prev = np.broadcast_to(np.asarray(o.u_prev, dtype=np.float64), (m,)).copy()
        res = _solve_reference(
            ControlChangeDynamics(dynamics),
            ControlChangeCost(cost, n0, W),
            np.concatenate([x0, u_prev]),
            U,
            o,
        )
        res.K_uprev = res.K[:, :, n0:]
        res.K = res.K[:, :, :n0]
        res.X = res.X[:, :n0]
        res.u_prev = u_prev
        return res
    return _solve_reference(dynamics, cost, x0, U, o)
