"""Principal component analysis of particle clouds, exactly as in the paper (section PCA).

Data matrix (paper eq. PCA_data_matrix): one row of x-coordinates and one row of
y-coordinates per observed frame, one column per particle::

    X_d = [x_1; y_1; x_2; y_2; ...; x_{m_o}; y_{m_o}]   in R^{2 m_o x n_n}

with m_o the number of frames (all training episodes, all frames) and n_n the number of
(normal, i.e. sand) particles. Then

    mu = (1 / (2 m_o)) * sum_rows X_d                    in R^{n_n}  (x and y rows together)
    S  = (1 / m_o) (X_d - 1 mu)^T (X_d - 1 mu)           in R^{n_n x n_n}  (the paper's 1/m_o)
    W  = leading eigenvectors of S                       in R^{n_n x n_modes}
    z  = (q - mu) W  (for the x row and the y row)       reduced particles [n_modes, 2]
    q  = z W^T + mu                                      reconstruction [n_n, 2]

The paper writes "mu = 1/m_o sum_i [X_d]_i" although X_d has 2 m_o rows; we take the mean of
all rows (the only reading under which the data are centred). The 1/m_o factor of S only
scales the eigenvalues; it changes neither W nor the variance fractions.

Sign convention (deterministic): every eigenvector is flipped so that its entry of largest
absolute value is positive (ties: the first such entry).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

# This module is the one PCA projection of the project (gran_eval uses it for bag
# evaluation): it imports numpy only. project/reconstruct also accept torch tensors; torch is
# imported lazily, only when a tensor is passed.


def _is_tensor(x: Any) -> bool:
    return type(x).__module__.split(".")[0] == "torch" and hasattr(x, "detach")

PCA_FORMAT = "gran_model.pca/1"


def _as_frames(positions: np.ndarray) -> np.ndarray:
    arr = np.asarray(positions, dtype=np.float64)
    if arr.ndim == 2:
        arr = arr[None]
    if arr.ndim != 3 or arr.shape[-1] != 2:
        raise ValueError(
            f"positions must have shape [frames, n_particles, 2] (or [n_particles, 2]), "
            f"got {arr.shape}"
        )
    if not np.all(np.isfinite(arr)):
        raise ValueError("positions contain NaN or infinite values")
    return arr


def data_matrix(positions: np.ndarray) -> np.ndarray:
    """Paper's data matrix X_d.

    Args:
        positions: [m_o, n_n, 2] particle positions (box frame, m).

    Returns:
        [2 m_o, n_n]: rows x_1, y_1, x_2, y_2, ... (row 2i = x of frame i, row 2i+1 = y).
    """
    frames = _as_frames(positions)
    return np.transpose(frames, (0, 2, 1)).reshape(2 * frames.shape[0], frames.shape[1])


def _flip_signs(vectors: np.ndarray) -> np.ndarray:
    """Make the largest-magnitude entry of every column positive. vectors: [n, k]."""
    idx = np.argmax(np.abs(vectors), axis=0)
    signs = np.sign(vectors[idx, np.arange(vectors.shape[1])])
    signs[signs == 0] = 1.0
    return vectors * signs


class PCABasis:
    """A fitted PCA subspace of particle clouds.

    Attributes:
        mean: [n_n] mean mu over all x and y rows (m).
        W: [n_n, n_modes] loading matrix, orthonormal columns.
        eigenvalues: [r] all eigenvalues of S in descending order (r = min(n_n, 2 m_o)
            as computed; m^2), used for the cumulative variance curve; None when the basis
            was given by mean and W only (then the variance methods raise ValueError).
        num_frames: m_o, number of frames the basis was fitted on.
    """

    def __init__(
        self,
        mean: np.ndarray,
        W: np.ndarray,
        eigenvalues: np.ndarray | None = None,
        num_frames: int = 0,
    ) -> None:
        mean = np.asarray(mean, dtype=np.float64)
        W = np.asarray(W, dtype=np.float64)
        if eigenvalues is not None:
            eigenvalues = np.asarray(eigenvalues, dtype=np.float64)
        if mean.ndim != 1:
            raise ValueError(f"PCA mean must be 1-D [n_particles], got shape {mean.shape}")
        if W.ndim != 2 or W.shape[0] != mean.shape[0]:
            raise ValueError(
                f"PCA W must have shape [n_particles={mean.shape[0]}, n_modes], got {W.shape}"
            )
        if W.shape[1] < 1 or W.shape[1] > W.shape[0]:
            raise ValueError(f"PCA n_modes must be in 1..{W.shape[0]}, got {W.shape[1]}")
        if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(W))):
            raise ValueError("PCA mean and W must be finite")
        if eigenvalues is not None and (eigenvalues.ndim != 1
                                        or eigenvalues.shape[0] < W.shape[1]):
            raise ValueError(
                f"PCA eigenvalues must be 1-D with at least n_modes={W.shape[1]} entries, "
                f"got shape {eigenvalues.shape}"
            )
        self.mean = mean
        self.W = W
        self.eigenvalues = eigenvalues
        self.num_frames = int(num_frames)
        self._torch_cache: dict[tuple[Any, Any], tuple[Any, Any]] = {}

    # ------------------------------------------------------------------ properties
    @property
    def num_particles(self) -> int:
        """n_n, number of particles of a cloud."""
        return int(self.mean.shape[0])

    @property
    def num_modes(self) -> int:
        """n_modes (m), number of reduced particles."""
        return int(self.W.shape[1])

    def _eigenvalues(self) -> np.ndarray:
        if self.eigenvalues is None:
            raise ValueError("this PCA basis has no eigenvalues (it was given by mean and W "
                             "only): the variance fractions are unknown")
        return self.eigenvalues

    def explained_variance_ratio(self) -> np.ndarray:
        """[r] lambda_i / sum_j lambda_j (descending)."""
        self._eigenvalues()
        total = float(np.sum(self.eigenvalues))
        if total <= 0.0:
            return np.zeros_like(self.eigenvalues)
        return self.eigenvalues / total

    def cumulative_variance(self) -> np.ndarray:
        """[r] total energy of the first i modes, sum_{k<=i} lambda_k / sum_k lambda_k."""
        return np.cumsum(self.explained_variance_ratio())

    def retained_variance(self) -> float:
        """Fraction of the variance kept by the n_modes modes of this basis."""
        cum = self.cumulative_variance()
        return float(cum[self.num_modes - 1]) if cum.size else 0.0

    # ------------------------------------------------------------------ mapping
    def _torch_params(self, like: Any) -> tuple[Any, Any]:
        import torch  # only reached with tensor inputs

        key = (like.dtype, like.device)
        if key not in self._torch_cache:
            self._torch_cache[key] = (
                torch.as_tensor(self.mean, dtype=like.dtype, device=like.device),
                torch.as_tensor(self.W, dtype=like.dtype, device=like.device),
            )
        return self._torch_cache[key]

    def project(self, q: Any) -> Any:
        """Reduce clouds: z = (q - mu) W for the x and the y coordinates.

        Args:
            q: [..., n_n, 2] positions (box frame, m), numpy array or torch tensor.

        Returns:
            z: [..., n_modes, 2] reduced-particle coordinates (same array type).
        """
        if tuple(q.shape[-2:]) != (self.num_particles, 2):
            raise ValueError(
                f"project expects [..., {self.num_particles}, 2] (the basis has "
                f"{self.num_particles} particles), got {tuple(q.shape)}"
            )
        if _is_tensor(q):
            import torch

            mean, W = self._torch_params(q)
            return torch.einsum("...nd,nm->...md", q - mean[:, None], W)
        q = np.asarray(q, dtype=np.float64)
        return np.einsum("...nd,nm->...md", q - self.mean[:, None], self.W)

    def reconstruct(self, z: Any) -> Any:
        """Map back to full space: q = z W^T + mu.

        Args:
            z: [..., n_modes, 2] reduced coordinates, numpy array or torch tensor.

        Returns:
            q: [..., n_n, 2] reconstructed positions (m).
        """
        if tuple(z.shape[-2:]) != (self.num_modes, 2):
            raise ValueError(
                f"reconstruct expects [..., {self.num_modes}, 2] (the basis has "
                f"{self.num_modes} modes), got {tuple(z.shape)}"
            )
        if _is_tensor(z):
            import torch

            mean, W = self._torch_params(z)
            return torch.einsum("...md,nm->...nd", z, W) + mean[:, None]
        z = np.asarray(z, dtype=np.float64)
        return np.einsum("...md,nm->...nd", z, self.W) + self.mean[:, None]

    def reconstruction_rmse(self, q: np.ndarray) -> np.ndarray:
        """Per-frame RMS Euclidean distance between clouds and their reconstructions.

        Args:
            q: [..., n_n, 2] positions (m).

        Returns:
            [...] sqrt(mean_i |q_i - q^dagger_i|^2) in m.
        """
        q = np.asarray(q, dtype=np.float64)
        rec = self.reconstruct(self.project(q))
        return np.sqrt(np.mean(np.sum((q - rec) ** 2, axis=-1), axis=-1))

    def truncated(self, num_modes: int) -> PCABasis:
        """A basis with the first num_modes modes of this one."""
        if not 1 <= num_modes <= self.num_modes:
            raise ValueError(f"num_modes must be in 1..{self.num_modes}, got {num_modes}")
        return PCABasis(self.mean, self.W[:, :num_modes], self.eigenvalues, self.num_frames)

    # ------------------------------------------------------------------ persistence
    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable dict (floats round-trip exactly through json)."""
        return {
            "format": PCA_FORMAT,
            "num_particles": self.num_particles,
            "num_modes": self.num_modes,
            "num_frames": self.num_frames,
            "mean": self.mean.tolist(),
            "W": self.W.tolist(),
            "eigenvalues": None if self.eigenvalues is None else self.eigenvalues.tolist(),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PCABasis:
        """Inverse of to_dict (``eigenvalues`` may be null: unknown); raises ValueError on a
        wrong format or shapes."""
        if not isinstance(data, dict):
            raise ValueError(f"PCA data must be a dict, got {type(data).__name__}")
        if data.get("format") != PCA_FORMAT:
            raise ValueError(f"PCA format must be {PCA_FORMAT!r}, got {data.get('format')!r}")
        missing = [k for k in ("mean", "W", "eigenvalues") if k not in data]
        if missing:
            raise ValueError(f"PCA data lacks keys {missing}")
        basis = cls(data["mean"], data["W"], data["eigenvalues"], data.get("num_frames", 0))
        for key, value in (("num_particles", basis.num_particles), ("num_modes", basis.num_modes)):
            if key in data and int(data[key]) != value:
                raise ValueError(f"PCA {key}={data[key]} does not match the arrays ({value})")
        return basis

    def save_npz(self, path: str | Path) -> None:
        """Write mean, W, eigenvalues, num_frames to an .npz file."""
        np.savez(
            Path(path), format=np.array(PCA_FORMAT), mean=self.mean, W=self.W,
            eigenvalues=np.zeros(0) if self.eigenvalues is None else self.eigenvalues,
            num_frames=np.array(self.num_frames),
        )

    @classmethod
    def load_npz(cls, path: str | Path) -> PCABasis:
        """Read a basis written by save_npz."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"PCA file {path} does not exist")
        with np.load(path, allow_pickle=False) as data:
            fmt = str(data["format"]) if "format" in data else None
            if fmt != PCA_FORMAT:
                raise ValueError(f"{path}: PCA format must be {PCA_FORMAT!r}, got {fmt!r}")
            eig = data["eigenvalues"]
            return cls(data["mean"], data["W"], eig if eig.size else None,
                       int(data["num_frames"]))


def fit_pca(
    frames: np.ndarray | Iterable[np.ndarray],
    num_modes: int | None = 8,
    variance: float | None = None,
) -> PCABasis:
    """Fit the paper's PCA on training clouds.

    Args:
        frames: [m_o, n_n, 2] positions, or an iterable of [F_e, n_n, 2] arrays (one per
            training episode; they are stacked frame-wise). Box frame, m.
        num_modes: number of modes to keep (default 8). Ignored if variance is given.
        variance: if given, keep the smallest number of modes whose cumulative variance
            fraction is >= variance (0 < variance <= 1).

    Returns:
        The fitted PCABasis.
    """
    if isinstance(frames, np.ndarray):
        chunks: Sequence[np.ndarray] = [_as_frames(frames)]
    else:
        chunks = [_as_frames(f) for f in frames]
    if not chunks:
        raise ValueError("fit_pca needs at least one frame")
    n = chunks[0].shape[1]
    for i, c in enumerate(chunks):
        if c.shape[1] != n:
            raise ValueError(
                f"all episodes must have the same particle count for PCA; episode 0 has {n}, "
                f"episode {i} has {c.shape[1]}"
            )
    m_o = sum(c.shape[0] for c in chunks)
    rows = 2 * m_o
    # mean over all 2 m_o rows (x and y rows together)
    mean = sum(c.sum(axis=(0, 2)) for c in chunks) / rows
    if rows >= n:
        # S = (1/m_o) Xc^T Xc, accumulated chunk by chunk
        S = np.zeros((n, n))
        for c in chunks:
            Xc = data_matrix(c) - mean
            S += Xc.T @ Xc
        S /= m_o
        evals, evecs = np.linalg.eigh(S)
        order = np.argsort(evals)[::-1]
        evals = np.clip(evals[order], 0.0, None)
        evecs = evecs[:, order]
    else:
        # fewer rows than particles: thin SVD of the centred data, S = V diag(s^2 / m_o) V^T
        Xc = np.concatenate([data_matrix(c) for c in chunks]) - mean
        _, s, vt = np.linalg.svd(Xc, full_matrices=False)
        evals = s**2 / m_o
        evecs = vt.T
    evecs = _flip_signs(evecs)
    if variance is not None:
        if not 0.0 < variance <= 1.0:
            raise ValueError(f"variance fraction must be in (0, 1], got {variance}")
        total = evals.sum()
        cum = np.cumsum(evals) / total if total > 0 else np.ones_like(evals)
        k = int(np.searchsorted(cum, variance - 1e-12) + 1)
        k = min(k, evecs.shape[1])
    else:
        if num_modes is None:
            raise ValueError("give num_modes or variance")
        if not 1 <= int(num_modes) <= evecs.shape[1]:
            raise ValueError(
                f"num_modes must be in 1..{evecs.shape[1]} (particles {n}, rows {rows}), "
                f"got {num_modes}"
            )
        k = int(num_modes)
    return PCABasis(mean, evecs[:, :k], evals, m_o)


def plot_cumulative_variance(
    basis: PCABasis, path: str | Path, marks: Sequence[int] = (8, 16, 32, 64, 128)
) -> Path:
    """Write the paper's 'total energy vs number of modes' figure as a PNG.

    Args:
        basis: fitted basis (its full eigenvalue spectrum is used).
        path: output PNG path.
        marks: mode counts drawn as vertical lines (those <= the spectrum length).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cum = basis.cumulative_variance()
    fig, ax = plt.subplots(figsize=(5.0, 3.5))
    ax.plot(np.arange(1, cum.size + 1), cum, lw=1.5)
    for m in marks:
        if m <= cum.size:
            ax.axvline(m, color="grey", lw=0.7, ls="--")
    ax.axvline(basis.num_modes, color="red", lw=1.0, label=f"kept: {basis.num_modes} modes "
               f"({100 * basis.retained_variance():.1f}%)")
    ax.set_xscale("log")
    ax.set_xlabel("number of modes (reduced particles)")
    ax.set_ylabel("cumulative variance fraction")
    ax.set_ylim(0.0, 1.02)
    ax.grid(True, which="both", lw=0.3)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
