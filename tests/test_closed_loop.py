"""End to end over real topics: simulator, model, planner and recorder as separate `ros2 run`
processes (gran_eval closed_loop drives them), with the committed reference model."""
from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest

from gran_common import topics
from gran_common.bagio import cloud_positions, read_messages
from rosutil import ROOT, node_env

MODEL = ROOT / "models" / "reference"
STEPS = 90
# Example 2 (mild slope). Whether feedback on the projected simulator state ends closer to the
# target than open loop is a property of the model, not of the wiring: with the models before
# 24 Dec it did; with the two models trained on the A = 0.48 data of gran_sim-1156e80d8924 it
# did not (the base of 24 Dec 4.954e-3 against 4.032e-3 m, its fine-tuning of 25 Dec 4.496e-3
# against 3.232e-3 m; this was a strict xfail then), and with the present reference model
# (fine-tuned on the targets' motion families, A = 2.4 data of gran_sim-01e42c069a68, 25 Dec)
# it does again: 2.386e-3 against 5.013e-3 m, the subspace tracking error RMS 25.1 against
# 46.1 mm (A-D of these two runs; the lock-step loop is deterministic, so the test reproduces
# them). The wiring (u = clip(u_bar + fb), |fb| <= max_feedback, the same plan in both
# modes, the simulator applying the command) is asserted below, and the sign and layout of
# the gains by the known answers of src/gran_ddp/test (feedback brings a disturbed toy system
# closer to its nominal than open loop).
TARGET = "example2"
pytestmark = pytest.mark.skipif(not (MODEL / "metadata.json").is_file(),
                                reason="reference model missing")


def closed_loop(out: Path, mode: str, *extra: str, timeout: float = 900) -> dict:
    res = subprocess.run(["ros2", "run", "gran_eval", "closed_loop", "--model", str(MODEL),
                          "--target", TARGET, "--mode", mode, "--steps", str(STEPS),
                          "--out", str(out), *extra],
                         capture_output=True, text=True, env=node_env(), timeout=timeout)
    assert res.returncode == 0, f"{res.stdout[-3000:]}\n{res.stderr[-3000:]}"
    return json.loads((out / "summary.json").read_text())


def by_topic(bag: Path) -> dict[str, list]:
    out: dict[str, list] = {}
    for topic, _, _, msg in read_messages(bag):
        out.setdefault(topic, []).append(msg)
    return out


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("closed_loop")
    return {mode: (base / mode, closed_loop(base / mode, mode))
            for mode in ("feedback", "open_loop")}


def test_every_step_has_cloud_state_and_command_in_order(runs):
    out, summary = runs["feedback"]
    msgs = by_topic(out / "bag")
    last = 5 + STEPS
    cloud_steps = [int(round((m.header.stamp.sec + m.header.stamp.nanosec * 1e-9) * 60))
                   for m in msgs[topics.CLOUD]]
    state_steps = [m.step for m in msgs[topics.SUBSPACE_STATE]]
    cmd_steps = [m.step for m in msgs[topics.BOX_COMMAND]]
    box_steps = [m.step for m in msgs[topics.BOX_STATE]]
    assert cloud_steps == list(range(last + 1))
    assert box_steps == list(range(last + 1))
    assert state_steps == list(range(last + 1))
    assert cmd_steps == list(range(5, last))
    assert all(m.mode == 1 for m in msgs[topics.BOX_COMMAND]), "feedback mode, no safe holds"
    # the simulator applied exactly the commanded accelerations
    ax = {m.step: m.ax for m in msgs[topics.BOX_STATE]}
    for c in msgs[topics.BOX_COMMAND]:
        assert ax[c.step + 1] == pytest.approx(c.accel_x, abs=1e-12)
        # the clipped sum, unless the box guard moved it (then `clipped` is set as well)
        guarded = c.clipped and c.accel_x != pytest.approx(
            np.clip(c.feedforward + c.feedback, -8, 8))
        assert guarded or c.accel_x == pytest.approx(np.clip(c.feedforward + c.feedback, -8, 8))
        assert abs(c.accel_x) <= 8.0
        assert len(c.nominal_state) == 108
    preds = [m.step for m in msgs[topics.SUBSPACE_PREDICTION]]
    assert preds == list(range(6, last + 1))
    assert len(msgs[topics.PLAN]) == 1 and msgs[topics.PLAN][0].horizon == STEPS
    assert summary["frames"] == last + 1 and summary["commands"] == STEPS
    assert summary["safe_commands"] == 0


def test_evaluation_report_exists(runs):
    out, _ = runs["feedback"]
    metrics = json.loads((out / "report" / "metrics.json").read_text())
    text = json.dumps(metrics)
    assert "rmse" in text.lower() and "chamfer" in text.lower() and "emd" in text.lower()
    assert list((out / "report").glob("*.png"))
    assert (out / "report" / "report.md").is_file()


def test_both_modes_execute_the_same_plan(runs):
    cmds = {mode: {m.step: m for _, _, _, m in read_messages(out / "bag", [topics.BOX_COMMAND])}
            for mode, (out, _) in runs.items()}
    fb, ol = cmds["feedback"], cmds["open_loop"]
    assert sorted(fb) == sorted(ol)
    assert all(c.mode == 0 for c in ol.values()), "open loop had safe holds: not comparable"
    for k in fb:
        assert fb[k].feedforward == pytest.approx(ol[k].feedforward, abs=1e-9)
        assert ol[k].feedback == 0.0
        if not ol[k].clipped:  # else clipped or moved by the box guard
            assert ol[k].accel_x == pytest.approx(ol[k].feedforward)
    assert max(abs(c.feedback) for c in fb.values()) > 0.0
    # the feedback mode's bound PlannerConfig.max_feedback (2 m/s^2), applied before the sum
    from gran_ddp.planner import PlannerConfig
    assert max(abs(c.feedback) for c in fb.values()) <= PlannerConfig().max_feedback + 1e-12


def test_feedback_ends_closer_to_target_than_open_loop(runs):
    from gran_ddp.targets import load_target
    target = load_target(TARGET).positions

    def terminal_rmse(out: Path) -> float:
        clouds = [m for t, _, _, m in read_messages(out / "bag", [topics.CLOUD])]
        q = cloud_positions(clouds[-1])
        return float(np.sqrt(np.mean(np.sum((q - target) ** 2, axis=1))))

    fb, ol = terminal_rmse(runs["feedback"][0]), terminal_rmse(runs["open_loop"][0])
    assert fb < ol, f"feedback RMSE {fb:.4f} m is not below open-loop {ol:.4f} m"
