"""Run whole episodes in batches: accelerations in, numpy episode arrays out.

Layout (ARCHITECTURE.md): frames 0..F-1, command k = box x acceleration from frame k to
k+1 (accel [F-1]); frame 0 is the freshly spawned block.
"""

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from .config import SimConfig
from .solver import Simulator, wall_points


@dataclass
class EpisodeArrays:
    """One simulated episode.

    positions [F, n, 2] particle positions, box frame [m] (float64)
    box_pos [F, 2] box origin, world frame [m]; box_vel [F, 2] [m/s]
    accel [F-1] box x acceleration of each step [m/s^2]
    walls [n_b, 2] rigid box particles, box frame [m]; width inner box width [m]; seed
    """

    positions: np.ndarray
    box_pos: np.ndarray
    box_vel: np.ndarray
    accel: np.ndarray
    walls: np.ndarray
    width: float
    seed: int


def run_episodes(cfg: SimConfig, accels: np.ndarray, seeds: Sequence[int],
                 widths: Sequence[float] | None = None, arch: str | None = None,
                 batch_size: int = 16,
                 progress: Callable[[int, int], None] | None = None) -> list[EpisodeArrays]:
    """Simulate B episodes, batch_size at a time in one Simulator (one launch per stage).

    cfg: configuration; accels [B, F-1] [m/s^2]; seeds [B]; widths [B] [m] (default
    cfg.scene.box_width). The last batch is padded with copies of its first episode (whose
    results are dropped), so every batch reuses the same compiled kernels.
    progress(done, total) is called after each batch. Returns B EpisodeArrays in order.
    Raises SimulationError (naming the frame) on a blow-up.
    """
    acc = np.asarray(accels, dtype=np.float64)
    if acc.ndim != 2:
        raise ValueError(f"accels must have shape [B, F-1], got {acc.shape}")
    B, steps = acc.shape
    seeds = [int(s) for s in seeds]
    if len(seeds) != B:
        raise ValueError(f"got {len(seeds)} seeds for {B} episodes")
    w = np.full(B, cfg.scene.box_width) if widths is None else np.asarray(widths, float)
    if w.shape != (B,):
        raise ValueError(f"widths must have shape [{B}], got {w.shape}")
    if not np.all(np.isfinite(acc)):
        raise ValueError("accels contain non-finite values")
    nb = max(1, min(int(batch_size), B))
    sim = Simulator(cfg, arch=arch, batch=nb, widths=np.full(nb, w.max()))
    out: list[EpisodeArrays] = []
    for start in range(0, B, nb):
        idx = list(range(start, min(start + nb, B)))
        pad = idx + [idx[0]] * (nb - len(idx))
        sim.set_widths(w[pad])
        frames = [sim.reset([seeds[i] for i in pad])]
        for k in range(steps):
            frames.append(sim.step(acc[pad, k]))
        pos = np.stack([f.positions.reshape(nb, -1, 2) for f in frames], axis=1)
        bp = np.stack([f.box_pos.reshape(nb, 2) for f in frames], axis=1)
        bv = np.stack([f.box_vel.reshape(nb, 2) for f in frames], axis=1)
        for j, i in enumerate(idx):
            out.append(EpisodeArrays(positions=pos[j], box_pos=bp[j], box_vel=bv[j],
                                     accel=acc[i].copy(), walls=wall_points(cfg, float(w[i])),
                                     width=float(w[i]), seed=seeds[i]))
        if progress is not None:
            progress(len(out), B)
    return out
