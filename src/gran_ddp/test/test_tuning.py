"""In-process closed loop (gran_ddp.inprocess_loop) and the tuning sweep (gran_ddp.tuning).

Tiny set-up as test_onpolicy: 120 particles, 30 controlled steps, a tiny model trained two
epochs on two design episodes, one tuning and one evaluation target made by the simulator.
Known answers: in open loop the commands are the plan's (bounded, guarded) and re-simulating
them with a fresh simulator gives the loop's final frame and A-D exactly (no frame/command
offset); MPC re-plans every step and ends inside the task's hard constraints.
"""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from tiny_suite import make_tiny_suite

from gran_ddp.target_suite import MotionSpec

torch.set_num_threads(1)

STEPS = 30


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    specs = [MotionSpec("tune_tiny", "push", 1, {"a1": 3.0, "n1": 5, "n2": 3}, 0.35, 311,
                        "tuning", "tiny push to +x"),
             MotionSpec("eval_tiny", "push", -1, {"a1": 3.0, "n1": 5, "n2": 3}, 0.40, 312,
                        "eval", "tiny push to -x")]
    return make_tiny_suite(tmp_path_factory.mktemp("tuning"), specs, STEPS)


def test_open_loop_commands_are_the_plan_and_resimulate_exactly(setup):
    from gran_ddp.inprocess_loop import run_closed_loop
    from gran_ddp.planner import PlannerConfig, plan
    from gran_ddp.targets import load_target
    from gran_model.model_io import load_model
    from gran_sim.config import SimConfig
    from gran_sim.solver import Simulator

    model = load_model(setup / "model")
    tfile = setup / "suite" / "tuning" / "tune_tiny.npz"
    cfg = PlannerConfig(max_iterations=3)
    res = run_closed_loop(model, tfile, cfg, "open_loop")
    C = model.history
    assert res.safe_commands == 0 and res.accel.shape == (C + STEPS,)
    assert np.all(res.accel[:C] == 0.0)
    target = load_target(tfile)
    planned, _, _ = plan(model, target, PlannerConfig(max_iterations=3, horizon=STEPS))
    U = np.asarray(planned.U)[:, 0]
    moved = np.abs(res.accel[C:] - U) > 1e-9  # only where the box guard acted
    assert moved.sum() <= 3, f"open-loop commands differ from the plan at {moved.sum()} steps"
    sim = Simulator(SimConfig.from_dict(target.meta["config"]), arch="cpu", batch=1,
                    widths=[target.box_width])
    frame = sim.reset(int(target.meta["seed"]))
    for u in res.accel:
        frame = sim.step(float(u))
    np.testing.assert_array_equal(frame.positions, res.final_positions)
    want = 1e3 * np.sqrt(np.mean(np.sum((target.positions - frame.positions) ** 2, -1)))
    assert res.A_D_mm == pytest.approx(want, rel=1e-12)
    assert res.peak_u <= 8.0


def test_mpc_replans_every_step_and_meets_the_hard_constraints(setup, monkeypatch):
    from gran_ddp import controller
    from gran_ddp.inprocess_loop import run_closed_loop
    from gran_ddp.planner import PlannerConfig
    from gran_model.model_io import load_model

    ticks = []
    real = controller.ClosedLoopController._install_replan

    def counting(self, result, step, *args):
        ticks.append(step)
        return real(self, result, step, *args)

    monkeypatch.setattr(controller.ClosedLoopController, "_install_replan", counting)
    model = load_model(setup / "model")
    res = run_closed_loop(model, setup / "suite" / "tuning" / "tune_tiny.npz",
                          PlannerConfig(max_iterations=3), "mpc")
    C = model.history
    # a re-plan installed at every step with two or more steps left (the pipelined default)
    assert ticks == list(range(C + 1, C + STEPS - 1)), ticks
    assert res.safe_commands == 0
    assert res.final_box_speed <= 0.02 + 1e-9, res.final_box_speed
    assert 0.2 - 1e-9 <= res.box_x_min and res.box_x_max <= 0.8 + 1e-9


