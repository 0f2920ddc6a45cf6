"""Planner (targets, initial and goal states, iLQR on a learned model) and the closed-loop
controller, on a tiny model whose own rollout serves as the plant."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from gran_ddp.controller import ClosedLoopController
from gran_ddp.planner import PlannerConfig, goal_state, initial_state, plan
from gran_ddp.targets import Target, TargetError, load_target
from tiny_model import synthetic_target

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def target(model):
    return synthetic_target(reference_accels=True)


def test_initial_and_goal_states_follow_the_stacked_layout(model, target):
    x0 = initial_state(model, target)
    assert x0.shape == (6 * 10,)
    blocks = x0.reshape(6, 10)
    np.testing.assert_allclose(blocks[:, :8].reshape(6, 4, 2),
                               model.pca.project(target.initial_positions))
    np.testing.assert_allclose(blocks[:, 8:], target.initial_box)
    xg = goal_state(model, target, x0).reshape(6, 10)
    for j in range(6):
        np.testing.assert_allclose(xg[j, :8].reshape(4, 2), model.pca.project(target.positions))
    np.testing.assert_allclose(xg[:, 8:], blocks[:, 8:])


def test_plan_lowers_the_cost_within_bounds(model, target):
    # the plain iLQR (no hard constraints): accepted steps never raise J
    cfg = PlannerConfig(horizon=20, max_iterations=8, u_max=3.0, terminal_speed=None,
                        workspace_constraint=False)
    res, system, _ = plan(model, target, cfg)
    assert res.U.shape == (20, 1) and res.K.shape == (20, 1, 60)
    assert res.cost < res.cost_history[0]
    assert np.all(np.diff(res.cost_history) <= 1e-12)  # accepted steps never raise J
    assert np.all(np.abs(res.U) <= 3.0 + 1e-12)
    # float32 model: the solver's batched line-search rollouts and this batch-1 rollout
    # differ only by the float32 rounding of differently blocked matrix products
    np.testing.assert_allclose(system.rollout(res.X[0], res.U), res.X, atol=1e-7)


def test_target_errors_name_the_problem(model, tmp_path):
    bad = Target(name="bad", positions=np.zeros((39, 2)))
    with pytest.raises(TargetError, match="39 particles.*needs 40"):
        initial_state(model, Target(name="bad", positions=np.zeros((39, 2)),
                                    initial_positions=np.zeros((6, 39, 2)),
                                    initial_box=np.zeros((6, 2))))
    with pytest.raises(TargetError, match="39 particles"):
        bad.check(40)
    with pytest.raises(TargetError, match="neither a preset"):
        load_target(tmp_path / "missing.npz")
    (tmp_path / "junk.npz").write_bytes(b"not an npz")
    with pytest.raises(TargetError, match="cannot be read"):
        load_target(tmp_path / "junk.npz")
    np.savez(tmp_path / "nopos.npz", x=np.zeros(3))
    with pytest.raises(TargetError, match="no 'positions'"):
        load_target(tmp_path / "nopos.npz")


def test_presets_load_with_initial_frames():
    for name in ("example1", "example2"):
        t = load_target(name)
        assert t.initial_positions.shape == (6,) + t.positions.shape
        assert t.reference_accels is not None and t.box_width > 0


def _run(controller, system, x_start, steps, disturbance):
    """Close the loop on the model itself; returns the final stacked state."""
    L = system.layout
    X = x_start.copy()
    X[L.reduced_slice(-1)] += disturbance
    start = controller.start_step
    z, box = L.unstack(X)
    for j in range(L.num_frames):
        controller.add_state(start - L.history + j, z[j], box[j])
    cmds = []
    for s in range(start, start + steps):
        cmd = controller.command(s)
        cmds.append(cmd)
        X = system.f(X, cmd.u)
        z, box = L.unstack(X)
        controller.add_state(s + 1, z[-1], box[-1])
    return X, cmds


@pytest.mark.parametrize("mode", ["open_loop", "feedback", "mpc"])
def test_controller_modes(model, target, mode):
    cfg = PlannerConfig(horizon=15, max_iterations=6, mpc_iterations=2, u_max=3.0)
    res, system, _ = plan(model, target, cfg)
    ctrl = ClosedLoopController(model, cfg, mode=mode, replan_interval=5)
    ctrl.install(res, start_step=5, target=target)
    X, cmds = _run(ctrl, system, res.X[0], 15, disturbance=0.0)
    assert [c.step for c in cmds] == list(range(5, 20))
    assert all(c.source == "plan" for c in cmds)
    if mode != "mpc":
        # On the nominal trajectory every mode applies u_bar. The model runs in float32:
        # states differ from the nominal by ~1e-7 m of rounding, times gains |K| < 100.
        np.testing.assert_allclose([c.u[0] for c in cmds], res.U[:, 0], atol=1e-5)
        np.testing.assert_allclose(X, res.X[-1], atol=1e-6)
    else:
        assert [r.step for r in ctrl.replans] == [10, 15]
        assert all(r.cost <= res.cost * (1 + 1e-6) for r in ctrl.replans)
    assert not ctrl.wants(20)


def test_feedback_tracks_the_nominal_better_than_open_loop(model, target):
    cfg = PlannerConfig(horizon=15, max_iterations=6, u_max=3.0)
    res, system, _ = plan(model, target, cfg)
    L = system.layout
    dist = {}
    for mode in ("open_loop", "feedback"):
        ctrl = ClosedLoopController(model, cfg, mode=mode)
        ctrl.install(res, start_step=5, target=target)
        X, _ = _run(ctrl, system, res.X[0], 15, disturbance=2e-3)
        dist[mode] = np.linalg.norm((X - res.X[-1])[L.reduced_slice(-1)])
    assert dist["feedback"] < dist["open_loop"]


def test_missing_frames_give_the_safe_command(model, target):
    cfg = PlannerConfig(horizon=10, max_iterations=2)
    res, _, _ = plan(model, target, cfg)
    ctrl = ClosedLoopController(model, cfg)
    ctrl.install(res, start_step=5, target=target)
    cmd = ctrl.command(5)  # no states at all
    assert cmd.source == "safe" and "not all projected" in cmd.reason and cmd.u[0] == 0.0


@pytest.mark.parametrize("guard", [True, False])
def test_box_guard_ends_a_bad_plan_at_rest_inside_the_workspace(model, target, guard):
    """A plan that pushes at +3 m/s^2 to the end (the box leaves at ~0.75 m/s): with the
    guard the executed commands end with |v_N| <= 0.02 m/s, without it they do not."""
    from dataclasses import replace
    cfg = PlannerConfig(horizon=15, max_iterations=0, u_max=3.0)
    res, system, _ = plan(model, target, cfg)
    bad = replace(res, U=np.full_like(res.U, 3.0), K=np.zeros_like(res.K))
    ctrl = ClosedLoopController(model, cfg, mode="open_loop", box_guard=guard)
    ctrl.install(bad, start_step=5, target=target)
    L = system.layout
    X, cmds = _run(ctrl, system, res.X[0], 15, disturbance=0.0)
    p = X.reshape(L.num_frames, -1)[:, -2]  # box coordinates p_x of the last C+1 frames
    v_end = (p[-1] - p[-2]) / model.dt
    if guard:
        assert abs(v_end) <= 0.02 and sum(ctrl.guard_counts.values()) > 0
        assert any("box guard (terminal_speed)" in c.reason for c in cmds)
    else:
        assert abs(v_end) > 0.5 and not ctrl.guard_counts
    assert all(abs(c.u[0]) <= 3.0 for c in cmds)
