"""Thread policy of every process: torch intra-/inter-op, BLAS/OpenMP and Taichi CPU threads.

Why: on the 2-core machine a sim, a model node and a planner run at once. Left alone, each
library starts one worker per core and OpenMP workers spin while they wait, so under a load
average of ~4 a 5 s plan took 40-150 s (issue 10). Every entry point (nodes, CLIs, benches)
calls :func:`apply_thread_policy` first thing in its ``main()``; it sets

- ``OMP_NUM_THREADS``, ``OPENBLAS_NUM_THREADS``, ``MKL_NUM_THREADS`` and friends (effective for
  libraries that read them at load time, i.e. when numpy/torch are not imported yet; the
  project's ``env.sh`` sets the same default for every shell) and ``OMP_WAIT_POLICY=PASSIVE``
  (idle OpenMP workers sleep instead of spinning on a busy core);
- ``torch.set_num_threads`` (intra-op) and ``torch.set_num_interop_threads`` (1; only
  possible before torch's first parallel work, later calls keep the current value);
- the CPU thread cap that :func:`taichi_threads` hands to ``ti.init(cpu_max_num_threads=)``
  (gran_sim.ti_backend asks for it when its caller gives none).

Configuration, first match wins: the ``threads`` argument (a node parameter or a CLI
``--threads`` flag, see :func:`add_thread_argument`), the environment variable
``GRAN_THREADS`` (torch and BLAS) / ``GRAN_TAICHI_THREADS`` (Taichi; default: the same as
``GRAN_THREADS``), else 1. 0 means all cores (``os.cpu_count()``).
"""

from __future__ import annotations

import argparse
import os
import sys
from dataclasses import dataclass

__all__ = [
    "BLAS_VARIABLES",
    "ENV_THREADS",
    "ENV_TAICHI_THREADS",
    "ThreadPolicy",
    "add_thread_argument",
    "apply_thread_policy",
    "resolve_threads",
    "taichi_threads",
]

ENV_THREADS = "GRAN_THREADS"
ENV_TAICHI_THREADS = "GRAN_TAICHI_THREADS"
DEFAULT_THREADS = 1
BLAS_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
                  "BLIS_NUM_THREADS", "NUMEXPR_NUM_THREADS", "VECLIB_MAXIMUM_THREADS")


@dataclass(frozen=True)
class ThreadPolicy:
    """What :func:`apply_thread_policy` set (counts of threads)."""

    threads: int  # torch intra-op and BLAS/OpenMP
    interop_threads: int  # torch inter-op (what torch reports after the call)
    taichi_threads: int  # cap for ti.init(cpu_max_num_threads=)
    blas_env_effective: bool  # False if numpy was imported before (its BLAS kept its pool)


def _parse(value: object, source: str) -> int:
    try:
        n = int(str(value).strip())
    except ValueError:
        raise ValueError(f"{source} must be an integer >= 0 (0 = all cores), got "
                         f"{value!r}") from None
    if n < 0:
        raise ValueError(f"{source} must be an integer >= 0 (0 = all cores), got {n}")
    return n if n > 0 else (os.cpu_count() or 1)


def resolve_threads(threads: int | None = None, env: str = ENV_THREADS) -> int:
    """Thread count from the argument, else the environment variable ``env``, else 1."""
    if threads is not None:
        return _parse(threads, "threads")
    value = os.environ.get(env, "").strip()
    if value:
        return _parse(value, env)
    if env == ENV_TAICHI_THREADS:
        return resolve_threads(None, ENV_THREADS)
    return DEFAULT_THREADS


def taichi_threads(threads: int | None = None) -> int:
    """CPU thread cap for ``ti.init(cpu_max_num_threads=...)`` (see module docstring)."""
    return resolve_threads(threads, ENV_TAICHI_THREADS)


def apply_thread_policy(threads: int | None = None, taichi: int | None = None) -> ThreadPolicy:
    """Set the thread counts of this process (call first in every ``main()``).

    Args:
        threads: torch intra-op and BLAS threads (None: ``GRAN_THREADS``, else 1; 0: all).
        taichi: Taichi CPU threads (None: ``GRAN_TAICHI_THREADS``, else ``threads``).

    Returns:
        The ThreadPolicy in effect. The chosen counts are also written to ``GRAN_THREADS`` /
        ``GRAN_TAICHI_THREADS`` so that later library initialisations (gran_sim.ti_backend)
        and child processes follow them.
    """
    n = resolve_threads(threads)
    nt = resolve_threads(taichi, ENV_TAICHI_THREADS) if taichi is not None or \
        os.environ.get(ENV_TAICHI_THREADS, "").strip() else n
    os.environ[ENV_THREADS] = str(n)
    os.environ[ENV_TAICHI_THREADS] = str(nt)
    blas_effective = "numpy" not in sys.modules
    for var in BLAS_VARIABLES:
        os.environ[var] = str(n)
    os.environ["OMP_WAIT_POLICY"] = "PASSIVE"
    os.environ.setdefault("KMP_BLOCKTIME", "0")
    import torch

    torch.set_num_threads(n)
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:  # torch already ran parallel work: the pool stays as it is
        pass
    return ThreadPolicy(n, torch.get_num_interop_threads(), nt, blas_effective)


def add_thread_argument(parser: argparse.ArgumentParser) -> None:
    """Add ``--threads N`` (default: ``GRAN_THREADS``, else 1; 0 = all cores)."""
    parser.add_argument("--threads", type=int, default=None,
                        help=f"torch/BLAS/Taichi CPU threads of this process (default: "
                             f"${ENV_THREADS}, else {DEFAULT_THREADS}; 0 = all cores)")
