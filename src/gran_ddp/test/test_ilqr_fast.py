"""The fast paths of gran_ddp.ilqr: structured backward pass, closed-form scalar box QP, lazy
re-linearisation with Broyden updates; each against the plain computation."""
from __future__ import annotations

import numpy as np
import pytest

from gran_ddp import ilqr
from gran_ddp.ilqr import ILQROptions, RunningDerivatives, solve


def _structured_problem(seed: int = 0):
    rng = np.random.default_rng(seed)
    N, n, m = 30, 40, 1
    A = np.zeros((N, n, n))
    for i in range(n - 8):
        A[:, i, i + 6] = 1.0  # shift
    A[:, n - 8: n - 2] = 0.1 * rng.standard_normal((N, 6, n))  # varying (learned) rows
    A[:, n - 2, n - 2], A[:, n - 2, n - 4] = 2.0, -1.0  # integrator
    B = 0.01 * rng.standard_normal((N, n, m))
    M = rng.standard_normal((n, n))
    P = M @ M.T / n
    d = RunningDerivatives(rng.standard_normal((N, n)), rng.standard_normal((N, m)),
                           np.repeat(0.01 * P[None], N, 0), np.repeat(np.eye(m)[None], N, 0),
                           np.zeros((N, m, n)))
    return A, B, d, rng.standard_normal(n), P, np.zeros((N, m))


@pytest.mark.parametrize("bounds", [None, (np.array([-0.5]), np.array([0.5]))])
def test_structured_backward_pass_equals_the_dense_one(bounds):
    A, B, d, Phi_x, Phi_xx, U = _structured_problem()
    lo, hi = bounds if bounds else (None, None)
    dense = ilqr._backward_pass(A, B, d, Phi_x, Phi_xx, U, 0.0, lo, hi, np.zeros_like(U),
                                structured=False)
    fast = ilqr._backward_pass(A, B, d, Phi_x, Phi_xx, U, 0.0, lo, hi, np.zeros_like(U),
                               structured=True)
    assert dense.ok and fast.ok
    np.testing.assert_allclose(fast.k, dense.k, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(fast.K, dense.K, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(fast.expected, dense.expected, rtol=1e-10)
    if bounds:
        assert np.any(np.abs(dense.k) >= 0.5 - 1e-12)  # some steps clamped


def test_scalar_box_qp_in_closed_form_matches_box_qp():
    rng = np.random.default_rng(2)
    for _ in range(200):
        H = np.array([[rng.uniform(0.1, 5.0)]])
        g = rng.standard_normal(1) * 3
        lo, hi = np.array([-1.0]), np.array([rng.uniform(0.0, 2.0)])
        qp = ilqr.box_qp(H, g, lo, hi)
        closed = np.clip(-g / H[0, 0], lo, hi)
        np.testing.assert_allclose(qp.x, closed, atol=1e-12)


class _Cubic:
    """x_{k+1} = x + 0.1 (u - x^3), n = m = 1 (nonlinear, smooth)."""

    state_dim, control_dim = 1, 1
    calls = 0

    def f(self, x, u, k):
        return x + 0.1 * (u - x**3)

    def jacobians(self, X, U):
        self.calls += 1
        return (1.0 - 0.3 * X**2)[:, :, None], np.full((X.shape[0], 1, 1), 0.1)


class _Quadratic:
    def __init__(self, goal):
        self.goal = goal

    def running(self, x, u, k):
        return 0.5 * 1e-2 * float(u @ u)

    def terminal(self, x):
        return 0.5 * 10.0 * float((x - self.goal) @ (x - self.goal))

    def running_derivatives(self, X, U):
        N = X.shape[0]
        return RunningDerivatives(np.zeros_like(X), 1e-2 * U, np.zeros((N, 1, 1)),
                                  np.full((N, 1, 1), 1e-2), np.zeros((N, 1, 1)))

    def terminal_derivatives(self, x):
        return 10.0 * (x - self.goal), np.array([[10.0]])


@pytest.mark.parametrize("update", ["broyden", "none"])
def test_lazy_relinearisation_descends_and_counts_evaluations(update):
    dyn = _Cubic()
    res = solve(dyn, _Quadratic(np.array([0.8])), np.array([0.0]), np.zeros((20, 1)),
                ILQROptions(max_iterations=12, relinearise_every=3, jacobian_update=update,
                            rel_cost_tol=0.0, grad_tol=0.0))
    assert np.all(np.diff(res.cost_history) <= 1e-12)
    assert res.cost < 0.2 * res.cost_history[0]
    accepted = int(np.sum(res.alpha_history > 0))
    assert res.jacobian_evaluations == dyn.calls
    assert res.jacobian_evaluations <= 1 + accepted // 3 + 1
    exact = solve(_Cubic(), _Quadratic(np.array([0.8])), np.array([0.0]), np.zeros((20, 1)),
                  ILQROptions(max_iterations=40))
    assert res.cost <= exact.cost * 1.5 + 1e-6  # close to the converged exact answer
    with pytest.raises(ValueError, match="relinearise_every"):
        ILQROptions(relinearise_every=0).validated(1)
    with pytest.raises(ValueError, match="jacobian_update"):
        ILQROptions(jacobian_update="bfgs").validated(1)
