"""Distances between particle clouds (pure numpy / scipy, no ROS).

All clouds are arrays of points [n, d] (d = 2 for the planar scene) in metres. Definitions:

- RMSE with correspondence (the paper's Table I, particles matched by index):
  ``rmse(a, b) = sqrt( (1/n) sum_i ||a_i - b_i||^2 )`` [m], where ||.|| is the Euclidean norm
  over the d coordinates. ``mse = rmse^2`` [m^2] (Table I's column headers say "MSE" while
  its caption says "RMSE"; we report both). The per-coordinate variant
  ``rmse_per_coordinate(a, b)[j] = sqrt( (1/n) sum_i (a_ij - b_ij)^2 )`` satisfies
  ``sum_j rmse_per_coordinate[j]^2 = rmse^2``.
- Chamfer distance (no correspondence, any sizes n_a, n_b >= 1), symmetric mean of plain
  nearest-neighbour distances, in metres:
  ``chamfer(a, b) = 1/2 [ (1/n_a) sum_i min_j ||a_i - b_j||
  + (1/n_b) sum_j min_i ||b_j - a_i|| ]``.
  With ``squared=True`` the distances are squared ([m^2]). The 1/2 keeps it in the units and
  scale of the RMSE: for clouds shifted far less than their spacing both equal the shift.
- Earth mover's distance between equal-size clouds with uniform weights 1/n (exact: the
  optimal transport plan between two uniform discrete measures of the same size is a
  permutation, Birkhoff-von Neumann), solved with the Hungarian algorithm
  (scipy.optimize.linear_sum_assignment):
  ``emd(a, b, p) = ( min_sigma (1/n) sum_i ||a_i - b_sigma(i)||^p )^(1/p)`` [m]
  (p = 1: the Wasserstein-1 distance, default; p = 2: Wasserstein-2).
"""
from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist

__all__ = ["chamfer", "emd", "emd_matching", "mse", "rmse", "rmse_per_coordinate"]


def _cloud(x: np.ndarray, name: str) -> np.ndarray:
    arr = np.asarray(x, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[0] < 1 or arr.shape[1] < 1:
        raise ValueError(f"{name} must be a cloud of shape [n >= 1, d >= 1], got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or infinite coordinates")
    return arr


def _pair(a: np.ndarray, b: np.ndarray, same_size: bool) -> tuple[np.ndarray, np.ndarray]:
    a, b = _cloud(a, "a"), _cloud(b, "b")
    if a.shape[1] != b.shape[1]:
        raise ValueError(f"clouds differ in dimension: a {a.shape}, b {b.shape}")
    if same_size and a.shape[0] != b.shape[0]:
        raise ValueError(f"clouds must have the same number of points (correspondence by index "
                         f"or equal-weight matching): a has {a.shape[0]}, b has {b.shape[0]}")
    return a, b


def mse(a: np.ndarray, b: np.ndarray) -> float:
    """(1/n) sum_i ||a_i - b_i||^2 [m^2] for clouds a, b [n, d] matched by index."""
    a, b = _pair(a, b, same_size=True)
    return float(np.mean(np.sum((a - b) ** 2, axis=1)))


def rmse(a: np.ndarray, b: np.ndarray) -> float:
    """sqrt((1/n) sum_i ||a_i - b_i||^2) [m] for clouds a, b [n, d] matched by index."""
    return float(np.sqrt(mse(a, b)))


def rmse_per_coordinate(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """[d] sqrt((1/n) sum_i (a_ij - b_ij)^2) [m] for each coordinate j (x, y, ...)."""
    a, b = _pair(a, b, same_size=True)
    return np.sqrt(np.mean((a - b) ** 2, axis=0))


def chamfer(a: np.ndarray, b: np.ndarray, squared: bool = False) -> float:
    """Symmetric Chamfer distance (see module docstring) between a [n_a, d] and b [n_b, d].

    Returns metres (squared=False) or m^2 (squared=True).
    """
    a, b = _pair(a, b, same_size=False)
    d_ab, _ = cKDTree(b).query(a, k=1)
    d_ba, _ = cKDTree(a).query(b, k=1)
    if squared:
        d_ab, d_ba = d_ab ** 2, d_ba ** 2
    return float(0.5 * (np.mean(d_ab) + np.mean(d_ba)))


def emd_matching(a: np.ndarray, b: np.ndarray, p: float = 1.0) -> np.ndarray:
    """Optimal permutation sigma [n] (a_i is transported to b_sigma(i)) for cost ||.||^p."""
    a, b = _pair(a, b, same_size=True)
    if not (np.isfinite(p) and p >= 1.0):
        raise ValueError(f"p must be a finite number >= 1, got {p}")
    cost = cdist(a, b) ** p
    rows, cols = linear_sum_assignment(cost)
    sigma = np.empty(a.shape[0], dtype=np.int64)
    sigma[rows] = cols
    return sigma


def emd(a: np.ndarray, b: np.ndarray, p: float = 1.0) -> float:
    """Earth mover's distance (Wasserstein-p, uniform weights) between a, b [n, d] [m]."""
    sigma = emd_matching(a, b, p)
    a, b = _pair(a, b, same_size=True)
    d = np.linalg.norm(a - b[sigma], axis=1)
    return float(np.mean(d ** p) ** (1.0 / p))
