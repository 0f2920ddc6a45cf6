"""Launch-free test helpers: a private rclpy Context, an executor spun to a deadline, and
subprocess nodes started with `ros2 run` in this run's ROS_DOMAIN_ID on loopback."""
from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import time
from collections.abc import Callable, Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


@contextlib.contextmanager
def ros_context() -> Iterator[object]:
    """Yield an initialised private rclpy Context; shut it down afterwards."""
    import rclpy
    from rclpy.context import Context
    ctx = Context()
    rclpy.init(context=ctx)
    try:
        yield ctx
    finally:
        ctx.try_shutdown()


def spin_until(executor, condition: Callable[[], bool], timeout: float,
               step: float = 0.02) -> bool:
    """Spin `executor` until `condition()` is true or `timeout` seconds pass; return it."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        executor.spin_once(timeout_sec=step)
    return condition()


def node_env(**extra: str) -> dict[str, str]:
    """Environment for child processes: this run's domain, loopback-only DDS."""
    from gran_common.dds import dds_env
    env = dds_env()
    env.setdefault("ROS_DOMAIN_ID", "42")
    env["PYTHONUNBUFFERED"] = "1"
    env.update(extra)
    return env


class RosRun:
    """A `ros2 run <pkg> <exe> ...` child process with its output captured to a file."""

    def __init__(self, pkg: str, exe: str, *args: str, log_dir: Path, **env: str) -> None:
        self.name = f"{pkg}.{exe}"
        self.log_path = Path(log_dir) / f"{self.name}.log"
        self._log = open(self.log_path, "w")  # noqa: SIM115  (closed in stop())
        self.proc = subprocess.Popen(["ros2", "run", pkg, exe, *args], stdout=self._log,
                                     stderr=subprocess.STDOUT, env=node_env(**env),
                                     start_new_session=True)

    def log(self) -> str:
        """The process's output so far (also after stop())."""
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text()

    def alive(self) -> bool:
        return self.proc.poll() is None

    def send(self, sig: int) -> None:
        if self.alive():
            os.killpg(self.proc.pid, sig)

    def stop(self, sig: int = signal.SIGINT, timeout: float = 20.0) -> int:
        """Send `sig`, wait, escalate to SIGKILL; return the exit code."""
        if self.alive():
            self.send(sig)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.send(signal.SIGKILL)
                self.proc.wait(10)
        self._log.close()
        return self.proc.returncode
