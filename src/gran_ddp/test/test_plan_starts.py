"""Library starts of a full plan (gran_ddp.plan_starts, PlannerConfig.plan_starts).

The library's commands must be admissible starts of the task (|u| <= u_max, the box back at
rest at the end, inside its excursion bound at every step, on the exact box kinematics of
gran_model.stacked_state), deterministic, and the planner with extra starts must return the
best of its solves: never a higher cost than the zero start alone, within the constraints.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from gran_ddp.plan_starts import screen_starts, start_library
from gran_ddp.planner import PlannerConfig, plan, with_overrides
from tiny_model import synthetic_target

torch.set_num_threads(1)
DT = 1.0 / 60.0


def test_library_commands_are_admissible_and_deterministic():
    names, U = start_library(90, u_max=8.0, frame_dt=DT, max_excursion=0.2)
    names2, U2 = start_library(90, u_max=8.0, frame_dt=DT, max_excursion=0.2)
    assert names == names2 and np.array_equal(U, U2)
    assert U.shape == (len(names), 90) and len(set(names)) == len(names) >= 32
    assert np.abs(U).max() <= 8.0 + 1e-12, np.abs(U).max()
    # exact box kinematics of a per-frame constant acceleration (simulator, stacked_state)
    v = np.cumsum(U * DT, axis=1)
    v_before = v - U * DT
    x = np.cumsum(v_before * DT + 0.5 * U * DT * DT, axis=1)
    assert np.abs(v[:, -1]).max() < 1e-9, f"final speed {np.abs(v[:, -1]).max():.3g} m/s"
    # the families' governor brakes on the continuous stopping distance v^2 / (2 u_max); the
    # last, partial braking frame of the discrete command adds up to ~0.15 mm (measured
    # 0.1447 mm here), far inside the planner's workspace margin (box start 0.5 m, bounds
    # [0.2, 0.8] m: 0.1 m beyond the governor's 0.2 m)
    assert np.abs(x).max() <= 0.2 + 5e-4, f"excursion {np.abs(x).max():.5f} m"
    assert all(np.abs(row).max() > 0.1 for row in U), "a library start that does not move"
    with pytest.raises(ValueError, match="horizon = 0"):
        start_library(0, u_max=8.0, frame_dt=DT)


def test_screen_keeps_the_lowest_costs_and_drops_non_finite_rollouts():
    names = ["a", "b", "c", "d"]
    library = np.array([[3.0], [1.0], [np.nan], [2.0]])

    def rollout(U):
        return np.array([[0.0], [U[0]]])

    picked = screen_starts(rollout, lambda X, U: float(X[-1, 0]), names, library, 3)
    assert [name for name, _ in picked] == ["b", "d", "a"]
    assert screen_starts(rollout, lambda X, U: 0.0, names, library, 0) == []
    with pytest.raises(ValueError, match="count = -1"):
        screen_starts(rollout, lambda X, U: 0.0, names, library, -1)


@pytest.fixture(scope="module")
def target(model):
    return synthetic_target(initial_box_vel=True)


@pytest.mark.parametrize("constrained", [True, False])
def test_more_starts_never_raise_the_cost(model, target, constrained):
    kw = {} if constrained else {"terminal_speed": None, "workspace_constraint": False}
    cfg = with_overrides(PlannerConfig(horizon=30, max_iterations=6, u_max=2.0, **kw),
                         box_position_terminal=100.0, box_goal_x=0.6, control=0.01)
    zero, _, _ = plan(model, target, cfg)
    multi, _, _ = plan(model, target, replace(cfg, plan_starts=3))
    again, _, _ = plan(model, target, replace(cfg, plan_starts=3))
    assert zero.start == "zero" and multi.start
    assert multi.cost <= zero.cost * (1 + 1e-12), (multi.cost, zero.cost, multi.start)
    assert multi.start == again.start and np.array_equal(multi.U, again.U)
    if constrained:
        assert multi.violation <= cfg.constraint_tol, multi.violation
    given, _, _ = plan(model, target, replace(cfg, plan_starts=3),
                       U0=np.zeros((30, 1)))
    assert given.start == "" and np.array_equal(given.U, zero.U)  # U0 given: one start


def test_plan_starts_is_validated():
    with pytest.raises(ValueError, match="plan_starts = -1 must be an integer in"):
        PlannerConfig(plan_starts=-1)
    with pytest.raises(ValueError, match="plan_starts = 2.5"):
        PlannerConfig(plan_starts=2.5)
    with pytest.raises(ValueError, match="mpc_plan_starts = 33 must be an integer in"):
        PlannerConfig(mpc_plan_starts=33)


def test_mpc_mode_uses_its_own_starts():
    from gran_ddp.planner import config_for_mode
    from gran_ddp.tuning import setting_config

    cfg = PlannerConfig()
    assert cfg.plan_starts == 0 and cfg.mpc_plan_starts == 3
    assert config_for_mode(cfg, "mpc").plan_starts == 3
    assert config_for_mode(cfg, "open_loop").plan_starts == 0
    assert config_for_mode(cfg, "feedback").plan_starts == 0
    assert config_for_mode(PlannerConfig(plan_starts=2, mpc_plan_starts=None),
                           "mpc").plan_starts == 2
    swept = setting_config({"plan_starts": 1.0})  # a swept plan_starts: every mode
    assert config_for_mode(swept, "mpc").plan_starts == 1
    assert config_for_mode(swept, "open_loop").plan_starts == 1
    assert config_for_mode(setting_config({"mpc_plan_starts": 0.0}), "mpc").plan_starts == 0
    with pytest.raises(ValueError, match="plan_starts = 1.5 must be an integer"):
        setting_config({"plan_starts": 1.5})
