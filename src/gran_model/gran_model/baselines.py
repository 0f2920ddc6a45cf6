"""Baselines of the reduced dynamics, with the GNN's predictor interface.

Both map (z_hist [B, C+1, m, 2], box_hist [B, C+1, 2], u [B]) to z_next [B, m, 2] (numpy):

* ConstantVelocity: z_{k+1} = 2 z_k - z_{k-1} (zero acceleration label).
* LinearDynamics: the acceleration label a = z_{k+1} - 2 z_k + z_{k-1} as an affine function
  of the same inputs as the GNN (flattened reduced history, box history, u), fitted by ridge
  regression in closed form on standardised features (the intercept is not penalised):

      Theta = (Phi^T Phi + lambda S I)^{-1} Phi^T Y,   S = number of samples,

  with Phi the centred, standardised features and Y the centred labels. With lambda -> 0
  and noise-free data of a linear system it recovers that system exactly.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from gran_model.data import Windows

LINEAR_FORMAT = "gran_model.linear_baseline/1"


class ConstantVelocity:
    """z_{k+1} = 2 z_k - z_{k-1}."""

    name = "constant_velocity"

    def predict_reduced(self, z_hist: np.ndarray, box_hist: np.ndarray, u: np.ndarray,
                        box_particles: Any = None) -> np.ndarray:
        z_hist = np.asarray(z_hist, dtype=np.float64)
        return 2.0 * z_hist[:, -1] - z_hist[:, -2]


def linear_features(z_hist: np.ndarray, box_hist: np.ndarray, u: np.ndarray) -> np.ndarray:
    """[B, (C+1) 2 m + (C+1) 2 + 1] = [flatten z_hist, flatten box_hist, u]."""
    B = z_hist.shape[0]
    return np.concatenate([np.asarray(z_hist).reshape(B, -1), np.asarray(box_hist).reshape(B, -1),
                           np.asarray(u).reshape(B, 1)], axis=1)


class LinearDynamics:
    """Ridge-regression linear model of the reduced acceleration (module docstring).

    Attributes:
        coef: [D, 2m] weights on standardised features.
        feat_mean, feat_std: [D] feature standardisation.
        target_mean: [2m] label mean (intercept).
        history, num_modes: C and m.
        ridge: lambda used.
    """

    name = "linear"

    def __init__(self, coef: np.ndarray, feat_mean: np.ndarray, feat_std: np.ndarray,
                 target_mean: np.ndarray, history: int, num_modes: int, ridge: float) -> None:
        self.coef = np.asarray(coef, dtype=np.float64)
        self.feat_mean = np.asarray(feat_mean, dtype=np.float64)
        self.feat_std = np.asarray(feat_std, dtype=np.float64)
        self.target_mean = np.asarray(target_mean, dtype=np.float64)
        self.history = int(history)
        self.num_modes = int(num_modes)
        self.ridge = float(ridge)
        D = (self.history + 1) * (2 * self.num_modes + 2) + 1
        if self.coef.shape != (D, 2 * self.num_modes):
            raise ValueError(f"linear baseline coef must be [{D}, {2 * self.num_modes}], "
                             f"got {self.coef.shape}")

    @classmethod
    def fit(cls, windows: Windows, ridge: float = 1e-6) -> LinearDynamics:
        """Fit on training windows (closed form). ridge: lambda >= 0 (dimensionless)."""
        if ridge < 0:
            raise ValueError(f"ridge must be >= 0, got {ridge}")
        if len(windows) == 0:
            raise ValueError("LinearDynamics.fit needs at least one window")
        z = windows.z_hist
        C, m = z.shape[1] - 1, z.shape[2]
        phi = linear_features(z, windows.box_hist, windows.u)
        y = (windows.z_next - 2.0 * z[:, -1] + z[:, -2]).reshape(len(windows), -1)
        mu, sd = phi.mean(0), phi.std(0)
        sd = np.where(sd < 1e-12, 1.0, sd)
        P = (phi - mu) / sd
        ym = y.mean(0)
        G = P.T @ P + ridge * len(windows) * np.eye(P.shape[1])
        rhs = P.T @ (y - ym)
        try:
            coef = np.linalg.solve(G, rhs)
        except np.linalg.LinAlgError:
            coef = np.linalg.lstsq(G, rhs, rcond=None)[0]
        return cls(coef, mu, sd, ym, C, m, ridge)

    def acceleration(self, z_hist: np.ndarray, box_hist: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Predicted label a [B, m, 2]."""
        z_hist = np.asarray(z_hist, dtype=np.float64)
        phi = linear_features(z_hist, np.asarray(box_hist, dtype=np.float64),
                              np.asarray(u, dtype=np.float64))
        a = ((phi - self.feat_mean) / self.feat_std) @ self.coef + self.target_mean
        return a.reshape(z_hist.shape[0], self.num_modes, 2)

    def predict_reduced(self, z_hist: np.ndarray, box_hist: np.ndarray, u: np.ndarray,
                        box_particles: Any = None) -> np.ndarray:
        z_hist = np.asarray(z_hist, dtype=np.float64)
        if z_hist.shape[1:] != (self.history + 1, self.num_modes, 2):
            raise ValueError(f"z_hist must be [B, {self.history + 1}, {self.num_modes}, 2], "
                             f"got {z_hist.shape}")
        return 2.0 * z_hist[:, -1] - z_hist[:, -2] + self.acceleration(z_hist, box_hist, u)

    def raw_affine(self) -> tuple[np.ndarray, np.ndarray]:
        """(G [2m, D], c [2m]) with a = G phi + c in unstandardised features phi."""
        G = (self.coef / self.feat_std[:, None]).T
        c = self.target_mean - G @ self.feat_mean
        return G, c

    def save(self, path: str | Path) -> None:
        np.savez(Path(path), format=np.array(LINEAR_FORMAT), coef=self.coef,
                 feat_mean=self.feat_mean, feat_std=self.feat_std, target_mean=self.target_mean,
                 history=np.array(self.history), num_modes=np.array(self.num_modes),
                 ridge=np.array(self.ridge))

    @classmethod
    def load(cls, path: str | Path) -> LinearDynamics:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"linear baseline {path} does not exist")
        with np.load(path, allow_pickle=False) as d:
            if "format" not in d or str(d["format"]) != LINEAR_FORMAT:
                raise ValueError(f"{path}: not a {LINEAR_FORMAT} file")
            return cls(d["coef"], d["feat_mean"], d["feat_std"], d["target_mean"],
                       int(d["history"]), int(d["num_modes"]), float(d["ridge"]))
