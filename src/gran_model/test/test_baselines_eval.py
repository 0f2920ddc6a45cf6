"""Baselines and evaluation against known answers."""

from __future__ import annotations

import json

import numpy as np
import pytest

from gran_model.baselines import ConstantVelocity, LinearDynamics, linear_features
from gran_model.data import Windows, make_windows, reduce_episode, split_episodes
from gran_model.evaluation import evaluate, one_step_batch, rollout_batch, write_report
from gran_model.pca import fit_pca


def test_linear_baseline_recovers_a_known_linear_system():
    rng = np.random.default_rng(3)
    S, C, m = 400, 5, 3
    z_hist = rng.normal(size=(S, C + 1, m, 2))
    box = rng.normal(size=(S, C + 1, 2))
    box[..., 1] = 0.0  # constant box y, as in the data (a zero-variance feature)
    u = rng.normal(size=S)
    phi = linear_features(z_hist, box, u)
    G = rng.normal(size=(2 * m, phi.shape[1]))
    G[:, (C + 1) * 2 * m + 1::2] = 0.0  # no dependence on the constant box y columns
    c = rng.normal(size=2 * m)
    a = (phi @ G.T + c).reshape(S, m, 2)
    z_next = 2 * z_hist[:, -1] - z_hist[:, -2] + a
    w = Windows(z_hist, box, u, z_next, np.zeros(S, int), np.zeros(S, int))
    lin = LinearDynamics.fit(w, ridge=0.0)
    G_fit, c_fit = lin.raw_affine()
    # exact data, full column rank except the constant columns: recovered up to round-off
    np.testing.assert_allclose(G_fit, G, atol=1e-9)
    np.testing.assert_allclose(c_fit, c, atol=1e-9)
    np.testing.assert_allclose(lin.predict_reduced(z_hist, box, u), z_next, atol=1e-9)
    # a ridge penalty shrinks the fit (and is not exact any more)
    shrunk = LinearDynamics.fit(w, ridge=1.0).raw_affine()[0]
    assert np.linalg.norm(shrunk) < np.linalg.norm(G_fit)


def test_linear_baseline_save_load(tmp_path):
    rng = np.random.default_rng(0)
    w = Windows(rng.normal(size=(50, 4, 2, 2)), rng.normal(size=(50, 4, 2)),
                rng.normal(size=50), rng.normal(size=(50, 2, 2)), np.zeros(50, int),
                np.zeros(50, int))
    lin = LinearDynamics.fit(w, 1e-3)
    lin.save(tmp_path / "lin.npz")
    other = LinearDynamics.load(tmp_path / "lin.npz")
    np.testing.assert_array_equal(other.coef, lin.coef)
    with pytest.raises(ValueError, match="ridge"):
        LinearDynamics.fit(w, -1.0)


def test_rollouts_of_the_exact_linear_model_reproduce_synthetic_episodes(episodes):
    # the synthetic dynamics are linear in the reduced coordinates (7 exact modes), so the
    # linear baseline fitted on 6 episodes must roll out the 2 held-out ones to round-off
    pca = fit_pca([e.positions for e in episodes[:6]], num_modes=7)
    red = [reduce_episode(e, pca, 6) for e in episodes]
    lin = LinearDynamics.fit(make_windows(red[:6], 5), ridge=0.0)
    roll = rollout_batch(lin, red[6:], 5)
    for p, ep in zip(roll, red[6:]):
        scale = np.abs(ep.z).max()
        assert np.abs(p - ep.z).max() < 1e-8 * scale
    res = evaluate({"linear": lin, "cv": ConstantVelocity()}, red[6:], pca, 5)
    agg = res["models"]["linear"]["rollout"]["aggregate"]
    assert agg["full_rmse_mean"]["max"] < 1e-9
    assert agg["pca_floor_rmse_mean"]["max"] < 1e-12
    cv = res["models"]["cv"]
    assert cv["rollout"]["aggregate"]["subspace_rmse_mean"]["mean"] > 1e-6
    # one-step errors are smaller than rollout errors for the imperfect baseline
    assert (cv["one_step"]["aggregate"]["subspace_rmse_mean"]["mean"]
            < cv["rollout"]["aggregate"]["subspace_rmse_mean"]["mean"])


def test_constant_velocity_is_exact_on_uniform_motion():
    from gran_model.data import ReducedEpisode

    F, m = 20, 3
    t = np.arange(F)[:, None, None]
    z = 0.1 + 0.01 * t * np.ones((F, m, 2))
    ep = ReducedEpisode(z, np.zeros((F, 2)), np.zeros(F - 1), np.zeros((4, 2)), None, "u")
    for preds in (rollout_batch(ConstantVelocity(), [ep], 5),
                  one_step_batch(ConstantVelocity(), [ep], 5)):
        np.testing.assert_allclose(preds[0], z, atol=1e-14)


def test_report_files(episodes, tmp_path):
    pca = fit_pca([e.positions for e in episodes[:6]], num_modes=4)
    red = [reduce_episode(e, pca, 6) for e in episodes[6:]]
    res = evaluate({"cv": ConstantVelocity()}, red, pca, 5)
    paths = write_report(res, red, pca, tmp_path, extra={"model_id": "x"})
    data = json.loads(paths["json"].read_text())
    assert data["episodes"] == [e.episode_id for e in red]
    frames = data["models"]["cv"]["rollout_frames"][red[0].episode_id]["full"]
    assert len(frames) == red[0].num_frames - 6  # all controlled frames C+1 .. F-1
    assert "| cv |" in paths["markdown"].read_text()
    assert paths["figure"].stat().st_size > 1000


def test_split_is_by_episode_and_deterministic():
    ids = [f"e{i}" for i in range(20)]
    tr, va = split_episodes(ids, 0.2, seed=4)
    assert len(va) == 4 and not set(tr) & set(va) and sorted(tr + va) == list(range(20))
    assert (tr, va) == split_episodes(ids, 0.2, seed=4)
    assert split_episodes(ids, 0.2, seed=5) != (tr, va)
    assert split_episodes(["a", "b"], 0.1)[1] != []
