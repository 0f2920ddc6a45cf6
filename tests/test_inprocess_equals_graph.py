"""The in-process closed loop that the tuning sweeps use (gran_ddp.inprocess_loop) is the
node graph's closed loop: the same target, model, mode and settings give the same commands
and the same final cloud as `closed_loop` over real topics (sim_node, model_node, ddp_node).

Not bit for bit: the graph projects the float32 clouds of /gran/cloud, the in-process loop
the simulator's float64 frames, so the feedback sees states that differ at float32 rounding
(~1e-7 relative). Tolerances: commands within 1e-3 m/s^2 (u_max is 8), final particles
within 0.01 mm, A-D within 0.01 mm.

The graph runs with a 120 s state timeout: the comparison is of the computation, and a
watchdog's safe command on a loaded machine (a clean clone's test run beside two busy tuning
workers once waited more than the default 3 s for a state at step 20) is not part of it.
The graph's summary must report no safe command.
"""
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
STEPS = 20
pytestmark = pytest.mark.skipif(not (MODEL / "metadata.json").is_file(),
                                reason="reference model missing")


def _graph(out: Path) -> tuple[np.ndarray, np.ndarray]:
    res = subprocess.run(["ros2", "run", "gran_eval", "closed_loop", "--model", str(MODEL),
                          "--target", "example2", "--mode", "feedback", "--steps", str(STEPS),
                          "--max-iterations", "3", "--no-evaluate", "--out", str(out),
                          "--ddp-param", "state_timeout:=120.0"],
                         capture_output=True, text=True, env=node_env(), timeout=900)
    assert res.returncode == 0, f"{res.stdout[-3000:]}\n{res.stderr[-3000:]}"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["safe_commands"] == 0, f"the graph sent safe commands: {summary}"
    cmds, last = [], None
    for topic, _, _, msg in read_messages(out / "bag"):
        if topic == topics.BOX_COMMAND:
            cmds.append((msg.step, msg.accel_x))
        elif topic == topics.CLOUD:
            last = cloud_positions(msg)
    return np.array(sorted(cmds)), np.asarray(last, dtype=np.float64)


def test_inprocess_loop_gives_the_graphs_commands(tmp_path):
    import torch

    from gran_ddp.inprocess_loop import run_closed_loop
    from gran_ddp.planner import PlannerConfig
    from gran_ddp.targets import load_target
    from gran_model.model_io import load_model

    torch.set_num_threads(1)
    cmds, last = _graph(tmp_path / "graph")
    model = load_model(MODEL)
    res = run_closed_loop(model, "example2", PlannerConfig(max_iterations=3), "feedback",
                          steps=STEPS)
    C = model.history
    assert cmds.shape == (STEPS, 2) and list(cmds[:, 0]) == list(range(C, C + STEPS))
    du = np.abs(cmds[:, 1] - res.accel[C:])
    assert du.max() < 1e-3, f"commands differ by up to {du.max():.3g} m/s^2 at step " \
                            f"{int(cmds[int(du.argmax()), 0])}"
    dp = np.max(np.linalg.norm(last - res.final_positions, axis=-1))
    assert dp < 1e-5, f"final clouds differ by up to {1e3 * dp:.4f} mm"
    target = load_target("example2")
    ad_graph = 1e3 * np.sqrt(np.mean(np.sum((target.positions - last) ** 2, -1)))
    assert abs(ad_graph - res.A_D_mm) < 0.01, (ad_graph, res.A_D_mm)
    print(json.dumps({"max_command_difference": float(du.max()),
                      "max_particle_difference_m": float(dp), "A_D_mm": res.A_D_mm}))
