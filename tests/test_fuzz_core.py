"""Seeded fuzz and regression tests of the pure cores behind the nodes (no ROS): the model
node's online projector, SubspaceState decoding in the planner, the planner's safe command
and target checks, and the rate-limited reason log. Each input kind (NaN, +-inf, huge,
negative, wrong sizes, old / future / max step indices, duplicates, bursts, empty) must be
refused with a reason or handled; nothing non-finite comes out; the next good input works."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from tiny_model import make_tiny_model_dir

torch.set_num_threads(1)
BAD_FLOATS = [np.nan, np.inf, -np.inf, 1e9, -1e12, 1e308]
BAD_STEPS = [-1, -(2**31), 2**32 - 1]


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    from gran_model.model_io import load_model
    return load_model(make_tiny_model_dir(tmp_path_factory.mktemp("m") / "model"))


def _good_frames(model, rng, n=6):
    base = model.pca.mean[:, None] + np.zeros((model.pca.num_particles, 2))
    return [base + rng.normal(scale=1e-3, size=base.shape) for _ in range(n)]


def _feed_good(proj, frames, start=0):
    out = []
    for k, q in enumerate(frames, start):
        out += proj.add_cloud(k, q, "box")
        out += proj.add_box(k, np.array([0.5, 0.0]))
    return out


def test_online_projector_refuses_every_bad_box_state_command_and_wall(model):
    from gran_model.online import BadInput, OnlineProjector
    rng = np.random.default_rng(13)
    proj = OnlineProjector(model, keep=32)
    frames = _good_frames(model, rng)
    assert len(_feed_good(proj, frames)) == 6
    walls_before = model.box_particles.clone()
    for v in BAD_FLOATS:  # High: one non-finite BoxState used to raise AttributeError
        with pytest.raises(BadInput, match="box state of step 6"):
            proj.add_box(6, [v, 0.0])
        with pytest.raises(BadInput, match="box state of step 6"):
            proj.add_box(6, [0.5, v])
        with pytest.raises(BadInput, match="command of step 5"):
            proj.add_command(5, v)
        with pytest.raises(BadInput, match="walls"):
            proj.add_walls(np.array([[0.0, 0.0], [v, 0.1], [0.2, 0.3]]))
    for bad in (np.zeros((0, 2)), np.zeros((5, 3)), np.zeros(4)):
        with pytest.raises(BadInput, match="walls"):
            proj.add_walls(bad)
    with pytest.raises(BadInput, match="box state"):
        proj.add_box(6, [0.5])
    for s in BAD_STEPS[:2]:
        with pytest.raises(BadInput, match="negative"):
            proj.add_command(s, 1.0)
    assert torch.equal(model.box_particles, walls_before), "a bad /gran/walls was applied"
    assert not proj.commands and 6 not in proj.boxes
    proj.add_command(5, 1.0)  # the next good message is handled
    preds = proj.ready_predictions()
    assert [p[0] for p in preds] == [6] and np.all(np.isfinite(preds[0][1]))


def test_online_projector_memory_is_bounded_under_floods(model):
    from gran_model.online import OnlineProjector
    rng = np.random.default_rng(14)
    proj = OnlineProjector(model, keep=16)
    q = _good_frames(model, rng, 1)[0]
    for k in range(1, 500):  # clouds that never get a box state, and the reverse
        proj.add_cloud(k, q, "box")
        proj.add_box(10_000 + k, [0.5, 0.0])
        proj.add_command(20_000 + k, 0.1)
    proj.add_cloud(2**32 - 1, q, "box")  # a max step index
    assert len(proj.clouds) <= 16 and len(proj.boxes) <= 16 and len(proj.commands) <= 16
    # after the flood, a reset and good frames give a prediction again
    frames = _good_frames(model, rng)
    assert len(_feed_good(proj, frames)) == 6
    proj.add_command(5, 0.5)
    assert [p[0] for p in proj.ready_predictions()] == [6]


def test_online_projector_drops_non_finite_predictions(model, monkeypatch):
    from gran_model.online import OnlineProjector
    rng = np.random.default_rng(15)
    proj = OnlineProjector(model)
    _feed_good(proj, _good_frames(model, rng))
    proj.add_command(5, 1.0)
    monkeypatch.setattr(model, "predict_reduced",
                        lambda z, b, u: torch.full((1, model.num_modes, 2), float("nan")))
    assert proj.ready_predictions() == []
    assert proj.rejected and "not finite" in proj.rejected[0]


def _state_msg(num_modes, coords, box=(0.5, 0.0), step=6):
    return SimpleNamespace(step=step, num_modes=num_modes, coords=list(coords),
                           box_x=box[0], box_y=box[1])


def test_subspace_state_decoding_checks_modes_and_values():
    from gran_model.conversions import subspace_from_msg
    rng = np.random.default_rng(16)
    good = rng.normal(scale=0.01, size=8)
    step, z, box = subspace_from_msg(_state_msg(4, good), num_modes=4)
    assert z.shape == (4, 2) and step == 6
    # High: a state of another model (num_modes 3 vs 4) made ddp_node exit with rc 2
    with pytest.raises(ValueError, match="num_modes 3; the model has 4"):
        subspace_from_msg(_state_msg(3, good[:6]), num_modes=4)
    with pytest.raises(ValueError, match="coords for num_modes"):
        subspace_from_msg(_state_msg(4, good[:7]), num_modes=4)
    for v in BAD_FLOATS:
        bad = good.copy()
        bad[int(rng.integers(8))] = v
        with pytest.raises(ValueError, match="coords"):
            subspace_from_msg(_state_msg(4, bad), num_modes=4)
        with pytest.raises(ValueError, match="box position"):
            subspace_from_msg(_state_msg(4, good, box=(v, 0.0)), num_modes=4)
    with pytest.raises(ValueError):
        subspace_from_msg(_state_msg(0, []), num_modes=4)


def test_safe_command_brakes_from_the_last_known_velocity(model):
    from gran_ddp.controller import ClosedLoopController
    from gran_ddp.planner import PlannerConfig
    cfg = PlannerConfig(horizon=10, max_iterations=1, u_max=8.0)
    ctrl = ClosedLoopController(model, cfg, brake_time=0.25)
    z = np.zeros((model.num_modes, 2))
    dt = model.dt
    # only two frames known (fewer than C+1): the old code sent a = 0
    ctrl.add_state(1, z, np.array([0.50, 0.0]))
    ctrl.add_state(2, z, np.array([0.50 + 0.3 * dt, 0.0]))
    cmd = ctrl.safe(3, "no state")
    assert cmd.source == "safe" and cmd.u[0] == pytest.approx(-0.3 / 0.25)
    # nothing known: u = 0
    fresh = ClosedLoopController(model, cfg)
    assert fresh.safe(3, "no state").u[0] == 0.0


def test_absurd_targets_are_refused(model, tmp_path):
    from gran_ddp.targets import Target, TargetError, load_target
    n = model.pca.num_particles
    pos = np.full((n, 2), 0.1)
    Target("ok", pos).check(n)
    for v in (1e12, -1e3):
        p = pos.copy()
        p[3, 1] = v
        Target("absurd", p).save(tmp_path / "absurd.npz")
        with pytest.raises(TargetError, match="allowed"):
            load_target(tmp_path / "absurd.npz").check(n)
    p = pos.copy()
    p[0, 0] = np.nan
    np.savez(tmp_path / "nan.npz", positions=p)
    with pytest.raises(TargetError, match="finite"):
        load_target(tmp_path / "nan.npz")


def test_rate_limited_log_suppresses_floods_and_counts_them():
    from gran_common.guard import RateLimitedLog, guarded
    now = [0.0]
    lines: list[str] = []
    log = RateLimitedLog(lines.append, period=1.0, clock=lambda: now[0])
    for k in range(100):
        log(f"dropped cloud: cloud has {k} points, the model's PCA needs 40")
    log("dropped cloud: cloud contains NaN or inf coordinates")
    assert len(lines) == 2 and log.count == 101
    now[0] = 1.5
    log("dropped cloud: cloud has 7 points, the model's PCA needs 40")
    assert len(lines) == 3 and "99 more like it" in lines[-1]

    def boom(x):
        return [][x]

    safe = guarded(boom, log, "/gran/x callback")
    now[0] = 5.0
    assert safe(3) is None and "IndexError" in lines[-1] and "/gran/x callback" in lines[-1]


def test_hull_of_the_target_outline():
    from gran_eval.animation import hull
    rng = np.random.default_rng(17)
    pts = rng.uniform(0, 1, size=(200, 2))
    square = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=float)
    h = hull(np.vstack([pts, square]))
    assert np.array_equal(h[0], h[-1]) and len(h) == 5  # the square's corners, closed
    assert {tuple(p) for p in h[:-1]} == {tuple(p) for p in square}


def test_frames_lost_in_a_burst_are_reported(model):
    from gran_model.online import OnlineProjector
    rng = np.random.default_rng(18)
    proj = OnlineProjector(model)
    frames = _good_frames(model, rng, 3)
    proj.add_cloud(0, frames[0], "box")
    proj.add_cloud(1, frames[1], "box")
    assert not proj.rejected
    proj.add_cloud(7, frames[2], "box")  # frames 2..6 never arrived
    assert proj.rejected == ["clouds of frames 2..6 never arrived (dropped by a full queue "
                             "in a burst?)"]