def test_mpc_trace_records_every_tick_and_leaves_the_loop_unchanged(setup):
    """bench/mpc_trace.py (the diagnosis of README "MPC's re-plan penalty") on the tiny
    tuning target, with resolves every 10 steps: one row per RTI tick (also the ticks that
    weigh a solve), and the traced loop's A-D equals the untraced loop's bit for bit."""
    import importlib.util

    from gran_ddp.inprocess_loop import run_closed_loop
    from gran_ddp.planner import PlannerConfig
    from gran_model.model_io import load_model
    from rosutil import ROOT

    spec = importlib.util.spec_from_file_location("mpc_trace", ROOT / "bench" / "mpc_trace.py")
    trace = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(trace)
    tfile = setup / "suite" / "tuning" / "tune_tiny.npz"
    out = trace.main(["--model", str(setup / "model"), "--target", str(tfile),
                      "--set", "rti_resolve_every=10"])
    model = load_model(setup / "model")
    C = model.history
    plain = run_closed_loop(model, tfile, PlannerConfig(), "mpc",
                            controller={"rti_resolve_every": 10})
    assert out["closed_loop"]["A_D_mm"] == plain.A_D_mm
    assert [t["step"] for t in out["ticks"]] == list(range(C + 1, C + STEPS - 1))
    assert all(np.isfinite(t["predicted_terminal_mm"]) for t in out["ticks"])


def test_grid_parsing_and_bad_values():
    from gran_ddp.tuning import parse_grid

    assert parse_grid([]) == [{}]
    assert parse_grid(["control=0.1,0.01", "control_change=0,1"]) == [
        {"control": 0.1, "control_change": 0.0}, {"control": 0.1, "control_change": 1.0},
        {"control": 0.01, "control_change": 0.0}, {"control": 0.01, "control_change": 1.0}]
    with pytest.raises(ValueError, match="'gain=1'.*NAME one of"):
        parse_grid(["gain=1"])
    with pytest.raises(ValueError, match="values must be numbers"):
        parse_grid(["control=a"])
    with pytest.raises(ValueError, match="finite and >= 0"):
        parse_grid(["control=-1"])
    # controller options: a flag and an iteration count
    from gran_ddp.tuning import controller_options

    assert parse_grid(["rti_iterations=1,2"]) == [{"rti_iterations": 1.0},
                                                  {"rti_iterations": 2.0}]
    assert controller_options({"rti_iterations": 2.0, "rti_pipeline": 0.0}) == {
        "rti_pipeline": False, "rti_iterations": 2}
    with pytest.raises(ValueError, match="rti_iterations must be integers >= 1"):
        parse_grid(["rti_iterations=1.5"])
    with pytest.raises(ValueError, match="rti_iterations must be integers >= 1"):
        parse_grid(["rti_iterations=0"])
    assert controller_options({"rti_resolve_every": 10.0}) == {"rti_resolve_every": 10}
    assert parse_grid(["rti_resolve_every=0"]) == [{"rti_resolve_every": 0.0}]
    with pytest.raises(ValueError, match="rti_resolve_every must be integers >= 0"):
        parse_grid(["rti_resolve_every=2.5"])
    with pytest.raises(ValueError, match="rti_pipeline is a flag"):
        parse_grid(["rti_pipeline=2"])


def test_summary_counts_targets_no_worse_than_open_loop():
    from gran_ddp.tuning import summarise

    def run(t, mode, ad, s=0.1):
        return {"setting": {"control": s}, "target": t, "mode": mode, "A_D_mm": ad,
                "final_box_speed": 0.01}

    runs = [run("a", "open_loop", 5.0), run("a", "mpc", 4.0), run("b", "open_loop", 2.0),
            run("b", "mpc", 3.0), run("c", "open_loop", 1.0), run("c", "mpc", 1.0),
            run("a", "open_loop", 1.0, 0.01), run("a", "mpc", 9.0, 0.01),
            {"setting": {"control": 0.01}, "target": "b", "mode": "mpc", "error": "x"}]
    by = {(json.dumps(s["setting"]), s["mode"]): s for s in summarise(runs)}
    mpc = by[(json.dumps({"control": 0.1}), "mpc")]
    assert mpc["no_worse_than_open_loop"] == "2/3" and mpc["median_A_D_mm"] == 3.0
    assert mpc["worst_A_D_mm"] == 4.0 and mpc["runs_ok"] == 3
    other = by[(json.dumps({"control": 0.01}), "mpc")]
    assert other["runs_ok"] == 1 and other["runs"] == 2
    assert other["no_worse_than_open_loop"] == "0/1"


