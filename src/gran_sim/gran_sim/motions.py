"""Scripted box motions for the dataset, as one constant x acceleration per frame.

Timeline (ARCHITECTURE.md): commands of steps k < C = settle_frames - 1 are zero; the
motion starts at rest at frame C (time t_C = C T, T = frame_dt) and command k >= C is held
from frame k to k+1.

Sinusoidal box displacement starting at rest: with tau = t - t_C and w = 2 pi f,
  x(tau) = A (1 - cos(w tau)),  v(tau) = A w sin(w tau),  a(tau) = A w^2 cos(w tau).
The command of a frame is the mean acceleration over it, a_k = (v(tau_{k+1}) - v(tau_k)) / T,
so the simulator's exact constant-acceleration integration reproduces v at every frame
exactly and x up to O(A w^3 T^3) per frame. The box oscillates between 0 and 2A (A < 0:
toward -x first) with peak acceleration |A| w^2.
"""

from __future__ import annotations

import math

import numpy as np

MAX_FREQUENCY = 3.0   # Hz, the paper's stability/runtime cap


def sinusoid_velocity(frequency: float, amplitude: float, tau: np.ndarray) -> np.ndarray:
    """Box x velocity [m/s] at times tau [s] after the motion start (zero before)."""
    w = 2.0 * math.pi * frequency
    tau = np.asarray(tau, dtype=np.float64)
    return np.where(tau > 0.0, amplitude * w * np.sin(w * np.maximum(tau, 0.0)), 0.0)


def sinusoid_accels(frequency: float, amplitude: float, num_steps: int = 95,
                    settle_frames: int = 6, frame_dt: float = 1.0 / 60.0) -> np.ndarray:
    """Per-frame box accelerations [num_steps] [m/s^2] of the sinusoidal displacement.

    frequency in (0, 3] Hz; amplitude [m] (sign: first direction); num_steps = F - 1
    commands; zero for steps k < settle_frames - 1.
    """
    if not (0.0 < frequency <= MAX_FREQUENCY) or not math.isfinite(frequency):
        raise ValueError(f"frequency = {frequency!r} Hz is not allowed: must be in "
                         f"(0, {MAX_FREQUENCY}]")
    if not math.isfinite(amplitude):
        raise ValueError(f"amplitude must be finite, got {amplitude!r}")
    if num_steps < 1 or settle_frames < 1:
        raise ValueError(f"num_steps = {num_steps} and settle_frames = {settle_frames} must "
                         "be >= 1")
    k = np.arange(num_steps + 1, dtype=np.float64)
    tau = (k - (settle_frames - 1)) * frame_dt
    v = sinusoid_velocity(frequency, amplitude, tau)
    return np.diff(v) / frame_dt


def peak_acceleration(frequency: float, amplitude: float) -> float:
    """Peak |a| = |A| (2 pi f)^2 of the sinusoidal displacement [m/s^2]."""
    return abs(amplitude) * (2.0 * math.pi * frequency) ** 2


def box_trajectory(accels: np.ndarray, frame_dt: float = 1.0 / 60.0,
                   start: tuple[float, float] = (0.5, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """Exact box trajectory of per-frame constant accelerations, as the simulator does it.

    accels [F-1] [m/s^2] -> (box_pos [F, 2] [m], box_vel [F, 2] [m/s]), starting at rest.
    """
    a = np.asarray(accels, dtype=np.float64).reshape(-1)
    F = a.size + 1
    pos = np.zeros((F, 2))
    vel = np.zeros((F, 2))
    pos[0] = start
    for k in range(F - 1):
        pos[k + 1, 0] = pos[k, 0] + vel[k, 0] * frame_dt + 0.5 * a[k] * frame_dt ** 2
        pos[k + 1, 1] = pos[k, 1]
        vel[k + 1, 0] = vel[k, 0] + a[k] * frame_dt
    return pos, vel
