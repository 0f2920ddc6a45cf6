"""iLQR on nonlinear and non-convex problems; fast solver against the reference solver."""

import numpy as np
import pytest
import scipy.optimize

from gran_ddp.costs import GranularCost
from gran_ddp.ilqr import (
    ILQROptions,
    RunningDerivatives,
    cost_gradient,
    rollout,
    solve,
    total_cost,
)
from gran_ddp.ilqr_reference import solve_reference
from gran_ddp.toy_problems import LinearDynamics, Pendulum, lqr_batch

N_PEND = 60


def _pendulum():
    pend = Pendulum(dt=0.05)
    cost = GranularCost(np.diag([0.1, 0.01]), np.diag([100.0, 10.0]), 0.01,
                        np.array([np.pi, 0.0]))
    return pend, cost, np.zeros(2), np.zeros((N_PEND, 1))


def test_pendulum_swing_up_monotone_and_converged():
    pend, cost, x0, U0 = _pendulum()
    res = solve(pend, cost, x0, U0)
    assert res.converged, res.termination
    assert np.all(np.diff(res.cost_history) <= 0.0)
    assert res.cost_history[-1] < 0.1 * res.cost_history[0]
    assert abs(res.X[-1, 0] - np.pi) < 0.1  # swung up
    # At convergence the gradient of J(U) vanishes (relative to its initial size).
    g_end, _ = cost_gradient(pend, cost, x0, res.U)
    g_0, _ = cost_gradient(pend, cost, x0, U0)
    assert np.linalg.norm(g_end) < 1e-3 * np.linalg.norm(g_0)
    assert res.timings["total"] > 0 and len(res.regulariser_history) == res.iterations


def test_pendulum_gradient_matches_finite_differences():
    pend, cost, x0, _ = _pendulum()
    U = 0.5 * np.sin(np.linspace(0, 6, N_PEND))[:, None]
    grad, J = cost_gradient(pend, cost, x0, U)
    h = 1e-6
    fd = np.empty_like(U)
    for k in range(N_PEND):
        Up, Um = U.copy(), U.copy()
        Up[k] += h
        Um[k] -= h
        fd[k] = (total_cost(cost, rollout(pend, x0, Up), Up)
                 - total_cost(cost, rollout(pend, x0, Um), Um)) / (2 * h)
    # Truncation error O(h^2 J''') ~ 1e-11 plus rounding eps J / h ~ 1e-8.
    np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-6 * np.abs(fd).max())


@pytest.mark.parametrize("umax", [None, 3.0, 5.0])
def test_fast_matches_reference(umax):
    pend, cost, x0, U0 = _pendulum()
    o = ILQROptions(u_lower=None if umax is None else -umax, u_upper=umax)
    fast = solve(pend, cost, x0, U0, o)
    ref = solve_reference(pend, cost, x0, U0, o)
    assert fast.iterations == ref.iterations > 3
    assert fast.termination == ref.termination
    # Same algorithm, different linear algebra (Cholesky vs solve, projected Newton vs
    # enumeration): differences are rounding, amplified over tens of iterations.
    np.testing.assert_allclose(fast.U, ref.U, atol=1e-9, rtol=0)
    np.testing.assert_allclose(fast.X, ref.X, atol=1e-9, rtol=0)
    np.testing.assert_allclose(fast.K, ref.K, atol=1e-9, rtol=1e-9)
    np.testing.assert_allclose(fast.k, ref.k, atol=1e-9, rtol=0)
    np.testing.assert_allclose(fast.cost_history, ref.cost_history, atol=1e-9, rtol=0)
    np.testing.assert_array_equal(fast.regulariser_history, ref.regulariser_history)
    np.testing.assert_array_equal(fast.alpha_history, ref.alpha_history)


def test_fast_matches_reference_with_control_change_penalty():
    pend, cost, x0, U0 = _pendulum()
    o = ILQROptions(control_change_weight=0.5, u_prev=0.3, u_lower=-6.0, u_upper=6.0)
    fast = solve(pend, cost, x0, U0, o)
    ref = solve_reference(pend, cost, x0, U0, o)
    assert fast.iterations == ref.iterations > 3
    np.testing.assert_allclose(fast.U, ref.U, atol=1e-9, rtol=0)
    np.testing.assert_allclose(fast.K, ref.K, atol=1e-9, rtol=1e-9)
    np.testing.assert_allclose(fast.K_uprev, ref.K_uprev, atol=1e-9, rtol=1e-9)
    assert fast.K.shape == (N_PEND, 1, 2) and fast.X.shape == (N_PEND + 1, 2)


def test_bounds_never_violated_and_clamped_gain_rows_zero():
    pend, cost, x0, U0 = _pendulum()
    umax = 3.0
    seen = []

    class Spy(Pendulum):
        def f(self, x, u, k=0):
            seen.append(float(u[0]))
            return super().f(x, u, k)

    res = solve(Spy(dt=0.05), cost, x0, U0 + 10.0, ILQROptions(u_lower=-umax, u_upper=umax))
    # Every control ever rolled out (initial rollout and every line-search trial) is feasible.
    assert len(seen) >= 3 * N_PEND
    assert max(seen) <= umax and min(seen) >= -umax
    assert np.all(np.abs(res.U) <= umax)
    at_bound = np.isclose(np.abs(res.U[:, 0]), umax, atol=0, rtol=1e-12)
    assert at_bound.sum() >= 5
    # Controls clamped in the final box QP carry no feedback.
    clamped = at_bound & (np.abs(res.k[:, 0]) < 1e-12)
    assert clamped.sum() >= 5
    assert np.all(res.K[clamped] == 0.0)
    assert np.any(res.K[~at_bound] != 0.0)