def test_sweep_writes_its_files_and_refuses_evaluation_targets(setup, tmp_path):
    from gran_ddp.targets import TargetError
    from gran_ddp.tune_cli import main
    from gran_ddp.tuning import run_sweep

    with pytest.raises(TargetError, match="split 'eval'"):
        run_sweep(setup / "model", [setup / "suite" / "eval"], [{}], ["open_loop"], tmp_path)
    assert main(["--model", str(setup / "model"), "--targets", str(setup / "suite"),
                 "--grid", "bogus=1", "--out", str(tmp_path)]) == 2
    data = run_sweep(setup / "model", [setup / "suite"], [{"control": 0.1}, {"control": 0.01}],
                     ["open_loop"], tmp_path / "sweep", workers=1)
    assert [r["target"] for r in data["runs"]] == ["tune_tiny", "tune_tiny"]
    assert all("error" not in r for r in data["runs"])
    on_disk = json.loads((tmp_path / "sweep" / "tuning.json").read_text())
    assert on_disk["summary"] == data["summary"] and len(on_disk["summary"]) == 2
    md = (tmp_path / "sweep" / "tuning.md").read_text()
    assert "| {'control': 0.01} | open_loop | 1/1 |" in md
    # the second setting against the first on the one target, and the model's identity
    (pair,) = on_disk["paired"]
    assert pair["setting"] == {"control": 0.01} and pair["baseline"] == {"control": 0.1}
    ads = [r["A_D_mm"] for r in data["runs"]]
    assert pair["median_diff_mm"] == pytest.approx(ads[1] - ads[0])
    assert pair["targets"] == 1 and not pair["clear_gain"]
    assert on_disk["replicate_spread"] == [] and len(on_disk["model_sha256"]) == 64
    from gran_sim.version import host_signature
    assert on_disk["hosts"] == [host_signature()]
    assert "| {'control': 0.01} | {'control': 0.1} | open_loop | 1 |" in md


def test_mode_configs_and_sweep_settings():
    from gran_ddp.planner import PlannerConfig, config_for_mode
    from gran_ddp.tuning import setting_config

    cfg = PlannerConfig()
    assert config_for_mode(cfg, "mpc").weights.control == cfg.mpc_control_weight
    assert config_for_mode(cfg, "feedback") is cfg and config_for_mode(cfg, "open_loop") is cfg
    assert config_for_mode(PlannerConfig(mpc_control_weight=None), "mpc").weights.control == \
        cfg.weights.control
    with pytest.raises(ValueError, match="mpc_control_weight = -1"):
        PlannerConfig(mpc_control_weight=-1.0)
    swept = setting_config({"control": 0.01})
    assert config_for_mode(swept, "mpc").weights.control == 0.01
    assert config_for_mode(swept, "feedback").weights.control == 0.01
    own = setting_config({"mpc_control_weight": 0.02})
    assert config_for_mode(own, "mpc").weights.control == 0.02
    assert config_for_mode(own, "open_loop").weights.control == cfg.weights.control
    gain = setting_config({"feedback_gain": 0.5, "control": 0.05})
    assert gain.feedback_gain == 0.5 and gain.weights.control == 0.05
    assert PlannerConfig().feedback_gain == 1.0


def test_control_weight_schedule_over_the_remaining_horizon():
    """control_final: R(h) = R_N (R_1 / R_N)^((N - h) / (N - 1)), exact at both ends and
    geometric between; full-horizon plans (open loop, feedback, MPC's first) keep R_N."""
    from gran_ddp.planner import PlannerConfig, config_for_mode, control_weight_at
    from gran_ddp.tuning import setting_config

    cfg = config_for_mode(PlannerConfig(horizon=91, control_final=0.003), "mpc")
    r0 = cfg.weights.control
    assert r0 == PlannerConfig().mpc_control_weight
    assert control_weight_at(cfg, 91) == r0
    assert control_weight_at(cfg, 1) == pytest.approx(0.003, rel=1e-12)
    assert control_weight_at(cfg, 46) == pytest.approx(np.sqrt(r0 * 0.003), rel=1e-12)
    assert control_weight_at(cfg, 500) == r0 and control_weight_at(cfg, 0) == pytest.approx(
        0.003, rel=1e-12)  # clipped to the ends
    assert control_weight_at(PlannerConfig(), 5) == PlannerConfig().weights.control
    with pytest.raises(ValueError, match="control_final = 0.0 must be finite and > 0"):
        PlannerConfig(control_final=0.0)
    assert setting_config({"control_final": 0.01}).control_final == 0.01


