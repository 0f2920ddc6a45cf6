"""Augmented-Lagrangian iLQR on toy problems with known answers, each constraint active.

Known answers: the min-energy double integrator under a terminal-rest equality (closed form
u* = R^-1 G' (G R^-1 G')^-1 (x_T - A^N x0), multiplier nu* = -(G R^-1 G')^-1 (x_T - A^N x0),
controls linear in k); for inequalities and the |u| bound, the KKT system of the condensed
QP on the active set the solver reports, which certifies the optimum of a convex QP when its
multipliers have the right signs and the inactive constraints hold. Tolerances are stated per
assertion (the solver stops at a violation of 1e-9).
"""

import numpy as np
import pytest

from gran_ddp import al_ilqr
from gran_ddp.al_ilqr import ALOptions
from gran_ddp.constraints import (
    LinearConstraint,
    TaskConstraints,
    granular_task_constraints,
    violation,
)
from gran_ddp.costs import GranularCost
from gran_ddp.ilqr import ILQROptions, RunningDerivatives
from gran_ddp.toy_problems import LinearDynamics
from gran_model.stacked_state import StackedLayout

T = 0.1
A = np.array([[1.0, T], [0.0, 1.0]])  # double integrator, exact zero-order hold
B = np.array([[0.5 * T * T], [T]])
R = 0.1
TIGHT = ILQROptions(max_iterations=50, rel_cost_tol=1e-14, grad_tol=1e-12)


def _opts(**kw) -> ALOptions:
    return ALOptions(**{"constraint_tol": 1e-9, "max_outer_iterations": 30,
                        "inner": TIGHT, **kw})


class TrackingCost:
    """``0.5 w (x_pos,k - r_k)^2 + 0.5 R u^2``, terminal ``0.5 w_N (x_pos,N - r_N)^2``."""

    def __init__(self, ref: np.ndarray, w: float, w_N: float) -> None:
        self.ref, self.w, self.w_N = np.asarray(ref, float), w, w_N

    def running(self, x, u, k):
        return 0.5 * self.w * (x[0] - self.ref[k]) ** 2 + 0.5 * R * float(u @ u)

    def terminal(self, x):
        return 0.5 * self.w_N * (x[0] - self.ref[-1]) ** 2

    def running_derivatives(self, X, U):
        N = X.shape[0]
        l_x = np.zeros((N, 2))
        l_x[:, 0] = self.w * (X[:, 0] - self.ref[:N])
        l_xx = np.zeros((N, 2, 2))
        l_xx[:, 0, 0] = self.w
        return RunningDerivatives(l_x, R * U, l_xx, np.full((N, 1, 1), R), np.zeros((N, 1, 2)))

    def terminal_derivatives(self, x):
        return (np.array([self.w_N * (x[0] - self.ref[-1]), 0.0]),
                np.diag([self.w_N, 0.0]))


def _condensed(N: int, x0: np.ndarray, cost: TrackingCost):
    """X_k = Phi_k x0 + G_k U: returns (Phi [N+1, 2, 2], G [N+1, 2, N]) and the QP
    0.5 U'HU + g'U of the tracking cost."""
    Phi = np.zeros((N + 1, 2, 2))
    G = np.zeros((N + 1, 2, N))
    Phi[0] = np.eye(2)
    for k in range(N):
        Phi[k + 1] = A @ Phi[k]
        G[k + 1] = A @ G[k]
        G[k + 1][:, k] = B[:, 0]
    H = R * np.eye(N)
    g = np.zeros(N)
    for k in range(N + 1):
        w = cost.w_N if k == N else (cost.w if k >= 1 else 0.0)
        a = G[k][0]
        H += w * np.outer(a, a)
        g += w * a * ((Phi[k] @ x0)[0] - cost.ref[k])
    return Phi, G, H, g


