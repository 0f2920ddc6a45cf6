"""Execution engines for embarrassingly parallel task maps: a local process pool or Ray.

One interface, `TaskEngine.map_unordered(fn, items)`, runs `fn(item)` for every item and
yields `(index, result)` pairs as tasks finish. The callers (dataset generation, the target
suite, an on-policy aggregation round) keep all effects inside `fn`, which writes through
the atomic staging of gran_common.bagio (or its own os.replace), so a task that is run
again after a crash finds its finished outputs and a half-written output never looks done.

Engines:
- "local" (default): `workers` == 1 runs the tasks in this process; more use a `spawn`
  process pool (Taichi and ROS runtimes must not be forked). A task whose worker process
  dies (a segfault in a native library, the OOM killer) is run again in a fresh process,
  up to `max_retries` times, as Ray does (each worker has its own single-process pool, so
  a death is charged to the task that caused it, never to one that ran beside it); an
  exception raised by `fn` is re-raised. (A multiprocessing.Pool would wait forever for
  the lost task: a 420-episode dataset hung at 404 when two Taichi workers segfaulted,
  21 Dec 2026.)
- "ray": Ray tasks. Without an address a private single-node Ray instance is started for
  this process only: `num_cpus` fixed, no dashboard, every socket on 127.0.0.1, a private
  temporary directory under /tmp (so concurrent runs never share a session) and random free
  ports. With `address` ("HOST:PORT" of a running head) the tasks go to that cluster. A task
  whose worker process (or node) dies is retried up to `max_retries` times by Ray; an
  exception raised by `fn` itself is not retried (it would fail the same way again) and is
  re-raised here. Ray is imported only when this engine is built, so nothing else needs it.

`fn` and the items must be picklable (`fn` a module-level function of an installed package:
Ray and `spawn` workers import it by name).
"""
from __future__ import annotations

import ipaddress
import multiprocessing as mp
import os
import shutil
import socket
import tempfile
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any

from gran_common.process import die_with_parent

ENGINES = ("local", "ray")


class EngineError(RuntimeError):
    """An engine could not be started or a task could not be completed."""


class TaskEngine:
    """Runs `fn(item)` for a list of items; see the module docstring."""

    name = "base"

    def map_unordered(self, fn: Callable[[Any], Any], items: Sequence[Any]
                      ) -> Iterator[tuple[int, Any]]:
        """Yield (index into items, fn(item)) in completion order; every index once."""
        raise NotImplementedError

    def map(self, fn: Callable[[Any], Any], items: Sequence[Any]) -> list[Any]:
        """[fn(item) for item in items], computed by the engine, in the order of items."""
        out: dict[int, Any] = dict(self.map_unordered(fn, items))
        return [out[i] for i in range(len(items))]

    @property
    def parallelism(self) -> int:
        """Number of tasks that run at the same time (CPU slots)."""
        return 1

    def close(self) -> None:
        """Release the workers (and a Ray instance this engine started)."""

    def __enter__(self) -> TaskEngine:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _apply(fn: Callable[[Any], Any], item: Any) -> Any:
    """fn(item): the one Ray remote function (fn may be any picklable callable)."""
    return fn(item)


