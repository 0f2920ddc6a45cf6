"""Penalty on control changes (state augmentation): exactness and smoothing."""

import numpy as np

from gran_ddp.ilqr import (
    ControlChangeCost,
    ControlChangeDynamics,
    ILQROptions,
    RunningDerivatives,
    rollout,
    solve,
    total_cost,
)
from gran_ddp.toy_problems import LinearDynamics

N = 40


class _Tracking:
    """0.5 q (x_k - r_k)^2 + 0.5 r u_k^2 (k < N), 0.5 q (x_N - r_N)^2, scalar x and u."""

    def __init__(self, ref, q=1.0, r=1e-3):
        self.ref, self.q, self.r = ref, q, r

    def running(self, x, u, k):
        return float(0.5 * self.q * (x[0] - self.ref[k]) ** 2 + 0.5 * self.r * u[0] ** 2)

    def terminal(self, x):
        return float(0.5 * self.q * (x[0] - self.ref[-1]) ** 2)

    def running_derivatives(self, X, U):
        n = X.shape[0]
        return RunningDerivatives(
            self.q * (X - self.ref[:n, None]), self.r * U,
            np.full((n, 1, 1), self.q), np.full((n, 1, 1), self.r), np.zeros((n, 1, 1)))

    def terminal_derivatives(self, x):
        return self.q * (x - self.ref[-1]), np.array([[self.q]])


def _problem():
    rng = np.random.default_rng(0)
    ref = np.cumsum(rng.standard_normal(N + 1)) * 0.1 + 0.5 * rng.standard_normal(N + 1)
    return LinearDynamics(np.eye(1), np.eye(1)), _Tracking(ref), np.zeros(1)


def _least_squares(ref, q, r, w, u_prev):
    """Exact minimiser: x_k = sum_{j<k} u_j, all residuals linear in U."""
    S = np.tril(np.ones((N + 1, N)), -1)  # x = S U (x0 = 0)
    D = np.eye(N) - np.eye(N, k=-1)
    rows = [np.sqrt(q) * S, np.sqrt(r) * np.eye(N), np.sqrt(w) * D]
    d0 = np.zeros(N)
    d0[0] = u_prev
    rhs = [np.sqrt(q) * ref, np.zeros(N), np.sqrt(w) * d0]
    U, *_ = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)
    return U


def test_augmented_penalty_is_exact():
    dyn, cost, x0 = _problem()
    w, u_prev = 0.3, 0.7
    res = solve(dyn, cost, x0, np.zeros((N, 1)),
                ILQROptions(control_change_weight=w, u_prev=u_prev))
    assert res.iterations == 1 and res.converged  # still an LQ problem
    U_ls = _least_squares(cost.ref, cost.q, cost.r, w, u_prev)
    # Both are direct solves of well-conditioned linear systems (cond < 1e5).
    np.testing.assert_allclose(res.U[:, 0], U_ls, atol=1e-8)
    # The augmented cost equals the original cost plus the penalty, evaluated directly.
    aug_dyn = ControlChangeDynamics(dyn)
    aug_cost = ControlChangeCost(cost, 1, w * np.eye(1))
    Xa = rollout(aug_dyn, np.array([0.0, u_prev]), res.U)
    du = np.diff(np.concatenate([[u_prev], res.U[:, 0]]))
    direct = total_cost(cost, rollout(dyn, x0, res.U), res.U) + 0.5 * w * np.sum(du**2)
    assert abs(total_cost(aug_cost, Xa, res.U) - direct) < 1e-12 * max(1.0, direct)
    assert abs(res.cost - direct) < 1e-12 * max(1.0, direct)
    assert res.K_uprev.shape == (N, 1, 1) and res.K.shape == (N, 1, 1)


def test_penalty_reduces_high_frequency_content():
    dyn, cost, x0 = _problem()
    plain = solve(dyn, cost, x0, np.zeros((N, 1)))
    smooth = solve(dyn, cost, x0, np.zeros((N, 1)), ILQROptions(control_change_weight=0.5))

    def high_freq_fraction(u):
        spec = np.abs(np.fft.rfft(u - u.mean())) ** 2
        return spec[len(spec) // 2 :].sum() / spec.sum()

    u0, u1 = plain.U[:, 0], smooth.U[:, 0]
    assert high_freq_fraction(u1) < 0.5 * high_freq_fraction(u0)
    assert np.sum(np.diff(u1) ** 2) < 0.1 * np.sum(np.diff(u0) ** 2)
