"""Synthetic episodes with known low-rank dynamics, for tests and benchmarks.

Particles q_t = base + sum_k a_{k,t} phi_k  (n particles, K hidden modes phi_k [n, 2]),
each mode amplitude a_k a damped oscillator driven by the box acceleration u:

    a_{k,t+1} = 2 a_{k,t} - a_{k,t-1}
                + dt^2 (-omega_k^2 a_{k,t} - 2 zeta omega_k (a_{k,t} - a_{k,t-1}) / dt
                        - gain_k u_t - nonlinear * omega_k^2 a_{k,t}^3 / scale^2)

The box follows b_{t+1} = 2 b_t - b_{t-1} + [u_t dt^2, 0] from b_0 = b_1 = ... = (0.5, 0).
Commands are zero for the C+1 settling frames, then a sinusoid of random frequency and
amplitude, as in the dataset design. `nonlinear` > 0 adds a cubic (hardening) spring, as
strong as the linear one at |a| = scale = 1 mm. The x and y rows of the data matrix span
at most 2K + 1 centred directions, so PCA with 2K + 1 modes reconstructs them up to
round-off.
"""

from __future__ import annotations

import numpy as np

from gran_model.data import FRAME_DT, Episode


def box_walls(width: float, height: float, spacing: float) -> np.ndarray:
    """Wall particles [n_w, 2] of an open box (floor + two side walls), box frame (m)."""
    xs = np.arange(-width / 2, width / 2 + 1e-12, spacing)
    ys = np.arange(spacing, height + 1e-12, spacing)
    floor = np.stack([xs, np.zeros_like(xs)], axis=1)
    left = np.stack([np.full_like(ys, -width / 2), ys], axis=1)
    right = np.stack([np.full_like(ys, width / 2), ys], axis=1)
    return np.concatenate([floor, left, right])


def make_synthetic_episodes(
    num_episodes: int = 6,
    num_particles: int = 40,
    hidden_modes: int = 3,
    frames: int = 30,
    settle_frames: int = 6,
    dt: float = FRAME_DT,
    nonlinear: float = 0.0,
    seed: int = 0,
) -> list[Episode]:
    """Episodes of the model of the module docstring (deterministic for a seed).

    Args:
        num_episodes: count.
        num_particles: n.
        hidden_modes: K.
        frames: F (including the settle frames).
        settle_frames: C+1 leading frames with zero command.
        dt: frame period (s).
        nonlinear: strength of the cubic spring (dimensionless); 0 for linear dynamics.
        seed: random seed; the hidden modes and oscillators are shared by all episodes.
    """
    rng = np.random.default_rng(seed)
    side = int(np.ceil(np.sqrt(num_particles)))
    gx, gy = np.meshgrid(np.linspace(-0.05, 0.05, side), np.linspace(0.005, 0.05, side))
    base = np.stack([gx.ravel(), gy.ravel()], axis=1)[:num_particles]
    phis = rng.normal(size=(hidden_modes, num_particles, 2))
    phis /= np.linalg.norm(phis.reshape(hidden_modes, -1), axis=1)[:, None, None]
    omega = rng.uniform(4.0, 20.0, size=hidden_modes)  # rad/s
    zeta = rng.uniform(0.05, 0.3, size=hidden_modes)
    gain = rng.uniform(0.5, 2.0, size=hidden_modes) * 1e-2 * rng.choice([-1, 1], hidden_modes)
    scale = 3e-3  # [m] amplitude at which the cubic spring equals the linear one
    episodes = []
    for e in range(num_episodes):
        freq = rng.uniform(0.5, 3.0)
        amp = rng.uniform(0.005, 0.02)
        width = rng.uniform(0.15, 0.25)
        accel = np.zeros(frames - 1)
        k = np.arange(settle_frames - 1, frames - 1)
        tt = (k - settle_frames + 1) * dt
        accel[k] = amp * (2 * np.pi * freq) ** 2 * np.sin(2 * np.pi * freq * tt)
        a = np.zeros((frames, hidden_modes))
        box = np.zeros((frames, 2))
        box[:, 0] = 0.5
        box_vel = np.zeros_like(box)
        a[0] = a[1] = rng.normal(scale=2e-3, size=hidden_modes)
        for t in range(1, frames - 1):
            vel = (a[t] - a[t - 1]) / dt
            acc = (-omega**2 * a[t] - 2 * zeta * omega * vel - gain * accel[t]
                   - nonlinear * omega**2 * a[t] ** 3 / scale**2)
            a[t + 1] = 2 * a[t] - a[t - 1] + dt**2 * acc
            # the box kinematics of the simulator (exact for a held acceleration)
            box[t + 1] = box[t] + dt * box_vel[t]
            box[t + 1, 0] += 0.5 * accel[t] * dt**2
            box_vel[t + 1] = box_vel[t]
            box_vel[t + 1, 0] += accel[t] * dt
        positions = base[None] + np.einsum("fk,knd->fnd", a, phis)
        info = {"episode_id": f"syn{e:03d}", "frame_dt": dt, "settle_frames": settle_frames,
                "box_width": width, "frequency": freq, "amplitude": amp}
        episodes.append(Episode(positions, box, box_vel, accel,
                                box_walls(width, 0.1, 0.01), info))
    return episodes
