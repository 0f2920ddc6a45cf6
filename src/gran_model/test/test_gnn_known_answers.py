"""Known-answer tests of the GNN's wiring: they fail on a broken feature, residual or
normalisation, which training would otherwise partly hide.

Each test sets some weights so that the exact output is known in closed form:
* processor MLPs that output exactly 0 must leave the model equal to one without message
  passing (the residual connections e += phi_e, v += phi_v);
* a decoder that outputs exactly 0 (or 1) must give z_{k+1} = 2 z_k - z_{k-1} + acc_mean
  (+ acc_std): the label de-normalisation;
* the node-encoder input, on the training windows, has zero mean and unit std in every
  position, velocity and global-feature column that varies (the input normalisation);
* a linear system is recovered exactly by the linear baseline (its own known answer), and a
  GNN trained on it shrinks the one-step error far below the constant-velocity one.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from torch import nn

from gran_model.baselines import ConstantVelocity, LinearDynamics
from gran_model.data import make_windows, reduce_episode
from gran_model.evaluation import one_step_batch
from gran_model.gnn import GNS
from gran_model.pca import fit_pca
from gran_model.synthetic import make_synthetic_episodes
from gran_model.training import TrainConfig, train


def _zero_mlp_output(seq: nn.Sequential) -> None:
    """Make an MLP (ending in Linear [+ LayerNorm]) output exactly zero."""
    last = seq[-1]
    with torch.no_grad():
        if isinstance(last, nn.LayerNorm):
            last.weight.zero_()
            last.bias.zero_()
        else:
            last.weight.zero_()
            last.bias.zero_()


def _inputs(model, red, k: int = 10):
    """Network inputs of frame k of the first two reduced episodes (float64 tensors)."""
    C = model.gns.config.history
    z = torch.tensor(np.stack([r.z[k - C:k + 1] for r in red[:2]]))
    b = torch.tensor(np.stack([r.box[k - C:k + 1] for r in red[:2]]))
    u = torch.tensor(np.array([r.accel[k] for r in red[:2]]))
    bp = torch.tensor(red[0].box_particles)
    return z, b, u, bp


def test_processor_residual_connections(small_model):
    """Zero processor MLPs => identical to a GNN with mp_steps = 0 (same encoders/decoder)."""
    _check_residual(*small_model)


def _check_residual(model, red) -> None:
    gns = copy.deepcopy(model.gns)
    for block in gns.processor:
        _zero_mlp_output(block.edge_mlp.rest)
        _zero_mlp_output(block.node_mlp)
    cfg0 = type(gns.config)(**{**gns.config.to_dict(), "mp_steps": 0})
    gns0 = GNS(cfg0, gns.stats()).double()
    missing, unexpected = gns0.load_state_dict(gns.state_dict(), strict=False)
    assert not missing and all(k.startswith("processor.") for k in unexpected)
    z, b, u, bp = _inputs(model, red)
    with torch.no_grad():
        out = gns(z, b, u, bp)
        out0 = gns0(z, b, u, bp)
        full = model.gns(z, b, u, bp)
    err = (out - out0).abs().max().item()
    assert err < 1e-12, f"zeroed processor changed the output by {err:.3e}: residual broken?"
    # and the untouched processor does change it (the test can tell the two apart)
    assert (full - out0).abs().max().item() > 1e-6


@pytest.mark.parametrize("bias", [0.0, 1.0])
def test_label_denormalisation(small_model, bias):
    """Decoder output == bias => z_{k+1} = 2 z_k - z_{k-1} + acc_mean + bias acc_std."""
    _check_denormalisation(*small_model, bias)


def _check_denormalisation(model, red, bias: float) -> None:
    gns = copy.deepcopy(model.gns)
    last = gns.decoder[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.fill_(bias)
    z, b, u, bp = _inputs(model, red)
    with torch.no_grad():
        out = gns(z, b, u, bp)
    expected = 2 * z[:, -1] - z[:, -2] + gns.acc_mean + bias * gns.acc_std
    err = (out - expected).abs().max().item()
    assert err < 1e-12, f"output differs from 2z_k - z_k-1 + mean + {bias} std by {err:.3e}"
    # acc_mean and acc_std are not trivial for these episodes, so dropping either is seen
    assert gns.acc_mean.abs().max().item() > 1e-9
    assert (gns.acc_std - 1).abs().max().item() > 1e-3


def test_node_features_are_normalised(small_model):
    """On the training windows, every varying position/velocity/global column of the
    node-encoder input has mean 0 and std 1 (tolerance 1e-4: the statistics are stored as
    float32 buffers; a missing normalisation is off by orders of magnitude)."""
    _check_normalisation(*small_model)


def _check_normalisation(model, red) -> None:
    gns = model.gns
    C, m = gns.config.history, gns.config.num_modes
    w = make_windows(red, C)
    captured = []
    handle = gns.node_encoder.register_forward_hook(
        lambda mod, inp, out: captured.append(inp[0].detach()))
    try:
        with torch.no_grad():
            gns(torch.tensor(w.z_hist), torch.tensor(w.box_hist), torch.tensor(w.u),
                torch.tensor(red[0].box_particles))
    finally:
        handle.remove()
    feat = captured[0][:, :m]  # [S, m, F] reduced-particle nodes
    # columns: 2 position, 2 C velocity, 7 global, then the type embedding
    cols = feat[..., : 2 + 2 * C + 7]
    mean = cols.mean(0)
    std = cols.std(0, unbiased=False)
    varying = cols.std(0) > 1e-9
    assert varying[:, : 2 + 2 * C].all(), "positions and velocities of every mode must vary"
    # positions and the global features are normalised on exactly these windows; the
    # velocity statistics pool all C lags, so each lag is only close to (0, 1)
    pos_err = (mean[:, :2].abs().max().item(), (std[:, :2] - 1).abs().max().item())
    assert max(pos_err) < 1e-4, f"position features not standardised: {pos_err}"
    glob = cols[:, 0, 2 + 2 * C:]
    gvary = glob.std(0) > 1e-9
    g_err = (glob.mean(0)[gvary].abs().max().item(),
             (glob.std(0, unbiased=False)[gvary] - 1).abs().max().item())
    assert max(g_err) < 1e-4, f"global features not standardised: {g_err}"
    vel = cols[..., 2: 2 + 2 * C]
    v_mean = vel.mean(0).abs().max().item()
    v_std = vel.std(0, unbiased=False)
    assert v_mean < 0.5 and 0.5 < v_std.min().item() and v_std.max().item() < 2.0, (
        f"velocity features not normalised: |mean| {v_mean:.3g}, std "
        f"{v_std.min().item():.3g}..{v_std.max().item():.3g} (expected ~0 and ~1)")


def _skip_node_residual(self, v, e, recv, send, incidence):
    e = e + self.edge_mlp(e, v, recv, send)
    agg = torch.einsum("ne,bel->bnl", incidence.to(e.dtype), e)
    return self.node_mlp(torch.cat([v, agg], dim=-1)), e


def _drop_acc_mean(self, z_hist, box_hist, u, box_particles):
    a = self.normalised_acceleration(z_hist, box_hist, u, box_particles) * self.acc_std
    return 2.0 * z_hist[:, -1] - z_hist[:, -2] + a


_normalised_acceleration = GNS.normalised_acceleration


def _unnormalised_velocity(self, z_hist, box_hist, u, box_particles):
    saved = self.vel_mean.clone(), self.vel_std.clone()
    self.vel_mean.zero_()
    self.vel_std.fill_(1.0)
    try:
        return _normalised_acceleration(self, z_hist, box_hist, u, box_particles)
    finally:
        self.vel_mean.copy_(saved[0])
        self.vel_std.copy_(saved[1])


@pytest.mark.parametrize("bug, target, check", [
    ("skipped node residual", "InteractionBlock.forward", "residual"),
    ("dropped acceleration mean", "GNS.forward", "denormalisation"),
    ("unnormalised velocity features", "GNS.normalised_acceleration", "normalisation"),
])
def test_the_checks_catch_wiring_bugs(small_model, monkeypatch, bug, target, check):
    """Mutation test of the checks above: each injected bug must make its check fail."""
    import gran_model.gnn as gnn_module
    patch = {"residual": _skip_node_residual, "denormalisation": _drop_acc_mean,
             "normalisation": _unnormalised_velocity}[check]
    cls_name, attr = target.split(".")
    monkeypatch.setattr(getattr(gnn_module, cls_name), attr, patch)
    run = {"residual": lambda: _check_residual(*small_model),
           "denormalisation": lambda: _check_denormalisation(*small_model, 1.0),
           "normalisation": lambda: _check_normalisation(*small_model)}[check]
    with pytest.raises(AssertionError):
        run()


@pytest.fixture(scope="module")
def linear_system():
    """Noise-free episodes of a linear system (3 damped oscillator modes driven by u)."""
    return make_synthetic_episodes(num_episodes=10, num_particles=30, hidden_modes=3,
                                   frames=40, nonlinear=0.0, seed=4)


def test_linear_baseline_recovers_a_linear_system(linear_system):
    """Known answer: the system is linear in (z history, u), so the fit is exact."""
    pca = fit_pca([e.positions for e in linear_system[:8]], num_modes=7)
    red = [reduce_episode(e, pca, 6) for e in linear_system]
    lin = LinearDynamics.fit(make_windows(red[:8], 5), ridge=0.0)
    held = make_windows(red[8:], 5)
    pred = lin.predict_reduced(held.z_hist, held.box_hist, held.u)
    label = held.z_next - 2 * held.z_hist[:, -1] + held.z_hist[:, -2]
    rel = np.abs(pred - held.z_next).max() / np.abs(label).max()
    assert rel < 1e-6, f"linear baseline one-step error {rel:.3e} of the label scale"


def test_gnn_learns_a_linear_system(linear_system, tmp_path):
    """A small GNN trained on the linear system: held-out one-step error well below
    constant velocity (the known answer is 0: the system is exactly representable).
    Measured 0.46 after 30 epochs (5 s); training hides some wiring bugs (unnormalised
    velocities gave 0.64, the others 0.39-0.48), which is why the white-box checks above
    exist; this one guards the training loop as a whole."""
    cfg = TrainConfig(num_modes=7, num_box_particles=6, latent=32, mlp_hidden=32, mp_steps=2,
                      type_embedding=4, batch_size=32, lr=3e-3, lr_final=3e-4,
                      val_fraction=0.2, noise_scale=0.0, threads=1, epochs=30)
    result = train(linear_system, cfg, tmp_path, progress=False,
                   dataset_info={"manifest_sha256": "linear"}, command_line="test")
    model = result.model
    val = [reduce_episode(e, model.pca, 6) for e in linear_system
           if e.episode_id in result.val_ids]
    err = {}
    for name, pred in (("gnn", model), ("cv", ConstantVelocity())):
        p = one_step_batch(pred, val, 5)
        err[name] = float(np.mean([np.abs(pp[6:] - ep.z[6:]).mean()
                                   for pp, ep in zip(p, val)]))
    ratio = err["gnn"] / err["cv"]
    assert ratio < 0.55, f"GNN one-step error {ratio:.3f} x constant velocity (want < 0.55)"
