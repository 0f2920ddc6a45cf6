"""Faults of a running closed loop: SIGKILL and SIGINT of each process (recorder, simulator,
model, planner) and of closed_loop itself, on a tiny model (40 particles, 60 steps).

Asserted for every case: no orphans (every child of closed_loop is gone soon after),
a bag that a plain rosbags Reader opens, summary.json with the outcome (the failure reason
where the run cannot finish), and no traceback in any output. The model and planner are not
needed to finish an episode (the simulator brakes by itself), so killing either still ends
with a complete episode; killing the simulator or the recorder ends the run with the reason.
Fast cases run in make test; the rest are marked slow (pytest --run-slow).
"""
from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import time
from pathlib import Path

import pytest
from rosbags.rosbag2 import Reader

from gran_common.bagio import is_complete
from rosutil import node_env
from tiny_model import make_tiny_model_dir

pytestmark = pytest.mark.ros
STEPS = 60  # long enough (a few seconds) that a fault lands mid-episode
FAULT_AT = 10  # frame (settling 0..5, then controlled steps)


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    from gran_ddp.targets import Target
    from gran_model.synthetic import make_synthetic_episodes
    d = tmp_path_factory.mktemp("cl")
    model = make_tiny_model_dir(d / "model", num_particles=40)
    ep = make_synthetic_episodes(num_episodes=1, num_particles=40, hidden_modes=3, frames=30,
                                 seed=3)[0]
    target = Target(name="synthetic", positions=ep.positions[-1],
                    initial_positions=ep.positions[:6], initial_box=ep.box_pos[:6],
                    box_width=0.2).save(d / "target.npz")
    return model, target


