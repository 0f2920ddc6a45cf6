"""Dataset generation on a two-node Ray cluster on this machine (a head and a second worker
node, both started with `ray start` on 127.0.0.1, random free ports): the bags are the same
bytes as the local path's, a worker process killed mid-job is retried by Ray with nothing
lost or duplicated, and a driver killed mid-run resumes like the local path."""
from __future__ import annotations

import hashlib
import json
import os
import secrets
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from gran_common.engine import free_loopback_port, loopback_ray_env
from rosutil import node_env

pytest.importorskip("ray")

GEN = ["--design", "small", "--batch-size", "2", "--no-progress",
       "--set", "scene.n_particles=150", "--set", "sim.controlled_steps=24"]
NUM_EPISODES = 8
TASK = "ray::_run_job"  # Ray's process title of a worker executing gran_sim.dataset._run_job
WORKER_START = """
import sys
import ray._private.services as services
services.get_node_ip_address = lambda address=None: "127.0.0.1"
from ray.scripts.scripts import main
sys.argv[0] = "ray"
sys.exit(main())
"""
NODES_PROBE = """
import time, ray
ray.init(address={address!r}, _node_ip_address="127.0.0.1", logging_level="ERROR")
for _ in range(100):
    alive = sum(x["Alive"] for x in ray.nodes())
    if alive >= {n}:
        break
    time.sleep(0.3)
print(alive)
"""


TOKEN = secrets.token_hex(32)  # this test's cluster only accepts clients that know it


def ray_env() -> dict[str, str]:
    env = node_env(**loopback_ray_env(), RAY_AUTH_MODE="token", RAY_AUTH_TOKEN=TOKEN)
    env.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    return env


def generate_cmd(out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "gran_sim.generate_dataset", "--out", str(out), *GEN, *extra]


def bag_hashes(out: Path) -> dict[str, str]:
    """episode id -> sha256 of all bytes of its bag directory (files in name order)."""
    result = {}
    for d in sorted((out / "episodes").iterdir()):
        h = hashlib.sha256()
        for f in sorted(d.rglob("*")):
            h.update(f.name.encode() + f.read_bytes())
        result[d.name] = h.hexdigest()
    return result


def check_manifest(out: Path) -> None:
    """Manifest consistent with the disk: every design episode done once, no staging left."""
    m = json.loads((out / "manifest.json").read_text())
    ids = [e["episode_id"] for e in m["episodes"]]
    assert len(ids) == len(set(ids)) == m["num_episodes"] == NUM_EPISODES
    assert m["num_done"] == NUM_EPISODES and {e["status"] for e in m["episodes"]} == {"done"}
    on_disk = sorted(p.name for p in (out / "episodes").iterdir())
    assert on_disk == sorted(ids), f"stray or missing entries: {on_disk}"


def process_table() -> list[tuple[int, int, int, str]]:
    """(pid, ppid, pgid, args) of every process."""
    res = subprocess.run(["ps", "-ww", "-eo", "pid=,ppid=,pgid=,args="], capture_output=True,
                         text=True)
    rows = []
    for line in res.stdout.splitlines():
        pid, ppid, pgid, *args = line.split(None, 3)
        rows.append((int(pid), int(ppid), int(pgid), args[0] if args else ""))
    return rows