def _kkt(H, g, rows, rhs, fixed, u_fixed):
    """Minimise 0.5 U'HU + g'U s.t. rows U = rhs, U[fixed] = u_fixed. Returns (U, nu, grad)
    with grad = H U + g + rows' nu (the bound multipliers are -grad[fixed])."""
    N = H.shape[0]
    free = np.setdiff1d(np.arange(N), fixed)
    Ff = rows[:, free] if rows.size else np.zeros((0, free.size))
    g_f = g[free] + H[np.ix_(free, fixed)] @ u_fixed
    rhs_f = rhs - (rows[:, fixed] @ u_fixed if rows.size else 0.0)
    r = Ff.shape[0]
    K = np.block([[H[np.ix_(free, free)], Ff.T], [Ff, np.zeros((r, r))]])
    sol = np.linalg.solve(K, np.concatenate([-g_f, rhs_f]))
    U = np.zeros(N)
    U[fixed] = u_fixed
    U[free] = sol[: free.size]
    nu = sol[free.size:]
    grad = H @ U + g + (rows.T @ nu if rows.size else 0.0)
    return U, nu, grad


def test_min_energy_terminal_rest_matches_closed_form():
    N = 30
    x0 = np.array([0.0, 0.0])
    x_T = np.array([1.0, 0.0])  # move 1 m and end at rest
    dyn = LinearDynamics(A, B)
    cost = GranularCost(0.0, 0.0, R, np.zeros(2))
    cons = TaskConstraints(terminal=(LinearConstraint(np.eye(2), x_T, "eq", "rest"),))
    # tolerance 1e-8: the multiplier iteration shrinks the violation ~7x per outer step; at
    # 7.3e-9 the penalty's conditioning reaches float64 rounding and, on some hosts (AMD
    # EPYC AVX2, 21 Dec), the inner solve can no longer decrease the cost
    # (regularisation_limit) before 1e-9; 1e-8 is met on every host tried
    res = al_ilqr.solve(dyn, cost, cons, x0, np.zeros((N, 1)), _opts(constraint_tol=1e-8))
    assert res.termination == "converged" and res.converged
    G = np.stack([np.linalg.matrix_power(A, N - 1 - k) @ B[:, 0] for k in range(N)], axis=1)
    e = x_T - np.linalg.matrix_power(A, N) @ x0
    M = G @ G.T / R
    u_star = G.T @ np.linalg.solve(M, e) / R
    nu_star = -np.linalg.solve(M, e)
    np.testing.assert_allclose(res.U[:, 0], u_star, atol=1e-6)  # 1e-6 m/s^2
    np.testing.assert_allclose(res.multipliers_terminal[0], nu_star, rtol=1e-5)
    assert np.max(np.abs(np.diff(res.U[:, 0], 2))) < 1e-6  # linear in k (closed form)
    np.testing.assert_allclose(res.X[-1], x_T, atol=1e-8)
    assert res.violation <= 1e-8
    # the multiplier iteration converges: violations fall to the tolerance
    assert res.violation_history[0] > 1e-3 and res.violation_history[-1] <= 1e-8
    assert res.outer_iterations >= 3


def test_terminal_speed_inequality_active():
    """Reach x = 1 m in 2 s: unconstrained, the box arrives at about 0.8 m/s; |v_N| <= 0.05
    is active (upper row, positive multiplier) and the result is the KKT optimum."""
    N = 20
    x0 = np.zeros(2)
    ref = np.ones(N + 1)
    cost = TrackingCost(ref, w=0.0, w_N=100.0)
    dyn = LinearDynamics(A, B)
    plain = al_ilqr.solve(dyn, cost, TaskConstraints(), x0, np.zeros((N, 1)), _opts())
    assert plain.X[-1, 1] > 0.3  # the constraint matters
    speed = LinearConstraint(np.array([[0.0, 1.0], [0.0, -1.0]]), [0.05, 0.05], "ineq",
                             "terminal_speed")
    res = al_ilqr.solve(dyn, cost, TaskConstraints(terminal=(speed,)), x0,
                        np.zeros((N, 1)), _opts())
    assert res.termination == "converged"
    assert abs(res.X[-1, 1]) <= 0.05 + 1e-9 and res.X[-1, 1] == pytest.approx(0.05, abs=1e-8)
    lam = res.multipliers_terminal[0]
    assert lam[0] > 1e-3 and lam[1] == 0.0  # upper row active, lower inactive
    Phi, G, H, g = _condensed(N, x0, cost)
    rows = G[N][1][None]
    U_ref, nu, _ = _kkt(H, g, rows, np.array([0.05 - (Phi[N] @ x0)[1]]), np.array([], int),
                        np.zeros(0))
    assert nu[0] > 0  # KKT sign of an active upper bound
    np.testing.assert_allclose(res.U[:, 0], U_ref, atol=1e-6)
    assert lam[0] == pytest.approx(nu[0], rel=1e-4)


