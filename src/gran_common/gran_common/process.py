"""Child processes that do not outlive their parent (Linux prctl PR_SET_PDEATHSIG).

A worker pool's processes (the local engine's, a tuning sweep's) and a closed loop's nodes
would otherwise keep running when the process that started them is killed (SIGKILL, or a
SIGTERM that ends Python without its clean-up): they waste the cores and, worse, a resumed
run would then write the same episodes or bags beside them.
"""
from __future__ import annotations

import ctypes
import os
import signal

__all__ = ["die_with_parent"]

PR_SET_PDEATHSIG = 1  # prctl option (linux/prctl.h)


def die_with_parent(parent_pid: int | None = None, sig: int = signal.SIGTERM) -> None:
    """Ask the kernel to send `sig` to this process when its parent dies, even by SIGKILL
    (a no-op where prctl is unavailable). Call it in the child (a pool initializer, or
    before exec); with `parent_pid` (the parent's pid, passed in) a parent that died before
    the call ends this process at once."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0)
    except (OSError, AttributeError):
        return
    if parent_pid is not None and os.getppid() != parent_pid:
        os.kill(os.getpid(), int(sig))