class RayCluster:
    """`ray start --block` head + worker node on 127.0.0.1 with a token of this test, each in
    its own process group; stopping kills exactly these processes and their descendants (no
    `ray stop`, which would hit every cluster of the host)."""

    def __init__(self) -> None:
        self.procs: list[subprocess.Popen] = []
        self.temp = tempfile.mkdtemp(prefix="gran_rt_", dir="/tmp")  # short: unix sockets
        try:
            self._launch()
        except BaseException:
            self.stop()
            raise

    def _launch(self) -> None:
        self.port = free_loopback_port()
        self.address = f"127.0.0.1:{self.port}"
        common = ["--block", "--num-cpus=1", "--disable-usage-stats"]
        self._start(["--head", f"--port={self.port}", "--node-ip-address=127.0.0.1",
                     "--include-dashboard=false", f"--temp-dir={self.temp}",
                     f"--dashboard-agent-listen-port={free_loopback_port()}", *common],
                    "head", ray_env())
        self._wait_nodes(1)
        # `ray start` of a worker node refuses to run with Ray's cluster IP detection off,
        # and with it on it swaps 127.0.0.1 for the host's outward address: WORKER_START
        # keeps the detection on and makes it answer 127.0.0.1 (a real node has a real IP).
        env = ray_env()
        del env["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"]
        self._start([f"--address={self.address}", "--node-ip-address=127.0.0.1",
                     f"--dashboard-agent-listen-port={free_loopback_port()}", *common],
                    "worker", env, launcher=[sys.executable, "-c", WORKER_START])
        self._wait_nodes(2)

    def _start(self, args: list[str], name: str, env: dict[str, str],
               launcher: list[str] | None = None) -> None:
        log = open(Path(self.temp) / f"{name}.log", "w")  # noqa: SIM115 - lives with the node
        self.procs.append(subprocess.Popen([*(launcher or ["ray"]), "start", *args],
                                           stdout=log, stderr=subprocess.STDOUT, env=env,
                                           start_new_session=True))

    def _wait_nodes(self, n: int, timeout: float = 90.0) -> None:
        """Wait for `ray start` to say it started, then until the cluster has n live nodes."""
        deadline = time.monotonic() + timeout
        logs = sorted(Path(self.temp).glob("*.log"))
        while not all("Ray runtime started" in f.read_text() for f in logs):
            for p in self.procs:
                assert p.poll() is None, f"ray start exited: {self.log()}"
            assert time.monotonic() < deadline, f"ray start did not finish: {self.log()}"
            time.sleep(0.3)
        probe = NODES_PROBE.format(address=self.address, n=n)
        res = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                             env=ray_env(), timeout=max(10.0, deadline - time.monotonic()))
        assert res.stdout.strip().splitlines()[-1:] == [str(n)], res.stderr[-2000:] + self.log()

    def processes(self) -> dict[int, str]:
        """pid -> args of the node processes and their descendants (Ray workers run in
        process groups of their own, so the groups alone do not find them)."""
        table = process_table()
        ours = {pid: args for pid, _, pgid, args in table
                if pgid in {p.pid for p in self.procs}}  # start_new_session: pid == pgid
        grew = True
        while grew:
            new = {pid: args for pid, ppid, _, args in table if ppid in ours and pid not in ours}
            ours.update(new)
            grew = bool(new)
        return ours

    def task_pids(self) -> list[int]:
        """Worker processes of this cluster that execute a generation job right now."""
        return sorted(pid for pid, args in self.processes().items() if args.startswith(TASK))

    def listening_outside_loopback(self) -> list[str]:
        """Sockets of this cluster's processes listening on a non-loopback address."""
        res = subprocess.run(["ss", "-ltnpH"], capture_output=True, text=True)
        ours = [str(pid) for pid in self.processes()]
        bad = []
        for line in res.stdout.splitlines():
            local = line.split()[3]
            host = local.rsplit(":", 1)[0].strip("[]")
            if any(f"pid={pid}," in line for pid in ours) and host not in (
                    "127.0.0.1", "::1", "::ffff:127.0.0.1"):
                bad.append(line)
        return bad

    def log(self) -> str:
        return "".join(p.read_text()[-1500:] for p in Path(self.temp).glob("*.log"))

    def stop(self) -> None:
        workers = [pid for pid in self.processes() if pid not in {p.pid for p in self.procs}]
        for p in reversed(self.procs):
            for sig in (signal.SIGTERM, signal.SIGKILL):
                try:
                    os.killpg(p.pid, sig)
                except ProcessLookupError:
                    break
                try:
                    p.wait(5)
                    time.sleep(0.5)  # let the group's other processes go
                except subprocess.TimeoutExpired:
                    continue
        for pid in workers:  # workers outside the groups that outlived their raylet
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        shutil.rmtree(self.temp, ignore_errors=True)


