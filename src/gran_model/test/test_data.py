"""Episodes, windows, wall subsampling and dataset loading."""

from __future__ import annotations

import json

import numpy as np
import pytest

from gran_model.data import (
    Episode,
    ReducedEpisode,
    as_episode,
    load_dataset,
    make_windows,
    save_dataset_npz,
    subsample_walls,
)
from gran_model.features import compute_stats, global_features


def test_windows_use_the_right_frames_and_command():
    F, m, C = 12, 2, 5
    z = np.arange(F, dtype=float)[:, None, None] * np.ones((F, m, 2))
    box = np.stack([np.arange(F) * 10.0, np.zeros(F)], 1)
    acc = np.arange(F - 1) * 100.0
    ep = ReducedEpisode(z, box, acc, np.zeros((3, 2)), None, "a")
    w = make_windows([ep], C)
    assert len(w) == F - C - 1
    for s, t in enumerate(range(C + 1, F)):
        np.testing.assert_array_equal(w.z_hist[s, :, 0, 0], np.arange(t - C - 1, t))
        np.testing.assert_array_equal(w.box_hist[s, :, 0], 10.0 * np.arange(t - C - 1, t))
        assert w.u[s] == 100.0 * (t - 1)  # command of step t-1 moves frame t-1 to t
        assert w.z_next[s, 0, 0] == t and w.frame[s] == t


def test_global_features_are_finite_differences():
    dt = 0.1
    b = np.stack([0.5 + 0.5 * 3.0 * (np.arange(6) * dt) ** 2, np.zeros(6)], 1)  # a = 3 m/s^2
    g = global_features(b, np.array(7.0), dt)
    np.testing.assert_allclose(g[:2], b[-1])
    np.testing.assert_allclose(g[2], (b[-1, 0] - b[-2, 0]) / dt)
    np.testing.assert_allclose(g[4], 3.0, rtol=1e-10)
    assert g[6] == 7.0 and g[3] == 0 and g[5] == 0


def test_stats_are_per_mode_and_floor_constant_components(episodes):
    from gran_model.data import reduce_episode
    from gran_model.pca import fit_pca

    pca = fit_pca([e.positions for e in episodes], num_modes=4)
    red = [reduce_episode(e, pca, 5) for e in episodes]
    w = make_windows(red, 5)
    st = compute_stats(w, [r.box_particles for r in red], 1 / 60)
    np.testing.assert_allclose(st.pos_std, w.z_hist[:, -1].std(0))
    assert st.pos_std.shape == (4, 2) and st.acc_std.shape == (4, 2)
    assert st.glob_std[1] == 1.0  # box y is constant: std replaced by 1


def test_subsample_walls_fps_is_deterministic_and_covers_the_box():
    from gran_model.synthetic import box_walls

    walls = box_walls(0.2, 0.1, 0.01)
    a = subsample_walls(walls, 8, "fps")
    b = subsample_walls(walls[::-1].copy(), 8, "fps")
    assert a.shape == (8, 2)
    np.testing.assert_array_equal(np.sort(a, axis=0), np.sort(b, axis=0))
    # the subsample spans the box (both walls, floor and top) and covers every wall
    # particle within the farthest-point bound (here 0.05 m, a quarter of the width)
    np.testing.assert_allclose([a[:, 0].min(), a[:, 0].max()], [-0.1, 0.1], atol=1e-9)
    assert a[:, 1].min() == 0.0 and a[:, 1].max() == pytest.approx(0.1)
    cover = np.linalg.norm(walls[:, None] - a[None], axis=-1).min(1).max()
    assert cover <= 0.05
    np.testing.assert_array_equal(subsample_walls(walls[:3], 8, "fps"), walls[:3])


def test_subsample_walls_contour_is_symmetric_and_continuous_in_width():
    from gran_model.synthetic import box_walls

    walls = box_walls(0.2, 0.1, 0.01)
    a = subsample_walls(walls, 8)
    assert a.shape == (8, 2)
    # a symmetric box gives a mirror-symmetric set that includes both top ends
    mirror = a * np.array([-1.0, 1.0])
    np.testing.assert_allclose(np.sort(a[:, 0]), np.sort(mirror[:, 0]), atol=1e-9)
    np.testing.assert_allclose(a[0], [-0.1, 0.1], atol=1e-9)
    np.testing.assert_allclose(a[-1], [0.1, 0.1], atol=1e-9)
    # input order does not matter
    rng = np.random.default_rng(0)
    np.testing.assert_array_equal(subsample_walls(walls[rng.permutation(len(walls))], 8), a)
    # a slightly wider box (same particle count) moves every node by about the change
    wider = walls * np.array([1.02, 1.0])
    assert np.abs(subsample_walls(wider, 8) - a).max() <= 0.02 * 0.1 + 1e-12
    with pytest.raises(ValueError, match="wall sampling"):
        subsample_walls(walls, 4, "random")


def test_as_episode_names_the_bad_field():
    F, n = 10, 4
    good = Episode(np.zeros((F, n, 2)), np.zeros((F, 2)), np.zeros((F, 2)), np.zeros(F - 1),
                   np.zeros((3, 2)))
    as_episode(good)
    bad = Episode(np.zeros((F, n, 2)), np.zeros((F, 2)), np.zeros((F, 2)), np.zeros(F),
                  np.zeros((3, 2)))
    with pytest.raises(ValueError, match=r"accel must be \[F-1=9\]"):
        as_episode(bad)
    nan = Episode(np.full((F, n, 2), np.nan), np.zeros((F, 2)), np.zeros((F, 2)),
                  np.zeros(F - 1), np.zeros((3, 2)))
    with pytest.raises(ValueError, match="positions contains NaN"):
        as_episode(nan)


def test_load_dataset_follows_the_manifest(episodes, tmp_path):
    save_dataset_npz(tmp_path, episodes[:3])
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    manifest["episodes"][1]["status"] = "pending"  # unfinished episodes are skipped
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    eps, info = load_dataset(tmp_path)
    assert [e.episode_id for e in eps] == [episodes[0].episode_id, episodes[2].episode_id]
    np.testing.assert_array_equal(eps[1].positions, episodes[2].positions)
    assert len(info["manifest_sha256"]) == 64
    manifest["episodes"].append({"episode_id": "ghost", "status": "done"})
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(FileNotFoundError, match="ghost"):
        load_dataset(tmp_path)
    (tmp_path / "manifest.json").write_text("{")
    with pytest.raises(ValueError, match="not valid JSON"):
        load_dataset(tmp_path)
    with pytest.raises(FileNotFoundError, match="manifest.json not found"):
        load_dataset(tmp_path / "nothing")
