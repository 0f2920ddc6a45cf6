"""Dataset generation -> training -> evaluation on a tiny simulator-generated dataset:
the generator writes readable bags and a manifest and resumes; a short training lowers the
loss; the evaluation reports the GNN and both baselines."""
from __future__ import annotations

import csv
import json
import subprocess

from gran_common.bagio import read_episode
from rosutil import node_env


def ros2run(*args: str, timeout: float = 900) -> subprocess.CompletedProcess:
    res = subprocess.run(["ros2", "run", *args], capture_output=True, text=True,
                         env=node_env(), timeout=timeout)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    return res


def test_generate_train_evaluate(tmp_path):
    data = tmp_path / "data"
    gen = ("gran_sim", "generate_dataset", "--out", str(data), "--design", "small",
           "--limit", "4", "--batch-size", "4", "--no-progress",
           "--set", "scene.n_particles=150", "--set", "sim.controlled_steps=24")
    first = json.loads(ros2run(*gen).stdout.strip().splitlines()[-1])
    assert first["generated"] == 4
    again = json.loads(ros2run(*gen).stdout.strip().splitlines()[-1])
    assert again == {**again, "generated": 0, "skipped": 4}  # resumed: nothing redone
    manifest = json.loads((data / "manifest.json").read_text())
    assert manifest["num_done"] == 4 and manifest["num_particles"] == 150
    ep = read_episode(data / manifest["episodes"][0]["path"])
    assert ep.positions.shape == (30, 150, 2) and ep.accel.shape == (29,)
    model = tmp_path / "model"
    ros2run("gran_model", "train", "--data", str(data), "--out", str(model), "--modes", "4",
            "--latent", "16", "--hidden", "16", "--mp-steps", "1", "--epochs", "6",
            "--batch-size", "16", "--no-progress", "--threads", "1")
    rows = list(csv.DictReader(open(model / "train_log.csv")))
    losses = [float(r["train_loss"]) for r in rows]
    assert losses[-1] < losses[0], f"training did not lower the loss: {losses}"
    meta = json.loads((model / "metadata.json").read_text())
    assert meta["num_particles"] == 150 and meta["history"] == 5
    out = tmp_path / "eval"
    ros2run("gran_model", "evaluate", "--model", str(model), "--data", str(data), "--out",
            str(out), "--split", "all")
    text = json.dumps(json.loads(next(out.glob("*.json")).read_text())).lower()
    assert "gnn" in text and "linear" in text and "constant" in text
