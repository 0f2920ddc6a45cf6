"""`make reproduce` end to end on a tiny configuration (scripts/reproduce.sh with a 4-episode
dataset of 150 particles, a 2-epoch base model fine-tuned for 1 epoch on a dataset that links
those episodes and simulates 2 more, 2 suite targets, open loop and MPC): every stage runs and
is timed, the fine-tuned model starts from the base and is evaluated without the base's
training episodes, every run succeeds and re-simulates bitwise for its settled score, the
results agree with the runs' own reports, and the README block splices and checks."""
from __future__ import annotations

import json
import shutil
import subprocess

import pytest

from rosutil import ROOT, node_env

STAGES = ("dataset", "train", "dataset_targets", "finetune", "model_evaluation", "targets",
          "baselines", "own_motion", "suite", "settle")


@pytest.mark.slow
def test_reproduce_tiny_end_to_end(tmp_path):
    out, results = tmp_path / "out", tmp_path / "results"
    env = node_env(
        OUT=str(out), RESULTS=str(results), DESIGN="small", WORKERS="2", ENGINE="local",
        DATASET_ARGS="--limit 4 --batch-size 4 --no-progress --set scene.n_particles=150 "
                     "--set sim.controlled_steps=24",
        TRAIN_ARGS="--modes 4 --latent 16 --hidden 16 --mp-steps 1 --epochs 2 "
                   "--batch-size 16 --no-progress --threads 1",
        FINETUNE_DESIGN="small_targets",
        FINETUNE_DATASET_ARGS="--limit 6 --batch-size 4 --no-progress --set "
                              "scene.n_particles=150 --set sim.controlled_steps=24",
        FINETUNE_ARGS="--modes 4 --latent 16 --hidden 16 --mp-steps 1 --epochs 1 "
                      "--batch-size 16 --no-progress --threads 1 --lr 1e-4",
        EVAL_ARGS="--split all", MODES="open_loop mpc", SUITE_ARGS="--max-iterations 2",
        TARGET_ARGS="--split eval --only jab_neg example1 --n-particles 150 --batch-size 2",
        OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    res = subprocess.run(["bash", str(ROOT / "scripts" / "reproduce.sh")], env=env,
                         capture_output=True, text=True, timeout=1500)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    base = json.loads((out / "model_base" / "metadata.json").read_text())
    tuned = json.loads((out / "model" / "metadata.json").read_text())
    assert tuned["training"]["init_model"] == base["model_id"]
    assert (out / "data_targets" / "episodes").is_dir()
    linked = [p for p in (out / "data" / "episodes").rglob("*.mcap")]
    assert len(linked) == 4 and all(
        (out / "data_targets" / "episodes" / p.relative_to(out / "data" / "episodes"))
        .stat().st_ino == p.stat().st_ino for p in linked)  # linked, not simulated again
    evaluation = json.loads((out / "model" / "evaluation" / "evaluation.json").read_text())
    # --split all (EVAL_ARGS) less the base's training episodes: the 2 it never had at least
    assert "unseen by model_base" in evaluation["selection"], evaluation["selection"]
    assert len(evaluation["episodes"]) >= 2
    assert not set(base["training"]["train_episodes"]) & set(evaluation["episodes"])
    doc = json.loads((results / "results.json").read_text())
    assert set(doc["timings"]) == set(STAGES) and all(v > 0 for v in doc["timings"].values())
    assert doc["modes"] == ["open_loop", "mpc"]
    assert [t["name"] for t in doc["targets"]] == ["example1", "jab_neg"]
    suite = json.loads((out / "suite" / "suite_results.json").read_text())
    assert suite["num_success"] == suite["num_cases"] == 4
    for case in suite["cases"]:
        s = case["settled"]
        assert s["resim"]["verified"] and s["resim"]["max_dev_final"] == 0.0
        t = next(t for t in doc["targets"] if t["name"] == case["target"].split("/")[-1][:-4])
        row = t["modes"][case["mode"]]
        report = json.loads((out / "suite" / "runs" / case["case"] / "report" /
                             "metrics.json").read_text())
        assert row["A_D_mm"] == pytest.approx(1e3 * report["A_D"]["rmse"], abs=1e-6)
        assert row["A_D_mm"] == pytest.approx(1e3 * s["A_D_final"]["rmse"], abs=1e-6)
        assert row["A_D_settled_mm"] == pytest.approx(1e3 * s["A_D_settled"]["rmse"], abs=1e-6)
    base = json.loads((out / "baselines.json").read_text())
    assert all(r["reachable"] and r["own_motion"]["max_dev"] == 0.0
               for r in base["targets"].values())
    assert doc["model_eval"] is not None and len(doc["criteria"]) == 13
    # the model on the targets' own motions: one finite value per target, and its median
    own = [t["model_own_motion_mm"] for t in doc["targets"]]
    assert all(v is not None and v >= 0 for v in own), own
    assert doc["model_own_motion"]["median_mm"] is not None
    md = (results / "RESULTS.md").read_text()
    assert "| jab_neg |" in md and "## Must show (issue 12)" in md
    assert (results / "ad_per_target.png").is_file() and (results / "settled.png").is_file()
    readme = tmp_path / "README.md"
    shutil.copy(ROOT / "README.md", readme)
    splice = [str(ROOT / "scripts" / "readme_results.py"), "--results",
              str(results / "results.json"), "--readme", str(readme)]
    check = subprocess.run(["python3", *splice, "--check"], env=env, capture_output=True)
    assert check.returncode == 1  # the committed README does not hold these numbers
    subprocess.run(["python3", *splice], env=env, check=True, capture_output=True)
    assert subprocess.run(["python3", *splice, "--check"], env=env).returncode == 0
    assert "| jab_neg |" in readme.read_text()
