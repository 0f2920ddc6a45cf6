"""A recorded simulator run (sim_node free-running a given acceleration sequence, recorded
by `record`) is replayed with `play` through model_node, the replay is recorded, and the
replay bag is evaluated: the model's online projections and predictions are in it."""
from __future__ import annotations

import json
import subprocess
import time

import numpy as np

from gran_common import topics
from gran_common.bagio import read_messages
from rosutil import RosRun, node_env
from tiny_model import make_tiny_model_dir

N_PART = 200
STEPS = 12


def _wait_for(path, text, proc, timeout=60.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.exists() and text in path.read_text():
            return
        assert proc.alive(), proc.log()
        time.sleep(0.1)
    raise AssertionError(f"{text!r} not in {path}:\n{path.read_text()[-2000:]}")


def test_replay_simulator_bag_through_model_node(tmp_path):
    accels = tmp_path / "accels.json"
    accels.write_text(json.dumps(list(np.linspace(0.5, -0.5, STEPS))))
    sim_bag, replay_bag = tmp_path / "sim_bag", tmp_path / "replay_bag"
    # 1. record a free-running simulator episode
    rec = RosRun("gran_eval", "record", "--out", str(sim_bag), log_dir=tmp_path)
    try:
        # start_subscribers: the simulator starts once the recorder (and nobody else) is
        # subscribed to /gran/box_state
        sim = RosRun("gran_sim", "sim_node", "--ros-args", "-p", f"n_particles:={N_PART}",
                     "-p", "mode:=free_run", "-p", f"accel_file:={accels}",
                     "-p", f"controlled_steps:={STEPS}", "-p", "free_run_rate:=0.0",
                     "-p", "start_subscribers:=1", "-p", "exit_on_done:=true",
                     log_dir=tmp_path)
        _wait_for(rec.log_path, f"matched {topics.CLOUD}", rec)
        rc = sim.proc.wait(180)
        assert rc == 0, sim.log()
        time.sleep(3.0)  # let the last frames reach the recorder (it lags under load)
    finally:
        rec.stop()
    frames = 6 + STEPS
    boxes = [m for _, _, _, m in read_messages(sim_bag, [topics.BOX_STATE])]
    assert [m.step for m in boxes] == list(range(frames))
    np.testing.assert_allclose([m.ax for m in boxes[6:]], np.linspace(0.5, -0.5, STEPS))
    # 2. replay it through model_node, recording the replay
    model_dir = make_tiny_model_dir(tmp_path / "model", num_particles=N_PART)
    rec2 = RosRun("gran_eval", "record", "--out", str(replay_bag), log_dir=tmp_path)
    model = RosRun("gran_model", "model_node", "--ros-args", "-p", f"model_dir:={model_dir}",
                   log_dir=tmp_path)
    try:
        _wait_for(rec2.log_path, f"matched {topics.SUBSPACE_STATE}", rec2)
        play = subprocess.run(
            ["ros2", "run", "gran_eval", "play", str(sim_bag), "--as-fast-as-possible",
             "--topics", topics.CLOUD, topics.BOX_STATE, topics.BOX_COMMAND,
             "--wait-for-subscribers", "2", "--settle", "1.0"],
            capture_output=True, text=True, env=node_env(), timeout=180)
        assert play.returncode == 0, play.stdout + play.stderr
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not model.alive():
            time.sleep(0.2)
        time.sleep(3.0)  # let the last projections and predictions reach the recorder
    finally:
        model.stop()
        rec2.stop()
    msgs: dict[str, list] = {}
    for topic, _, _, m in read_messages(replay_bag):
        msgs.setdefault(topic, []).append(m)
    assert [m.step for m in msgs[topics.SUBSPACE_STATE]] == list(range(frames))
    assert [m.step for m in msgs[topics.SUBSPACE_PREDICTION]] == list(range(6, frames))
    assert len(msgs[topics.CLOUD]) == frames
    # 3. evaluate the replay bag (no plan in it: model and projection metrics)
    out = tmp_path / "report"
    res = subprocess.run(["ros2", "run", "gran_eval", "evaluate", str(replay_bag), "--model",
                          str(model_dir), "--out", str(out)], capture_output=True, text=True,
                         env=node_env(), timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    metrics = json.loads((out / "metrics.json").read_text())
    text = json.dumps(metrics)
    assert "prediction" in text
