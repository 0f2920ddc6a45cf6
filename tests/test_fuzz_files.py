"""No file a user may pass is unpickled: crafted checkpoints, model weights, targets, plans
and acceleration files that would run code while unpickling are refused with a clear error,
and the code never runs (the payload would create a marker file)."""
from __future__ import annotations

import os
import shutil

import numpy as np
import pytest
import torch

from tiny_model import make_tiny_model_dir


class _Payload:
    """Unpickling this object calls os.system(...), which creates `marker`."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def _crafted_torch(path, marker):
    torch.save({"model": _Payload(marker)}, path)


def _crafted_npz(path, marker, key="positions"):
    arr = np.empty(1, dtype=object)
    arr[0] = _Payload(marker)
    np.savez(path, **{key: arr})


def test_crafted_training_checkpoint_is_not_unpickled(tmp_path):
    from gran_model.synthetic import make_synthetic_episodes
    from gran_model.training import CHECKPOINT_FILE, TrainConfig, train

    marker = tmp_path / "pwned"
    _crafted_torch(tmp_path / CHECKPOINT_FILE, marker)
    eps = make_synthetic_episodes(num_episodes=4, num_particles=20, hidden_modes=2,
                                  frames=20, seed=0)
    cfg = TrainConfig(epochs=1, num_modes=3, num_box_particles=4, latent=8, mlp_hidden=8,
                      mp_steps=1, type_embedding=2, batch_size=16, threads=1)
    with pytest.raises(ValueError, match="not a checkpoint this trainer wrote"):
        train(eps, cfg, tmp_path, resume=True, progress=False)
    assert not marker.exists()


def test_crafted_model_weights_are_not_unpickled(tmp_path):
    from gran_model.model_io import WEIGHTS_FILE, ModelLoadError, load_model

    d = make_tiny_model_dir(tmp_path / "model", num_particles=20)
    marker = tmp_path / "pwned"
    _crafted_torch(d / WEIGHTS_FILE, marker)
    with pytest.raises(ModelLoadError):
        load_model(d, verify_checksum=False)
    assert not marker.exists()


def test_crafted_target_plan_and_accel_files_are_not_unpickled(tmp_path):
    from gran_ddp.plan_io import load_plan
    from gran_ddp.targets import TargetError, load_target
    from gran_sim.sim_node import load_accels

    marker = tmp_path / "pwned"
    _crafted_npz(tmp_path / "target.npz", marker)
    with pytest.raises(TargetError, match="cannot be read"):
        load_target(tmp_path / "target.npz")
    shutil.copy(tmp_path / "target.npz", tmp_path / "plan.npz")
    with pytest.raises(ValueError):
        load_plan(tmp_path / "plan.npz")["positions"]
    arr = np.empty(1, dtype=object)
    arr[0] = _Payload(marker)
    with open(tmp_path / "accel.npy", "wb") as f:
        np.lib.format.write_array(f, arr, allow_pickle=True)
    with pytest.raises(ValueError):
        load_accels(tmp_path / "accel.npy", 5)
    assert not marker.exists()
