"""Target baselines and the settled score, on a tiny simulator configuration (150 particles):
do nothing and own motion equal independent simulations, A-B is the PCA reconstruction error,
a target moved by 1 mm is flagged unreachable; a bag re-simulates bitwise, the box is braked
with |a| <= u_max and held at rest, and a tampered bag is caught."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from gran_eval import metrics
from gran_eval.settle import SettleError, brake_commands, read_bag, settle, settle_run
from gran_eval.target_baselines import BaselineError, target_baselines
from gran_eval.target_baselines import main as baselines_main

DT = 1 / 60


@pytest.fixture(scope="module")
def cfg():
    from gran_sim.config import SimConfig
    return SimConfig().with_overrides(scene={"n_particles": 150, "box_width": 0.35})


def _sim(cfg, accels, seed, width):
    from gran_sim.episodes import run_episodes
    return run_episodes(cfg, np.asarray(accels)[None], [seed], widths=[width],
                        batch_size=1)[0]


@pytest.fixture(scope="module")
def suite(tmp_path_factory, cfg):
    from gran_ddp.target_suite import suite_specs, write_suite
    out = tmp_path_factory.mktemp("targets")
    write_suite(out, cfg.replace(controlled_steps=50),
                suite_specs("eval", ["jab_pos", "push_neg_hard"]), batch_size=2)
    return out


def test_brake_commands_stop_the_box_within_u_max():
    for v0 in (0.3, -0.47, 0.0133, 1e-5):
        a = brake_commands(v0, DT, 8.0)
        assert a.size == max(1, math.ceil(abs(v0) / (8.0 * DT)))
        assert np.all(np.abs(a) <= 8.0 + 1e-12)
        assert abs(v0 + DT * a.sum()) < 1e-12
    assert brake_commands(0.0, DT).size == 0
    assert brake_commands(0.5, DT, 8.0).size == 4  # 0.5 / (8/60) = 3.75 -> 4 frames
    with pytest.raises(SettleError, match="u_max"):
        brake_commands(0.1, DT, 0.0)


def test_baselines_equal_independent_simulations(suite, cfg):
    from gran_ddp.targets import load_target
    from gran_model.pca import fit_pca

    files = sorted((suite / "eval").glob("*.npz"))
    tgts = [load_target(f) for f in files]
    basis = fit_pca(np.stack([t.positions for t in tgts] + [t.initial_positions[-1]
                                                           for t in tgts]), num_modes=2)
    doc = target_baselines(files, basis, batch_size=4)
    assert set(doc["targets"]) == {"jab_pos", "push_neg_hard"}
    for t in tgts:
        row = doc["targets"][t.name]
        C1 = cfg.settle_frames
        idle = _sim(cfg, np.zeros(C1 - 1 + 50), t.meta["seed"], t.box_width)
        assert row["do_nothing"]["rmse"] == pytest.approx(
            metrics.rmse(t.positions, idle.positions[-1]), abs=1e-12)
        assert row["do_nothing"]["rmse"] > 1e-3  # the motion changed the shape
        assert row["own_motion"]["max_dev"] == 0.0 and row["reachable"]
        assert row["initial_frames_max_dev"] == 0.0
        B = basis.reconstruct(basis.project(t.positions))
        assert row["A_B"]["rmse"] == pytest.approx(metrics.rmse(t.positions, B), rel=1e-12)
        assert row["split"] == "eval" and row["width"] == t.box_width


def test_moved_target_is_flagged_and_bad_files_refused(suite, tmp_path):
    from gran_ddp.targets import load_target

    t = load_target(suite / "eval" / "jab_pos.npz")
    t.positions = t.positions + np.array([1e-3, 0.0])
    moved = t.save(tmp_path / "jab_pos.npz")
    out = tmp_path / "b.json"
    assert baselines_main(["--targets", str(moved), "--out", str(out)]) == 1
    row = json.loads(out.read_text())["targets"]["jab_pos"]
    assert not row["reachable"] and row["own_motion"]["max_dev"] == pytest.approx(1e-3)
    assert "A_B" not in row  # no model given
    evil = tmp_path / "evil.npz"
    np.savez(evil, positions=np.array([object()], dtype=object))
    with pytest.raises(BaselineError, match="cannot be read|positions"):
        target_baselines([evil])
    t.meta.pop("config")
    with pytest.raises(BaselineError, match="no simulator config"):
        target_baselines([t.save(tmp_path / "noconf.npz")])


@pytest.fixture(scope="module")
def run_bag(tmp_path_factory, cfg):
    """A bag of an episode that ends with the box moving (as closed_loop records it)."""
    from gran_common.bagio import EpisodeData, write_episode

    C1, seed, width = cfg.settle_frames, 7, 0.35
    acc = np.concatenate([np.zeros(C1 - 1), np.full(12, 2.5), np.zeros(8)])
    ep = _sim(cfg, acc, seed, width)
    run = tmp_path_factory.mktemp("run")
    info = {"episode_id": "t", "material": cfg.material, "settle_frames": C1,
            "frame_dt": DT, "box_width": width, "box_height": cfg.scene.wall_height,
            "seed": seed, "config": cfg.to_dict()}
    write_episode(run / "bag", EpisodeData(ep.positions, ep.box_pos, ep.box_vel, acc,
                                           ep.walls, info))
    return run, acc, ep


def test_settle_resimulates_bitwise_then_brakes_and_holds(run_bag, cfg):
    run, acc, ep = run_bag
    A = ep.positions[8]  # any shape of the right size
    T = acc.size
    s = settle(read_bag(run / "bag"), A, T, hold_frames=30)
    v = 12 * 2.5 * DT  # 0.5 m/s at the end
    assert s["resim"]["max_dev_final"] == 0.0 and s["resim"]["verified"]
    assert s["brake_frames"] == 4 and s["box"]["final_speed"] == pytest.approx(v)
    assert s["box"]["settled_speed"] < 1e-12
    assert s["box"]["max_abs_u"] == pytest.approx(2.5)
    assert s["box"]["max_abs_offset"] == pytest.approx(ep.box_pos[T, 0] - 0.5)
    ref = _sim(cfg, np.concatenate([acc, brake_commands(v, DT), np.zeros(30)]), 7, 0.35)
    assert s["A_D_settled"]["rmse"] == pytest.approx(metrics.rmse(A, ref.positions[-1]),
                                                      abs=1e-12)
    assert s["A_D_final"]["rmse"] == pytest.approx(metrics.rmse(A, ep.positions[T]),
                                                    abs=1e-12)
    assert s["D_final_vs_settled_rmse"] > 1e-4  # the sand moved while the box stopped
    short = settle(read_bag(run / "bag"), A, T, hold_frames=0)
    assert short["A_D_settled"]["rmse"] != s["A_D_settled"]["rmse"]


def test_tampered_bag_is_not_verified(run_bag, tmp_path):
    run, acc, ep = run_bag
    data = read_bag(run / "bag")
    T = acc.size
    data["clouds"][T] = data["clouds"][T] + 2e-4
    s = settle(data, ep.positions[-1], T, hold_frames=2)
    assert not s["resim"]["verified"] and s["resim"]["max_dev_final"] == pytest.approx(2e-4)
    del data["box"][5]
    with pytest.raises(SettleError, match=r"frame\(s\) \[5\]"):
        settle(data, ep.positions[-1], T)
    with pytest.raises(SettleError, match="shape"):
        settle(read_bag(run / "bag"), ep.positions[:10], T)


def test_settle_run_writes_settled_json(run_bag, tmp_path):
    run, acc, ep = run_bag
    from gran_ddp.targets import Target

    tf = Target("A", ep.positions[-1]).save(tmp_path / "A.npz")
    (run / "summary.json").write_text(json.dumps({"target": str(tf), "success": True}))
    doc = settle_run(run, hold_frames=3)
    assert doc["A_D_final"]["rmse"] == 0.0 and doc["terminal_frame"] == acc.size
    saved = json.loads((run / "report" / "settled.json").read_text())
    assert saved["A_D_settled"] == doc["A_D_settled"] and saved["target"] == str(tf)
    with pytest.raises(SettleError, match="no bag"):
        settle_run(tmp_path)


def test_settle_suite_fills_rows_and_reuses_fresh_results(run_bag, tmp_path):
    from gran_ddp.targets import Target
    from gran_eval.settle import settle_suite

    run, acc, ep = run_bag
    tf = Target("A", ep.positions[-1]).save(tmp_path / "A.npz")
    (run / "summary.json").write_text(json.dumps({"target": str(tf), "success": True}))
    rows = [{"case": "a__open_loop", "target": str(tf), "mode": "open_loop", "success": True,
             "run_dir": str(run)},
            {"case": "b__mpc", "target": str(tf), "mode": "mpc", "success": False,
             "run_dir": str(tmp_path / "nothing")},
            {"case": "c__mpc", "target": str(tf), "mode": "mpc", "success": True,
             "run_dir": str(tmp_path / "nothing")}]
    suite = tmp_path / "suite"
    suite.mkdir()
    (suite / "suite_results.json").write_text(json.dumps({"cases": rows}))
    doc = settle_suite(suite, hold_frames=2, log=lambda *_: None)
    a, b, c = doc["cases"]
    assert a["settled"]["hold_frames"] == 2 and a["settled"]["resim"]["verified"]
    assert "settled" not in b and "settle_error" not in b  # failed runs are not settled
    assert "no bag" in c["settle_error"]
    assert json.loads((suite / "suite_results.json").read_text())["cases"][0] == a
    out = run / "report" / "settled.json"
    stamp = out.stat().st_mtime_ns
    settle_suite(suite, hold_frames=2, log=lambda *_: None)
    assert out.stat().st_mtime_ns == stamp  # fresh and made with the same hold: kept
    again = settle_suite(suite, hold_frames=4, log=lambda *_: None)
    assert again["cases"][0]["settled"]["hold_frames"] == 4 and out.stat().st_mtime_ns > stamp
