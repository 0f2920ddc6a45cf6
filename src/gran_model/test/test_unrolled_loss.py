"""The unrolled (K-step) training loss: sequences, known answers, and training with it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from gran_model.data import make_sequences, make_windows
from gran_model.training import (
    DistInfo,
    TrainConfig,
    _loss,
    _Unroll,
    _unrolled_train_loss,
    train,
)


def test_sequences_hold_consecutive_frames(small_model):
    _, red = small_model
    C, K = 5, 4
    q = make_sequences(red, C, K, stride=3)
    ep, t = int(q.episode[5]), int(q.frame[5])
    np.testing.assert_array_equal(q.z[5], red[ep].z[t - C - 1: t + K])
    np.testing.assert_array_equal(q.box[5], red[ep].box[t - C - 1: t + K])
    np.testing.assert_array_equal(q.u[5], red[ep].accel[t - 1: t - 1 + K])
    F = red[0].num_frames
    assert list(q.frame[q.episode == 0]) == list(range(C + 1, F - K + 1, 3))
    # K = 1, stride 1: the one-step windows
    w, q1 = make_windows(red, C), make_sequences(red, C, 1)
    np.testing.assert_array_equal(q1.z[:, :C + 1], w.z_hist)
    np.testing.assert_array_equal(q1.z[:, C + 1], w.z_next)
    np.testing.assert_array_equal(q1.u[:, 0], w.u)
    with pytest.raises(ValueError, match="steps"):
        make_sequences(red, C, 0)
    with pytest.raises(ValueError, match="frames"):
        make_sequences(red, C, F)


def _batch(red, C, K):
    q = make_sequences(red, C, K, stride=2)
    d = torch.float64
    bp = torch.as_tensor(np.stack([red[i].box_particles for i in q.episode]), dtype=d)
    return (torch.as_tensor(q.z[:, :C + 1], dtype=d), torch.as_tensor(q.box, dtype=d),
            torch.as_tensor(q.u, dtype=d), torch.as_tensor(q.z[:, C + 1:], dtype=d), bp)


@pytest.mark.parametrize("noise", [0.0, 0.3])
def test_one_step_unroll_is_the_one_step_loss(small_model, noise):
    """Known answer: with K = 1 the unrolled loss is the GNS one-step loss (same noise draw),
    to float64 rounding: (z_hat - z - n) / acc_std = normalised acceleration error."""
    model, red = small_model
    gns = model.gns
    z_hist, box, u, z_next, bp = _batch(red, 5, 1)
    g1, g2 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    with torch.no_grad():
        one = _loss(gns, z_hist, box[:, :6], u[:, 0], z_next[:, 0], bp, noise, g1)
        unrolled, _ = _unrolled_train_loss(_Unroll(gns), gns, z_hist, box, u, z_next, bp,
                                           noise, g2, DistInfo())
    assert abs(float(unrolled) / float(one) - 1.0) < 1e-10, (float(unrolled), float(one))


def test_unroll_feeds_the_model_its_own_predictions(small_model):
    """The K-step unroll equals K calls of the model's step on a sliding history, and its
    loss is the mean of the per-step squared errors in units of acc_std."""
    model, red = small_model
    gns = model.gns
    C, K = 5, 3
    z_hist, box, u, z_seq, bp = _batch(red, C, K)
    with torch.no_grad():
        pred = _Unroll(gns)(z_hist, box, u, bp)
        h = z_hist.clone()
        for j in range(K):
            z_next = gns(h, box[:, j:j + C + 1], u[:, j], bp)
            torch.testing.assert_close(pred[:, j], z_next, rtol=0, atol=0)
            h = torch.cat([h[:, 1:], z_next[:, None]], 1)
        loss, _ = _unrolled_train_loss(_Unroll(gns), gns, z_hist, box, u, z_seq, bp, 0.0,
                                       None, DistInfo())
    per_step = [torch.mean(((pred[:, j] - z_seq[:, j]) / gns.acc_std) ** 2) for j in range(K)]
    assert abs(float(loss) - float(sum(per_step)) / K) < 1e-12 * float(loss)


def test_bad_rollout_settings_are_rejected():
    with pytest.raises(ValueError, match="rollout_steps"):
        TrainConfig(rollout_steps=0)
    with pytest.raises(ValueError, match="rollout_stride"):
        TrainConfig(rollout_stride=0)


def test_unrolled_training_learns_and_records_its_setting(tmp_path):
    """A tiny model trained with the 4-step loss: the rollout error falls by 2x from the
    untrained one (measured about 10x) and the metadata records K and the sequence count."""
    from gran_model.synthetic import make_synthetic_episodes

    eps = make_synthetic_episodes(num_episodes=8, num_particles=30, hidden_modes=2,
                                  frames=30, nonlinear=1.0, seed=2)
    cfg = TrainConfig(num_modes=5, num_box_particles=6, latent=24, mlp_hidden=24, mp_steps=2,
                      type_embedding=4, batch_size=32, lr=3e-3, lr_final=3e-4,
                      val_fraction=0.25, noise_scale=0.05, threads=1, epochs=20,
                      rollout_steps=4, rollout_stride=2)
    result = train(eps, cfg, tmp_path, progress=False,
                   dataset_info={"manifest_sha256": "abc"}, command_line="test")
    log = result.log
    assert result.best_val_rollout_rmse < 0.5 * log[0]["val_rollout_rmse"], (
        f"rollout RMSE {result.best_val_rollout_rmse:.3e} vs untrained "
        f"{log[0]['val_rollout_rmse']:.3e}")
    import json

    meta = json.loads((tmp_path / "metadata.json").read_text())["training"]
    assert meta["config"]["rollout_steps"] == 4
    # 6 training episodes x first frames 6, 8, .., 26 (t + K - 1 <= 29)
    assert meta["num_train_sequences"] == 6 * len(range(6, 27, 2))
