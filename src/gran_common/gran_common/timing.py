"""Frame index <-> message stamp. Frame k has simulation time t = k * frame_dt."""
from __future__ import annotations

import math

from gran_common.topics import FRAME_DT


def step_to_ns(step: int, frame_dt: float = FRAME_DT) -> int:
    """Return the stamp of frame `step` in integer nanoseconds (rounded to nearest)."""
    if step < 0:
        raise ValueError(f"step must be >= 0, got {step}")
    return int(round(step * frame_dt * 1e9))


def step_to_stamp(step: int, frame_dt: float = FRAME_DT) -> tuple[int, int]:
    """Return (sec, nanosec) of frame `step`."""
    ns = step_to_ns(step, frame_dt)
    return ns // 1_000_000_000, ns % 1_000_000_000


def stamp_to_step(sec: int, nanosec: int, frame_dt: float = FRAME_DT) -> int:
    """Return the frame index of a stamp (inverse of `step_to_stamp`).

    Raises ValueError if the stamp is more than a quarter frame away from a frame time.
    """
    t = sec + nanosec * 1e-9
    k = round(t / frame_dt)
    if not math.isfinite(t) or abs(t - k * frame_dt) > 0.25 * frame_dt or k < 0:
        raise ValueError(f"stamp {sec}.{nanosec:09d} s is not a frame time of dt={frame_dt} s")
    return int(k)
