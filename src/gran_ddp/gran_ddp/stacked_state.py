"""Layout of the stacked DDP state (docs/ARCHITECTURE.md, "Stacked state").

Per frame j the block is ``[x_0, y_0, ..., x_{m-1}, y_{m-1}, box_x, box_y]`` (length
``2m + 2``): reduced-particle coordinates row-major [m, 2] in the box frame [m], then the box
bottom centre in the world frame [m]. ``X_k`` stacks the ``C + 1`` frames k-C..k, oldest
first, so ``n = (C + 1)(2m + 2)`` (108 for m = 8, C = 5). Frame index -1 (or C) is the
newest frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class StackedLayout:
    """Index helpers for a stacked state with ``num_modes`` m and history C."""

    num_modes: int  # m
    history: int  # C

    def __post_init__(self) -> None:
        if self.num_modes < 1 or self.history < 1:
            raise ValueError(
                f"need num_modes >= 1 and history >= 1, got num_modes={self.num_modes}, "
                f"history={self.history}"
            )

    @property
    def num_frames(self) -> int:
        """C + 1 frames in the stack."""
        return self.history + 1

    @property
    def block(self) -> int:
        """Length 2m + 2 of one frame block."""
        return 2 * self.num_modes + 2

    @property
    def n(self) -> int:
        """State dimension (C + 1)(2m + 2)."""
        return self.num_frames * self.block

    def _frame(self, frame: int) -> int:
        j = frame + self.num_frames if frame < 0 else frame
        if not 0 <= j < self.num_frames:
            raise ValueError(f"frame must be in [-{self.num_frames}, {self.history}], got {frame}")
        return j

    def frame_slice(self, frame: int = -1) -> slice:
        """Slice of the whole block of ``frame`` (0 = oldest, -1 = newest)."""
        j = self._frame(frame)
        return slice(j * self.block, (j + 1) * self.block)

    def reduced_slice(self, frame: int = -1) -> slice:
        """Slice of the 2m reduced-particle coordinates of ``frame``."""
        j = self._frame(frame)
        return slice(j * self.block, j * self.block + 2 * self.num_modes)

    def box_slice(self, frame: int = -1) -> slice:
        """Slice of (box_x, box_y) of ``frame``."""
        j = self._frame(frame)
        start = j * self.block + 2 * self.num_modes
        return slice(start, start + 2)

    def box_x_index(self, frame: int = -1) -> int:
        """Index of box_x of ``frame``."""
        return self.box_slice(frame).start

    def stack(self, z_hist: np.ndarray, box_hist: np.ndarray) -> np.ndarray:
        """``X`` [..., n] from ``z_hist`` [..., C+1, m, 2] and ``box_hist`` [..., C+1, 2]."""
        z_hist = np.asarray(z_hist, dtype=np.float64)
        box_hist = np.asarray(box_hist, dtype=np.float64)
        F, m = self.num_frames, self.num_modes
        if z_hist.shape[-3:] != (F, m, 2) or box_hist.shape[-2:] != (F, 2):
            raise ValueError(
                f"need z_hist [..., {F}, {m}, 2] and box_hist [..., {F}, 2], got "
                f"{z_hist.shape} and {box_hist.shape}"
            )
        batch = z_hist.shape[:-3]
        blocks = np.concatenate([z_hist.reshape(*batch, F, 2 * m), box_hist], axis=-1)
        return blocks.reshape(*batch, self.n)

    def unstack(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(z_hist [..., C+1, m, 2], box_hist [..., C+1, 2])`` from ``X`` [..., n]."""
        X = np.asarray(X)
        if X.shape[-1] != self.n:
            raise ValueError(f"state must have last dimension n={self.n}, got {X.shape}")
        F, m = self.num_frames, self.num_modes
        blocks = X.reshape(*X.shape[:-1], F, self.block)
        return blocks[..., : 2 * m].reshape(*X.shape[:-1], F, m, 2), blocks[..., 2 * m :]

    def box_velocity(self, X: np.ndarray, dt: float) -> np.ndarray:
        """Backward-difference box velocity [..., 2] [m/s] of the newest frame."""
        X = np.asarray(X)
        return (X[..., self.box_slice(-1)] - X[..., self.box_slice(-2)]) / dt
