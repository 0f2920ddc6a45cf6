"""PlanExecutor: feedback law, clipping, safe command, MPC warm starts."""

import numpy as np
import pytest

from gran_ddp.costs import GranularCost
from gran_ddp.execution import ExecutionMode, PlanExecutor, StoredPlan
from gran_ddp.ilqr import ILQROptions, solve
from gran_ddp.toy_problems import LinearDynamics
from gran_model.stacked_state import StackedLayout

A = np.array([[1.02, 0.1], [0.0, 1.01]])  # mildly unstable: open loop lets errors grow
B = np.array([[0.005], [0.1]])
N = 50


def _plan():
    dyn = LinearDynamics(A, B)
    cost = GranularCost(np.diag([1.0, 0.1]), np.diag([100.0, 10.0]), 0.01, np.zeros(2))
    x0 = np.array([1.0, 0.0])
    return dyn, x0, solve(dyn, cost, x0, np.zeros((N, 1)))


def _execute(executor, dyn, x0, start_step=5):
    x = x0.copy()
    cmds = []
    for i in range(N):
        cmd = executor.command(start_step + i, x)
        cmds.append(cmd)
        x = dyn.f(x, cmd.u)
    return x, cmds


def test_feedback_ends_closer_to_nominal_than_open_loop():
    dyn, x0, res = _plan()
    x_dist = x0 + np.array([0.2, -0.3])
    finals = {}
    for mode in ("open_loop", "feedback"):
        ex = PlanExecutor(mode)
        ex.set_plan(res, start_step=5)
        finals[mode], cmds = _execute(ex, dyn, x_dist)
        assert all(c.source == "plan" for c in cmds)
    err_ol = np.linalg.norm(finals["open_loop"] - res.X[-1])
    err_fb = np.linalg.norm(finals["feedback"] - res.X[-1])
    assert err_fb < 0.1 * err_ol
    # Without disturbance, feedback reproduces the nominal exactly (u = u_bar).
    ex = PlanExecutor("feedback")
    ex.set_plan(res, start_step=5)
    x_end, cmds = _execute(ex, dyn, x0)
    np.testing.assert_allclose(x_end, res.X[-1], atol=1e-12)
    np.testing.assert_allclose([c.u[0] for c in cmds], res.U[:, 0], atol=1e-12)


def test_command_parts_and_clipping():
    _, x0, res = _plan()
    ex = PlanExecutor(ExecutionMode.FEEDBACK, u_lower=-1.0, u_upper=1.0)
    ex.set_plan(res, start_step=0)
    dx = np.array([0.5, 0.5])
    cmd = ex.command(3, res.X[3] + dx)
    np.testing.assert_allclose(cmd.feedforward, res.U[3])
    np.testing.assert_allclose(cmd.feedback, res.K[3] @ dx)
    raw = res.U[3] + res.K[3] @ dx
    np.testing.assert_allclose(cmd.u, np.clip(raw, -1, 1))
    assert cmd.clipped == bool(abs(raw[0]) > 1.0)
    big = ex.command(0, res.X[0] + np.array([100.0, 0.0]))
    assert big.clipped and abs(big.u[0]) == 1.0
    limited = PlanExecutor("feedback", max_feedback=0.01)
    limited.set_plan(res, start_step=0)
    assert abs(limited.command(0, res.X[0] + np.array([100.0, 0.0])).feedback[0]) == 0.01


def test_feedback_gain_scales_the_feedback_term():
    """feedback_gain g: u = U_bar + g K (X - X_bar), before max_feedback; g = 0 is open loop;
    a negative or non-finite gain is refused (PlanExecutor and PlannerConfig)."""
    from gran_ddp.planner import PlannerConfig

    dyn, x0, res = _plan()
    dx = np.array([0.3, -0.2])
    full = PlanExecutor("feedback")
    full.set_plan(res, start_step=0)
    ref = full.command(4, res.X[4] + dx)
    for g in (0.0, 0.5):
        ex = PlanExecutor("feedback", feedback_gain=g)
        ex.set_plan(res, start_step=0)
        cmd = ex.command(4, res.X[4] + dx)
        np.testing.assert_allclose(cmd.feedback, g * ref.feedback, rtol=0, atol=1e-15)
        np.testing.assert_allclose(cmd.u, res.U[4] + g * ref.feedback, rtol=0, atol=1e-15)
    capped = PlanExecutor("feedback", feedback_gain=0.5, max_feedback=1e-3)
    capped.set_plan(res, start_step=0)
    assert abs(capped.command(4, res.X[4] + 100 * dx).feedback[0]) == 1e-3
    zero = PlanExecutor("feedback", feedback_gain=0.0)
    zero.set_plan(res, start_step=5)
    ol = PlanExecutor("open_loop")
    ol.set_plan(res, start_step=5)
    x_dist = x0 + np.array([0.2, -0.3])
    np.testing.assert_array_equal(_execute(zero, dyn, x_dist)[0], _execute(ol, dyn, x_dist)[0])
    for bad in (-0.1, float("nan")):
        with pytest.raises(ValueError, match="feedback_gain"):
            PlanExecutor("feedback", feedback_gain=bad)
        with pytest.raises(ValueError, match="feedback_gain"):
            PlannerConfig(feedback_gain=bad)