class LocalEngine(TaskEngine):
    """In-process (workers == 1) or `workers` `spawn` worker processes, each in its own
    single-worker pool; a task whose worker died is retried up to `max_retries` times in a
    fresh process, and a task that kills its worker more often fails with EngineError."""

    name = "local"

    def __init__(self, workers: int = 1, max_retries: int = 3) -> None:
        if int(workers) < 1:
            raise ValueError(f"workers = {workers} must be >= 1")
        if int(max_retries) < 0:
            raise ValueError(f"max_retries = {max_retries} must be >= 0")
        self.workers = int(workers)
        self.max_retries = int(max_retries)

    @property
    def parallelism(self) -> int:
        return self.workers

    def map_unordered(self, fn: Callable[[Any], Any], items: Sequence[Any]
                      ) -> Iterator[tuple[int, Any]]:
        items = list(items)
        if self.workers == 1 or len(items) <= 1:
            for i, item in enumerate(items):
                yield i, fn(item)
            return
        # One single-worker pool per slot, each running one task at a time: a worker that
        # dies takes down only its own pool, and the death is charged to the one task it
        # ran (one shared pool loses every running task with it, and a retry could then
        # blame a task that was only running beside the crashing one).
        ctx = mp.get_context("spawn")
        queue = list(range(len(items)))  # waiting task indices, run in index order
        deaths = dict.fromkeys(queue, 0)
        idle: list[ProcessPoolExecutor] = []
        running: dict[Future, tuple[int, ProcessPoolExecutor]] = {}
        finished = False
        try:
            for _ in range(min(self.workers, len(items))):
                idle.append(self._new_pool(ctx))
            while queue or running:
                while queue and idle:
                    i = queue.pop(0)
                    pool = idle.pop()
                    running[pool.submit(fn, items[i])] = (i, pool)
                done, _ = wait(running, return_when=FIRST_COMPLETED)
                for fut in sorted(done, key=lambda f: running[f][0]):
                    i, pool = running.pop(fut)
                    if isinstance(fut.exception(), BrokenProcessPool):
                        # this task's worker died (a segfault, the OOM killer, os._exit)
                        pool.shutdown(wait=False, cancel_futures=True)
                        deaths[i] += 1
                        if deaths[i] > self.max_retries:
                            raise EngineError(
                                f"task {i} killed its worker process {deaths[i]} times "
                                f"(max_retries = {self.max_retries})") from None
                        queue.insert(0, i)  # run again first, in a fresh process
                        idle.append(self._new_pool(ctx))
                        continue
                    idle.append(pool)  # back in the clean-up's list before a re-raise
                    yield i, fut.result()  # re-raises an exception of fn itself
            finished = True
        finally:
            pools = idle + [pool for _, pool in running.values()]
            for pool in pools:
                if not finished:  # interrupted, a task raised, or the caller stopped early:
                    _terminate_workers(pool)  # do not leave tasks running
                pool.shutdown(wait=finished, cancel_futures=True)

    @staticmethod
    def _new_pool(ctx: Any) -> ProcessPoolExecutor:
        # the worker dies with this process, also when it is killed (gran_common.process)
        return ProcessPoolExecutor(max_workers=1, mp_context=ctx, initializer=die_with_parent,
                                   initargs=(os.getpid(),))


def _terminate_workers(pool: ProcessPoolExecutor) -> None:
    """SIGTERM the pool's worker processes (ProcessPoolExecutor has no terminate())."""
    for proc in list((getattr(pool, "_processes", None) or {}).values()):
        if proc.is_alive():
            proc.terminate()


