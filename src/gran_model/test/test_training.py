"""Training, model directory round trip, damaged directories and the CLIs."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from gran_model.baselines import ConstantVelocity
from gran_model.data import reduce_episode, save_dataset_npz
from gran_model.evaluation import one_step_batch
from gran_model.model_io import ModelLoadError, load_model, save_model
from gran_model.synthetic import make_synthetic_episodes
from gran_model.training import TrainConfig, train

TINY = dict(num_modes=5, num_box_particles=6, latent=24, mlp_hidden=24, mp_steps=2,
            type_embedding=4, batch_size=32, lr=3e-3, lr_final=3e-4, val_fraction=0.25,
            noise_scale=0.05, threads=1)


@pytest.fixture(scope="module")
def nonlinear_episodes():
    # damped oscillating modes driven by the box acceleration, with a sin nonlinearity
    return make_synthetic_episodes(num_episodes=8, num_particles=30, hidden_modes=2,
                                   frames=30, nonlinear=1.0, seed=2)


@pytest.fixture(scope="module")
def trained(nonlinear_episodes, tmp_path_factory):
    out = tmp_path_factory.mktemp("model")
    result = train(nonlinear_episodes, TrainConfig(epochs=25, **TINY), out, progress=False,
                   dataset_info={"manifest_sha256": "abc"}, command_line="train --test")
    return result, out


def test_tiny_training_lowers_loss_and_beats_constant_velocity(trained, nonlinear_episodes):
    result, out = trained
    log = result.log
    assert [r["epoch"] for r in log] == list(range(26))  # epoch 0 = untrained model
    # the normalised one-step loss of the untrained model is O(1) (unit-variance labels);
    # 25 tiny epochs must cut it by 4x and the rollout error by 2x (measured: 13x and 15x)
    assert log[0]["val_loss"] > 0.1
    assert log[-1]["val_loss"] < 0.25 * log[0]["val_loss"]
    assert log[-1]["train_loss"] < log[1]["train_loss"]
    assert result.best_val_rollout_rmse < 0.5 * log[0]["val_rollout_rmse"]
    model = result.model
    val = [reduce_episode(nonlinear_episodes[i], model.pca, 6) for i in range(8)
           if nonlinear_episodes[i].episode_id in result.val_ids]
    err = {}
    for name, pred in (("gnn", model), ("cv", ConstantVelocity())):
        p = one_step_batch(pred, val, 5)
        err[name] = np.mean([np.abs(pp[6:] - ep.z[6:]).mean() for pp, ep in zip(p, val)])
    assert err["gnn"] < err["cv"]
    for name in ("model.pt", "metadata.json", "checkpoint.pt", "train_log.csv", "loss.png",
                 "rollout.png", "pca_variance.png", "linear_baseline.npz"):
        assert (out / name).is_file(), name


def test_model_dir_round_trip(trained, tmp_path):
    result, out = trained
    model = load_model(out)
    meta = json.loads((out / "metadata.json").read_text())
    assert meta["model_id"] == model.model_id == result.model_id
    assert meta["command_line"] == "train --test"
    assert meta["dataset"]["manifest_sha256"] == "abc"
    assert meta["history"] == 5 and meta["num_modes"] == 5 and meta["dt"] == pytest.approx(1 / 60)
    assert meta["pca_quality"]["retained_variance"] == pytest.approx(1.0, abs=1e-9)
    assert meta["pca_quality"]["val_reconstruction_rmse"] < 1e-9  # rank 2K+1 = 5 modes
    assert set(meta["training"]["val_episodes"]).isdisjoint(meta["training"]["train_episodes"])
    assert model.box_particles.shape == (6, 2) and model.state_dim == 6 * 12
    z = torch.zeros(2, 6, 5, 2) + torch.as_tensor(model.pca.project(
        make_synthetic_episodes(1, 30, 2, 30, nonlinear=1.0, seed=2)[0].positions[:6]),
        dtype=torch.float32)
    b = torch.full((2, 6, 2), 0.5)
    u = torch.tensor([0.0, 1.0])
    ref = result.model.predict_reduced(z, b, u)
    torch.testing.assert_close(model.predict_reduced(z, b, u), ref, rtol=0, atol=0)
    # save again elsewhere: same weights -> same id
    assert save_model(model, tmp_path / "copy") == model.model_id


def _copy(out, tmp_path, name):
    dst = tmp_path / name
    shutil.copytree(out, dst)
    return dst


def test_damaged_model_dirs_raise_clear_errors(trained, tmp_path):
    _, out = trained
    with pytest.raises(ModelLoadError, match="does not exist"):
        load_model(tmp_path / "nope")
    d = _copy(out, tmp_path, "nometa")
    (d / "metadata.json").unlink()
    with pytest.raises(ModelLoadError, match="metadata.json is missing"):
        load_model(d)
    d = _copy(out, tmp_path, "badjson")
    (d / "metadata.json").write_text("{not json")
    with pytest.raises(ModelLoadError, match="not valid JSON"):
        load_model(d)
    d = _copy(out, tmp_path, "version")
    meta = json.loads((d / "metadata.json").read_text())
    meta["format_version"] = 99
    (d / "metadata.json").write_text(json.dumps(meta))
    with pytest.raises(ModelLoadError, match="format_version 99"):
        load_model(d)
    d = _copy(out, tmp_path, "noweights")
    (d / "model.pt").unlink()
    with pytest.raises(ModelLoadError, match="model.pt is missing"):
        load_model(d)
    d = _copy(out, tmp_path, "corrupt")
    raw = bytearray((d / "model.pt").read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    (d / "model.pt").write_bytes(bytes(raw))
    with pytest.raises(ModelLoadError, match="SHA-256"):
        load_model(d)
    with pytest.raises(ModelLoadError, match="cannot be read|shape|keys"):
        (d / "model.pt").write_bytes(b"garbage")
        load_model(d, verify_checksum=False)
    d = _copy(out, tmp_path, "shape")
    meta = json.loads((d / "metadata.json").read_text())
    meta["gns_config"]["latent"] = 8
    (d / "metadata.json").write_text(json.dumps(meta))
    with pytest.raises(ModelLoadError, match="shape mismatch"):
        load_model(d)
    d = _copy(out, tmp_path, "missingkey")
    meta = json.loads((d / "metadata.json").read_text())
    del meta["pca"]
    (d / "metadata.json").write_text(json.dumps(meta))
    with pytest.raises(ModelLoadError, match="missing keys"):
        load_model(d)


def test_resume_continues_from_checkpoint(nonlinear_episodes, tmp_path):
    cfg = TrainConfig(epochs=4, **TINY)
    first = train(nonlinear_episodes, cfg, tmp_path, progress=False, max_epochs=2)
    assert [r["epoch"] for r in first.log] == [0, 1, 2]
    second = train(nonlinear_episodes, cfg, tmp_path, resume=True, progress=False)
    assert [r["epoch"] for r in second.log] == [0, 1, 2, 3, 4]
    assert second.log[:3] == first.log
    assert second.log[3]["step"] > first.log[2]["step"]
    other = TrainConfig(epochs=4, **dict(TINY, latent=16))
    with pytest.raises(ValueError, match="config differs"):
        train(nonlinear_episodes, other, tmp_path, resume=True, progress=False)


def test_cli_train_and_evaluate(tmp_path, capsys):
    from gran_model.evaluate_cli import main as evaluate_main
    from gran_model.train_cli import main as train_main

    data = save_dataset_npz(tmp_path / "data", make_synthetic_episodes(
        num_episodes=4, num_particles=20, hidden_modes=2, frames=20, seed=4))
    model_dir = tmp_path / "m"
    rc = train_main(["--data", str(data), "--out", str(model_dir), "--modes", "4",
                     "--box-particles", "4", "--latent", "8", "--hidden", "8", "--epochs", "2",
                     "--threads", "1", "--no-progress", "--val-fraction", "0.25"])
    assert rc == 0
    meta = json.loads((model_dir / "metadata.json").read_text())
    assert meta["command_line"].startswith("train --data")
    assert len(meta["dataset"]["manifest_sha256"]) == 64
    rc = evaluate_main(["--model", str(model_dir), "--data", str(data)])
    assert rc == 0
    report = json.loads((model_dir / "evaluation" / "evaluation.json").read_text())
    assert set(report["models"]) == {"gnn", "constant_velocity", "linear"}
    assert report["episodes"] == meta["training"]["val_episodes"]  # held out = val here
    assert evaluate_main(["--model", str(model_dir), "--data", str(data), "--split", "train",
                          "--no-baselines", "--out", str(tmp_path / "ev")]) == 0
    report = json.loads((tmp_path / "ev" / "evaluation.json").read_text())
    assert report["episodes"] == meta["training"]["train_episodes"]
    assert set(report["models"]) == {"gnn"}
    assert evaluate_main(["--model", str(model_dir), "--data", str(data), "--split",
                          "unseen"]) == 2  # every episode was used
    ids = meta["training"]["train_episodes"]
    one_char = f"{ids[1][:-1]}[{ids[1][-1]}]"  # a glob that matches ids[1] only
    assert evaluate_main(["--model", str(model_dir), "--data", str(data), "--split", "all",
                          "--match", ids[0], "--match", one_char, "--no-baselines",
                          "--out", str(tmp_path / "ev2")]) == 0
    report = json.loads((tmp_path / "ev2" / "evaluation.json").read_text())
    assert report["episodes"] == ids[:2]
    # --unseen-by the same model: only its validation episodes are left
    assert evaluate_main(["--model", str(model_dir), "--data", str(data), "--split", "all",
                          "--unseen-by", str(model_dir), "--no-baselines",
                          "--out", str(tmp_path / "ev3")]) == 0
    report = json.loads((tmp_path / "ev3" / "evaluation.json").read_text())
    assert report["episodes"] == meta["training"]["val_episodes"]
    assert evaluate_main(["--model", str(model_dir), "--data", str(data),
                          "--unseen-by", str(tmp_path / "missing")]) == 2
    assert train_main(["--data", str(tmp_path / "missing"), "--out", str(tmp_path / "x")]) == 2
    assert evaluate_main(["--model", str(tmp_path / "missing"), "--data", str(data)]) == 2
    assert "error" in capsys.readouterr().err


def test_cli_fine_tune_from_init_model(tmp_path, capsys):
    """`train --init M`: the PCA basis of M is kept, its weights are epoch 0, the metadata
    names M; a network argument that differs from M's is refused naming the field."""
    import numpy as np

    from gran_model.model_io import load_model
    from gran_model.train_cli import main as train_main

    data = save_dataset_npz(tmp_path / "data", make_synthetic_episodes(
        num_episodes=4, num_particles=20, hidden_modes=2, frames=20, seed=5))
    more = save_dataset_npz(tmp_path / "more", make_synthetic_episodes(
        num_episodes=5, num_particles=20, hidden_modes=2, frames=20, seed=6))
    net = ["--modes", "4", "--box-particles", "4", "--latent", "8", "--hidden", "8",
           "--threads", "1", "--no-progress", "--val-fraction", "0.25"]
    base = tmp_path / "base"
    assert train_main(["--data", str(data), "--out", str(base), "--epochs", "2", *net]) == 0
    tuned = tmp_path / "tuned"
    assert train_main(["--data", str(more), "--out", str(tuned), "--epochs", "2",
                       "--lr", "3e-4", "--init", str(base), *net]) == 0
    m0, m1 = load_model(base), load_model(tuned)
    np.testing.assert_array_equal(m0.pca.W, m1.pca.W)
    np.testing.assert_array_equal(m0.pca.mean, m1.pca.mean)
    meta = json.loads((tuned / "metadata.json").read_text())
    assert meta["training"]["init_model"] == m0.model_id
    assert m1.model_id != m0.model_id
    log = (tuned / "train_log.csv").read_text().splitlines()
    assert log[1].split(",")[0] == "0"  # the initial model is evaluated as epoch 0
    capsys.readouterr()
    bad = [a if a != "8" else "16" for a in net]  # --latent 16 --hidden 16
    assert train_main(["--data", str(more), "--out", str(tmp_path / "bad"), "--epochs", "1",
                       "--init", str(base), *bad]) == 2
    err = capsys.readouterr().err
    assert "cannot fine-tune" in err and "latent" in err, err
    assert train_main(["--data", str(more), "--out", str(tmp_path / "bad2"),
                       "--init", str(tmp_path / "missing"), *net]) == 2
    assert "--init" in capsys.readouterr().err


def test_bad_training_config_is_rejected(nonlinear_episodes, tmp_path):
    with pytest.raises(ValueError, match="device must be"):
        TrainConfig(device="tpu")
    with pytest.raises(ValueError, match="epochs"):
        TrainConfig(epochs=0)
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="CUDA is not available"):
            train(nonlinear_episodes, TrainConfig(device="cuda", **dict(TINY)), tmp_path,
                  progress=False)
    with pytest.raises(ValueError, match="fewer wall particles"):
        train(nonlinear_episodes, TrainConfig(**dict(TINY, num_box_particles=500)), tmp_path,
              progress=False)
