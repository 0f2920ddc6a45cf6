"""Box motions of the shaping targets, as velocity profiles, and random draws of them.

The target suite (gran_ddp.target_suite) makes every target from one of these motions, and
the dataset design ``target_motions`` (gran_sim.design) simulates random draws of the same
families, so that the model is trained on the kind of motion that makes a target (and that
a planner copying it commands). One owner: both use :func:`velocity_profile`.

A motion is a box x velocity profile at the frame boundaries, ``v_0 = 0, v_1, ..., v_N = 0``
[m/s]; the command of step k is ``a_k = (v_{k+1} - v_k) / T`` [m/s^2], held over the frame as
the simulator does, so the box ends exactly at rest. Families and their ``params`` (a [m/s^2],
n [frames], f [Hz], d [m]), ``direction`` +1 (first toward +x) or -1:

- ``push`` (a1, n1, n2): ramp to ``V = a1 n1 T`` over n1 frames, stop over n2 frames;
- ``stop_and_go`` (a1, n1, n2, pause): a push and stop, ``pause`` frames at rest, again;
- ``reversal`` (a1, n1, n2, n3): ramp to V over n1 frames, reverse to -V over n2, stop over n3;
- ``oscillation`` (f, d, periods): ``v(t) = pi f d sin(2 pi f t)`` over ``periods`` periods:
  the box swings by d (peak to peak) and returns.

Pure numpy (no Taichi).
"""

from __future__ import annotations

import math

import numpy as np

from .motions import box_trajectory

MOTION_FAMILIES = ("push", "stop_and_go", "reversal", "oscillation")
PARAMS = {"push": ("a1", "n1", "n2"), "stop_and_go": ("a1", "n1", "n2", "pause"),
          "reversal": ("a1", "n1", "n2", "n3"), "oscillation": ("f", "d", "periods")}

__all__ = ["MOTION_FAMILIES", "PARAMS", "motion_accels", "random_motion", "velocity_profile"]


def _ramp(v_from: float, v_to: float, frames: int) -> list[float]:
    return list(v_from + (v_to - v_from) * np.arange(1, frames + 1) / frames)


def velocity_profile(family: str, direction: int, params: dict, dt: float) -> np.ndarray:
    """Box x velocity [m/s] at the frame boundaries of a motion (module docstring), starting
    and ending at 0; dt [s] is the frame period."""
    if family not in MOTION_FAMILIES:
        raise ValueError(f"motion family {family!r} is unknown: choose one of "
                         f"{MOTION_FAMILIES}")
    if direction not in (1, -1):
        raise ValueError(f"direction must be +1 or -1, got {direction!r}")
    missing = [k for k in PARAMS[family] if k not in params]
    if missing:
        raise ValueError(f"{family} motion needs params {PARAMS[family]}, missing {missing}")
    p, s = params, float(direction)
    for k in PARAMS[family]:
        if k.startswith("n") or k in ("pause", "periods"):
            if int(p[k]) != p[k] or p[k] < (0 if k == "pause" else 1):
                raise ValueError(f"{family} motion: {k} = {p[k]!r} must be an integer >= "
                                 f"{0 if k == 'pause' else 1}")
        elif not (math.isfinite(p[k]) and p[k] > 0):
            raise ValueError(f"{family} motion: {k} = {p[k]!r} must be finite and > 0")
    if family == "push":
        V = s * p["a1"] * p["n1"] * dt
        return np.array([0.0, *_ramp(0, V, p["n1"]), *_ramp(V, 0, p["n2"])])
    if family == "stop_and_go":
        V = s * p["a1"] * p["n1"] * dt
        leg = [*_ramp(0, V, p["n1"]), *_ramp(V, 0, p["n2"])]
        return np.array([0.0, *leg, *([0.0] * p["pause"]), *leg])
    if family == "reversal":
        V = s * p["a1"] * p["n1"] * dt
        return np.array([0.0, *_ramp(0, V, p["n1"]), *_ramp(V, -V, p["n2"]),
                         *_ramp(-V, 0, p["n3"])])
    f, d, periods = p["f"], p["d"], p["periods"]
    frames = int(round(periods / (f * dt)))
    t = np.arange(frames + 1) * dt
    v = s * math.pi * f * d * np.sin(2 * math.pi * f * t)
    v[-1] = 0.0
    return v