def _oscillation(N: int):
    ref = np.sin(np.linspace(0, 2 * np.pi, N + 1))  # amplitude 1 m, one period
    return TrackingCost(ref, w=50.0, w_N=50.0)


def test_workspace_bound_active_mid_horizon():
    N = 40
    x0 = np.zeros(2)
    cost = _oscillation(N)
    dyn = LinearDynamics(A, B)
    ws = LinearConstraint(np.array([[1.0, 0.0], [-1.0, 0.0]]), [0.6, 0.6], "ineq", "workspace")
    cons = TaskConstraints(stage=(ws,))
    plain = al_ilqr.solve(dyn, cost, TaskConstraints(), x0, np.zeros((N, 1)), _opts())
    assert np.max(np.abs(plain.X[:, 0])) > 0.8
    res = al_ilqr.solve(dyn, cost, cons, x0, np.zeros((N, 1)), _opts())
    assert res.termination == "converged"
    assert np.max(np.abs(res.X[1:, 0])) <= 0.6 + 1e-9
    lam = res.multipliers_stage[0]  # [N+1, 2]
    active_hi = np.flatnonzero(lam[:, 0] > 1e-8)
    active_lo = np.flatnonzero(lam[:, 1] > 1e-8)
    assert active_hi.size and active_lo.size
    assert 1 < active_hi.min() and active_hi.max() < N // 2 < active_lo.min()  # mid-horizon
    assert active_lo.max() < N
    _certify(res, cost, x0, N, ws_bound=0.6, u_max=None)


def test_workspace_terminal_rest_and_u_bound_together():
    N = 40
    x0 = np.zeros(2)
    cost = _oscillation(N)
    dyn = LinearDynamics(A, B)
    u_max = 4.0
    ws = LinearConstraint(np.array([[1.0, 0.0], [-1.0, 0.0]]), [0.6, 0.6], "ineq", "workspace")
    speed = LinearConstraint(np.array([[0.0, 1.0], [0.0, -1.0]]), [0.02, 0.02], "ineq",
                             "terminal_speed")
    cons = TaskConstraints(stage=(ws,), terminal=(speed,))
    inner = ILQROptions(max_iterations=50, rel_cost_tol=1e-14, grad_tol=1e-12,
                        u_lower=-u_max, u_upper=u_max)
    free_u = al_ilqr.solve(dyn, cost, cons, x0, np.zeros((N, 1)), _opts())
    assert np.max(np.abs(free_u.U)) > u_max + 0.5  # the bound matters
    res = al_ilqr.solve(dyn, cost, cons, x0, np.zeros((N, 1)), _opts(inner=inner))
    assert res.termination == "converged"
    assert np.max(np.abs(res.U)) <= u_max  # exact, never exceeded
    assert np.sum(np.isclose(np.abs(res.U[:, 0]), u_max)) >= 2
    assert abs(res.X[-1, 1]) <= 0.02 + 1e-9
    assert np.max(np.abs(res.X[1:, 0])) <= 0.6 + 1e-9
    assert np.any(res.multipliers_stage[0] > 1e-8)
    assert np.any(res.multipliers_terminal[0] > 1e-8)
    _certify(res, cost, x0, N, ws_bound=0.6, u_max=u_max, speed=0.02)


