"""The lock-step closed loop does not depend on timing: the same target, model and mode give
bitwise-identical commands and terminal cloud whether or not the machine is busy.

One MPC run (a real-time iteration every step; pipelined as by default, each tick prepared
on ddp_node's worker thread while the simulator steps, and unpipelined, each tick inside the
planner's state callback) alone and one beside two CPU-bound co-processes (on the 2-core
machines of this project: a load of 2 on top of the run); the bags' /gran/box_command
accelerations and the simulator's last cloud must be equal bit for bit. (The simulator
waits for each step's command in lock-step and the feedback waits for the preparation; only
a planner slower than the simulator's command timeout could change a command, which is
reported as a safe hold.)
"""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gran_common import topics
from gran_common.bagio import cloud_positions, read_messages
from rosutil import ROOT, node_env

MODEL = ROOT / "models" / "reference"
STEPS = 30
pytestmark = pytest.mark.skipif(not (MODEL / "metadata.json").is_file(),
                                reason="reference model missing")

BUSY = "import time\nt = time.time()\nwhile time.time() - t < 900:\n    pass\n"


def _run(out: Path, extra: list[str]) -> tuple[np.ndarray, np.ndarray, dict]:
    res = subprocess.run(["ros2", "run", "gran_eval", "closed_loop", "--model", str(MODEL),
                          "--target", "example2", "--mode", "mpc", "--steps", str(STEPS),
                          "--max-iterations", "4", "--no-evaluate", "--out", str(out),
                          *extra],
                         capture_output=True, text=True, env=node_env(), timeout=900)
    assert res.returncode == 0, f"{res.stdout[-3000:]}\n{res.stderr[-3000:]}"
    # the driver's own options (--ddp-param NAME:=V) are not handed to rcl as remap rules
    assert "remap rule" not in res.stderr, res.stderr[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    cmds, last_cloud, plans = [], None, []
    for topic, _, _, msg in read_messages(out / "bag"):
        if topic == topics.BOX_COMMAND:
            cmds.append((msg.step, msg.accel_x))
        elif topic == topics.CLOUD:
            last_cloud = cloud_positions(msg)
        elif topic == topics.PLAN:
            plans.append((msg.start_step, msg.horizon))
    cmds.sort()
    summary["plans"] = plans
    return np.array(cmds), np.asarray(last_cloud), summary


@pytest.mark.parametrize("pipeline", [False, True], ids=["rti", "rti_pipelined"])
def test_same_commands_alone_and_beside_busy_processes(tmp_path, pipeline):
    extra = ["--ddp-param", f"rti_pipeline:={'true' if pipeline else 'false'}"]
    quiet = _run(tmp_path / "quiet", extra)
    busy = [subprocess.Popen([sys.executable, "-c", BUSY]) for _ in range(2)]
    try:
        loaded = _run(tmp_path / "loaded", extra)
    finally:
        for p in busy:
            p.kill()
            p.wait()
    assert quiet[0].shape == (STEPS, 2), quiet[0].shape
    # the first plan (steps 5..34) and every real-time re-plan (one per step up to the last
    # but one) are in the bag, each ending at the task's end
    assert quiet[2]["plans"] == [(s, 35 - s) for s in range(5, 34)], quiet[2]["plans"]
    assert np.array_equal(quiet[0][:, 0], loaded[0][:, 0])
    diff = np.flatnonzero(quiet[0][:, 1] != loaded[0][:, 1])
    assert diff.size == 0, (
        f"commands differ from step {int(quiet[0][diff[0], 0])} on "
        f"({diff.size} of {STEPS}); safe commands: {quiet[2].get('safe_commands')} / "
        f"{loaded[2].get('safe_commands')}")
    assert np.array_equal(quiet[1], loaded[1]), "terminal clouds differ"
