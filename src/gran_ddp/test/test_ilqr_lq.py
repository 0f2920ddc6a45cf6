"""iLQR on linear-quadratic problems: known answers from the discrete Riccati recursion."""

import numpy as np
import pytest

from gran_ddp.costs import GranularCost
from gran_ddp.ilqr import ILQROptions, cost_gradient, rollout, shift_plan, solve, total_cost
from gran_ddp.toy_problems import LinearDynamics, lqr_batch, lqr_riccati


def _lq_problem(seed: int = 0, n: int = 4, m: int = 2, N: int = 25):
    rng = np.random.default_rng(seed)
    A = np.eye(n) + 0.1 * rng.standard_normal((n, n))
    B = 0.2 * rng.standard_normal((n, m))
    L = rng.standard_normal((n, n))
    P = 0.1 * L @ L.T
    Q = np.diag(rng.uniform(1.0, 5.0, n))
    R = np.diag(rng.uniform(0.05, 0.2, m))
    x0 = rng.standard_normal(n)
    return A, B, P, Q, R, x0, N


def test_lq_converges_in_one_iteration_to_riccati():
    A, B, P, Q, R, x0, N = _lq_problem()
    dyn = LinearDynamics(A, B)
    cost = GranularCost(P, Q, R, np.zeros(A.shape[0]), control_dim=B.shape[1])
    res = solve(dyn, cost, x0, np.zeros((N, B.shape[1])))
    # One Newton step is exact for an LQ problem; the next backward pass certifies it.
    assert res.iterations == 1
    assert res.termination == "gradient" and res.converged
    assert res.alpha_history.tolist() == [1.0]
    K_ric = lqr_riccati(A, B, P, Q, R, N)
    U_opt = lqr_batch(A, B, P, Q, R, x0, N)
    # Both references are direct linear solves of condition number < 1e4: 1e-8 is ~1e4
    # times rounding.
    np.testing.assert_allclose(res.K, K_ric, atol=1e-8, rtol=0)
    np.testing.assert_allclose(res.U, U_opt, atol=1e-8, rtol=0)
    # The optimal closed loop u_k = K_k x_k reproduces the optimal open-loop controls.
    X = res.X
    np.testing.assert_allclose(np.einsum("kmn,kn->km", K_ric, X[:-1]), res.U, atol=1e-8)
    assert np.max(np.abs(res.k)) < 1e-10
    assert res.cost == pytest.approx(total_cost(cost, rollout(dyn, x0, U_opt), U_opt), rel=1e-12)
    assert res.cost_history[1] <= res.cost_history[0]


def test_warm_start_at_optimum_needs_no_iteration():
    A, B, P, Q, R, x0, N = _lq_problem(1)
    dyn = LinearDynamics(A, B)
    cost = GranularCost(P, Q, R, np.zeros(A.shape[0]), control_dim=B.shape[1])
    U_opt = lqr_batch(A, B, P, Q, R, x0, N)
    res = solve(dyn, cost, x0, U_opt)
    assert res.iterations == 0 and res.termination == "gradient"
    np.testing.assert_allclose(res.U, U_opt, atol=1e-12)
    grad, _ = cost_gradient(dyn, cost, x0, U_opt)
    assert np.max(np.abs(grad)) < 1e-9


def test_lq_gradient_matches_finite_differences():
    A, B, P, Q, R, x0, N = _lq_problem(2, N=8)
    dyn = LinearDynamics(A, B)
    cost = GranularCost(P, Q, R, np.ones(A.shape[0]), control_dim=B.shape[1])
    U = np.random.default_rng(3).standard_normal((N, B.shape[1]))
    grad, J = cost_gradient(dyn, cost, x0, U)
    h = 1e-6
    fd = np.zeros_like(U)
    for idx in np.ndindex(U.shape):
        Up, Um = U.copy(), U.copy()
        Up[idx] += h
        Um[idx] -= h
        fd[idx] = (total_cost(cost, rollout(dyn, x0, Up), Up)
                   - total_cost(cost, rollout(dyn, x0, Um), Um)) / (2 * h)
    # Central differences of a quadratic are exact up to rounding ~ eps J / h ~ 1e-9.
    np.testing.assert_allclose(grad, fd, atol=1e-7, rtol=1e-7)


def test_callback_receives_progress_and_can_cancel():
    A, B, P, Q, R, x0, N = _lq_problem()
    dyn = LinearDynamics(A, B)
    cost = GranularCost(P, Q, R, np.zeros(A.shape[0]), control_dim=B.shape[1])
    seen = []

    def cb(it, J, mu, alpha):
        seen.append((it, J, mu, alpha))
        return True

    res = solve(dyn, cost, x0, np.zeros((N, 2)), ILQROptions(callback=cb, grad_tol=0.0))
    assert res.termination == "cancelled" and not res.converged
    assert seen == [(1, res.cost_history[1], 0.0, 1.0)]


