"""Real-time iteration MPC (gran_ddp.rti) on a tiny learned model whose rollout is the plant."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from gran_ddp.controller import ClosedLoopController
from gran_ddp.ilqr import ILQROptions, broyden_update
from gran_ddp.planner import PlannerConfig, mpc_cost_factory, plan
from gran_ddp.rti import RealTimeIteration, RTIOptions
from gran_ddp.targets import Target
from tiny_model import make_tiny_model_dir

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    from gran_model.model_io import load_model
    from gran_model.synthetic import make_synthetic_episodes
    model = load_model(make_tiny_model_dir(tmp_path_factory.mktemp("m") / "model"))
    ep = make_synthetic_episodes(num_episodes=1, num_particles=40, hidden_modes=3,
                                 frames=40, seed=3)[0]
    target = Target(name="synthetic", positions=ep.positions[-1],
                    initial_positions=ep.positions[:6], initial_box=ep.box_pos[:6],
                    reference_accels=ep.accel[5:], box_width=0.2)
    cfg = PlannerConfig(horizon=16, max_iterations=6, u_max=3.0)
    res, system, _ = plan(model, target, cfg)
    return model, target, cfg, res, system


def test_broyden_update_satisfies_the_secant_condition(setup):
    _, _, _, res, system = setup
    X0, U0 = res.X, res.U
    U1 = U0 + 0.3
    X1 = system.rollout(X0[0], U1)
    A, B = system.jacobians(X0[:-1], U0)
    A2, B2 = broyden_update(A, B, X0, U0, X1, U1)
    lhs = np.einsum("kij,kj->ki", A2, X1[:-1] - X0[:-1]) + np.einsum("kij,kj->ki", B2, U1 - U0)
    np.testing.assert_allclose(lhs, X1[1:] - X0[1:], atol=1e-10)
    # the analytic rows (shift, box integrator) are not touched beyond rounding
    L = system.layout
    np.testing.assert_allclose(A2[:, : L.history * L.block], A[:, : L.history * L.block],
                               atol=1e-9)


def test_tick_shifts_starts_at_the_measurement_and_never_loses_to_the_shifted_plan(setup):
    model, target, cfg, res, system = setup
    rti = RealTimeIteration(system, mpc_cost_factory(model, target, cfg, res),
                            ILQROptions(u_lower=-cfg.u_max, u_upper=cfg.u_max),
                            RTIOptions(refresh=3))
    rti.reset(res, start_step=5)
    rng = np.random.default_rng(0)
    x = res.X[1] + 1e-4 * rng.standard_normal(res.X.shape[1])
    out = rti.tick(6, x, res.U[0])
    assert out.horizon == 15 and out.K.shape == (15, 1, system.state_dim)
    np.testing.assert_allclose(out.X[0], x, atol=0)
    np.testing.assert_allclose(system.rollout(x, out.U), out.X, atol=1e-6)
    assert np.all(np.abs(out.U) <= cfg.u_max + 1e-12)
    assert out.alpha_history[0] in RTIOptions().alphas
    # three steps were re-linearised exactly at the new nominal
    A_ex, B_ex = system.jacobians(out.X[:-1], out.U)
    exact = [k for k in range(15) if np.allclose(rti.A[k], A_ex[k], atol=1e-7)]
    assert len(exact) >= 3
    for k in range(16):  # the horizon shrinks toward the plan's end, then ends
        last = rti.tick(6 + 1 + k, out.X[min(k + 1, out.horizon)], out.U[0])
        if last is None:
            break
    assert last is None and k == 14  # ticks 7..20 had horizons 14..1
    with pytest.raises(ValueError, match="precedes"):
        rti.tick(3, x)


def _engaged_mpc(setup, **kw) -> tuple[ClosedLoopController, np.ndarray]:
    """An MPC controller with the setup's plan installed at step 5 and its initial frames
    added; returns it and the plan's initial stacked state."""
    model, target, cfg, res, system = setup
    ctrl = ClosedLoopController(model, cfg, mode="mpc", **kw)
    ctrl.install(res, start_step=5, target=target)
    L = system.layout
    z, box = L.unstack(res.X[0])
    for j in range(L.num_frames):
        ctrl.add_state(5 - L.history + j, z[j], box[j])
    return ctrl, res.X[0]


