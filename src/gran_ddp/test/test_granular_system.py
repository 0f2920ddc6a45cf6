"""Stacked state, transition F and the structured Jacobian of the granular system."""

import numpy as np
import pytest
import torch

from gran_ddp.granular_system import GranularSystem
from gran_ddp.standin_models import GNNStandIn, LinearStandIn, MLPStandIn
from gran_model.stacked_state import StackedLayout

M, C = 3, 2  # small sizes: n = (C+1)(2M+2) = 24


def _states(layout, B, seed=0):
    rng = np.random.default_rng(seed)
    z = 0.1 * rng.standard_normal((B, layout.num_frames, layout.num_modes, 2))
    box = np.zeros((B, layout.num_frames, 2))
    box[..., 0] = 0.5 + 0.01 * np.cumsum(rng.standard_normal((B, layout.num_frames)), axis=1)
    return layout.stack(z, box), rng.standard_normal((B, 1))


def test_layout_round_trip_and_indices():
    L = StackedLayout(num_modes=8, history=5)
    assert L.n == 108 and L.block == 18
    assert L.box_slice(-1) == slice(106, 108) and L.reduced_slice(-1) == slice(90, 106)
    assert L.box_slice(0) == slice(16, 18)
    z = np.arange(6 * 8 * 2, dtype=float).reshape(6, 8, 2)
    box = 1000 + np.arange(12, dtype=float).reshape(6, 2)
    X = L.stack(z, box)
    np.testing.assert_array_equal(X[:16], z[0].ravel())  # row-major x0, y0, x1, ...
    np.testing.assert_array_equal(X[16:18], box[0])
    z2, b2 = L.unstack(X)
    np.testing.assert_array_equal(z2, z)
    np.testing.assert_array_equal(b2, box)
    with pytest.raises(ValueError, match="frame"):
        L.box_slice(6)
    with pytest.raises(ValueError, match="z_hist"):
        L.stack(z[:5], box[:5])


@pytest.mark.parametrize("model_cls", [LinearStandIn, MLPStandIn])
def test_transition_shift_model_and_box_integrator(model_cls):
    model = model_cls(num_modes=M, history=C)
    sys = GranularSystem(model)
    L = sys.layout
    X, U = _states(L, 4)
    Xn = sys.step(X, U)
    np.testing.assert_array_equal(Xn[:, : C * L.block], X[:, L.block :])  # shift
    b = X[:, L.box_slice(-1)]
    bm = X[:, L.box_slice(-2)]
    expected_box = 2 * b - bm + np.stack([U[:, 0] * sys.dt**2, np.zeros(4)], axis=1)
    np.testing.assert_allclose(Xn[:, L.box_slice(-1)], expected_box, atol=1e-15)
    z_hist, box_hist = L.unstack(X)
    with torch.no_grad():
        z_next = model.predict_reduced(torch.tensor(z_hist), torch.tensor(box_hist),
                                       torch.tensor(U[:, 0])).numpy()
    np.testing.assert_allclose(Xn[:, L.reduced_slice(-1)], z_next.reshape(4, -1), atol=1e-15)
    np.testing.assert_allclose(sys.f(X[0], U[0]), Xn[0], atol=1e-15)


@pytest.mark.parametrize("model_cls", [LinearStandIn, MLPStandIn])
def test_structured_jacobian_equals_full_autodiff_and_finite_differences(model_cls):
    sys = GranularSystem(model_cls(num_modes=M, history=C))
    X, U = _states(sys.layout, 5, seed=1)
    A, B = sys.jacobians(X, U)
    A_full, B_full = sys.autodiff_jacobians(X, U)
    assert A.shape == (5, sys.state_dim, sys.state_dim) and B.shape == (5, sys.state_dim, 1)
    # Same derivatives by two autodiff routes in float64: equal to rounding.
    np.testing.assert_allclose(A, A_full, atol=1e-12, rtol=0)
    np.testing.assert_allclose(B, B_full, atol=1e-12, rtol=0)
    # Central differences: truncation O(h^2 f''') ~ 1e-10, rounding eps / h ~ 1e-10.
    h = 1e-6
    for b in range(2):
        fd = np.empty((sys.state_dim, sys.state_dim))
        for j in range(sys.state_dim):
            e = np.zeros(sys.state_dim)
            e[j] = h
            fd[:, j] = (sys.f(X[b] + e, U[b]) - sys.f(X[b] - e, U[b])) / (2 * h)
        fdu = (sys.f(X[b], U[b] + h) - sys.f(X[b], U[b] - h)) / (2 * h)
        np.testing.assert_allclose(A[b], fd, atol=1e-7)
        np.testing.assert_allclose(B[b, :, 0], fdu, atol=1e-7)
    # The analytic blocks: the box x row depends on box_x of the last two frames and u only.
    L = sys.layout
    row = A[0, L.box_x_index(-1)]
    assert row[L.box_x_index(-1)] == 2.0 and row[L.box_x_index(-2)] == -1.0
    assert np.count_nonzero(row) == 2 and B[0, L.box_x_index(-1), 0] == sys.dt**2


