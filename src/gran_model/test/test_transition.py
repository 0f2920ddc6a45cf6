"""Stacked-state transition and its Jacobians (checked against finite differences)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from gran_model.data import make_windows
from gran_model.gnn import GNSConfig


def _states(model, red, count=5):
    w = make_windows(red, model.history)
    sel = np.linspace(0, len(w) - 1, count).astype(int)
    X = model.transition.stack(torch.tensor(w.z_hist[sel]), torch.tensor(w.box_hist[sel]))
    u = torch.tensor(w.u[sel])[:, None] + 0.5  # non-zero commands
    return X, u, w, sel


def test_step_shapes_structure_and_box_kinematics(small_model):
    model, red = small_model
    X, u, w, sel = _states(model, red)
    n = model.state_dim
    assert n == (5 + 1) * (2 * 4 + 2) == X.shape[1]
    Xn = model.step(X, u)
    assert Xn.shape == X.shape
    blk = 2 * model.num_modes + 2
    torch.testing.assert_close(Xn[:, : 5 * blk], X[:, blk:], rtol=0, atol=0)  # shift
    z_next = model.predict_reduced(torch.tensor(w.z_hist[sel]), torch.tensor(w.box_hist[sel]),
                                   u[:, 0])
    torch.testing.assert_close(Xn[:, 5 * blk: 5 * blk + 8], z_next.reshape(5, -1))
    b, b_prev = X[:, -2:], X[:, -2 - blk: -blk]
    expected = 2 * b - b_prev
    expected[:, 0] += u[:, 0] * model.dt**2  # b_{k+1} = 2 b_k - b_{k-1} + [u dt^2, 0]
    torch.testing.assert_close(Xn[:, -2:], expected, rtol=0, atol=1e-15)
    with pytest.raises(ValueError, match="X must be"):
        model.step(X[:, :-1], u)
    with pytest.raises(ValueError, match="u must be"):
        model.step(X, torch.zeros(3, 1))


def _fd_jacobians(model, X, u, eps):
    n = X.shape[1]
    with torch.no_grad():
        A_fd = torch.zeros(X.shape[0], n, n, dtype=X.dtype)
        for j in range(n):
            d = torch.zeros_like(X)
            d[:, j] = eps
            A_fd[:, :, j] = (model.step(X + d, u) - model.step(X - d, u)) / (2 * eps)
        B_fd = (model.step(X, u + eps) - model.step(X, u - eps)) / (2 * eps)
    return A_fd, B_fd


def _smooth_copy(model):
    """The same model with SiLU activations (smooth, so finite differences are exact to
    O(eps^2))."""
    import dataclasses

    from gran_model.gnn import GNS
    from gran_model.transition import LearnedModel

    cfg = dataclasses.replace(model.config, activation="silu")
    torch.manual_seed(1)
    smooth = LearnedModel(GNS(cfg, model.gns.stats()), model.pca,
                          model.box_particles.numpy()).double()
    return smooth.eval()


@pytest.mark.parametrize("method", ["autograd", "vmap"])
def test_jacobians_match_central_finite_differences(small_model, method):
    relu_model, red = small_model
    model = _smooth_copy(relu_model)
    X, u, _, _ = _states(model, red, count=3)
    Xn, A, Bu = model.jacobians(X, u, method=method)
    torch.testing.assert_close(Xn, model.step(X, u), rtol=0, atol=1e-13)
    # float64 central differences on a smooth (SiLU) model. The GNN normalises velocities
    # by per-mode stds of about 1e-5 m/frame here, so the step must be small against that:
    # eps = 1e-8 m (1e-3 in normalised units) keeps the truncation error ~ (1e-3)^2 of the
    # scale, and round-off is ~ 1e-16 |X| / eps ~ 1e-8: both below the 1e-6 relative
    # tolerance.
    A_fd, B_fd = _fd_jacobians(model, X, u, 1e-8)
    scale_a = A_fd.abs().max()
    assert (A - A_fd).abs().max() <= 1e-6 * scale_a
    assert (Bu[:, :, 0] - B_fd).abs().max() <= 1e-6 * max(B_fd.abs().max(), 1.0)
    # the GNN really depends on the state and on u (non-trivial rows)
    blk = 2 * model.num_modes + 2
    assert A[:, 5 * blk: 5 * blk + 8].abs().max() > 1e-3
    assert Bu[:, 5 * blk: 5 * blk + 8].abs().max() > 0
    assert Bu[0, -2, 0] == pytest.approx(model.dt**2)


def test_relu_jacobians_match_finite_differences_away_from_kinks(small_model):
    # with ReLU the model is piecewise linear: central differences are exact except where
    # the +-eps step crosses a kink of one of the ~10^3 hidden units (probability ~1e-3 per
    # unit and entry at eps = 1e-8 m); require 99% of the entries to agree to 1e-6 of the
    # scale and all of them to 1e-2 (a crossing changes an entry by a fraction of a slope).
    model, red = small_model
    X, u, _, _ = _states(model, red, count=3)
    _, A, Bu = model.jacobians(X, u)
    A_fd, B_fd = _fd_jacobians(model, X, u, 1e-8)
    err = (A - A_fd).abs() / A_fd.abs().max()
    assert (err <= 1e-6).float().mean() >= 0.99
    assert err.max() <= 1e-2
    _, A_v, Bu_v = model.jacobians(X, u, method="vmap")
    torch.testing.assert_close(A_v, A, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(Bu_v, Bu, rtol=1e-10, atol=1e-12)
    with pytest.raises(ValueError, match="jacobian method"):
        model.jacobians(X, u, method="fd")


def test_gnn_is_equivariant_to_box_particle_order(small_model):
    model, red = small_model
    w = make_windows(red, model.history)
    args = (torch.tensor(w.z_hist[:4]), torch.tensor(w.box_hist[:4]), torch.tensor(w.u[:4]))
    bp = model.box_particles
    perm = torch.randperm(bp.shape[0], generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(model.predict_reduced(*args, bp[perm]),
                               model.predict_reduced(*args, bp), rtol=1e-12, atol=1e-14)
    # ... but does depend on where the box particles are (the box width)
    wider = bp * torch.tensor([1.2, 1.0], dtype=bp.dtype)
    assert (model.predict_reduced(*args, wider) - model.predict_reduced(*args, bp)).abs().max() > 0


def test_edge_mlp_split_first_layer_equals_concatenation():
    from gran_model.gnn import EdgeMLP

    torch.manual_seed(0)
    f = EdgeMLP(latent=5, hidden=7, layers=2).double()
    v = torch.randn(2, 4, 5, dtype=torch.float64)
    recv, send = torch.tensor([0, 1, 2, 3, 0]), torch.tensor([1, 2, 3, 0, 2])
    e = torch.randn(2, 5, 5, dtype=torch.float64)
    W = torch.cat([f.lin_e.weight, f.lin_r.weight, f.lin_s.weight], dim=1)
    h = torch.cat([e, v[:, recv], v[:, send]], -1) @ W.T + f.lin_e.bias
    torch.testing.assert_close(f(e, v, recv, send), f.rest(h), rtol=1e-12, atol=1e-14)


def test_graph_edges_counts():
    from gran_model.gnn import graph_edges

    recv, send, inc = graph_edges(8, 8, box_box=False)
    assert recv.numel() == 16 * 15 - 8 * 7 == 184
    assert not torch.any((recv >= 8) & (send >= 8)) and not torch.any(recv == send)
    assert torch.equal(inc.sum(0), torch.ones(184))
    assert graph_edges(8, 8, box_box=True)[0].numel() == 16 * 15


def test_jacobians_batched_equals_single(small_model):
    model, red = small_model
    X, u, _, _ = _states(model, red, count=4)
    _, A, Bu = model.jacobians(X, u)
    _, A1, B1 = model.jacobians(X[2:3], u[2:3])
    torch.testing.assert_close(A[2:3], A1, rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(Bu[2:3], B1, rtol=1e-12, atol=1e-14)


def test_predict_reduced_is_differentiable_and_rollout_consistent(small_model):
    model, red = small_model
    ep = red[0]
    zh = torch.tensor(ep.z[None, :6], requires_grad=True)
    out = model.predict_reduced(zh, torch.tensor(ep.box[None, :6]), torch.tensor([1.0]))
    (g,) = torch.autograd.grad(out.sum(), zh)
    assert torch.isfinite(g).all() and g.abs().max() > 0
    # rollout along the recorded box path equals repeated stacked steps when the box
    # path satisfies b_{k+1} = 2 b_k - b_{k-1} + [u dt^2, 0] (true for the synthetic data)
    roll = model.rollout_reduced(ep.z[:6], ep.box, ep.accel)
    X0 = model.transition.stacked_state(ep.z[:6], ep.box[:6])
    Xs = model.transition.rollout(X0, ep.accel[5:])
    blk = 2 * model.num_modes + 2
    z_last = Xs[:, 5 * blk: 5 * blk + 8].reshape(-1, 4, 2).numpy()
    np.testing.assert_allclose(z_last, roll[5:], atol=1e-10)
    np.testing.assert_allclose(Xs[:, -2:].numpy(), ep.box[5:], atol=1e-12)


def test_config_validation():
    with pytest.raises(ValueError, match="mp_steps"):
        GNSConfig(mp_steps=-1)
    with pytest.raises(ValueError, match="unknown GNSConfig keys"):
        GNSConfig.from_dict({"latnet": 3})