def test_controller_mpc_runs_one_rti_tick_every_step(setup):
    model, target, cfg, res, system = setup
    ctrl, x = _engaged_mpc(setup)  # defaults: RTI, every step
    L = system.layout
    steps = []
    for s in range(5, 5 + res.horizon):
        cmd = ctrl.command(s)
        steps.append(cmd.step)
        x = system.f(x, cmd.u)
        z, box = L.unstack(x)
        ctrl.add_state(s + 1, z[-1], box[-1])
    assert [r.step for r in ctrl.replans] == list(range(6, 5 + res.horizon - 1))
    assert all(r.iterations == 1 for r in ctrl.replans)
    with pytest.raises(ValueError, match="mpc_scheme"):
        ClosedLoopController(model, cfg, mode="mpc", mpc_scheme="sqp")


def test_more_gauss_newton_iterations_per_tick_never_raise_the_tick_cost(setup):
    """rti_iterations = 2: the second iteration of a tick starts from the first's nominal and
    rolls out step size 0 among the others, so on the exact model its cost is at most the
    first's; every tick records both."""
    model, _, cfg, _, system = setup
    u1, c1 = _run_mpc(setup, system.f, rti_pipeline=False)
    u2, c2 = _run_mpc(setup, system.f, rti_pipeline=False, rti_iterations=2)
    assert [r.step for r in c1.replans] == [r.step for r in c2.replans]
    assert all(r.iterations == 2 for r in c2.replans)
    # the first tick starts from the same state and nominal in both loops
    assert c2.replans[0].cost <= c1.replans[0].cost * (1 + 1e-9)
    assert not np.array_equal(u1, u2)  # the extra iteration moved the plan
    with pytest.raises(ValueError, match="rti_iterations must be an integer >= 1, got 0"):
        ClosedLoopController(model, cfg, mode="mpc", rti_iterations=0)


def _run_mpc(setup, plant, **kw) -> tuple[np.ndarray, ClosedLoopController]:
    """Closed loop of the MPC controller on ``plant(x, u) -> x_next``: the commands [N]."""
    res, system = setup[3], setup[4]
    ctrl, x = _engaged_mpc(setup, **kw)
    L = system.layout
    us = []
    for s in range(5, 5 + res.horizon):
        cmd = ctrl.command(s)
        us.append(float(cmd.u[0]))
        x = plant(x, cmd.u)
        z, box = L.unstack(x)
        ctrl.add_state(s + 1, z[-1], box[-1])
    return np.array(us), ctrl


def _mismatched_plant(system):
    """The model with a state- and command-dependent error (a plant the model is not)."""
    L = system.layout

    def plant(x, u):
        x1 = system.f(x, u)
        i = np.arange(2 * L.num_modes) + (L.num_frames - 1) * L.block
        x1[i] += 2e-4 * np.sin(7.0 * x[i] + 3.0 * float(u[0]))
        return x1
    return plant


def test_pipelined_rti_equals_the_unpipelined_one_on_an_exact_model(setup):
    system = setup[4]
    u_pipe, c_pipe = _run_mpc(setup, system.f, rti_pipeline=True)
    u_sync, c_sync = _run_mpc(setup, system.f, rti_pipeline=False)
    # x_pred = F(X_k, u_k) is the measured next state, so the prepared tick is the tick
    np.testing.assert_array_equal(u_pipe, u_sync)
    assert [r.step for r in c_pipe.replans] == [r.step for r in c_sync.replans]
    assert len(c_pipe.replans) == setup[3].horizon - 2


