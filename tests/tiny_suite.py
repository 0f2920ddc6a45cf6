"""A tiny data/suite/model set-up for planner-loop tests (on-policy loop, tuning sweeps).

120 particles, episodes of ``steps`` controlled steps, a base dataset of two simulated
design episodes ("small" design), a target suite made by the simulator from ``specs``
(gran_ddp.target_suite.MotionSpec), and a model trained two epochs on the base dataset
(4 modes, width 16, one message-passing step). Layout under ``root``: data/, suite/, model/.
"""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path


def make_tiny_suite(root: Path, specs: Sequence, steps: int) -> Path:
    """Write the set-up under ``root`` (see module docstring) and return ``root``."""
    from gran_ddp.target_suite import write_suite
    from gran_model.data import load_dataset
    from gran_model.training import TrainConfig, train
    from gran_sim.config import SimConfig
    from gran_sim.dataset import generate
    from gran_sim.design import get_design

    cfg = SimConfig().with_overrides(scene={"n_particles": 120}).replace(
        controlled_steps=steps)
    generate(root / "data", get_design("small")[:2], cfg, "small", batch_size=2,
             command="test")
    write_suite(root / "suite", cfg, list(specs), batch_size=2, min_rest=10)
    episodes, info = load_dataset(root / "data")
    train(episodes, TrainConfig(num_modes=4, num_box_particles=6, latent=16, mlp_hidden=16,
                                mp_steps=1, epochs=2, batch_size=32, threads=1),
          root / "model", dataset_info=info, progress=False)
    return root
