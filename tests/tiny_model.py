"""A tiny untrained model directory (synthetic PCA, random GNN) for node tests."""
from __future__ import annotations

from pathlib import Path


def make_tiny_model_dir(directory: Path, num_particles: int = 40, seed: int = 0) -> Path:
    """Write a model (m = 4 modes, C = 5, 6 box particles) for `num_particles` particles."""
    import torch

    from gran_model.data import make_windows, reduce_episode
    from gran_model.features import compute_stats
    from gran_model.gnn import GNS, GNSConfig
    from gran_model.model_io import save_model
    from gran_model.pca import fit_pca
    from gran_model.synthetic import make_synthetic_episodes
    from gran_model.transition import LearnedModel

    eps = make_synthetic_episodes(num_episodes=4, num_particles=num_particles, hidden_modes=3,
                                  frames=20, seed=seed)
    pca = fit_pca([e.positions for e in eps], num_modes=4)
    red = [reduce_episode(e, pca, 6) for e in eps]
    stats = compute_stats(make_windows(red, 5), [r.box_particles for r in red], 1 / 60)
    torch.manual_seed(seed)
    cfg = GNSConfig(num_modes=4, history=5, num_box_particles=6, latent=16, mlp_hidden=16,
                    mlp_layers=2, mp_steps=2, type_embedding=4)
    model = LearnedModel(GNS(cfg, stats), pca, red[0].box_particles)
    save_model(model, directory, extra={"note": "tiny untrained test model"})
    return directory


def synthetic_target(name: str = "synthetic", **extra):
    """A gran_ddp Target for the tiny model: the final frame of a synthetic episode (40
    particles, 3 hidden modes, 40 frames, seed 3) with its first 6 frames as the initial
    frames, box width 0.2 m; ``extra`` sets further Target fields, e.g.
    ``reference_accels=True`` for the episode's own commands after the initial frames."""
    from gran_ddp.targets import Target
    from gran_model.synthetic import make_synthetic_episodes
    ep = make_synthetic_episodes(num_episodes=1, num_particles=40, hidden_modes=3,
                                 frames=40, seed=3)[0]
    if extra.pop("reference_accels", False):
        extra["reference_accels"] = ep.accel[5:]
    if extra.pop("initial_box_vel", False):
        extra["initial_box_vel"] = ep.box_vel[:6]
    return Target(name=name, positions=ep.positions[-1], initial_positions=ep.positions[:6],
                  initial_box=ep.box_pos[:6], box_width=0.2, **extra)
