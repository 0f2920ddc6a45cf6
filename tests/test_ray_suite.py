"""Target suite on an engine: ROS_DOMAIN_ID leases unique per host (also across processes,
released when the holder dies), and a two-case suite on a private Ray instance whose
parallel closed-loop runs each get their own domain and report into suite_results.json."""
from __future__ import annotations

import json
import os
import random
import subprocess
import sys
from pathlib import Path

import pytest

from gran_common.ros_domain import DOMAIN_IDS, DomainLease, DomainLeaseError
from rosutil import ROOT, node_env

HOLD = """
import sys, time
from gran_common.ros_domain import DomainLease
lease = DomainLease(avoid=set(), lock_dir=sys.argv[1])
print(lease.domain_id, flush=True)
time.sleep(60)
"""


def test_leases_are_unique_and_come_back(tmp_path):
    held = [DomainLease(avoid=set(), lock_dir=tmp_path, rng=random.Random(i))
            for i in range(len(DOMAIN_IDS) - 1)]
    ids = {lease.domain_id for lease in held}
    assert len(ids) == len(held) and ids <= set(DOMAIN_IDS)
    last = DomainLease(avoid=set(), lock_dir=tmp_path)
    assert last.domain_id not in ids
    with pytest.raises(DomainLeaseError, match="held by other runs"):
        DomainLease(avoid=set(), lock_dir=tmp_path)
    held[0].close()
    again = DomainLease(avoid=set(), lock_dir=tmp_path)
    assert again.domain_id == held[0].domain_id  # the only free id
    env = again.env({"ROS_DOMAIN_ID": "3"})
    assert env["ROS_DOMAIN_ID"] == str(again.domain_id)
    # the project's loopback-only DDS settings (gran_common.dds): the loopback profile
    assert env["FASTDDS_DEFAULT_PROFILES_FILE"].endswith("fastdds_loopback.xml")
    assert env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "SYSTEM_DEFAULT"
    for lease in [*held, last, again]:
        lease.close()


def test_lease_of_another_process_is_respected_and_freed_when_it_dies(tmp_path):
    other = subprocess.Popen([sys.executable, "-c", HOLD, str(tmp_path)],
                             stdout=subprocess.PIPE, text=True, env=node_env())
    try:
        taken = int(other.stdout.readline())
        mine = [DomainLease(avoid=set(), lock_dir=tmp_path) for _ in range(len(DOMAIN_IDS) - 1)]
        assert taken not in {lease.domain_id for lease in mine}
        other.kill()
        other.wait(10)
        freed = DomainLease(avoid=set(), lock_dir=tmp_path)
        assert freed.domain_id == taken  # the kernel dropped the dead holder's lock
    finally:
        if other.poll() is None:
            other.kill()
            other.wait(10)


def test_default_lease_avoids_own_domain(tmp_path, monkeypatch):
    monkeypatch.setenv("ROS_DOMAIN_ID", "7")
    leases = [DomainLease(lock_dir=tmp_path) for _ in range(len(DOMAIN_IDS) - 1)]
    assert 7 not in {lease.domain_id for lease in leases}
    with pytest.raises(DomainLeaseError):
        DomainLease(lock_dir=tmp_path)


MODEL = ROOT / "models" / "reference"


@pytest.mark.slow
@pytest.mark.skipif(not (MODEL / "metadata.json").is_file(), reason="reference model missing")
def test_suite_on_ray_runs_cases_in_their_own_domains(tmp_path):
    pytest.importorskip("ray")
    out = tmp_path / "suite"
    res = subprocess.run(["ros2", "run", "gran_eval", "suite", "--model", str(MODEL),
                          "--targets", "example2", "--modes", "open_loop", "feedback",
                          "--out", str(out), "--engine", "ray", "--workers", "2",
                          "--steps", "12", "--max-iterations", "2"],
                         capture_output=True, text=True, timeout=900,
                         env=node_env(OMP_NUM_THREADS="1", RAY_USAGE_STATS_ENABLED="0"))
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-3000:]
    doc = json.loads((out / "suite_results.json").read_text())
    assert doc["num_cases"] == doc["num_done"] == doc["num_success"] == 2
    cases = {c["mode"]: c for c in doc["cases"]}
    assert set(cases) == {"open_loop", "feedback"}
    domains = {c["domain_id"] for c in cases.values()}
    assert len(domains) == 2 and os.environ["ROS_DOMAIN_ID"] not in domains
    for c in cases.values():
        assert "metrics" in c and Path(c["run_dir"], "bag").is_dir()
    again = subprocess.run(res.args, capture_output=True, text=True, timeout=300,
                           env=node_env(OMP_NUM_THREADS="1", RAY_USAGE_STATS_ENABLED="0"))
    assert again.returncode == 0, again.stderr[-3000:]
    assert json.loads((out / "suite_results.json").read_text())["cases"] == doc["cases"]