def test_max_iterations_zero_returns_initial_rollout_and_gains():
    A, B, P, Q, R, x0, N = _lq_problem()
    dyn = LinearDynamics(A, B)
    cost = GranularCost(P, Q, R, np.zeros(A.shape[0]), control_dim=B.shape[1])
    res = solve(dyn, cost, x0, np.zeros((N, 2)), ILQROptions(max_iterations=0))
    assert res.termination == "max_iterations" and res.iterations == 0
    np.testing.assert_allclose(res.K, lqr_riccati(A, B, P, Q, R, N), atol=1e-8)
    np.testing.assert_allclose(res.U, 0.0)


def test_shift_plan():
    U = np.arange(10.0).reshape(5, 2)
    np.testing.assert_array_equal(shift_plan(U, 2)[:3], U[2:])
    np.testing.assert_array_equal(shift_plan(U, 2)[3:], [U[-1], U[-1]])
    np.testing.assert_array_equal(shift_plan(U, 2, pad="zero")[3:], 0.0)
    np.testing.assert_array_equal(shift_plan(U, 0), U)
    np.testing.assert_array_equal(shift_plan(U, 7, pad="zero"), 0.0)
    with pytest.raises(ValueError, match="shift"):
        shift_plan(U, -1)
    with pytest.raises(ValueError, match="pad"):
        shift_plan(U, 1, pad="mean")


def test_bad_inputs_raise_clear_errors():
    A, B, P, Q, R, x0, N = _lq_problem()
    dyn = LinearDynamics(A, B)
    cost = GranularCost(P, Q, R, np.zeros(A.shape[0]), control_dim=B.shape[1])
    with pytest.raises(ValueError, match="x0"):
        solve(dyn, cost, x0[:2], np.zeros((N, 2)))
    with pytest.raises(ValueError, match="U0"):
        solve(dyn, cost, x0, np.zeros((N, 3)))
    with pytest.raises(ValueError, match="u_lower"):
        solve(dyn, cost, x0, np.zeros((N, 2)), ILQROptions(u_lower=1.0, u_upper=-1.0))
    with pytest.raises(ValueError, match="delta_0"):
        solve(dyn, cost, x0, np.zeros((N, 2)), ILQROptions(delta_0=1.0))


def test_mpc_options_jacobians0_and_inexact_final_gains():
    from gran_ddp.ilqr import shift_jacobians
    from gran_ddp.toy_problems import Pendulum

    pend = Pendulum()
    cost = GranularCost(np.diag([0.1, 0.01]), np.diag([100.0, 10.0]), 0.01,
                        np.array([np.pi, 0.0]))
    x0, U0 = np.zeros(2), 0.1 * np.ones((40, 1))
    exact = solve(pend, cost, x0, U0, ILQROptions(max_iterations=3))
    X0 = rollout(pend, x0, U0)
    given = solve(pend, cost, x0, U0, ILQROptions(max_iterations=3),
                  jacobians0=pend.jacobians(X0[:-1], U0))
    np.testing.assert_array_equal(given.U, exact.U)
    np.testing.assert_array_equal(given.K, exact.K)
    assert exact.gains_at_nominal and exact.A.shape == (40, 2, 2)
    cheap = solve(pend, cost, x0, U0, ILQROptions(max_iterations=3, exact_final_gains=False))
    assert not cheap.gains_at_nominal and cheap.termination == "max_iterations"
    np.testing.assert_array_equal(cheap.U, exact.U)  # same iterates, older gains
    assert np.abs(cheap.K - exact.K).max() > 0
    # Stale (shifted) Jacobians still give a decrease of the true cost.
    A, B = shift_jacobians(exact.A, exact.B, 1)
    np.testing.assert_array_equal(A[-1], exact.A[-1])
    np.testing.assert_array_equal(A[0], exact.A[1])
    stale = solve(pend, cost, exact.X[1], np.roll(exact.U, -1, axis=0),
                  ILQROptions(max_iterations=1, exact_final_gains=False), jacobians0=(A, B))
    assert stale.cost_history[-1] <= stale.cost_history[0]
    with pytest.raises(ValueError, match="jacobians0"):
        solve(pend, cost, x0, U0, jacobians0=(A[:3], B[:3]))
    # With the control-change augmentation the Jacobians are given in the original state.
    aug = solve(pend, cost, x0, U0, ILQROptions(max_iterations=2, control_change_weight=0.1),
                jacobians0=pend.jacobians(X0[:-1], U0))
    assert aug.A.shape == (40, 2, 2) and aug.K.shape == (40, 1, 2)
