"""On-policy aggregation loop (gran_ddp.onpolicy): a tiny end-to-end run with an interrupted
round and its resume, the dataset it aggregates, and the refusal of evaluation targets.

Set-up at a tiny size: 120 particles, episodes of 30 controlled steps, a base dataset of two
simulated design episodes, one tuning and one evaluation target made by the simulator
(gran_ddp.target_suite), and a tiny model trained for two epochs on the base dataset.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from tiny_suite import make_tiny_suite

from gran_common.engine import LocalEngine
from gran_ddp.onpolicy import (
    OnPolicyConfig,
    OnPolicyError,
    execute_plan,
    load_tuning_targets,
    run_onpolicy,
)
from gran_ddp.target_suite import MotionSpec

torch.set_num_threads(1)

STEPS = 30  # controlled steps of the tiny episodes and targets
CFG = OnPolicyConfig(rounds=2, fine_tune_epochs=1, max_iterations=2)


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    specs = [MotionSpec("tune_tiny", "push", 1, {"a1": 3.0, "n1": 5, "n2": 3}, 0.35, 301,
                        "tuning", "tiny push to +x"),
             MotionSpec("eval_tiny", "push", -1, {"a1": 3.0, "n1": 5, "n2": 3}, 0.40, 302,
                        "eval", "tiny push to -x")]
    return make_tiny_suite(tmp_path_factory.mktemp("onpolicy"), specs, STEPS)


class _Interrupted(Exception):
    pass


class _InterruptingEngine(LocalEngine):
    """Runs the tasks in this process; in round ``at_round`` it dies after the first task
    (a killed run)."""

    def __init__(self, at_round: int) -> None:
        super().__init__(1)
        self.at_round = at_round

    def map_unordered(self, fn, items):
        for i, item in enumerate(items):
            if i == 1 and item.info["round"] == self.at_round:
                raise _Interrupted(f"killed in round {self.at_round}")
            yield i, fn(item)


def _files(d: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(d)): (p.stat().st_mtime_ns, p.stat().st_size)
            for p in sorted(d.rglob("*")) if p.is_file()}


def test_end_to_end_with_an_interrupted_round_resumed(setup):
    from gran_common.bagio import read_episode
    from gran_model.model_io import load_model
    from gran_sim.config import SimConfig
    from gran_sim.episodes import run_episodes

    root = setup
    out = root / "out"
    base_before = _files(root / "data")
    with pytest.raises(_Interrupted):
        run_onpolicy(root / "model", root / "data", [root / "suite"], out, CFG,
                     engine=_InterruptingEngine(at_round=1))
    rows = json.loads((out / "rounds.json").read_text())["rounds"]
    assert [r["round"] for r in rows] == [0] and rows[0]["training"] is not None
    kept = out / "data" / "episodes" / "onpolicy-r01-tune_tiny-open_loop"
    assert (kept / "metadata.yaml").is_file()  # round 1's first execution finished
    assert not (out / "data" / "episodes" / "onpolicy-r01-tune_tiny-feedback").exists()
    kept_files = _files(kept)
    plan_file = out / "rounds" / "r01" / "plans" / "tune_tiny.npz"
    plan_stat = plan_file.stat().st_mtime_ns
    with pytest.raises(OnPolicyError, match="fine_tune_epochs"):  # other settings: refused
        run_onpolicy(root / "model", root / "data", [root / "suite"], out,
                     OnPolicyConfig(rounds=2, fine_tune_epochs=3, max_iterations=2))

    rows = run_onpolicy(root / "model", root / "data", [root / "suite"], out, CFG)
    assert [r["round"] for r in rows] == [0, 1, 2]
    assert _files(kept) == kept_files and plan_file.stat().st_mtime_ns == plan_stat
    assert _files(root / "data") == base_before  # nothing of the base rewritten
    # one model per round, fine-tuned from the previous one, the PCA basis kept
    m0 = load_model(root / "model")
    for k in (1, 2):
        assert rows[k]["model_dir"] == str(out / "models" / f"r{k:02d}")
        assert rows[k - 1]["training"]["init_model"] == rows[k - 1]["model_id"]
        assert rows[k]["model_id"] == rows[k - 1]["training"]["model_id"]
        mk = load_model(out / "models" / f"r{k:02d}")
        np.testing.assert_array_equal(mk.pca.W, m0.pca.W)
    assert rows[2]["training"] is None  # the last row plans only
    for r in rows:
        assert [(x["target"], x["mode"]) for x in r["executions"]] == [
            ("tune_tiny", "open_loop"), ("tune_tiny", "feedback")]
        for x in r["executions"]:
            assert 0 < x["A_D_mm"] < 1e3 and 0 < x["rollout_full_mean_mm"] < 1e5
            assert x["peak_u"] <= CFG.u_max + 1e-12
        assert set(r["summary"]) == {"open_loop", "feedback"}
    assert rows[0]["executions"][0]["peak_feedback"] == 0.0  # open loop
    assert rows[0]["executions"][1]["peak_feedback"] > 0.0  # the gains act
    # the aggregated dataset: base (by path) + 3 rounds x 2 executions
    manifest = json.loads((out / "data" / "manifest.json").read_text())
    src = [e["source"] for e in manifest["episodes"]]
    assert src == ["base"] * 2 + ["onpolicy"] * 6 and manifest["num_onpolicy"] == 6
    assert all(Path(e["path"]).is_absolute() for e in manifest["episodes"][:2])
    # an episode records its plan, target and seed; its commands re-simulated give its frames
    ep = read_episode(out / "data" / "episodes" / "onpolicy-r02-tune_tiny-open_loop")
    info = ep.info["onpolicy"]
    assert info["round"] == 2 and info["target"] == "tune_tiny" and info["mode"] == "open_loop"
    assert info["target_split"] == "tuning" and Path(info["plan_file"]).is_file()
    assert info["model_id"] == rows[2]["model_id"] and ep.info["seed"] == 301
    with np.load(info["plan_file"]) as p:
        # open loop: the plan's commands, except where the box guard moved one (as in the
        # deployed controller; here the last, to end at rest), and each move is counted
        moved = ~np.isclose(ep.accel[-STEPS:], np.clip(p["U"][:, 0], -8, 8), rtol=1e-7)
    assert np.count_nonzero(moved) == rows[2]["executions"][0]["guarded_steps"] <= 3, moved
    cfg = SimConfig.from_dict(ep.info["config"])
    again = run_episodes(cfg, ep.accel[None], [ep.info["seed"]],
                         widths=[ep.info["box_width"]], batch_size=1)[0]
    np.testing.assert_allclose(again.positions[-1], ep.positions[-1], atol=1e-9)
    a_d = 1e3 * np.sqrt(np.mean(np.sum((again.positions[-1] - load_tuning_targets(
        [root / "suite"])[0][1].positions) ** 2, -1)))
    assert a_d == pytest.approx(rows[2]["executions"][0]["A_D_mm"], rel=1e-9)
    table = (out / "rounds.md").read_text()
    assert table.count("| tune_tiny |") == 6 and "| 2 |" in table


def test_only_tuning_targets_are_used(setup, tmp_path, capsys):
    from gran_ddp.onpolicy_cli import main
    from gran_ddp.targets import load_target

    root = setup
    pairs = load_tuning_targets([root / "suite"])  # a suite root: its tuning/ folder only
    assert [t.name for _, t in pairs] == ["tune_tiny"]
    ev = root / "suite" / "eval" / "eval_tiny.npz"
    with pytest.raises(OnPolicyError, match=r"split 'eval'.*tuning targets only"):
        load_tuning_targets([root / "suite" / "tuning", ev])
    with pytest.raises(OnPolicyError, match="evaluation preset"):
        load_tuning_targets(["example1"])
    # a target of the evaluation suite relabelled as tuning is still refused by its name
    t = load_target(ev)
    t.name, t.meta["split"] = "jab_neg", "tuning"
    t.save(tmp_path / "jab_neg.npz")
    with pytest.raises(OnPolicyError, match="named like an evaluation target"):
        load_tuning_targets([tmp_path / "jab_neg.npz"])
    rc = main(["--model", str(root / "model"), "--data", str(root / "data"), "--targets",
               str(ev), "--out", str(tmp_path / "o"), "--rounds", "1"])
    assert rc == 2 and "split 'eval'" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()  # refused before anything was written


def test_execution_is_deterministic_and_refuses_a_wrong_config(setup, tmp_path):
    """The same task twice gives the same episode; a target whose config does not give its
    own initial frames is refused (the plan would start from another state)."""
    import dataclasses

    from gran_ddp.onpolicy import ExecutionTask, plan_target
    from gran_ddp.targets import load_target
    from gran_model.model_io import load_model

    root = setup
    out = tmp_path / "plan.npz"
    model = load_model(root / "model")
    tgt = root / "suite" / "tuning" / "tune_tiny.npz"
    summary = plan_target(model, load_target(tgt), out, CFG)
    assert summary["horizon"] == STEPS and plan_target(model, None, out, CFG) == summary
    task = ExecutionTask(str(tmp_path / "a"), str(tgt), str(out), "feedback", model.pca,
                         model.history, 8.0, {"round": 0}, model_dt=float(model.dt))
    first = execute_plan(task)
    second = execute_plan(dataclasses.replace(task, episode_dir=str(tmp_path / "b")))
    assert first == {**second, "episode_id": first["episode_id"]}
    # executed as the deployed controller executes the same plan (the in-process loop of
    # gran_ddp.inprocess_loop, whose ClosedLoopController ddp_node runs): the same commands to
    # the last bit, the feedback bound and the box guard included
    from gran_common.bagio import read_episode
    from gran_ddp.inprocess_loop import run_closed_loop
    from gran_ddp.onpolicy import planner_config

    pcfg = planner_config(STEPS, 8.0, CFG.max_iterations)
    for mode, ep_dir in (("feedback", tmp_path / "a"), ("open_loop", tmp_path / "ol")):
        if mode == "open_loop":
            execute_plan(dataclasses.replace(task, mode=mode, episode_dir=str(ep_dir)))
        ep = read_episode(ep_dir)
        loop = run_closed_loop(model, tgt, pcfg, mode)
        assert np.array_equal(ep.accel, loop.accel), (mode, ep.accel - loop.accel)
        assert np.array_equal(ep.positions[-1], loop.final_positions), mode
    C = model.history
    with np.load(out) as f:
        U = f["U"][:, 0]
    fb = read_episode(tmp_path / "a")
    assert np.any(np.abs(fb.accel[C:] - np.clip(U, -8, 8)) > 1e-6)  # the gains act
    t = load_target(tgt)
    t.meta["seed"] = 999
    t.save(tmp_path / "tune_tiny.npz")
    with pytest.raises(OnPolicyError, match="does not reproduce its initial frames"):
        execute_plan(dataclasses.replace(task, target_file=str(tmp_path / "tune_tiny.npz"),
                                         episode_dir=str(tmp_path / "c")))


def test_fine_tuning_keeps_the_basis_and_refuses_another_architecture(setup, tmp_path):
    """train(init_model=...) starts from the model: epoch 0 of the log is the model itself
    (same validation rollout error as a fresh evaluation of it), the PCA basis is not
    refitted, and a config that gives another GNN is refused naming the field."""
    import dataclasses

    from gran_model.data import load_dataset
    from gran_model.model_io import load_model
    from gran_model.training import TrainConfig, train

    root = setup
    m0 = load_model(root / "model")
    tcfg = TrainConfig.from_dict(m0.metadata["training"]["config"])
    episodes, _ = load_dataset(root / "data")
    res = train(episodes, dataclasses.replace(tcfg, epochs=1), tmp_path / "ft",
                progress=False, init_model=m0)
    scratch = train(episodes, dataclasses.replace(tcfg, epochs=1, seed=1), tmp_path / "s",
                    progress=False)
    assert res.log[0]["val_rollout_rmse"] == pytest.approx(
        m0.metadata["training"]["best_val_rollout_rmse"], rel=1e-6)
    assert scratch.log[0]["val_rollout_rmse"] != pytest.approx(res.log[0]["val_rollout_rmse"])
    np.testing.assert_array_equal(res.model.pca.W, m0.pca.W)
    assert load_model(tmp_path / "ft").metadata["training"]["init_model"] == m0.model_id
    with pytest.raises(ValueError, match=r"differs from the training config in \['latent'\]"):
        train(episodes, dataclasses.replace(tcfg, epochs=1, latent=32), tmp_path / "bad",
              progress=False, init_model=m0)
