"""ROS_DOMAIN_ID leases: a domain id unique on this host for as long as a run holds it.

Parallel closed-loop runs on one host (a target suite on a process pool or on the Ray workers
of one node) must not see each other's topics. Each run takes a lease: an exclusive
`flock` on LOCK_DIR/<id>.lock for an id in 1..101 (the ids whose DDS ports stay below the
Linux ephemeral range). The kernel drops the lock when the holder exits, killed or not, so a
crashed run never leaks its id. Together with the project's loopback-only DDS settings
(gran_common.dds: the Fast DDS loopback profile, discovery on 127.0.0.1 only) runs on
different hosts never meet either.
"""
from __future__ import annotations

import fcntl
import os
import random
from pathlib import Path

LOCK_DIR = Path("/tmp/gran_ros_domains")
DOMAIN_IDS = range(1, 102)


class DomainLeaseError(RuntimeError):
    """Every domain id of the range is held by another run on this host."""


class DomainLease:
    """Holds one ROS_DOMAIN_ID of this host until close() (or the process ends).

    avoid: ids not to take (default: this process's own ROS_DOMAIN_ID, so a run never joins
    the domain of the process that started it). lock_dir: where the lock files live.
    """

    def __init__(self, avoid: set[int] | None = None, lock_dir: Path | str = LOCK_DIR,
                 rng: random.Random | None = None) -> None:
        if avoid is None:
            own = os.environ.get("ROS_DOMAIN_ID", "")
            avoid = {int(own)} if own.isdigit() else set()
        self.lock_dir = Path(lock_dir)
        self.lock_dir.mkdir(parents=True, exist_ok=True)
        ids = [i for i in DOMAIN_IDS if i not in avoid]
        (rng or random.SystemRandom()).shuffle(ids)  # few collisions between allocators
        self.domain_id = -1
        self._fd: int | None = None
        for i in ids:
            fd = os.open(self.lock_dir / f"{i}.lock", os.O_CREAT | os.O_RDWR, 0o666)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                continue
            os.ftruncate(fd, 0)
            os.write(fd, f"{os.getpid()}\n".encode())
            self.domain_id, self._fd = i, fd
            return
        raise DomainLeaseError(f"all {len(ids)} ROS domain ids {DOMAIN_IDS.start}.."
                               f"{DOMAIN_IDS.stop - 1} (less {sorted(avoid)}) are held by "
                               f"other runs on this host (locks in {self.lock_dir}); run "
                               f"fewer at once")

    def env(self, base: dict[str, str] | None = None) -> dict[str, str]:
        """`base` (default os.environ) with this lease's domain id and the project's
        loopback-only DDS settings (gran_common.dds.dds_env)."""
        from gran_common.dds import dds_env

        env = dds_env(os.environ if base is None else base)
        env["ROS_DOMAIN_ID"] = str(self.domain_id)
        return env

    def close(self) -> None:
        """Give the id back (idempotent)."""
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> DomainLease:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
