"""Lock-step protocol of the simulator node, without ROS (docs/ARCHITECTURE.md).

After frame k is published the simulator needs the command of step k:
- steps k < settle_frames - 1 are uncontrolled (zero acceleration, no waiting);
- otherwise it waits for a `BoxCommand` with step == k; a valid one is applied;
- a command with another step, NaN / inf, or |a| > max_accel is rejected with a reason;
- if none arrives within `timeout` seconds the safe command is applied and a warning
  raised: brake the box toward rest, a = clip(-v / brake_time, +-max_accel).
"""
from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class LockStepConfig:
    settle_frames: int = 6          # frames 0..settle_frames-1 are uncontrolled
    num_frames: int = 96            # frames of an episode (last index num_frames - 1)
    timeout: float = 2.0            # [s] wait for the command of a step before holding safe
    max_accel: float = 20.0         # [m/s^2] |a| above this is rejected
    brake_time: float = 0.25        # [s] time constant of the safe braking command

    def __post_init__(self) -> None:
        if self.settle_frames < 1 or self.num_frames <= self.settle_frames:
            raise ValueError(f"need 1 <= settle_frames ({self.settle_frames}) < num_frames "
                             f"({self.num_frames})")
        for name in ("timeout", "max_accel", "brake_time"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} = {v!r} must be finite and > 0")


class CommandRejected(ValueError):
    """A command that cannot be applied (the message is the logged reason)."""


class LockStep:
    """Decides, for the frame just published, what acceleration advances it."""

    def __init__(self, cfg: LockStepConfig) -> None:
        self.cfg = cfg
        self.step = 0                 # index of the frame just published
        self.wait_start: float | None = None
        self.safe_holds = 0           # number of steps advanced with the safe command

    def reset(self) -> None:
        self.step = 0
        self.wait_start = None
        self.safe_holds = 0

    @property
    def finished(self) -> bool:
        """True once the last frame of the episode is published."""
        return self.step >= self.cfg.num_frames - 1

    def needs_command(self) -> bool:
        """True if the current step waits for an external command."""
        return not self.finished and self.step >= self.cfg.settle_frames - 1

    def check(self, step: int, accel: float) -> float:
        """Validate a command for the current step; return the acceleration or raise."""
        if self.finished:
            raise CommandRejected(f"command for step {step} after the episode ended "
                                  f"(last frame {self.cfg.num_frames - 1})")
        if step != self.step:
            when = "stale" if step < self.step else "early"
            raise CommandRejected(f"{when} command: step {step}, the simulator waits for "
                                  f"step {self.step}")
        if not self.needs_command():
            raise CommandRejected(f"step {step} is an uncontrolled settling step "
                                  f"(< {self.cfg.settle_frames - 1})")
        if not math.isfinite(accel):
            raise CommandRejected(f"acceleration {accel!r} is not finite")
        if abs(accel) > self.cfg.max_accel:
            raise CommandRejected(f"acceleration {accel:.3f} m/s^2 is outside "
                                  f"[-{self.cfg.max_accel}, {self.cfg.max_accel}]")
        return float(accel)

    def safe_command(self, box_vx: float) -> float:
        """Braking acceleration [m/s^2] that brings the box toward rest."""
        a = -box_vx / self.cfg.brake_time
        return float(max(-self.cfg.max_accel, min(self.cfg.max_accel, a)))

    def timed_out(self, now: float) -> bool:
        """True if the current step has waited longer than the timeout (starts the clock)."""
        if not self.needs_command():
            return False
        if self.wait_start is None:
            self.wait_start = now
        return now - self.wait_start > self.cfg.timeout

    def advanced(self, safe: bool = False) -> None:
        """Record that the current frame was advanced (by a command, or safe if `safe`)."""
        self.step += 1
        self.wait_start = None
        self.safe_holds += int(safe)