def test_bounded_lq_matches_scipy_bound_constrained_qp():
    A = np.array([[1.0, 0.1], [0.0, 1.0]])
    B = np.array([[0.005], [0.1]])
    P, Q, R = np.diag([1.0, 0.1]), np.diag([50.0, 5.0]), np.array([[0.01]])
    x0, N, umax = np.array([1.0, 0.0]), 30, 2.0
    dyn = LinearDynamics(A, B)
    cost = GranularCost(P, Q, R, np.zeros(2))
    assert np.abs(lqr_batch(A, B, P, Q, R, x0, N)).max() > 2 * umax  # bounds are active
    res = solve(dyn, cost, x0, np.zeros((N, 1)), ILQROptions(u_lower=-umax, u_upper=umax))
    assert res.converged

    def fun(u):
        U = u.reshape(N, 1)
        g, J = cost_gradient(dyn, cost, x0, U)
        return J, g.ravel()

    opt = scipy.optimize.minimize(fun, np.zeros(N), jac=True, method="L-BFGS-B",
                                  bounds=[(-umax, umax)] * N,
                                  options={"ftol": 1e-15, "gtol": 1e-12, "maxiter": 10000})
    # The convex QP has a unique minimiser; L-BFGS-B reaches it to ~1e-6 in U.
    np.testing.assert_allclose(res.U[:, 0], opt.x, atol=1e-5)
    assert res.cost <= opt.fun + 1e-9


class _DoubleWellControlCost:
    """l = 0.25 u^4 - 0.5 u^2 + 0.5 x'x (l_uu = -1 at u = 0), Phi = 0.5 x'x."""

    def running(self, x, u, k):
        return float(0.25 * u[0] ** 4 - 0.5 * u[0] ** 2 + 0.5 * x @ x)

    def terminal(self, x):
        return float(0.5 * x @ x)

    def running_derivatives(self, X, U):
        N, n = X.shape
        u = U[:, 0]
        return RunningDerivatives(
            X.copy(), (u**3 - u)[:, None], np.repeat(np.eye(n)[None], N, 0),
            (3 * u**2 - 1)[:, None, None], np.zeros((N, 1, n)))

    def terminal_derivatives(self, x):
        return x.copy(), np.eye(x.shape[0])


def test_regularisation_rises_when_quu_not_positive_definite():
    dyn = LinearDynamics(np.eye(2), np.array([[0.01], [0.0]]))
    cost = _DoubleWellControlCost()
    res = solve(dyn, cost, np.array([0.5, -0.2]), np.zeros((10, 1)))
    # Q_uu = -1 + 1e-4 V_xx at u = 0: the first backward pass only succeeds once
    # mu > ~1, reached by the schedule mu_min * 2^(1+2+...) = 1e-6 * 2^21 > 1.
    assert res.regulariser_history[0] > 1.0 - 1e-3
    assert res.converged
    assert np.all(np.diff(res.cost_history) <= 0.0)
    # Near a minimum of the double well (|u| = 1, shifted slightly by the state cost) and
    # stationary.
    assert np.allclose(np.abs(res.U), 1.0, atol=5e-2)
    g, _ = cost_gradient(dyn, cost, np.array([0.5, -0.2]), res.U)
    assert np.max(np.abs(g)) < 1e-5
    assert res.regulariser_history[-1] < res.regulariser_history[0]
    ref = solve_reference(dyn, cost, np.array([0.5, -0.2]), np.zeros((10, 1)))
    np.testing.assert_allclose(res.U, ref.U, atol=1e-9)
    np.testing.assert_array_equal(res.regulariser_history, ref.regulariser_history)


def test_regularisation_limit_termination():
    dyn = LinearDynamics(np.eye(1), np.array([[1.0]]))

    class Concave(_DoubleWellControlCost):
        def running(self, x, u, k):
            return float(-0.5 * u[0] ** 2 + 0.5 * x @ x)

        def running_derivatives(self, X, U):
            d = super().running_derivatives(X, U)
            return d._replace(l_u=-U.copy(), l_uu=-np.ones((X.shape[0], 1, 1)))

    # Q_uu = -1 + V_xx' B^2 where V_xx' can be made small: with Phi = 0 it is -1 at the
    # last step, so mu must exceed 1 there; a mu_max of 0.5 forbids it.
    class NoTerminal(Concave):
        def terminal(self, x):
            return 0.0

        def terminal_derivatives(self, x):
            return np.zeros(1), np.zeros((1, 1))

    res = solve(dyn, NoTerminal(), np.array([1.0]), np.zeros((3, 1)), ILQROptions(mu_max=0.5))
    assert res.termination == "regularisation_limit" and not res.converged
    assert np.all(res.K == 0.0) and res.iterations == 0


@pytest.mark.parametrize("batch", [2, 5])
def test_batched_line_search_gives_the_same_iterates(batch):
    pend, cost, x0, U0 = _pendulum()
    o = ILQROptions(u_lower=-5.0, u_upper=5.0, control_change_weight=0.1)
    seq = solve(pend, cost, x0, U0, o)
    par = solve(pend, cost, x0, U0, ILQROptions(u_lower=-5.0, u_upper=5.0,
                                                control_change_weight=0.1,
                                                line_search_batch=batch))
    assert par.iterations == seq.iterations
    np.testing.assert_array_equal(par.alpha_history, seq.alpha_history)
    # Same arithmetic per row (f_batch loops over f): equal to rounding of the matrix
    # products of the feedback term.
    np.testing.assert_allclose(par.U, seq.U, atol=1e-10)
    np.testing.assert_allclose(par.K, seq.K, atol=1e-9, rtol=1e-9)