def is_loopback_address(address: str) -> bool:
    """True if "HOST:PORT" (or HOST) names this host's loopback (127.0.0.0/8, ::1, localhost)."""
    host = address.rsplit(":", 1)[0] if address.count(":") == 1 else address
    host = host.strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def loopback_ray_env() -> dict[str, str]:
    """Environment that makes Ray processes use (and bind to) 127.0.0.1 only.

    Ray takes the loopback address as the node address only when its "cluster" IP detection
    is off (RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0); its gRPC servers then listen on
    127.0.0.1. Usage statistics are off (nothing leaves the host).
    """
    return {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0", "RAY_USAGE_STATS_ENABLED": "0"}


def _import_ray() -> Any:
    try:
        import ray
    except ImportError as err:  # pragma: no cover - ray is in the lock file
        raise EngineError("--engine ray needs the `ray` package (requirements/lock.txt); "
                          "install it or use --engine local") from err
    return ray


class RayEngine(TaskEngine):
    """Ray tasks on a private local instance or on the cluster at `address`.

    address: "HOST:PORT" of a running Ray head (GCS), or None for a private instance.
    num_cpus: CPU slots of the private instance (ignored with an address).
    task_cpus: CPUs each task reserves (Ray schedules at most num_cpus / task_cpus at once).
    max_retries: retries of a task whose worker process or node died.
    object_store_mb: object store of the private instance [MiB] (results are small).
    """

    name = "ray"

    def __init__(self, address: str | None = None, num_cpus: int = 2, task_cpus: float = 1.0,
                 max_retries: int = 3, object_store_mb: int = 100) -> None:
        if address is None and int(num_cpus) < 1:
            raise ValueError(f"num_cpus = {num_cpus} must be >= 1")
        if task_cpus <= 0:
            raise ValueError(f"task_cpus = {task_cpus} must be > 0")
        if max_retries < 0:
            raise ValueError(f"max_retries = {max_retries} must be >= 0")
        local = address is None or is_loopback_address(address)
        if local:  # for the processes Ray starts (they import ray afresh) ...
            os.environ.update(loopback_ray_env())
        self._ray = ray = _import_ray()
        if local:  # ... and for this one, where ray may have been imported before
            from ray._private import ray_constants
            ray_constants.ENABLE_RAY_CLUSTER = False
        self.task_cpus = float(task_cpus)
        self.max_retries = int(max_retries)
        self._temp_dir: str | None = None
        self._owns = not ray.is_initialized()
        if self._owns:
            kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False,
                                      "logging_level": "WARNING", "configure_logging": True}
            if local:
                kwargs["_node_ip_address"] = "127.0.0.1"
            try:
                if address is None:
                    # short path: Ray's unix sockets live below it (108-byte limit)
                    self._temp_dir = tempfile.mkdtemp(prefix="gran_ray_", dir="/tmp")
                    ray.init(num_cpus=int(num_cpus), object_store_memory=object_store_mb << 20,
                             _temp_dir=self._temp_dir, **kwargs)
                else:
                    ray.init(address=address, **kwargs)
            except Exception as err:
                self._cleanup_temp()
                where = f"the Ray cluster at {address!r}" if address else "a local Ray instance"
                raise EngineError(f"could not start or join {where}: "
                                  f"{type(err).__name__}: {err}") from err
        self._apply = ray.remote(num_cpus=self.task_cpus, max_retries=self.max_retries,
                                 retry_exceptions=False)(_apply)

    @property
    def parallelism(self) -> int:
        cpus = self._ray.cluster_resources().get("CPU", 1.0)
        return max(1, int(cpus // self.task_cpus))

    def map_unordered(self, fn: Callable[[Any], Any], items: Sequence[Any]
                      ) -> Iterator[tuple[int, Any]]:
        ray = self._ray
        # named after fn: Ray shows a running task as process title "ray::<name>"
        remote = self._apply.options(name=getattr(fn, "__name__", "task"))
        fn_ref = ray.put(fn)
        refs = {remote.remote(fn_ref, item): i for i, item in enumerate(items)}
        try:
            while refs:
                ready, _ = ray.wait(list(refs), num_returns=1)
                for ref in ready:
                    index = refs.pop(ref)
                    try:
                        result = ray.get(ref)
                    except ray.exceptions.RayTaskError as err:
                        raise err.as_instanceof_cause() from None
                    except (ray.exceptions.WorkerCrashedError,
                            ray.exceptions.NodeDiedError) as err:
                        raise EngineError(f"task {index} failed {self.max_retries + 1} times "
                                          f"(worker died each time): {err}") from err
                    yield index, result
        finally:
            for ref in refs:  # interrupted or failed: do not leave tasks running
                ray.cancel(ref, force=True)

    def _cleanup_temp(self) -> None:
        if self._temp_dir:
            shutil.rmtree(self._temp_dir, ignore_errors=True)
            self._temp_dir = None

    def close(self) -> None:
        if self._owns and self._ray.is_initialized():
            self._ray.shutdown()
        self._owns = False
        self._cleanup_temp()


def make_engine(name: str = "local", workers: int = 1, address: str | None = None,
                max_retries: int = 3, task_cpus: float = 1.0) -> TaskEngine:
    """Engine by name: "local" (process pool of `workers`) or "ray" (`address` or a private
    instance with `workers` CPUs)."""
    if name not in ENGINES:
        raise ValueError(f"engine {name!r} is unknown: choose one of {list(ENGINES)}")
    if name == "local":
        if address:
            raise ValueError(f"--address {address!r} is only used with --engine ray")
        return LocalEngine(workers, max_retries=max_retries)
    return RayEngine(address=address, num_cpus=workers, task_cpus=task_cpus,
                     max_retries=max_retries)


def free_loopback_port() -> int:
    """A TCP port that was free on 127.0.0.1 a moment ago (for tests and torchrun)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def add_engine_arguments(parser: Any, workers_help: str = "worker processes / Ray CPUs"
                         ) -> None:
    """The shared CLI options: --engine, --address, --workers, --max-retries."""
    parser.add_argument("--engine", default="local", choices=ENGINES,
                        help="local: process pool on this machine; ray: Ray tasks")
    parser.add_argument("--address", default=None,
                        help="Ray head HOST:PORT to join (--engine ray); without it a private "
                        "local Ray instance on 127.0.0.1 with --workers CPUs is started")
    parser.add_argument("--workers", type=int, default=1, help=workers_help)
    parser.add_argument("--max-retries", type=int, default=3,
                        help="retries of a task whose worker process died (local and Ray)")


def engine_from_args(args: Any) -> TaskEngine:
    """make_engine from the options added by add_engine_arguments."""
    return make_engine(args.engine, workers=args.workers, address=args.address,
                       max_retries=args.max_retries)


def iter_chunks(items: Sequence[Any], size: int) -> Iterable[tuple[Any, ...]]:
    """Consecutive tuples of `size` items (the last one shorter)."""
    if size < 1:
        raise ValueError(f"chunk size = {size} must be >= 1")
    return [tuple(items[i:i + size]) for i in range(0, len(items), size)]