def _children(pid: int) -> dict[int, str]:
    """Child pid -> its command line (space-joined; "?" once it is gone)."""
    out = {}
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            kids = [int(c) for c in (task / "children").read_text().split()]
        except OSError:
            continue
        for kid in kids:
            try:
                cmd = Path(f"/proc/{kid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
            except OSError:
                cmd = "?"
            out[kid] = cmd.strip() or "?"
    return out


def _node_children(kids: dict[int, str]) -> dict[int, str]:
    """The node children (recorder, simulator, model, planner) among `kids`: `ros2 run PKG
    EXE`, or the package executable itself where `ros2 run` exec'd it (a child caught before
    its exec still shows closed_loop's own command line, which is not a node)."""
    node = re.compile(r"ros2 run gran_\w+ \w+|/lib/gran_\w+/(?!closed_loop )\w+ ")
    return {pid: cmd for pid, cmd in kids.items() if node.search(cmd)}


def _alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def _start(setup, out: Path, *extra: str) -> subprocess.Popen:
    model, target = setup
    return subprocess.Popen(
        ["ros2", "run", "gran_eval", "closed_loop", "--model", str(model), "--target",
         str(target), "--steps", str(STEPS), "--max-iterations", "2", "--command-timeout",
         "0.3", "--no-evaluate", "--out", str(out), *extra],
        stdout=open(out.parent / f"{out.name}.out", "w"),  # noqa: SIM115
        stderr=open(out.parent / f"{out.name}.err", "w"),  # noqa: SIM115
        env=node_env(), start_new_session=True)


def _wait_for_episode(proc, out: Path, timeout=240.0) -> dict[int, str]:
    """Every child seen (pid -> command line) once the episode runs (frame FAULT_AT)."""
    deadline = time.monotonic() + timeout
    kids: dict[int, str] = {}
    while time.monotonic() < deadline and proc.poll() is None:
        for pid, cmd in _children(proc.pid).items():
            if cmd != "?" or pid not in kids:  # the latest: a child execs after the fork
                kids[pid] = cmd
        err = (out.parent / f"{out.name}.err").read_text()
        done = [int(n) for n in re.findall(rf"(\d+)/{STEPS + 5} \[", err)]
        if done and max(done) >= FAULT_AT:
            return kids
        time.sleep(0.2)
    raise AssertionError("the episode did not reach frame "
                         f"{FAULT_AT}: {(out.parent / f'{out.name}.err').read_text()[-2000:]}")


def _check(out: Path, kids: dict[int, str], rc: int, expect_success: bool) -> dict:
    deadline = time.monotonic() + 30
    while any(_alive(k) for k in kids) and time.monotonic() < deadline:
        time.sleep(0.2)
    orphans = {k: cmd for k, cmd in kids.items() if _alive(k)}
    for k in orphans:
        os.kill(k, signal.SIGKILL)
    assert not orphans, f"children outlived closed_loop: {orphans}"
    bag = out / "bag"
    deadline = time.monotonic() + 30
    while not is_complete(bag) and time.monotonic() < deadline:
        time.sleep(0.2)
    with Reader(bag) as reader:  # a plain rosbags Reader, no project recovery
        assert sum(c.msgcount for c in reader.connections) > 0
    summary = json.loads((out / "summary.json").read_text())
    texts = [(out.parent / f"{out.name}.{s}").read_text() for s in ("out", "err")]
    texts += [p.read_text() for p in (out / "logs").glob("*.log")]
    assert not any("Traceback" in t for t in texts), [t[-1500:] for t in texts
                                                      if "Traceback" in t][0]
    if expect_success is None:
        expect_success = summary["success"]
        with Reader(bag) as reader:
            n = sum(c.msgcount for c in reader.connections if c.topic == "/gran/box_state")
        assert (n == STEPS + 6) is expect_success, (n, summary)
    assert summary["success"] is expect_success, summary
    if not expect_success:
        assert summary["failure"], summary
        assert rc != 0
    return summary


def test_sigkill_of_closed_loop_itself(setup, tmp_path):
    out = tmp_path / "run"
    proc = _start(setup, out)
    kids = _wait_for_episode(proc, out)
    # the recorder, simulator, model and planner; a short-lived helper process (seen once
    # in a CI run as a fifth child) is not one of them, but must be gone as well (_check)
    assert len(_node_children(kids)) == 4, kids
    proc.send_signal(signal.SIGKILL)
    proc.wait(10)
    s = _check(out, kids, proc.returncode, expect_success=False)
    assert "SIGKILL" in s["failure"]


def test_sigint_of_closed_loop_itself(setup, tmp_path):
    out = tmp_path / "run"
    proc = _start(setup, out)
    kids = _wait_for_episode(proc, out)
    proc.send_signal(signal.SIGINT)
    proc.send_signal(signal.SIGINT)  # a second Ctrl-C during the clean-up
    proc.wait(120)
    s = _check(out, kids, proc.returncode, expect_success=False)
    assert "interrupted" in s["failure"] and proc.returncode == 130


@pytest.mark.parametrize("name,sig,ok", [
    pytest.param("model", "KILL", True, id="model-KILL"),
    pytest.param("sim", "KILL", False, id="sim-KILL"),
    pytest.param("ddp", "INT", True, id="ddp-INT", marks=pytest.mark.slow),
    pytest.param("model", "INT", True, id="model-INT", marks=pytest.mark.slow),
    pytest.param("sim", "INT", False, id="sim-INT", marks=pytest.mark.slow),
    pytest.param("record", "KILL", False, id="record-KILL", marks=pytest.mark.slow),
    # a Ctrl-C'd recorder drains its queues for up to 2 s: on a fast machine the short
    # episode may end within them, and the run is then complete (None: either outcome, as
    # long as summary.json agrees with the bag)
    pytest.param("record", "INT", None, id="record-INT", marks=pytest.mark.slow),
])
def test_fault_of_a_child(setup, tmp_path, name, sig, ok):
    out = tmp_path / "run"
    proc = _start(setup, out, "--inject-fault", f"{name}:{sig}:{FAULT_AT}")
    kids = _wait_for_episode(proc, out)
    proc.wait(240)
    s = _check(out, kids, proc.returncode, expect_success=ok)
    assert s["faults"][0]["process"] == name
    if ok is None:
        pass  # checked in _check: the outcome agrees with the bag
    elif ok:  # the simulator braked without the model / planner and finished the episode
        assert s["frames"] == STEPS + 6 and s["exited"][name] is not None
    else:
        assert f"{name} exited" in s["failure"] or "the bag holds" in s["failure"], s
