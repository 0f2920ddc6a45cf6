"""Faults: the planner is killed (SIGKILL) mid-episode. The simulator then holds its safe
(braking) command every step with a warning, finishes the episode with the reason in its log,
and the recorder keeps a valid bag with every frame."""
from __future__ import annotations

import json
import subprocess

import pytest

from gran_common import topics
from gran_common.bagio import read_messages
from rosutil import ROOT, node_env

MODEL = ROOT / "models" / "reference"
pytestmark = pytest.mark.skipif(not (MODEL / "metadata.json").is_file(),
                                reason="reference model missing")
STEPS, KILL_AT, BRAKE = 40, 20, 0.25


def test_planner_killed_mid_run_simulator_holds_safe_command(tmp_path):
    out = tmp_path / "run"
    res = subprocess.run(["ros2", "run", "gran_eval", "closed_loop", "--model", str(MODEL),
                          "--target", "example1", "--mode", "feedback", "--steps", str(STEPS),
                          "--max-iterations", "5", "--kill-planner-at", str(KILL_AT),
                          "--command-timeout", "1.0", "--out", str(out)],
                         capture_output=True, text=True, env=node_env(), timeout=900)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    killed = summary["planner_killed_at"]
    assert KILL_AT <= killed < 5 + STEPS
    sim_log = (out / "logs" / "sim.log").read_text()
    assert "holding the safe command" in sim_log
    assert "safe holds)" in sim_log and "finished at frame" in sim_log
    states = {m.step: m for _, _, _, m in read_messages(out / "bag", [topics.BOX_STATE])}
    assert sorted(states) == list(range(6 + STEPS))  # the bag has every frame
    commands = {m.step for _, _, _, m in read_messages(out / "bag", [topics.BOX_COMMAND])}
    held = [k for k in range(5, 5 + STEPS) if k not in commands]
    # after the kill (seen by the driver at frame `killed`) no planner command can arrive:
    # every later step is advanced by the simulator's own safe command
    assert set(range(killed + 1, 5 + STEPS)) <= set(held)
    for k in held:  # the safe command brakes the box: a = -v / brake_time (clipped)
        assert states[k + 1].ax == pytest.approx(max(-20.0, min(20.0, -states[k].vx / BRAKE)),
                                                 abs=1e-9)
    assert abs(states[5 + STEPS].vx) < abs(states[min(held)].vx) + 1e-9