def test_pipelined_commands_do_not_depend_on_where_the_preparation_runs(setup):
    from concurrent.futures import Future, ThreadPoolExecutor
    system = setup[4]
    plant = _mismatched_plant(system)
    u_now, c_now = _run_mpc(setup, plant, rti_pipeline=True)
    with ThreadPoolExecutor(max_workers=1) as pool:
        u_thr, c_thr = _run_mpc(setup, plant, rti_pipeline=True, prepare_pool=pool)
        assert [r.step for r in c_now.replans] == [r.step for r in c_thr.replans]
        # the command of a step returns with the next step's preparation under way
        c_thr, _ = _engaged_mpc(setup, rti_pipeline=True, prepare_pool=pool)
        c_thr.command(5)
        assert isinstance(c_thr._pending[1], Future) and c_thr._pending[0] == 6
        c_thr.disengage()  # waits for it
        assert c_thr._pending is None
    np.testing.assert_array_equal(u_now, u_thr)
    # with model error the feedback phase acts on x_meas - x_pred, so the commands differ
    # from the unpipelined scheme (which starts each tick at the measurement)
    u_sync, _ = _run_mpc(setup, plant, rti_pipeline=False)
    assert not np.array_equal(u_now, u_sync)
    assert np.max(np.abs(u_now - u_sync)) < 0.5 * setup[2].u_max


def test_a_stale_preparation_falls_back_to_a_tick_from_the_measurement(setup):
    system = setup[4]
    ctrl, x = _engaged_mpc(setup, rti_pipeline=True)
    L = system.layout
    for s in range(5, 12):
        cmd = ctrl.safe(s, "test: a late state") if s == 8 else ctrl.command(s)
        x = system.f(x, cmd.u)
        z, box = L.unstack(x)
        ctrl.add_state(s + 1, z[-1], box[-1])
    steps = [r.step for r in ctrl.replans]
    # step 8 got the safe command, which starts no preparation: step 9 is a tick from the
    # measured state (step 8's prepared tick was never used), then the pipeline resumes
    assert steps == [6, 7, 9, 10, 11]
    assert ctrl.replans[2].latency == ctrl.replans[2].seconds  # computed after the state came
    assert all(np.isfinite(r.cost) for r in ctrl.replans)


def test_controller_passes_max_feedback_to_its_executor(setup):
    from dataclasses import replace
    model, _, cfg, _, _ = setup
    assert ClosedLoopController(model, replace(cfg, max_feedback=1.5),
                                mode="feedback").executor.max_feedback == 1.5
    assert ClosedLoopController(model, replace(cfg, max_feedback=None),
                                mode="feedback").executor.max_feedback is None
    # never in mpc, also when the mode is switched on a controller made for feedback (as
    # ddp_node does per goal) and a plan is installed
    assert ClosedLoopController(model, replace(cfg, max_feedback=1.5),
                                mode="mpc").executor.max_feedback is None
    ctrl = ClosedLoopController(model, replace(cfg, max_feedback=1.5), mode="feedback")
    ctrl.set_mode("mpc")
    ctrl.install(setup[3], start_step=5, target=setup[1])
    assert ctrl.executor.max_feedback is None
    ctrl.set_mode("feedback")
    ctrl.install(setup[3], start_step=5, target=setup[1])
    assert ctrl.executor.max_feedback == 1.5


def test_mpc_cost_factory_follows_the_control_weight_schedule(setup):
    """With control_final the re-plan over h remaining steps has R(h) (planner.control_weight_at);
    without it R stays the first plan's at every horizon (the base cost is reused)."""
    from dataclasses import replace

    from gran_ddp.planner import control_weight_at

    model, target, cfg, res, _ = setup
    x0 = res.X[0]
    sched = replace(cfg, control_final=1e-3)
    factory = mpc_cost_factory(model, target, sched, res)
    for h in (cfg.horizon, 8, 1):
        cost, _ = factory(x0, h, cfg.horizon - h)
        R = getattr(cost, "base", cost).R  # the AugmentedCost wraps the task cost
        np.testing.assert_allclose(R, [[control_weight_at(sched, h)]], rtol=1e-12)
    assert control_weight_at(sched, 1) == pytest.approx(1e-3)
    const = mpc_cost_factory(model, target, cfg, res)
    Rs = {float(getattr(c, "base", c).R[0, 0]) for c, _ in
          (const(x0, h, cfg.horizon - h) for h in (cfg.horizon, 8, 1))}
    assert Rs == {cfg.weights.control}


