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


@pytest.fixture(scope="session")
def small_model(episodes):
    """Untrained float64 model: m = 4 modes, C = 5, 6 box particles, latent 16."""
    pca = fit_pca([e.positions for e in episodes[:6]], num_modes=4)
    red = [reduce_episode(e, pca, 6) for e in episodes[:6]]
    stats = compute_stats(make_windows(red, 5), [r.box_particles for r in red], 1 / 60)
    torch.manual_seed(0)
    cfg = GNSConfig(num_modes=4, history=5, num_box_particles=6, latent=16, mlp_hidden=16,
                    mlp_layers=2, mp_steps=2, type_embedding=4)
    model = LearnedModel(GNS(cfg, stats), pca, red[0].box_particles).double()
    model.eval()
    return model, red
