"""Shared fixtures: tiny synthetic episodes and a small untrained model (CPU, 1 thread)."""

from __future__ import annotations

import pytest
import torch

from gran_model.data import make_windows, reduce_episode
from gran_model.features import compute_stats
from gran_model.gnn import GNS, GNSConfig
from gran_model.pca import fit_pca
from gran_model.synthetic import make_synthetic_episodes
from gran_model.transition import LearnedModel

torch.set_num_threads(1)


@pytest.fixture(scope="session")
def episodes():
    """8 episodes, 40 particles, 3 hidden modes (rank 2*3+1 = 7 around the mean), 30 frames."""
    return make_synthetic_episodes(num_episodes=8, num_particles=40, hidden_modes=3,
                                   frames=30, seed=1)


def _reduced(episodes):
    """PCA (4 modes) of the first 6 episodes, their reduced episodes (6 box particles), the
    windows (history 5) and the feature statistics."""
    pca = fit_pca([e.positions for e in episodes[:6]], num_modes=4)
    red = [reduce_episode(e, pca, 6) for e in episodes[:6]]
    windows = make_windows(red, 5)
    stats = compute_stats(windows, [r.box_particles for r in red], 1 / 60)
    return pca, red, windows, stats


@pytest.fixture(scope="session")
def small_model(episodes):
    """Untrained float64 model: m = 4 modes, C = 5, 6 box particles, latent 16."""
    pca, red, _, stats = _reduced(episodes)
    torch.manual_seed(0)
    cfg = GNSConfig(num_modes=4, history=5, num_box_particles=6, latent=16, mlp_hidden=16,
                    mlp_layers=2, mp_steps=2, type_embedding=4)
    model = LearnedModel(GNS(cfg, stats), pca, red[0].box_particles).double()
    model.eval()
    return model, red


@pytest.fixture(scope="session")
def make_small_model(episodes):
    """Factory of untrained float64 models on the synthetic episodes, with dataset states.

    ``make_small_model(seed=1, states=7, layernorm_noise=False, **overrides)`` returns
    (model, X [states, n] stacked dataset states, u [states] controls + 0.3 m/s^2). The
    architecture is m = 4, C = 5, 6 box particles, latent 16, hidden 12, type embedding 4;
    ``overrides`` replace GNSConfig fields. ``layernorm_noise`` draws the LayerNorm gains
    from U(0.5, 1.5) and the shifts from N(0, 0.5), so that an equivalence test also sees
    non-identity normalisations.
    """
    import numpy as np

    pca, red, w, stats = _reduced(episodes)

    def make(seed: int = 1, states: int = 7, layernorm_noise: bool = False, **overrides):
        torch.manual_seed(seed)
        config = GNSConfig(**{**dict(num_modes=4, history=5, num_box_particles=6, latent=16,
                                     mlp_hidden=12, type_embedding=4), **overrides})
        model = LearnedModel(GNS(config, stats), pca, red[0].box_particles).double().eval()
        if layernorm_noise:
            with torch.no_grad():
                for mod in model.gns.modules():
                    if isinstance(mod, torch.nn.LayerNorm):
                        mod.weight.uniform_(0.5, 1.5)
                        mod.bias.normal_(0.0, 0.5)
        sel = np.linspace(0, len(w) - 1, states).astype(int)
        X = model.transition.stack(torch.tensor(w.z_hist[sel]), torch.tensor(w.box_hist[sel]))
        return model, X.numpy(), w.u[sel] + 0.3
    return make