def test_mpc_al_penalty_sets_the_re_plans_penalty(setup):
    """mpc_al_penalty None: the re-plans continue with the first plan's final penalty (at
    least al_penalty_init); a value replaces it in every tick's augmented Lagrangian; a
    non-positive or non-finite one is refused."""
    from dataclasses import replace

    from gran_ddp.al_ilqr import AugmentedCost

    model, target, cfg, res, _ = setup
    x0 = res.X[0]
    cost, _ = mpc_cost_factory(model, target, cfg, res)(x0, cfg.horizon, 0)
    assert isinstance(cost, AugmentedCost)
    assert cost.mu == max(res.penalty, cfg.al_penalty_init)
    low = replace(cfg, mpc_al_penalty=7.5)
    for h in (cfg.horizon, 4):
        cost, _ = mpc_cost_factory(model, target, low, res)(x0, h, cfg.horizon - h)
        assert cost.mu == 7.5
    for bad in (0.0, -1.0, float("inf")):
        with pytest.raises(ValueError, match="mpc_al_penalty"):
            PlannerConfig(mpc_al_penalty=bad)


def _speed_clip(cfg, system):
    from gran_ddp.controller import make_box_guard
    L = system.layout
    return make_box_guard(cfg, system.dt).speed_clip(L.box_x_index(-1), L.box_x_index(-2))


def _box_speeds(system, X: np.ndarray) -> np.ndarray:
    L = system.layout
    return (X[..., L.box_x_index(-1)] - X[..., L.box_x_index(-2)]) / system.dt


@pytest.mark.parametrize("backend", ["torch", "numpy"])
@pytest.mark.parametrize("dv", [0.12, -0.12])
def test_speed_clipped_fast_rollouts_equal_the_step_by_step_reference(setup, backend, dv):
    """The fast paths' speed clip (gran_model.gnn_fast / gnn_numpy) is the box guard's
    terminal-speed interval applied step by step (rti._stepped_rollouts on f_batch), and it
    acts: the same rollouts without it end faster than the bound."""
    from gran_ddp.granular_system import GranularSystem
    from gran_ddp.rti import _stepped_rollouts
    model, _, cfg, res, _ = setup
    system = GranularSystem(model, rollout_backend=backend)
    clip = _speed_clip(cfg, system)
    N = res.horizon
    X0 = res.X.copy()
    X0[0, system.layout.box_x_index(-1)] += dv * system.dt  # the box off by dv [m/s]
    rng = np.random.default_rng(1)
    k = 0.3 * rng.standard_normal((N, 1))
    K = 2.0 * rng.standard_normal((N, 1, system.state_dim)) / system.state_dim
    alphas = (1.0, 0.5, 0.0)
    args = (X0, res.U, k, K, np.array(alphas), -cfg.u_max, cfg.u_max)
    Xf, Uf = system.rollout_policy(*args, speed_clip=(clip.newest, clip.previous, clip.T,
                                                      clip.reach(N)))
    Xr, Ur = _stepped_rollouts(system, X0, res.U, k, K, alphas, -cfg.u_max, cfg.u_max, clip)
    np.testing.assert_allclose(Uf, Ur, rtol=0, atol=1e-9)
    np.testing.assert_allclose(Xf, Xr, rtol=0, atol=1e-9)
    v_end = _box_speeds(system, Xf[:, -1])
    assert np.all(np.abs(v_end) <= cfg.terminal_speed - clip.margin_v + 1e-12), v_end
    Xp, _ = system.rollout_policy(*args)
    assert np.abs(_box_speeds(system, Xp[:, -1])).max() > cfg.terminal_speed  # it acted
    with pytest.raises(ValueError, match="speed_clip reach must be"):
        system.rollout_policy(*args, speed_clip=(clip.newest, clip.previous, clip.T,
                                                 clip.reach(N - 1)))
    with pytest.raises(ValueError, match="speed_clip indices"):
        system.rollout_policy(*args, speed_clip=(clip.newest, clip.newest, clip.T,
                                                 clip.reach(N)))