def test_setting_config_takes_the_guarded_rollouts_flag():
    from gran_ddp.planner import PlannerConfig
    from gran_ddp.tuning import setting_config

    assert setting_config({"mpc_guarded_rollouts": 1.0}).mpc_guarded_rollouts is True
    assert (setting_config({"mpc_guarded_rollouts": 0.0}).mpc_guarded_rollouts
            is False is PlannerConfig().mpc_guarded_rollouts)
    with pytest.raises(ValueError, match="mpc_guarded_rollouts is a flag, its values must be "
                       "0 or 1, got 0.5"):
        setting_config({"mpc_guarded_rollouts": 0.5})


class _Recording:
    """Engine stand-in: runs the tasks in this process and records them; with `stop_after`
    it raises KeyboardInterrupt after that many results (an interrupted sweep)."""

    def __init__(self, stop_after: int | None = None) -> None:
        self.tasks: list = []
        self.stop_after = stop_after

    def map_unordered(self, fn, items):
        for i, item in enumerate(items):
            if self.stop_after is not None and i == self.stop_after:
                raise KeyboardInterrupt
            self.tasks.append(item)
            yield i, fn(item)

    def close(self) -> None:
        pass


def test_sweep_keeps_finished_runs_and_resumes_only_the_missing(setup, tmp_path):
    """A real 2-process pool makes the sweep; runs are on disk as they end; an interrupted
    sweep keeps its finished runs; the same call again runs only the missing ones and gives
    the same file; another model in the same OUT is refused."""
    import shutil

    from gran_ddp.tuning import run_key, run_sweep

    grid = [{"control": 0.1}, {"control": 0.01}]
    out = tmp_path / "sweep"
    full = run_sweep(setup / "model", [setup / "suite"], grid, ["open_loop"], out, workers=2)
    assert all("error" not in r for r in full["runs"])
    keys = [run_key(s, "tune_tiny.npz", "open_loop") for s in grid]
    assert sorted(p.stem for p in (out / "runs").glob("*.json")) == sorted(keys + ["sweep"])

    # interrupted after its first run: that run is kept, the second is not written
    part = tmp_path / "part"
    with pytest.raises(KeyboardInterrupt):
        run_sweep(setup / "model", [setup / "suite"], grid, ["open_loop"], part,
                  engine=_Recording(stop_after=1))
    assert (part / "runs" / f"{keys[0]}.json").exists()
    assert not (part / "runs" / f"{keys[1]}.json").exists()
    assert not (part / "tuning.json").exists()
    again = _Recording()
    resumed = run_sweep(setup / "model", [setup / "suite"], grid, ["open_loop"], part,
                        engine=again)
    assert [t[1] for t in again.tasks] == [grid[1]]  # only the missing run
    assert resumed["summary"] == full["summary"]  # deterministic closed loops
    assert [r["A_D_mm"] for r in resumed["runs"]] == [r["A_D_mm"] for r in full["runs"]]

    other = tmp_path / "other_model"
    shutil.copytree(setup / "model", other)
    with open(other / "model.pt", "ab") as fh:
        fh.write(b"\0")
    with pytest.raises(ValueError, match="holds runs of another model"):
        run_sweep(other, [setup / "suite"], grid, ["open_loop"], part, engine=_Recording())


def test_tune_cli_bad_engine_options(setup, tmp_path, capsys):
    from gran_ddp.tune_cli import main

    args = ["--model", str(setup / "model"), "--targets", str(setup / "suite"),
            "--out", str(tmp_path)]
    assert main(args + ["--workers", "0"]) == 2
    assert "--workers 0 must be >= 1" in capsys.readouterr().err
    assert main(args + ["--address", "127.0.0.1:6379"]) == 2
    assert "only used with --engine ray" in capsys.readouterr().err


def test_sweep_on_a_private_ray_instance_equals_the_local_one(setup, tmp_path):
    """The same sweep as Ray tasks (a private loopback instance of 1 CPU) gives the same runs
    as the in-process engine, bit for bit."""
    pytest.importorskip("ray")
    from gran_common.engine import LocalEngine, RayEngine
    from gran_ddp.tuning import run_sweep

    grid = [{"control": 0.1}]
    local = run_sweep(setup / "model", [setup / "suite"], grid, ["open_loop"],
                      tmp_path / "local", engine=LocalEngine(1))
    engine = RayEngine(num_cpus=1)
    try:
        on_ray = run_sweep(setup / "model", [setup / "suite"], grid, ["open_loop"],
                           tmp_path / "ray", engine=engine)
    finally:
        engine.close()
    strip = lambda runs: [{k: v for k, v in r.items() if k != "seconds"} for r in runs]  # noqa: E731
    assert strip(on_ray["runs"]) == strip(local["runs"])
