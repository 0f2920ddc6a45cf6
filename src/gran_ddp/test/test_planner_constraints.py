"""The planner's default task ends at rest: hard terminal speed and workspace constraints
(gran_ddp.al_ilqr) on a tiny learned model, with |u| <= u_max, each of them active.

Task: drive the box toward x = 0.7 m (terminal position weight) with the workspace ending at
0.6 m, u_max = 1 m/s^2, 40 steps. Without the hard constraints the plan leaves the workspace
(0.69 m) and ends at 0.44 m/s; with them every step is inside and the final speed is
<= 0.02 m/s on the model (the planner tightens the bounds by its tolerance of 1e-3 m, m/s,
so a plan accepted at that tolerance meets them; 1e-9 for round-off).
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from gran_ddp.al_ilqr import ALResult
from gran_ddp.planner import PlannerConfig, plan, with_overrides
from tiny_model import synthetic_target

torch.set_num_threads(1)
TOL = 1e-3  # PlannerConfig.constraint_tol


@pytest.fixture(scope="module")
def target(model):
    return synthetic_target(initial_box_vel=True)


def _cfg(**kw) -> PlannerConfig:
    cfg = PlannerConfig(horizon=40, max_iterations=40, u_max=1.0, **kw)
    return with_overrides(cfg, workspace_min_x=0.2, workspace_max_x=0.6, workspace_weight=0.0,
                          box_velocity_terminal=0.0, box_position_terminal=100.0,
                          box_goal_x=0.7, control=0.01)


def _box(res, system):
    L = system.layout
    return L.box_position(res.X)[:, 0], L.box_velocity(res.X, system.dt)[:, 0]


def test_default_task_is_the_constrained_one():
    cfg = PlannerConfig()
    assert cfg.constrained and cfg.terminal_speed == 0.02 and cfg.workspace_constraint


@pytest.fixture(scope="module")
def plans(model, target):
    soft = plan(model, target, _cfg(terminal_speed=None, workspace_constraint=False))
    hard = plan(model, target, _cfg())
    return soft, hard


def test_without_constraints_the_box_leaves_and_keeps_moving(plans):
    (soft, system, _), _ = plans
    b, v = _box(soft, system)
    assert b.max() > 0.65 and abs(v[-1]) > 0.3
    assert not isinstance(soft, ALResult)


def test_constrained_plan_ends_at_rest_inside_the_workspace(plans):
    _, (hard, system, _) = plans
    assert isinstance(hard, ALResult) and hard.termination == "converged"
    b, v = _box(hard, system)
    assert abs(v[-1]) <= 0.02 + 1e-9
    assert b[1:].max() <= 0.6 + 1e-9 and b.min() >= 0.2
    assert np.max(np.abs(hard.U)) <= 1.0  # the |u| bound is exact
    assert np.sum(np.isclose(np.abs(hard.U), 1.0)) >= 1  # and active
    # both constraints are active: positive multipliers, the speed at its bound
    assert np.any(hard.multipliers_terminal[0] > 0) and np.any(hard.multipliers_stage[0] > 0)
    assert abs(v[-1]) == pytest.approx(0.02, abs=TOL) and b.max() == pytest.approx(0.6, abs=TOL)
    with pytest.raises(ValueError, match="constraint_tol"):
        PlannerConfig(constraint_tol=0.0)
    assert hard.violation <= TOL and set(hard.violations) == {"workspace", "terminal_speed"}
    np.testing.assert_allclose(system.rollout(hard.X[0], hard.U), hard.X, atol=1e-6)


def test_mpc_replan_keeps_the_constraints_with_warm_multipliers(model, plans, target):
    _, (hard, system, _) = plans
    s = 10
    U0 = hard.U[s:]
    re, system, _ = plan(model, target, _cfg(), x0=hard.X[s], U0=U0, max_iterations=5,
                         warm=hard, shift=s)
    assert isinstance(re, ALResult) and re.horizon == 40 - s
    assert re.penalty_history[0] == hard.penalty  # warm penalty
    b, v = _box(re, system)
    assert abs(v[-1]) <= 0.02 + 1e-9 and b.max() <= 0.6 + 1e-9
    assert np.max(np.abs(re.U)) <= 1.0


def test_feedback_penalty_recomputes_the_gains_about_the_same_nominal(model, target, plans):
    """PlannerConfig.feedback_penalty: the plan is the default's (same nominal, multipliers
    and penalty) but its gains come from one backward pass about it with the given penalty.
    At the solve's own final penalty that pass gives the solve's gains back; a lower one
    gives smaller gains on the box coordinates at the end, where the active terminal-speed
    constraint sets them (its curvature scales with the penalty)."""
    from dataclasses import replace

    from gran_ddp.planner import regained
    _, (hard, system, _) = plans
    L = system.layout
    box = [L.box_x_index(-1), L.box_x_index(-2)]
    low, _, _ = plan(model, target, replace(_cfg(), feedback_penalty=1.0))
    np.testing.assert_array_equal(low.U, hard.U)
    np.testing.assert_array_equal(low.X, hard.X)
    assert low.penalty == hard.penalty and low.gains_at_nominal
    last = slice(-5, None)
    assert (np.abs(low.K[last][..., box]).max()
            < 0.5 * np.abs(hard.K[last][..., box]).max()), (low.K[last][..., box],
                                                             hard.K[last][..., box])
    assert hard.gains_at_nominal  # the solve's last gains are about its nominal: reproduced
    from gran_ddp.costs import build_cost
    from gran_ddp.ilqr import ILQROptions
    from gran_ddp.planner import goal_state, task_constraints
    cfg = _cfg()
    cost, w = build_cost(L, cfg.weights, goal_state(model, target, hard.X[0]), system.dt,
                         x0=hard.X[0])
    same = regained(system, cost, task_constraints(system, cfg), hard.X[0], hard,
                    ILQROptions(u_lower=-cfg.u_max, u_upper=cfg.u_max,
                                control_change_weight=w), hard.penalty)
    np.testing.assert_allclose(same.K, hard.K, rtol=1e-6, atol=1e-8)
    with pytest.raises(ValueError, match="feedback_penalty = 0.0 must be finite and > 0"):
        PlannerConfig(feedback_penalty=0.0)
    from gran_ddp.planner import config_for_mode  # MPC's gains are its ticks': not changed
    assert config_for_mode(replace(cfg, feedback_penalty=1.0), "mpc").feedback_penalty is None
    assert config_for_mode(replace(cfg, feedback_penalty=1.0), "feedback").feedback_penalty == 1
