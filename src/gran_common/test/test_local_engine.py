"""The local process-pool engine survives workers that die: a task whose worker process is
killed (here: os._exit, as a segfault in a native library or the OOM killer would) runs
again in a fresh pool and every result arrives once; a task that kills its worker every
time fails with an EngineError naming it instead of hanging; an exception raised by the
task itself is re-raised as itself and not retried."""
from __future__ import annotations

import os
import time
from pathlib import Path

import pytest

from gran_common.engine import EngineError, LocalEngine


def _square_or_die(arg: tuple[str, int, str]) -> int:
    """value**2; mode "once": the first attempt of value 2 kills its worker process;
    "always": every attempt of value 2 does; "raise": value 2 raises ValueError. Value 1
    records each attempt and takes 1 s, so that it is running when value 2 dies."""
    marker_dir, value, mode = arg
    if value == 1:
        (Path(marker_dir) / f"neighbour_{os.getpid()}_{time.monotonic_ns()}").touch()
        time.sleep(1.0)
    if value == 2:
        marker = Path(marker_dir) / f"attempt_{os.getpid()}"
        attempts = len(list(Path(marker_dir).glob("attempt_*")))
        marker.touch()
        if mode == "raise":
            raise ValueError(f"bad value {value}")
        if mode == "always" or (mode == "once" and attempts == 0):
            os._exit(13)
    return value * value


def test_dead_worker_task_is_rerun(tmp_path):
    items = [(str(tmp_path), v, "once") for v in range(6)]
    out = list(LocalEngine(2, max_retries=2).map_unordered(_square_or_die, items))
    assert sorted(i for i, _ in out) == list(range(6)), out  # every index exactly once
    assert dict(out) == {i: i * i for i in range(6)}
    assert len(list(tmp_path.glob("attempt_*"))) == 2  # crashed once, then succeeded
    # the task running beside the crash was not lost with it: it ran once
    assert len(list(tmp_path.glob("neighbour_*"))) == 1


def test_task_that_always_kills_its_worker_fails_naming_it(tmp_path):
    items = [(str(tmp_path), v, "always") for v in range(4)]
    # task 1 runs beside every death of task 2 and must never be the one blamed
    with pytest.raises(EngineError, match=r"task 2 killed its worker process 2 times "
                                          r"\(max_retries = 1\)"):
        list(LocalEngine(2, max_retries=1).map_unordered(_square_or_die, items))
    assert len(list(tmp_path.glob("attempt_*"))) == 2  # the first run and one retry


def test_task_exception_is_reraised_not_retried(tmp_path):
    items = [(str(tmp_path), v, "raise") for v in range(4)]
    with pytest.raises(ValueError, match="bad value 2"):
        LocalEngine(2, max_retries=3).map(_square_or_die, items)
    assert len(list(tmp_path.glob("attempt_*"))) == 1
    # no worker outlives the raise, the raising task's own included
    import multiprocessing as mp
    deadline = time.monotonic() + 10
    while mp.active_children() and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not mp.active_children()


def test_bad_arguments_name_the_value():
    with pytest.raises(ValueError, match="workers = 0 must be >= 1"):
        LocalEngine(0)
    with pytest.raises(ValueError, match="max_retries = -1 must be >= 0"):
        LocalEngine(2, max_retries=-1)


def _record_pid_and_sleep(arg: tuple[str, int]) -> int:
    marker_dir, value = arg
    (Path(marker_dir) / f"worker_{os.getpid()}").touch()
    time.sleep(120)
    return value


def test_workers_die_with_a_killed_parent(tmp_path):
    """SIGKILL of the process that runs the engine (no clean-up runs) takes its pool's
    workers with it (gran_common.process.die_with_parent): a resumed run must not find the
    killed run's workers still writing beside it."""
    import signal
    import subprocess
    import sys
    import textwrap

    code = textwrap.dedent(f"""
        import sys
        sys.path.insert(0, {str(Path(__file__).parent)!r})
        from gran_common.engine import LocalEngine
        from test_local_engine import _record_pid_and_sleep
        items = [({str(tmp_path)!r}, v) for v in range(2)]
        list(LocalEngine(2).map_unordered(_record_pid_and_sleep, items))
    """)
    parent = subprocess.Popen([sys.executable, "-c", code])
    try:
        deadline = time.monotonic() + 60
        while len(list(tmp_path.glob("worker_*"))) < 2 and time.monotonic() < deadline:
            time.sleep(0.1)
        pids = [int(p.name.split("_")[1]) for p in tmp_path.glob("worker_*")]
        assert len(pids) == 2, f"workers did not start: {pids}"
        parent.send_signal(signal.SIGKILL)
        parent.wait(10)

        def alive(pid: int) -> bool:
            try:
                with open(f"/proc/{pid}/stat") as f:
                    return f.read().split()[2] != "Z"
            except FileNotFoundError:
                return False

        deadline = time.monotonic() + 10
        while any(alive(p) for p in pids) and time.monotonic() < deadline:
            time.sleep(0.1)
        left = [p for p in pids if alive(p)]
        assert not left, f"workers {left} outlived their killed parent"
    finally:
        if parent.poll() is None:
            parent.kill()
        for p in tmp_path.glob("worker_*"):
            try:
                os.kill(int(p.name.split("_")[1]), 9)
            except ProcessLookupError:
                pass