def test_guarded_rollouts_make_every_tick_plan_end_at_rest(setup):
    """mpc_guarded_rollouts: a tick from a box 0.1 m/s too fast with a few steps left plans
    the guard's braking, so its plan (the model's prediction) ends within the terminal
    speed; the plain tick's plan, from the same state, does not."""
    from dataclasses import replace
    model, target, cfg, res, system = setup
    out = {}
    for guarded in (False, True):
        ctrl = ClosedLoopController(model, replace(cfg, mpc_guarded_rollouts=guarded),
                                    mode="mpc")
        ctrl.install(res, start_step=5, target=target)
        assert (ctrl.rti.options.speed_clip is not None) == guarded
        s = 5 + res.horizon - 4  # four commands left
        x = res.X[res.horizon - 4].copy()
        x[system.layout.box_x_index(-1)] += 0.1 * system.dt
        ctrl.rti.reset(res, start_step=5)
        out[guarded] = ctrl.rti.tick(s, x, res.U[res.horizon - 5])
    v_plain = _box_speeds(system, out[False].X[-1])
    v_guarded = _box_speeds(system, out[True].X[-1])
    assert abs(v_guarded) <= cfg.terminal_speed - 2e-3 + 1e-12, v_guarded
    assert abs(v_plain) > cfg.terminal_speed, v_plain


