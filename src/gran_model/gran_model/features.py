"""Normalisation statistics of the GNN inputs and targets, computed on training windows.

Reduced coordinates z have very different scales per mode (the leading modes span metres
times sqrt(n), the trailing ones millimetres), so every quantity of the reduced particles is
normalised per mode and per axis ([m, 2] statistics):

* position   z_k                                 (node position, also used for edges)
* velocity   z_k - z_{k-1}                       (per frame, dt absorbed as in the paper)
* accel      z_{k+1} - 2 z_k + z_{k-1}           (the label, paper section GNN Training)

Box particles (box frame) are normalised with their own per-axis mean and std. Global
features (world box position, velocity (b_k - b_{k-1}) / dt, acceleration
(b_k - 2 b_{k-1} + b_{k-2}) / dt^2, commanded acceleration u) are normalised per component.
A standard deviation below STD_FLOOR (e.g. the constant box y) is replaced by 1.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from gran_model.data import Windows

STD_FLOOR = 1e-9  # below this a component is treated as constant (std := 1)

_FIELDS = (
    "pos_mean", "pos_std", "vel_mean", "vel_std", "acc_mean", "acc_std",
    "bp_mean", "bp_std", "glob_mean", "glob_std",
)


def _std(x: np.ndarray, axis: Any) -> np.ndarray:
    s = np.std(x, axis=axis)
    return np.where(s < STD_FLOOR, 1.0, s)


@dataclass
class NormStats:
    """Normalisation statistics (all float64 numpy arrays).

    Attributes:
        pos_mean, pos_std: [m, 2] reduced positions (m).
        vel_mean, vel_std: [m, 2] per-frame reduced displacements (m / frame).
        acc_mean, acc_std: [m, 2] acceleration labels (m / frame^2).
        bp_mean, bp_std: [2] box particle positions (box frame, m).
        glob_mean, glob_std: [7] global features [bx, by, vx, vy, ax, ay, u]
            (m, m/s, m/s^2, m/s^2).
    """

    pos_mean: np.ndarray
    pos_std: np.ndarray
    vel_mean: np.ndarray
    vel_std: np.ndarray
    acc_mean: np.ndarray
    acc_std: np.ndarray
    bp_mean: np.ndarray
    bp_std: np.ndarray
    glob_mean: np.ndarray
    glob_std: np.ndarray

    @property
    def num_modes(self) -> int:
        return int(self.pos_mean.shape[0])

    def to_dict(self) -> dict[str, list]:
        return {k: np.asarray(getattr(self, k)).tolist() for k in _FIELDS}

    @classmethod
    def from_dict(cls, data: dict[str, Any], num_modes: int | None = None) -> NormStats:
        missing = [k for k in _FIELDS if k not in data]
        if missing:
            raise ValueError(f"normalisation stats lack keys {missing}")
        stats = cls(**{k: np.asarray(data[k], dtype=np.float64) for k in _FIELDS})
        m = stats.num_modes if num_modes is None else int(num_modes)
        expected = {"pos_mean": (m, 2), "pos_std": (m, 2), "vel_mean": (m, 2),
                    "vel_std": (m, 2), "acc_mean": (m, 2), "acc_std": (m, 2),
                    "bp_mean": (2,), "bp_std": (2,), "glob_mean": (7,), "glob_std": (7,)}
        for k, shape in expected.items():
            if getattr(stats, k).shape != shape:
                raise ValueError(
                    f"normalisation stat {k} must have shape {shape}, got "
                    f"{getattr(stats, k).shape}"
                )
        return stats


def global_features(box_hist: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
    """Unnormalised global features.

    Args:
        box_hist: [..., C+1, 2] box positions (world, m), oldest first.
        u: [...] commanded box x acceleration of the step being predicted (m/s^2).
        dt: frame period (s).

    Returns:
        [..., 7] = [b_k (2), (b_k - b_{k-1}) / dt (2), (b_k - 2 b_{k-1} + b_{k-2}) / dt^2 (2), u].
    """
    b = box_hist
    vel = (b[..., -1, :] - b[..., -2, :]) / dt
    acc = (b[..., -1, :] - 2.0 * b[..., -2, :] + b[..., -3, :]) / dt**2
    return np.concatenate([b[..., -1, :], vel, acc, np.asarray(u)[..., None]], axis=-1)


def compute_stats(windows: Windows, box_particles: Sequence[np.ndarray], dt: float) -> NormStats:
    """Statistics over training windows and the box particles of the training episodes."""
    if len(windows) == 0:
        raise ValueError("compute_stats needs at least one window")
    z = windows.z_hist
    pos = z[:, -1]  # [S, m, 2]
    vel = np.diff(z, axis=1).reshape(-1, z.shape[2], 2)
    acc = windows.z_next - 2.0 * z[:, -1] + z[:, -2]
    bp = np.concatenate([np.asarray(b, dtype=np.float64) for b in box_particles])
    glob = global_features(windows.box_hist, windows.u, dt)
    return NormStats(
        pos_mean=pos.mean(0), pos_std=_std(pos, 0),
        vel_mean=vel.mean(0), vel_std=_std(vel, 0),
        acc_mean=acc.mean(0), acc_std=_std(acc, 0),
        bp_mean=bp.mean(0), bp_std=_std(bp, 0),
        glob_mean=glob.mean(0), glob_std=_std(glob, 0),
    )