def _certify(res, cost, x0, N, ws_bound, u_max, speed=None):
    """KKT certificate of the condensed QP on the solver's active set (tolerance 1e-5 m/s^2
    on U, 1e-3 relative on the multipliers)."""
    Phi, G, H, g = _condensed(N, x0, cost)
    rows, rhs, lam_al = [], [], []
    lam = res.multipliers_stage[0]
    for k in range(1, N + 1):
        for r, sgn in ((0, 1.0), (1, -1.0)):
            if lam[k, r] > 1e-8:
                rows.append(sgn * G[k][0])
                rhs.append(ws_bound - sgn * (Phi[k] @ x0)[0])
                lam_al.append(lam[k, r])
    if speed is not None:
        for r, sgn in ((0, 1.0), (1, -1.0)):
            if res.multipliers_terminal[0][r] > 1e-8:
                rows.append(sgn * G[N][1])
                rhs.append(speed - sgn * (Phi[N] @ x0)[1])
                lam_al.append(res.multipliers_terminal[0][r])
    rows = np.array(rows)
    fixed = (np.flatnonzero(np.isclose(np.abs(res.U[:, 0]), u_max, atol=1e-12))
             if u_max is not None else np.array([], int))
    U_ref, nu, grad = _kkt(H, g, rows, np.array(rhs), fixed, res.U[fixed, 0])
    assert np.all(nu > 0)  # active inequality multipliers have the KKT sign
    # bound multipliers: at +u_max the Lagrangian gradient is <= 0, at -u_max >= 0
    assert np.all(grad[fixed] * np.sign(res.U[fixed, 0]) <= 1e-6)
    X_ref = np.einsum("kij,j->ki", Phi, x0) + np.einsum("kin,n->ki", G, U_ref)
    assert np.max(np.abs(X_ref[1:, 0])) <= ws_bound + 1e-9  # inactive rows hold
    np.testing.assert_allclose(res.U[:, 0], U_ref, atol=1e-5)
    np.testing.assert_allclose(lam_al, nu, rtol=1e-3)


def test_granular_constraints_are_the_exact_box_readouts():
    L = StackedLayout(num_modes=2, history=2)
    dt = 1 / 60
    cons = granular_task_constraints(L, dt, 0.02, 0.2, 0.8)
    X = np.zeros((3, L.n))
    for j, (p_prev, p_cur) in enumerate([(0.5, 0.5), (0.79, 0.83), (0.3, 0.3 - 0.05 * dt)]):
        X[j, L.box_x_index(-2)], X[j, L.box_x_index(-1)] = p_prev, p_cur
    ws = cons.stage[0].value(X)
    np.testing.assert_allclose(ws[:, 0], [0.5 - 0.8, 0.81 - 0.8, 0.3 - 0.025 * dt - 0.8])
    sp = cons.terminal[0].value(X)
    np.testing.assert_allclose(sp[:, 0], [-0.02, 0.04 / dt - 0.02, -0.05 - 0.02])
    np.testing.assert_allclose(sp[:, 1], [-0.02, -0.04 / dt - 0.02, 0.05 - 0.02])
    assert cons.violations(X) == pytest.approx({"workspace": 0.01, "terminal_speed": 0.03})
    with pytest.raises(ValueError, match="x_min < x_max"):
        granular_task_constraints(L, dt, 0.02, 0.8, 0.2)
    with pytest.raises(ValueError, match="both workspace bounds"):
        granular_task_constraints(L, dt, 0.02, 0.2, None)
    with pytest.raises(ValueError, match="kind"):
        LinearConstraint(np.eye(2), 0.0, "le")
    with pytest.raises(ValueError, match="kind"):
        violation(np.zeros(2), "le")


