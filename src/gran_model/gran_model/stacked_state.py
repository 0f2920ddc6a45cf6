"""The stacked DDP state and the box kinematics: the one owner of both contracts (numpy only).

Layout (docs/ARCHITECTURE.md, "Stacked state"). Per frame j the block is
``[x_0, y_0, ..., x_{m-1}, y_{m-1}, p_x, p_y]`` (length ``2m + 2``): reduced-particle
coordinates row-major [m, 2] in the box frame [m], then the box coordinate ``p`` of that frame
(world frame, m; see below). ``X_k`` stacks the ``C + 1`` frames k-C..k, oldest first, so
``n = (C + 1)(2m + 2)`` (108 for m = 8, C = 5). Frame index -1 (or C) is the newest frame.

Box kinematics. The simulator holds the commanded acceleration ``a_k`` constant over the frame
k -> k+1 of length T and integrates the box exactly (gran_sim.solver)::

    b_{k+1} = b_k + T v_k + T^2 a_k / 2,    v_{k+1} = v_k + T a_k.

The stacked state does not hold ``b_k`` but the *box coordinate*
``p_k = b_k + (T / 2) v_k`` (:func:`box_coordinate`). For piecewise-constant acceleration
the second-difference recursion is exact in ``p`` (no approximation, any initial velocity)::

    p_{k+1} = 2 p_k - p_{k-1} + T^2 a_k             (:func:`next_box_coordinate`)
    v_k     = (p_k - p_{k-1}) / T                   (:func:`box_velocity`)
    b_k     = (p_k + p_{k-1}) / 2                   (:func:`box_position`)

(check: ``p_{k+1} - 2 p_k + p_{k-1} = T^2 (a_k + a_{k-1}) / 2 + T (v_{k+1} - 2 v_k +
v_{k-1}) / 2 = T^2 a_k``). Integrating the true positions ``b`` with that recursion instead
would drift from the simulator by ``T (v_k - v_0) / 2`` (up to 4 mm at 0.5 m/s, T = 1/60 s).
So the learned model, the planner's transition and its constraints all use ``p``; every
module that builds a stacked state from simulator data (dataset windows, the model node,
target initial frames) converts with :func:`box_coordinate`, and box positions and speeds
are read back with :func:`box_position` and :func:`box_velocity`, which are linear in X.
For a box at rest ``p = b``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "BOX_JACOBIAN",
    "StackedLayout",
    "box_coordinate",
    "box_position",
    "box_velocity",
    "check_speed_clip",
    "next_box_coordinate",
]

# d p_{k+1} / d p_k, d p_{k+1} / d p_{k-1} and (times T^2) d p_{k+1,x} / d a_k of
# next_box_coordinate; used by the analytic Jacobian blocks of the transitions.
BOX_JACOBIAN = (2.0, -1.0, 1.0)


def box_coordinate(box_pos: Any, box_vel: Any, dt: float) -> np.ndarray:
    """Box coordinate ``p = b + (dt / 2) v`` [..., 2] (m) of box positions ``b`` [..., 2] (world,
    m) and velocities ``v`` [..., 2] (m/s) at the same frames; ``dt`` is the frame time T [s]."""
    b = np.asarray(box_pos, dtype=np.float64)
    v = np.asarray(box_vel, dtype=np.float64)
    if b.shape != v.shape or b.shape[-1:] != (2,):
        raise ValueError(f"box positions and velocities must both be [..., 2], got {b.shape} "
                         f"and {v.shape}")
    if not dt > 0:
        raise ValueError(f"frame time dt must be > 0 s, got {dt}")
    return b + 0.5 * dt * v


def next_box_coordinate(p_cur: Any, p_prev: Any, u: Any, dt: float) -> Any:
    """``p_{k+1} = 2 p_k - p_{k-1} + [T^2 u, 0]`` (exact, see module docstring).

    ``p_cur``, ``p_prev``: [..., 2] box coordinates of frames k and k-1 (m), numpy arrays or
    torch tensors; ``u``: [...] box x acceleration of step k [m/s^2]; returns [..., 2] of the
    same array type.
    """
    c_cur, c_prev, c_u = BOX_JACOBIAN
    nxt = c_cur * p_cur + c_prev * p_prev
    if isinstance(nxt, np.ndarray):
        nxt = nxt.copy()
        nxt[..., 0] = nxt[..., 0] + c_u * dt * dt * np.asarray(u, dtype=np.float64)
        return nxt
    import torch  # only reached with tensors; the module itself never imports torch

    # out of place, so that the result stays differentiable in p and u
    return nxt + torch.stack([c_u * dt * dt * u, torch.zeros_like(u)], dim=-1)


def box_velocity(p_cur: Any, p_prev: Any, dt: float) -> Any:
    """Box velocity ``v_k = (p_k - p_{k-1}) / T`` [..., 2] (m/s), exact."""
    return (p_cur - p_prev) / dt


def box_position(p_cur: Any, p_prev: Any) -> Any:
    """Box position ``b_k = (p_k + p_{k-1}) / 2`` [..., 2] (world, m), exact."""
    return 0.5 * (p_cur + p_prev)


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
        """Slice of the box coordinate (p_x, p_y) of ``frame``."""
        j = self._frame(frame)
        start = j * self.block + 2 * self.num_modes
        return slice(start, start + 2)

    def box_x_index(self, frame: int = -1) -> int:
        """Index of p_x of ``frame``."""
        return self.box_slice(frame).start

    def stack(self, z_hist: Any, box_hist: Any) -> Any:
        """``X`` [..., n] from ``z_hist`` [..., C+1, m, 2] and ``box_hist`` [..., C+1, 2] (box
        coordinates). Numpy in, float64 numpy out; torch tensors in, a tensor out."""
        F, m = self.num_frames, self.num_modes
        if not isinstance(z_hist, np.ndarray) and hasattr(z_hist, "detach"):
            import torch  # only for tensor inputs

            if tuple(z_hist.shape[-3:]) != (F, m, 2) or tuple(box_hist.shape[-2:]) != (F, 2):
                raise ValueError(f"need z_hist [..., {F}, {m}, 2] and box_hist [..., {F}, 2], "
                                 f"got {tuple(z_hist.shape)} and {tuple(box_hist.shape)}")
            batch = tuple(z_hist.shape[:-3])
            blocks = torch.cat([z_hist.reshape(*batch, F, 2 * m), box_hist], dim=-1)
            return blocks.reshape(*batch, self.n)
        z_hist = np.asarray(z_hist, dtype=np.float64)
        box_hist = np.asarray(box_hist, dtype=np.float64)
        if z_hist.shape[-3:] != (F, m, 2) or box_hist.shape[-2:] != (F, 2):
            raise ValueError(
                f"need z_hist [..., {F}, {m}, 2] and box_hist [..., {F}, 2], got "
                f"{z_hist.shape} and {box_hist.shape}"
            )
        batch = z_hist.shape[:-3]
        blocks = np.concatenate([z_hist.reshape(*batch, F, 2 * m), box_hist], axis=-1)
        return blocks.reshape(*batch, self.n)

    def unstack(self, X: Any) -> tuple[Any, Any]:
        """``(z_hist [..., C+1, m, 2], box_hist [..., C+1, 2])`` from ``X`` [..., n] (views;
        numpy arrays or torch tensors)."""
        if not hasattr(X, "reshape") or not hasattr(X, "shape"):
            X = np.asarray(X)
        if X.shape[-1] != self.n:
            raise ValueError(f"state must have last dimension n={self.n} ((C+1)(2m+2) with "
                             f"C={self.history}, m={self.num_modes}), got {tuple(X.shape)}")
        F, m = self.num_frames, self.num_modes
        lead = tuple(X.shape[:-1])
        blocks = X.reshape(*lead, F, self.block)
        return blocks[..., : 2 * m].reshape(*lead, F, m, 2), blocks[..., 2 * m :]

    def box_velocity(self, X: Any, dt: float) -> Any:
        """Box velocity [..., 2] (m/s) of the newest frame (exact, :func:`box_velocity`)."""
        return box_velocity(X[..., self.box_slice(-1)], X[..., self.box_slice(-2)], dt)

    def box_position(self, X: Any) -> Any:
        """Box position [..., 2] (world, m) of the newest frame (exact, :func:`box_position`)."""
        return box_position(X[..., self.box_slice(-1)], X[..., self.box_slice(-2)])


def check_speed_clip(speed_clip: tuple | None, n: int, T: int
                     ) -> tuple[int, int, float, np.ndarray] | None:
    """The ``speed_clip`` argument of the fast paths' ``rollout_policy`` (gran_model.gnn_fast,
    gran_model.gnn_numpy), checked: ``(i_new, i_prev, T, reach [T])`` clips command t of a
    T-step rollout to ``[(-reach_t - v_t) / T, (reach_t - v_t) / T]`` with the box speed
    ``v_t = (x_t[i_new] - x_t[i_prev]) / T`` (:func:`box_velocity`; gran_ddp.box_guard makes
    it). Returns it normalised (ints, float, float64 [T]) or None; ValueError names a bad
    value (indices outside [0, n) or equal, T <= 0, reach not [T] speeds >= 0)."""
    if speed_clip is None:
        return None
    i_new, i_prev, T_box, reach = speed_clip
    i_new, i_prev, T_box = int(i_new), int(i_prev), float(T_box)
    if not (0 <= i_new < n and 0 <= i_prev < n and i_new != i_prev):
        raise ValueError(f"speed_clip indices must be two different state indices in [0, {n}),"
                         f" got {i_new}, {i_prev}")
    if not T_box > 0:
        raise ValueError(f"speed_clip frame time must be > 0 s, got {T_box}")
    reach = np.asarray(reach, dtype=np.float64).reshape(-1)
    if reach.shape != (T,) or not np.all(reach >= 0):
        raise ValueError(f"speed_clip reach must be [{T}] speeds >= 0 m/s, got shape "
                         f"{reach.shape}")
    return i_new, i_prev, T_box, reach