def test_safe_command_brakes_box_and_handles_bad_input():
    L = StackedLayout(num_modes=2, history=2)
    dt = 1 / 60
    ex = PlanExecutor("feedback", layout=L, dt=dt, brake_time=0.5, u_lower=-2.0, u_upper=2.0)
    X = np.zeros(L.n)
    X[L.box_x_index(-2)] = 0.5
    X[L.box_x_index(-1)] = 0.5 + 0.3 * dt  # moving at +0.3 m/s
    cmd = ex.command(7, X)  # no plan
    assert cmd.source == "safe" and cmd.reason == "no plan"
    np.testing.assert_allclose(cmd.u, [-0.6])  # -v / brake_time
    X[L.box_x_index(-1)] = 0.5 + 3.0 * dt
    assert ex.safe_command(7, X).u[0] == -2.0 and ex.safe_command(7, X).clipped
    assert ex.safe_command(7, None).u[0] == 0.0
    plan = StoredPlan(U=np.ones((3, 1)), X=np.zeros((4, L.n)), K=np.zeros((3, 1, L.n)),
                      start_step=10)
    ex.set_plan(plan)
    assert ex.command(12, X).source == "plan"
    assert ex.command(13, X).reason == "step 13 outside the plan"
    bad = X.copy()
    bad[0] = np.nan
    assert ex.command(10, bad).source == "safe"
    assert ex.command(10, X[:5]).source == "safe"
    # open loop does not need the state
    ol = PlanExecutor("open_loop", layout=L)
    ol.set_plan(plan)
    assert ol.command(10, None).u[0] == 1.0


def test_mpc_replanning_schedule_and_warm_start():
    _, _, res = _plan()
    ex = PlanExecutor("mpc", replan_interval=3)
    assert ex.due_for_replan(5)
    ex.set_plan(res, start_step=5)
    assert not ex.due_for_replan(7) and ex.due_for_replan(8)
    U0 = ex.warm_start(8, horizon=N - 3)
    np.testing.assert_array_equal(U0, res.U[3:])
    U1 = ex.warm_start(8)
    np.testing.assert_array_equal(U1[-3:], np.repeat(res.U[-1:], 3, axis=0))
    with pytest.raises(ValueError, match="before the plan start"):
        ex.warm_start(4)


def test_control_change_gain_used_in_feedback():
    dyn = LinearDynamics(A, B)
    cost = GranularCost(np.diag([1.0, 0.1]), np.diag([100.0, 10.0]), 0.01, np.zeros(2))
    x0 = np.array([1.0, 0.0])
    res = solve(dyn, cost, x0, np.zeros((N, 1)), ILQROptions(control_change_weight=0.2))
    ex = PlanExecutor("feedback")
    ex.set_plan(res, start_step=0)
    first = ex.command(0, x0)
    np.testing.assert_allclose(first.u, res.U[0], atol=1e-12)
    ex.last_u = res.U[0] + 0.5  # pretend a different command was applied at step 0
    cmd = ex.command(1, res.X[1])
    np.testing.assert_allclose(cmd.feedback, res.K_uprev[1] @ np.array([0.5]), atol=1e-12)


def test_bad_executor_arguments():
    with pytest.raises(ValueError, match="mode"):
        PlanExecutor("closed")
    with pytest.raises(ValueError, match="u_lower"):
        PlanExecutor(u_lower=1.0, u_upper=0.0)
    with pytest.raises(ValueError, match="start_step"):
        PlanExecutor().set_plan(_plan()[2])


def test_max_feedback_reaches_the_feedback_mode_only():
    """PlannerConfig.max_feedback bounds the feedback mode's term (ClosedLoopController's
    executor); config_for_mode lifts it in mpc; bad values are refused; tune's 0 = none."""
    from gran_ddp.planner import PlannerConfig, config_for_mode
    from gran_ddp.tuning import parse_grid, setting_config

    cfg = PlannerConfig(max_feedback=2.5)
    assert config_for_mode(cfg, "feedback").max_feedback == 2.5
    assert config_for_mode(cfg, "open_loop").max_feedback == 2.5
    assert config_for_mode(cfg, "mpc").max_feedback is None
    for bad in (0.0, -1.0, float("inf"), float("nan")):
        with pytest.raises(ValueError, match="max_feedback"):
            PlannerConfig(max_feedback=bad)
    grid = parse_grid(["max_feedback=0,3"])
    assert [setting_config(s).max_feedback for s in grid] == [None, 3.0]
