"""Measurements on particle clouds (box frame, [n, 2] in m) used by validation tests.

- `surface_heights`: free-surface height per x bin (a high quantile of y in the bin).
- `surface_angle`: least-squares slope of the surface over an x window, in degrees
  (positive = surface rises with x).
- `runout`: front position of a column collapse, measured from a back wall.
- `vertical_stress_profile`: mean s_yy per depth bin.
"""

from __future__ import annotations

import math

import numpy as np


def surface_heights(pos: np.ndarray, x_edges: np.ndarray, q: float = 0.98,
                    min_count: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Surface height per bin: (x centres [k], heights [k]) with NaN for sparse bins [m].

    pos: [n, 2] positions [m]; x_edges: [k+1] bin edges [m]; q: quantile of y taken as the
    surface (0.98 ignores single saltating particles).
    """
    pos = np.asarray(pos, dtype=np.float64)
    centres = 0.5 * (x_edges[1:] + x_edges[:-1])
    heights = np.full(centres.shape, np.nan)
    idx = np.digitize(pos[:, 0], x_edges) - 1
    for k in range(centres.size):
        y = pos[idx == k, 1]
        if y.size >= min_count:
            heights[k] = np.quantile(y, q)
    return centres, heights


def surface_angle(pos: np.ndarray, x_lo: float, x_hi: float, bin_width: float,
                  q: float = 0.98) -> float:
    """Slope angle [deg] of the free surface between x_lo and x_hi (least-squares line)."""
    n_bins = max(2, int(round((x_hi - x_lo) / bin_width)))
    edges = np.linspace(x_lo, x_hi, n_bins + 1)
    xc, h = surface_heights(pos, edges, q=q)
    ok = np.isfinite(h)
    if ok.sum() < 2:
        raise ValueError(f"fewer than 2 populated bins between x = {x_lo} and {x_hi}")
    slope = np.polyfit(xc[ok], h[ok], 1)[0]
    return math.degrees(math.atan(slope))


def runout(pos: np.ndarray, back_wall_x: float, q: float = 0.995) -> float:
    """Distance [m] from the back wall (at x = back_wall_x, material at larger x) to the
    front, taken as the q-quantile of x (ignores a few separated grains)."""
    return float(np.quantile(np.asarray(pos)[:, 0], q) - back_wall_x)


def vertical_stress_profile(pos: np.ndarray, stress: np.ndarray, surface: float,
                            edges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean vertical stress per depth bin: (depth centres [k] [m], mean s_yy [k] [Pa]).

    pos [n, 2]; stress [n, 3] (s_xx, s_yy, s_xy); depth = surface - y; edges [k+1] [m].
    """
    depth = surface - np.asarray(pos)[:, 1]
    idx = np.digitize(depth, edges) - 1
    centres = 0.5 * (edges[1:] + edges[:-1])
    mean = np.array([stress[idx == k, 1].mean() if np.any(idx == k) else np.nan
                     for k in range(centres.size)])
    return centres, mean
