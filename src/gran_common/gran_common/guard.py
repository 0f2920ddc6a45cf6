"""Rate-limited reasons and guarded callbacks for the nodes (no rclpy import).

A node drops a bad message with a logged reason; a flood of bad messages must neither flood
the log nor kill the node. `RateLimitedLog` logs each kind of reason (its text with the
numbers taken out) at most once per `period` seconds and says how many like it were
suppressed meanwhile; `guarded` wraps a callback so that any exception it raises is logged
that way instead of ending the process (rclpy would otherwise let it end the spin).
"""
from __future__ import annotations

import re
import time
import traceback
from collections.abc import Callable
from typing import Any

_NUMBER = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?|nan|inf", re.IGNORECASE)


def reason_kind(text: str) -> str:
    """The text of a reason with its numbers replaced by '#' (one kind per call site)."""
    return _NUMBER.sub("#", text)[:120]


class RateLimitedLog:
    """Log `emit(text)` at most once per `period` s per kind of reason (see module doc)."""

    def __init__(self, emit: Callable[[str], Any], period: float = 1.0,
                 clock: Callable[[], float] = time.monotonic, max_kinds: int = 1024) -> None:
        self.emit = emit
        self.period = float(period)
        self.clock = clock
        self.max_kinds = max_kinds
        self.last: dict[str, float] = {}
        self.suppressed: dict[str, int] = {}
        self.count = 0  # every reason reported, logged or not

    def __call__(self, text: str) -> bool:
        """Report one reason; return True if it was logged now."""
        self.count += 1
        kind = reason_kind(text)
        now = self.clock()
        if kind in self.last and now - self.last[kind] < self.period:
            self.suppressed[kind] = self.suppressed.get(kind, 0) + 1
            return False
        n = self.suppressed.pop(kind, 0)
        self.last[kind] = now
        while len(self.last) > self.max_kinds:  # bounded memory under any flood
            old = next(iter(self.last))
            self.last.pop(old)
            self.suppressed.pop(old, None)
        self.emit(text + (f" ({n} more like it in the last {self.period:g} s)" if n else ""))
        return True


def guarded(callback: Callable[..., Any], report: Callable[[str], Any],
            what: str) -> Callable[..., Any]:
    """`callback` that reports any Exception as "<what> failed: <type>: <msg> (at file:line)"
    instead of raising it (KeyboardInterrupt / SystemExit still pass through)."""

    def run(*args: Any, **kwargs: Any) -> Any:
        try:
            return callback(*args, **kwargs)
        except Exception as err:  # noqa: BLE001 - a bad message must not end the node
            tb = traceback.extract_tb(err.__traceback__)
            where = f" (at {tb[-1].filename.rsplit('/', 1)[-1]}:{tb[-1].lineno})" if tb else ""
            report(f"{what} failed: {type(err).__name__}: {err}{where}")
            return None

    run.__name__ = getattr(callback, "__name__", what)
    return run