def _commands(v: np.ndarray, steps: int, dt: float, what: str) -> np.ndarray:
    """Commands [steps] [m/s^2] of the velocity profile ``v`` followed by rest."""
    a = np.diff(v) / dt
    if a.size > steps:
        raise ValueError(f"{what} needs {a.size} steps, the episode has {steps}")
    return np.concatenate([a, np.zeros(steps - a.size)])


def motion_accels(family: str, direction: int, params: dict, steps: int,
                  dt: float) -> np.ndarray:
    """Commands [steps] [m/s^2] of a motion followed by rest; ValueError if it needs more
    than ``steps`` steps."""
    return _commands(velocity_profile(family, direction, params, dt), steps, dt,
                     f"{family} motion {params}")


def _draw(family: str, rng: np.random.Generator) -> dict:
    """Parameters of one random motion of ``family`` (ranges around the target suite's)."""
    if family == "push":
        if rng.random() < 0.35:  # a jab: short and hard
            return {"a1": float(rng.uniform(3.0, 7.0)), "n1": int(rng.integers(4, 9)),
                    "n2": int(rng.integers(3, 9))}
        return {"a1": float(rng.uniform(0.6, 2.2)), "n1": int(rng.integers(15, 37)),
                "n2": int(rng.integers(3, 21))}
    if family == "stop_and_go":
        return {"a1": float(rng.uniform(1.5, 4.5)), "n1": int(rng.integers(5, 12)),
                "n2": int(rng.integers(3, 9)), "pause": int(rng.integers(4, 16))}
    if family == "reversal":
        return {"a1": float(rng.uniform(1.2, 3.8)), "n1": int(rng.integers(7, 18)),
                "n2": int(rng.integers(8, 24)), "n3": int(rng.integers(4, 13))}
    return {"f": float(rng.uniform(0.8, 3.0)), "d": float(rng.uniform(0.015, 0.13)),
            "periods": int(rng.integers(1, 4))}


def random_motion(family: str, seed: int, steps: int, dt: float, a_max: float = 9.5,
                  max_excursion: float = 0.3, min_rest: int = 10,
                  max_draws: int = 1000) -> tuple[int, dict, np.ndarray]:
    """(direction, params, commands [steps]) of a random motion of ``family``, deterministic
    for ``seed``: drawn until it fits in ``steps`` steps with at least ``min_rest`` frames at
    rest at the end, keeps |a| <= a_max [m/s^2] and the box within +-max_excursion [m] of its
    start (the planner's workspace [0.2, 0.8] m around 0.5 m by default)."""
    if family not in MOTION_FAMILIES:
        raise ValueError(f"motion family {family!r} is unknown: choose one of "
                         f"{MOTION_FAMILIES}")
    rng = np.random.default_rng(seed)
    for _ in range(max_draws):
        direction = int(rng.choice([-1, 1]))
        params = _draw(family, rng)
        v = velocity_profile(family, direction, params, dt)
        if v.size - 1 > steps - min_rest:
            continue
        a = _commands(v, steps, dt, f"{family} motion {params}")
        b, _ = box_trajectory(a, dt, start=(0.0, 0.0))
        if np.max(np.abs(a)) <= a_max and np.max(np.abs(b[:, 0])) <= max_excursion:
            return direction, params, a
    raise ValueError(f"no {family} motion within |a| <= {a_max} m/s^2 and +-{max_excursion} m "
                     f"in {max_draws} draws (seed {seed})")
