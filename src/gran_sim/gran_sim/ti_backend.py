"""One-time Taichi initialisation that respects the chosen backend (CPU by default)."""

from __future__ import annotations

import taichi as ti

_STATE: dict[str, object] = {}

_ARCH = {"cpu": "cpu", "cuda": "cuda", "gpu": "gpu", "vulkan": "vulkan", "metal": "metal"}


def ensure_taichi(arch: str = "cpu", num_threads: int | None = None) -> str:
    """Initialise Taichi once for `arch` ("cpu" default, or "cuda", "gpu", ...).

    A later call with the same arch is a no-op. A later call with another arch raises
    RuntimeError, because re-initialising Taichi would invalidate the fields of every live
    simulator. `num_threads` caps the CPU threads (None: gran_common.threads.taichi_threads()).
    Returns the arch in use.
    """
    if arch not in _ARCH:
        raise ValueError(f"arch = {arch!r} is not allowed: choose one of {sorted(_ARCH)}")
    if "arch" in _STATE:
        if _STATE["arch"] != arch:
            raise RuntimeError(f"taichi is already initialised for arch {_STATE['arch']!r}; "
                               f"cannot switch to {arch!r} in the same process")
        return arch
    kwargs: dict[str, object] = {"arch": getattr(ti, _ARCH[arch]), "default_fp": ti.f32,
                                 "log_level": ti.WARN}
    if num_threads is None:  # the process's thread policy (GRAN_TAICHI_THREADS, default 1)
        from gran_common.threads import taichi_threads

        num_threads = taichi_threads()
    if arch == "cpu":
        kwargs["cpu_max_num_threads"] = int(num_threads)
    ti.init(**kwargs)
    _STATE["arch"] = arch
    _STATE["threads"] = int(num_threads)
    return arch


def current_arch() -> str | None:
    """The arch Taichi was initialised with by `ensure_taichi`, or None."""
    return _STATE.get("arch")  # type: ignore[return-value]


def single_cpu_thread() -> bool:
    """True if Taichi runs on the CPU with one thread (the project's default per process).

    A parallel loop then runs on one thread anyway; a serialised loop saves the task
    dispatch and lets Taichi turn its atomic additions into plain ones (measured on a 2-core
    AMD EPYC: a P2G-like scatter of 27 integer additions per particle, 8192 particles, 802 us
    atomic, 219 us plain).
    """
    return _STATE.get("arch") == "cpu" and _STATE.get("threads") == 1