def test_loop_jacobian_equals_vmap_and_float32_model():
    small = dict(num_modes=M, history=C, latent=16, hidden=16, mp_steps=2, num_box_particles=3)
    model = GNNStandIn(**small, dtype=torch.float64)
    X, U = _states(StackedLayout(M, C), 3, seed=2)
    A_v, B_v = GranularSystem(model, jacobian_method="vmap").jacobians(X, U)
    A_l, B_l = GranularSystem(model, jacobian_method="loop").jacobians(X, U)
    np.testing.assert_allclose(A_v, A_l, atol=1e-12)
    np.testing.assert_allclose(B_v, B_l, atol=1e-12)
    A_full, _ = GranularSystem(model).autodiff_jacobians(X, U)
    np.testing.assert_allclose(A_v, A_full, atol=1e-12)
    model32 = GNNStandIn(**small, dtype=torch.float32)
    model32.load_state_dict({k: v.float() for k, v in model.state_dict().items()})
    sys32 = GranularSystem(model32)
    assert sys32.dtype == torch.float32
    A32, _ = sys32.jacobians(X, U)
    assert A32.dtype == np.float64
    np.testing.assert_allclose(A32, A_v, atol=1e-4)  # float32 rounding of the model block


def test_bad_model_and_inputs():
    with pytest.raises(TypeError, match="predict_reduced"):
        GranularSystem(object())
    sys = GranularSystem(LinearStandIn(num_modes=M, history=C))
    with pytest.raises(ValueError, match="X must have shape"):
        sys.step(np.zeros((2, 5)), np.zeros((2, 1)))
    with pytest.raises(ValueError, match="jacobian_method"):
        GranularSystem(LinearStandIn(num_modes=M, history=C), jacobian_method="fd")


def test_ilqr_through_granular_system_reaches_goal_and_matches_reference():
    from gran_ddp.costs import CostWeights, build_cost
    from gran_ddp.ilqr import ILQROptions, solve
    from gran_ddp.ilqr_reference import solve_reference

    model = MLPStandIn(num_modes=M, history=C, accel_scale=50.0)
    sys = GranularSystem(model)
    L = sys.layout
    X0, _ = _states(L, 1, seed=3)
    x0 = X0[0]
    x0[[L.box_x_index(j) for j in range(L.num_frames)]] = 0.5  # box at rest
    U_probe = np.sin(np.linspace(0, 3, 12))[:, None] * 10.0
    X_goal = sys.rollout(x0, U_probe)[-1]  # a reachable target
    cost, _ = build_cost(L, CostWeights(particle_terminal=1e4, control=1e-4,
                                        box_velocity_terminal=0.0), X_goal, sys.dt)
    o = ILQROptions(max_iterations=30, u_lower=-20.0, u_upper=20.0)
    res = solve(sys, cost, x0, np.zeros((12, 1)), o)
    assert np.all(np.diff(res.cost_history) <= 0.0)
    assert res.cost < 0.1 * res.cost_history[0]
    sl = L.reduced_slice(-1)
    err0 = np.linalg.norm(sys.rollout(x0, np.zeros((12, 1)))[-1, sl] - X_goal[sl])
    assert np.linalg.norm(res.X[-1, sl] - X_goal[sl]) < 0.1 * err0
    ref = solve_reference(sys, cost, x0, np.zeros((12, 1)), o)
    np.testing.assert_allclose(res.U, ref.U, atol=1e-9)
    np.testing.assert_allclose(res.K, ref.K, atol=1e-9)


def test_rollout_backends_numpy_and_torch_agree(tmp_path):
    """The NumPy forward path of a LearnedModel (opt-in; the default is torch) gives the
    torch fast path's steps, rollouts and line-search rollouts (float32 layers)."""
    from gran_model.model_io import load_model
    from tiny_model import make_tiny_model_dir

    model = load_model(make_tiny_model_dir(tmp_path / "m"))
    sys_np = GranularSystem(model, rollout_backend="numpy")
    sys_t = GranularSystem(model, rollout_backend="torch")
    assert sys_np.forward is not None and sys_t.forward is None
    assert GranularSystem(model).forward is None  # the default keeps the suite's numerics
    L = sys_np.layout
    rng = np.random.default_rng(0)
    z = np.repeat(1e-2 * rng.standard_normal((1, L.num_modes, 2)), L.num_frames, 0)
    x0 = L.stack(z, np.tile([0.5, 0.0], (L.num_frames, 1)))
    U = 3.0 * np.sin(np.linspace(0.0, 6.0, 30))[:, None]
    X_t = sys_t.rollout(x0, U)
    scale = np.abs(X_t - x0).max()
    np.testing.assert_allclose(sys_np.rollout(x0, U), X_t, rtol=0, atol=1e-4 * scale)
    np.testing.assert_allclose(sys_np.step(X_t[:-1], U), sys_t.step(X_t[:-1], U), rtol=0,
                               atol=1e-4 * scale)
    k = np.full((30, 1), 0.5)
    K = 1e-2 * rng.standard_normal((30, 1, L.n))
    out_np = sys_np.rollout_policy(X_t, U, k, K, np.array([1.0, 0.0]), -2.0, 2.0)
    out_t = sys_t.rollout_policy(X_t, U, k, K, np.array([1.0, 0.0]), -2.0, 2.0)
    np.testing.assert_allclose(out_np[0], out_t[0], rtol=0, atol=1e-4 * scale)
    np.testing.assert_allclose(out_np[1], out_t[1], rtol=0, atol=1e-4)
    assert GranularSystem(model, fast=False).forward is None  # the reference baseline
    with pytest.raises(ValueError, match="rollout_backend must be"):
        GranularSystem(model, rollout_backend="jax")
    with pytest.raises(ValueError, match="numpy_path"):
        GranularSystem(LinearStandIn(num_modes=M, history=C), rollout_backend="numpy")