@pytest.fixture(scope="module")
def local_reference(tmp_path_factory) -> dict[str, str]:
    out = tmp_path_factory.mktemp("local") / "data"
    res = subprocess.run(generate_cmd(out), capture_output=True, text=True, env=ray_env(),
                         timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    check_manifest(out)
    return bag_hashes(out)


@pytest.fixture(scope="module")
def cluster():
    if shutil.which("ray") is None or shutil.which("ss") is None:
        pytest.skip("the `ray` CLI or `ss` is not installed")
    c = RayCluster()
    try:
        yield c
    finally:
        c.stop()


def test_two_node_cluster_survives_killed_worker(cluster, local_reference, tmp_path):
    assert not cluster.listening_outside_loopback()
    out = tmp_path / "data"
    driver = subprocess.Popen(generate_cmd(out, "--engine", "ray", "--address",
                                           cluster.address, "--max-retries", "3"),
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              env=ray_env())
    killed = None
    deadline = time.monotonic() + 120
    while killed is None and driver.poll() is None and time.monotonic() < deadline:
        pids = cluster.task_pids()
        if pids:
            time.sleep(1.0)  # inside the job: Taichi compiling or simulating
            if pids[0] in cluster.task_pids():
                os.kill(pids[0], signal.SIGKILL)
                killed = pids[0]
        time.sleep(0.1)
    outside = cluster.listening_outside_loopback()  # now with the workers running jobs
    stdout, stderr = driver.communicate(timeout=300)
    assert killed is not None, f"no running job was seen to kill: {stderr[-2000:]}"
    assert not outside, outside
    assert driver.returncode == 0, stderr[-3000:] + cluster.log()
    summary = json.loads(stdout.strip().splitlines()[-1])
    assert summary["generated"] == NUM_EPISODES and summary["skipped"] == 0
    check_manifest(out)
    assert bag_hashes(out) == local_reference


def test_killed_driver_resumes(cluster, local_reference, tmp_path):
    out = tmp_path / "data"
    cmd = generate_cmd(out, "--engine", "ray", "--address", cluster.address)
    driver = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                              env=ray_env(), start_new_session=True)
    manifest = out / "manifest.json"
    deadline = time.monotonic() + 120
    while driver.poll() is None and time.monotonic() < deadline:
        if manifest.exists() and json.loads(manifest.read_text())["num_done"] >= 2:
            break
        time.sleep(0.2)
    assert driver.poll() is None, "the driver finished before it could be killed"
    os.killpg(driver.pid, signal.SIGKILL)
    driver.wait(30)
    res = subprocess.run(cmd, capture_output=True, text=True, env=ray_env(), timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    summary = json.loads(res.stdout.strip().splitlines()[-1])
    assert summary["skipped"] >= 2 and summary["generated"] + summary["skipped"] == 8
    check_manifest(out)
    assert bag_hashes(out) == local_reference


def test_task_map_on_both_engines():
    """The generic task map (what an on-policy round uses): results in item order, a task's
    own exception re-raised as itself (not retried), the private Ray instance on loopback."""
    import math

    from gran_common.engine import LocalEngine, RayEngine, make_engine

    items = [4.0, 9.0, 16.0]
    assert LocalEngine(2).map(math.sqrt, items) == [2.0, 3.0, 4.0]
    with pytest.raises(ValueError, match="engine 'dask' is unknown"):
        make_engine("dask")
    with pytest.raises(ValueError, match="only used with --engine ray"):
        make_engine("local", address="127.0.0.1:6379")
    with RayEngine(num_cpus=1) as engine:
        assert engine.map(math.sqrt, items) == [2.0, 3.0, 4.0]
        with pytest.raises(ValueError, match="math domain error"):
            engine.map(math.sqrt, [-1.0])
        assert engine._temp_dir is not None  # a private instance, not a joined cluster
        pids = {pid for pid, _, _, args in process_table() if engine._temp_dir in args}
        res = subprocess.run(["ss", "-ltnpH"], capture_output=True, text=True)
        mine = [line for line in res.stdout.splitlines()
                if any(f"pid={pid}," in line for pid in pids)]
        assert mine, f"no listening socket of the private Ray instance: {pids} {res.stdout}"
        hosts = {line.split()[3].rsplit(":", 1)[0].strip("[]") for line in mine}
        assert hosts <= {"127.0.0.1", "::ffff:127.0.0.1", "::1"}, hosts
