"""gran_ddp.own_motion: the model on a target's own motion, with known answers (a target
made by the model itself is predicted exactly; a perturbed one is off by the perturbation)."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from gran_ddp.granular_system import GranularSystem
from gran_ddp.own_motion import FORMAT, own_motion_error
from gran_ddp.planner import initial_state
from gran_ddp.targets import Target, TargetError
from tiny_model import make_tiny_model_dir

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    return make_tiny_model_dir(tmp_path_factory.mktemp("m") / "model")


@pytest.fixture(scope="module")
def model(model_dir):
    from gran_model.model_io import load_model
    return load_model(model_dir)


@pytest.fixture(scope="module")
def episode():
    from gran_model.synthetic import make_synthetic_episodes
    return make_synthetic_episodes(num_episodes=1, num_particles=40, hidden_modes=3,
                                   frames=40, seed=3)[0]


def _self_target(model, ep, shift=(0.0, 0.0)) -> Target:
    """A target whose cloud is the model's own prediction of the episode's motion."""
    t = Target(name="self", positions=ep.positions[-1], initial_positions=ep.positions[:6],
               initial_box=ep.box_pos[:6], reference_accels=ep.accel[5:], box_width=0.2)
    S = GranularSystem(model)
    x0 = initial_state(model, t)
    U = np.asarray(t.reference_accels, dtype=np.float64).reshape(1, -1, 1)
    X = np.asarray(S.fast.rollout(x0[None], U).detach().cpu().numpy(), dtype=np.float64)[0]
    pred = model.pca.reconstruct(S.layout.unstack(X[-1])[0][-1])
    return Target(name="self", positions=pred + np.asarray(shift),
                  initial_positions=t.initial_positions, initial_box=t.initial_box,
                  reference_accels=t.reference_accels, box_width=0.2)


def test_a_target_made_by_the_model_is_predicted_exactly(model, episode):
    r = own_motion_error(model, _self_target(model, episode))
    assert r["steps"] == len(episode.accel) - 5
    # float32 rollout, reconstructed to metres: 1e-6 m is 1 um
    assert r["model_vs_target"] < 1e-6, r
    assert r["model_vs_floor"] < 1e-6, r


def test_a_shifted_target_is_off_by_the_shift(model, episode):
    # a rigid shift of 3 mm in x lies in the PCA span of the mean only partly; against the
    # target cloud itself the error is the shift exactly
    r = own_motion_error(model, _self_target(model, episode, shift=(3e-3, 0.0)))
    assert r["model_vs_target"] == pytest.approx(3e-3, rel=1e-4), r


def test_targets_without_a_motion_are_refused(model, episode):
    t = Target(name="nomotion", positions=episode.positions[-1],
               initial_positions=episode.positions[:6], initial_box=episode.box_pos[:6],
               box_width=0.2)
    with pytest.raises(TargetError, match="records no motion"):
        own_motion_error(model, t)
    bad = Target(name="nan", positions=episode.positions[-1],
                 initial_positions=episode.positions[:6], initial_box=episode.box_pos[:6],
                 reference_accels=np.array([0.0, np.nan]), box_width=0.2)
    with pytest.raises(TargetError, match="finite"):
        own_motion_error(model, bad)


def test_cli_writes_the_document(model, model_dir, episode, tmp_path, capsys):
    from gran_ddp.own_motion_cli import main
    path = tmp_path / "t" / "self.npz"
    path.parent.mkdir()
    _self_target(model, episode).save(path)
    out = tmp_path / "own.json"
    assert main(["--model", str(model_dir), "--targets", str(path.parent),
                 "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["format"] == FORMAT and doc["model"] == model.model_id
    assert doc["targets"]["self"]["model_vs_target"] < 1e-6
    assert "median model vs target over 1 targets" in capsys.readouterr().out
    assert main(["--model", str(model_dir), "--targets", str(tmp_path / "none")]) == 2
    assert "not a directory" in capsys.readouterr().err


def test_trajectory_re_simulates_the_target(model):
    """The per-frame error's last entry is the final-frame error against the target (the
    re-simulation is bitwise the target's episode), the floor is the PCA's own error, and a
    target without a recorded config is refused."""
    from gran_ddp.own_motion import own_motion_trajectory
    from gran_ddp.targets import make_target
    from gran_sim.config import SimConfig

    cfg = SimConfig().with_overrides(scene={"n_particles": model.pca.num_particles})
    accels = np.array([2.0] * 4 + [-2.0] * 4 + [0.0] * 4)
    t = make_target("short", accels, cfg, seed=1, width=0.3)
    tr = own_motion_trajectory(model, t)
    assert tr["model_vs_sim"].shape == (13,) and tr["floor"].shape == (13,)
    final = own_motion_error(model, t)
    assert tr["model_vs_sim"][-1] == pytest.approx(final["model_vs_target"], rel=1e-12)
    floor = model.pca.reconstruct(model.pca.project(t.positions))
    assert tr["floor"][-1] == pytest.approx(
        float(np.sqrt(np.mean(np.sum((floor - t.positions) ** 2, -1)))), rel=1e-12)
    # frame 0 is the model's own initial state: its error is the floor of that frame
    assert tr["model_vs_sim"][0] == pytest.approx(tr["floor"][0], rel=1e-5)
    t.meta.pop("config")
    with pytest.raises(TargetError, match="no simulator config"):
        own_motion_trajectory(model, t)


def test_rest_creep_matches_a_plain_subspace_rollout(model, episode):
    """rest_creep (stacked state, the planner's fast rollout) against the model's own
    subspace rollout along a box at rest (LearnedModel.rollout_reduced, another code path):
    the same displacement; bad seconds and a target without a final box are refused."""
    from gran_ddp.own_motion import rest_creep

    cloud = episode.positions[-1]
    t = Target(name="rest", positions=cloud, initial_positions=episode.positions[:6],
               initial_box=episode.box_pos[:6], box_width=0.2)
    t.meta["final_box"] = [0.5, 0.0]
    C1, steps = model.history + 1, 30
    z = model.pca.project(cloud)
    Z = model.rollout_reduced(np.repeat(z[None], C1, axis=0),
                              np.tile([0.5, 0.0], (C1 + steps, 1)), np.zeros(C1 + steps - 1))
    Z = np.asarray(Z, dtype=np.float64)
    first, last = model.pca.reconstruct(Z[C1 - 1]), model.pca.reconstruct(Z[-1])
    want = float(np.sqrt(np.mean(np.sum((last - first) ** 2, axis=-1))))
    got = rest_creep(model, t, steps * float(model.dt))
    assert want > 1e-5  # the untrained tiny model does creep: the comparison is not 0 == 0
    assert got == pytest.approx(want, rel=1e-4, abs=1e-7)
    with pytest.raises(TargetError, match="seconds must be > 0, got 0"):
        rest_creep(model, t, 0.0)
    t.meta.pop("final_box")
    with pytest.raises(TargetError, match="records no final_box"):
        rest_creep(model, t)
