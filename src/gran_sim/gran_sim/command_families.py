"""Planner-like command families for the dataset: motions like those DDP commands.

The paper's design (design.py) holds only sinusoids; the iLQR planner commands piecewise
constant pushes, bang-bang switching, stops and fast low-amplitude dither that the
sinusoids never show (the paper's discussion: DDP drives the model outside its training
design). These families cover that, each a per-frame constant x acceleration (m/s^2),
zero for the settling steps k < settle_frames - 1, like `motions.sinusoid_accels`:

* "piecewise": constant levels ~ U(-u_max, u_max) held 4..20 frames;
* "bangbang":  levels of alternating sign, |a| ~ U(0.5, 1) u_max, held 3..15 frames;
* "stop":      1-3 pushes, each braked exactly to rest and followed by 5-20 frames at rest;
* "dither":    a sinusoidal displacement of 3.5..8 Hz, peak acceleration <= u_max, with a
               random phase of its sign every 1-2 periods.

Every family runs through `workspace_governor`, which brakes at u_max whenever the box could
not otherwise stop inside +-max_excursion of its start, so the box stays in the workspace
for any seed; "end_at_rest" brakes the box to rest over the last frames (as the planner's
terminal constraint does) and holds it there. Deterministic for a seed.
"""

from __future__ import annotations

import math

import numpy as np

FAMILIES = ("piecewise", "bangbang", "stop", "dither")
# Frames left for braking to rest at the end: the governor caps the speed at
# sqrt(2 u_max 2 max_excursion) (2.5 m/s at 8 m/s^2, 0.2 m), which takes 19 frames to stop.
END_BRAKE_FRAMES = 25


def workspace_governor(accels: np.ndarray, frame_dt: float, u_max: float,
                       max_excursion: float) -> np.ndarray:
    """Commands [K] (m/s^2) modified so that |x_k - x_0| <= max_excursion for all k.

    Before each step, the command is replaced by full braking (-sign(v) u_max) when applying
    it would leave a stopping distance v^2 / (2 u_max) that ends outside the bound. The box
    starts at rest; the exact per-frame constant-acceleration integration is used.
    """
    a = np.clip(np.asarray(accels, dtype=np.float64).copy(), -u_max, u_max)
    x = v = 0.0
    T = frame_dt
    for k in range(a.size):
        xn = x + v * T + 0.5 * a[k] * T * T
        vn = v + a[k] * T
        stop = xn + math.copysign(vn * vn / (2.0 * u_max), vn)
        if abs(stop) > max_excursion or abs(xn) > max_excursion:
            # brake (or stay at rest) instead; the braking command never overshoots v = 0
            a[k] = -math.copysign(min(u_max, abs(v) / T), v) if v != 0.0 else 0.0
            xn = x + v * T + 0.5 * a[k] * T * T
            vn = v + a[k] * T
        x, v = xn, vn
    return a


def brake_to_rest(accels: np.ndarray, start: int, frame_dt: float, u_max: float) -> np.ndarray:
    """Commands from step `start` on replaced by braking at <= u_max, then zero (at rest)."""
    a = np.asarray(accels, dtype=np.float64).copy()
    v = float(np.sum(a[:start]) * frame_dt)
    for k in range(start, a.size):
        a[k] = -math.copysign(min(u_max, abs(v) / frame_dt), v) if abs(v) > 0.0 else 0.0
        v += a[k] * frame_dt
    return a


def family_accels(family: str, seed: int, num_steps: int = 95, settle_frames: int = 6,
                  frame_dt: float = 1.0 / 60.0, u_max: float = 8.0,
                  max_excursion: float = 0.2, end_at_rest: bool = False) -> np.ndarray:
    """Per-frame commands [num_steps] (m/s^2) of a family (module docstring)."""
    if family not in FAMILIES:
        raise ValueError(f"command family {family!r} is unknown: choose one of {FAMILIES}")
    if not (u_max > 0 and math.isfinite(u_max)):
        raise ValueError(f"u_max = {u_max!r} m/s^2 must be a finite number > 0")
    if not (max_excursion > 0 and math.isfinite(max_excursion)):
        raise ValueError(f"max_excursion = {max_excursion!r} m must be a finite number > 0")
    if num_steps < 1 or settle_frames < 1:
        raise ValueError(f"num_steps = {num_steps} and settle_frames = {settle_frames} must "
                         "be >= 1")
    rng = np.random.default_rng(seed)
    start = settle_frames - 1
    n = max(num_steps - start, 0)
    a = np.zeros(n)
    k = 0
    if family == "piecewise":
        while k < n:
            hold = int(rng.integers(4, 21))
            a[k:k + hold] = rng.uniform(-u_max, u_max)
            k += hold
    elif family == "bangbang":
        sign = rng.choice([-1.0, 1.0])
        while k < n:
            hold = int(rng.integers(3, 16))
            a[k:k + hold] = sign * rng.uniform(0.5, 1.0) * u_max
            sign = -sign
            k += hold
    elif family == "stop":
        for _ in range(int(rng.integers(1, 4))):
            push = int(rng.integers(4, 16))
            level = rng.choice([-1.0, 1.0]) * rng.uniform(0.3, 1.0) * u_max
            a[k:k + push] = level
            k += push
            brake = int(math.ceil(push * abs(level) / u_max))
            a[k:k + brake] = -level * push / brake  # exact: velocity back to 0
            k += brake + int(rng.integers(5, 21))
            if k >= n:
                break
    else:  # dither
        f = rng.uniform(3.5, 8.0)
        w = 2.0 * math.pi * f
        amp = rng.uniform(0.3, 1.0) * u_max / (w * w)
        tau = np.arange(n + 1) * frame_dt
        vel = amp * w * np.sin(w * tau)
        a = np.diff(vel) / frame_dt
    cmd = np.zeros(num_steps)
    cmd[start:] = a[: num_steps - start]
    cmd = workspace_governor(cmd, frame_dt, u_max, max_excursion)
    if end_at_rest:
        tail = min(num_steps, start + max(n - END_BRAKE_FRAMES, 0))
        cmd = brake_to_rest(cmd, tail, frame_dt, u_max)
        cmd = workspace_governor(cmd, frame_dt, u_max, max_excursion)
    return cmd