def test_open_loop_shift_candidate_is_kept_when_it_costs_least(setup):
    """RTIOptions.open_loop_shift adds the shifted plan rolled out open loop after its first
    command (the first corrected by K_0 for the measured start). With the true Jacobians the
    feedback rollouts win and the tick is the plain one; with Jacobians whose control sign is
    wrong (the feedback then amplifies the deviation, as a stale linearisation can) the
    open-loop shift wins, costs less than every feedback rollout, and its plan is that
    rollout exactly."""
    from gran_ddp.ilqr import trajectory_costs
    model, target, cfg, res, system = setup
    x = res.X[3] + 4e-3 * np.sin(np.arange(system.state_dim))
    out = {}
    for shift in (False, True):
        for wrong in (False, True):
            rti = RealTimeIteration(system, mpc_cost_factory(model, target, cfg, res),
                                    ILQROptions(u_lower=-cfg.u_max, u_upper=cfg.u_max),
                                    RTIOptions(open_loop_shift=shift))
            rti.reset(res, start_step=5)
            if wrong:
                rti.B = -rti.B
            out[shift, wrong] = (rti.tick(8, x, res.U[2]), rti.last_candidate)
    assert out[True, False][1].startswith("alpha=")
    np.testing.assert_array_equal(out[True, False][0].U, out[False, False][0].U)
    ols, label = out[True, True]
    assert label == "open_loop_shift" and out[False, True][1].startswith("alpha=")
    assert ols.cost < out[False, True][0].cost
    np.testing.assert_allclose(system.rollout(x, ols.U), ols.X, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(ols.U[1:], res.U[4:])  # the shifted nominal's commands
    cost, _ = mpc_cost_factory(model, target, cfg, res)(x, len(ols.U), 3)
    assert trajectory_costs(cost, ols.X[None], ols.U[None])[0] == pytest.approx(ols.cost,
                                                                                rel=1e-9)


def test_a_tick_keeps_an_extra_candidate_only_when_it_costs_least(setup):
    """RealTimeIteration.tick ``extra``: a candidate that costs more than the tick's own
    leaves the tick bitwise unchanged; the tick's own best commands given as a candidate
    tie with it (the first of equals is kept); a cheaper one is kept and is its open-loop
    rollout from the measurement; a wrong shape is refused."""
    model, target, cfg, res, system = setup

    def fresh() -> RealTimeIteration:
        r = RealTimeIteration(system, mpc_cost_factory(model, target, cfg, res),
                              ILQROptions(u_lower=-cfg.u_max, u_upper=cfg.u_max))
        r.reset(res, start_step=5)
        return r

    rng = np.random.default_rng(1)
    x = res.X[1] + 1e-3 * rng.standard_normal(res.X.shape[1])
    plain = fresh().tick(6, x, res.U[0])
    bad = np.full((1, 15, 1), cfg.u_max)
    r = fresh()
    out = r.tick(6, x, res.U[0], extra=bad)
    assert r.last_candidate != "extra=0"
    np.testing.assert_array_equal(out.U, plain.U)
    np.testing.assert_array_equal(out.X, plain.X)
    # a plan of more iterations from x is cheaper than one Gauss-Newton step
    better, _, _ = plan(model, target, cfg, x0=x, U0=plain.U, max_iterations=6, warm=res,
                        shift=1)
    r = fresh()
    out = r.tick(6, x, res.U[0], extra=np.stack([bad[0], better.U]))
    assert r.last_candidate == "extra=1" and out.cost < plain.cost
    np.testing.assert_allclose(out.X, system.rollout(x, better.U), atol=1e-9)
    with pytest.raises(ValueError, match="extra must be"):
        fresh().tick(6, x, res.U[0], extra=np.zeros((1, 14, 1)))


def test_a_resolve_weighs_a_warm_solve_and_restarts_the_rti_about_it(setup):
    """rti_resolve_every = 4: the ticks of steps 9, 13 and 17 also weigh a warm-started
    solve (gran_ddp.planner.plan from the measured state, the RTI's shifted nominal commands
    and the last solve's multipliers shifted); where its plan costs least it is installed
    and the RTI restarts about it, else the tick's plan stays. The pipelined loop equals the
    unpipelined one on an exact model, as for plain ticks."""
    model, target, cfg, res, system = setup
    L = system.layout
    ctrl, x = _engaged_mpc(setup, rti_pipeline=False, box_guard=False, rti_resolve_every=4)
    us, restarted = [], []
    for s in range(5, 5 + res.horizon):
        before = ctrl.rti
        if s in (9, 13, 17):  # what the resolve of step s weighs
            warm, at = ctrl.last_result
            expected, _, _ = plan(model, target, cfg, x0=x,
                                  U0=ctrl.rti.U[s - ctrl.rti.start_step:],
                                  max_iterations=cfg.mpc_iterations, warm=warm,
                                  shift=s - at)
        cmd = ctrl.command(s)
        us.append(float(cmd.u[0]))
        if ctrl.rti is not before:
            restarted.append(s)
            assert ctrl.rti.origin_step == s and ctrl.last_result[1] == s
            np.testing.assert_array_equal(ctrl.rti.U, expected.U)
            assert us[-1] == pytest.approx(float(expected.U[0, 0]), abs=1e-12)
        x = system.f(x, cmd.u)
        z, box = L.unstack(x)
        ctrl.add_state(s + 1, z[-1], box[-1])
    assert restarted == [r.step for r in ctrl.replans if r.solve]
    assert restarted and set(restarted) <= {9, 13, 17}
    assert all(r.iterations == 1 for r in ctrl.replans if not r.solve)
    u_plain, _ = _run_mpc(setup, system.f, rti_pipeline=False, box_guard=False)
    assert not np.array_equal(np.array(us), u_plain)
    u_pipe, _ = _run_mpc(setup, system.f, rti_pipeline=True, box_guard=False,
                         rti_resolve_every=4)
    np.testing.assert_array_equal(u_pipe, np.array(us))
    for bad in (-1, 1.5):
        with pytest.raises(ValueError, match="rti_resolve_every must be an integer >= 0"):
            ClosedLoopController(model, cfg, mode="mpc", rti_resolve_every=bad)