def test_terminations_budget_and_infeasible():
    N = 20
    dyn = LinearDynamics(A, B)
    cost = GranularCost(0.0, 0.0, R, np.zeros(2))
    rest = TaskConstraints(terminal=(LinearConstraint(np.eye(2), [1.0, 0.0], "eq", "rest"),))
    budget = al_ilqr.solve(dyn, cost, rest, np.zeros(2), np.zeros((N, 1)),
                           _opts(max_total_iterations=2))
    assert budget.termination == "iteration_budget" and not budget.converged
    assert budget.iterations == 2
    # 1 m in 2 s with |u| <= 0.1 m/s^2 is impossible: the penalty grows to its cap
    inner = ILQROptions(max_iterations=50, rel_cost_tol=1e-14, u_lower=-0.1, u_upper=0.1)
    infeasible = al_ilqr.solve(dyn, cost, rest, np.zeros(2), np.zeros((N, 1)),
                               _opts(inner=inner, penalty_max=1e4))
    assert infeasible.termination == "penalty_limit" and not infeasible.converged
    assert infeasible.violation > 0.1 and np.max(np.abs(infeasible.U)) <= 0.1
    calls = []
    cancelled = al_ilqr.solve(dyn, cost, rest, np.zeros(2), np.zeros((N, 1)),
                              _opts(callback=lambda *a: calls.append(a) or True))
    assert cancelled.termination == "cancelled" and len(calls) == 1
    for bad in ({"max_outer_iterations": 0}, {"constraint_tol": 0.0},
                {"penalty_scaling": 1.0}, {"penalty_init": 0.0},
                {"violation_decrease": 1.0}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            ALOptions(**bad)


def test_no_constraints_is_the_plain_solver():
    from gran_ddp.ilqr import solve

    N = 20
    cost = TrackingCost(np.ones(N + 1), w=1.0, w_N=10.0)
    dyn = LinearDynamics(A, B)
    res = al_ilqr.solve(dyn, cost, TaskConstraints(), np.zeros(2), np.zeros((N, 1)), _opts())
    ref = solve(dyn, cost, np.zeros(2), np.zeros((N, 1)), TIGHT)
    assert res.termination == "converged" and res.outer_iterations == 1
    np.testing.assert_allclose(res.U, ref.U, atol=1e-12)
    np.testing.assert_allclose(res.K, ref.K, atol=1e-12)
    assert res.cost == pytest.approx(ref.cost, rel=1e-12)


def test_vectorised_augmented_cost_matches_the_sum_of_stage_costs():
    rng = np.random.default_rng(1)
    N = 12
    ws = LinearConstraint(np.array([[1.0, 0.0], [-1.0, 0.0]]), [0.6, 0.6], "ineq", "ws")
    rest = LinearConstraint(np.eye(2), [1.0, 0.0], "eq", "rest")
    cons = TaskConstraints(stage=(ws,), terminal=(rest,))
    lam_s = (np.abs(rng.normal(size=(N + 1, 2))),)
    lam_t = (rng.normal(size=2),)
    aug = al_ilqr.AugmentedCost(TrackingCost(np.ones(N + 1), 1.0, 5.0), cons, lam_s, lam_t,
                                30.0)
    X = rng.normal(size=(3, N + 1, 2))
    U = rng.normal(size=(3, N, 1))
    from gran_ddp.ilqr import total_cost

    ref = [total_cost(aug, X[i], U[i]) for i in range(3)]
    np.testing.assert_allclose(aug.trajectory_costs(X, U), ref, rtol=1e-12)
    # finite-difference check of the augmented derivatives (piecewise quadratic)
    d = aug.running_derivatives(X[0, :-1], U[0])
    h = 1e-6
    for k in (1, 5):
        fd = [(aug.running(X[0, k] + h * e, U[0, k], k) - aug.running(X[0, k] - h * e, U[0, k],
                                                                      k)) / (2 * h)
              for e in np.eye(2)]
        np.testing.assert_allclose(d.l_x[k], fd, atol=1e-6)
    g, _ = aug.terminal_derivatives(X[0, -1])
    fd = [(aug.terminal(X[0, -1] + h * e) - aug.terminal(X[0, -1] - h * e)) / (2 * h)
          for e in np.eye(2)]
    np.testing.assert_allclose(g, fd, atol=1e-6)
