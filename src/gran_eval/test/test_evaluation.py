"""Evaluation of a synthetic closed-loop bag with known shapes, plans and errors.

Construction (n = 30 particles, m = 3 modes, C = 4, frames 0..14): an orthonormal W, so
|W dz|_F = |dz|_F and the B-C RMSE is |z_B - z_C|_F / sqrt(n) exactly; D = A + a constant
shift s, so the A-D RMSE is |s|; measured subspace states = nominal + a known offset per
frame; predictions = measured + a known offset; two plans (the second an MPC re-plan from
frame 9), so frames >= 9 and the terminal state C use the second plan.
Tolerances: clouds go through float32 PointCloud2 fields (relative error ~6e-8 on
coordinates of order 0.1 m), hence 1e-6 relative where D is involved; all else is float64.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from gran_common import topics
from gran_common.bagio import BagWriter, make_cloud, make_command, make_header
from gran_common.timing import step_to_ns
from gran_common.typestore import typestore
from gran_eval import evaluate_cli, metrics
from gran_eval.evaluation import (
    Basis,
    EvaluationError,
    Target,
    compare_runs,
    evaluate_bag,
    load_basis,
    load_target,
    newest_block,
    read_run,
    write_report,
)

N_P, M, C, START, H = 30, 3, 4, 4, 10
T_END = START + H
SHIFT = np.array([0.01, -0.02])
BOX_OFFSET = 0.002


def _world():
    rng = np.random.default_rng(42)
    W, _ = np.linalg.qr(rng.normal(size=(N_P, M)))
    mu = rng.uniform(-0.1, 0.1, N_P)
    A = np.c_[rng.uniform(-0.2, 0.2, N_P), rng.uniform(0.0, 0.15, N_P)]
    return Basis(mu, W), A, rng


def _stack(z_frames, box_frames):
    """Stacked state [(C+1)(2m+2)] from C+1 frames of z [m, 2] and box [2] (oldest first)."""
    return np.concatenate([np.r_[z.ravel(), b] for z, b in zip(z_frames, box_frames)])


def _plan_msg(start, horizon, z_nom, box_nom, costs, t_ns):
    """Plan whose nominal frame start+j has reduced coords z_nom[j], box box_nom[j]."""
    T = typestore().types
    X = []
    for j in range(horizon + 1):
        hist = [max(j - C + i, 0) for i in range(C + 1)]  # earlier frames (values irrelevant)
        X.append(_stack([z_nom[i] for i in hist], [box_nom[i] for i in hist]))
    X = np.array(X)
    n = X.shape[1]
    return T["gran_msgs/msg/Plan"](
        header=make_header(t_ns, topics.FRAME_BOX), horizon=horizon, state_dim=n, control_dim=1,
        start_step=start, num_modes=M, history=C,
        nominal_controls=np.linspace(-1, 1, horizon), nominal_states=X.ravel(),
        feedforward=np.zeros(horizon), gains=np.zeros(horizon * n), control_min=-5.0,
        control_max=5.0, final_cost=float(costs[-1]), iterations=len(costs) - 1,
        cost_per_iteration=np.asarray(costs, dtype=np.float64), converged=True,
        termination="cost change", target_name="synthetic", model_id="abc")


def _subspace(step, z, box, predicted, t_ns):
    T = typestore().types
    return T["gran_msgs/msg/SubspaceState"](
        header=make_header(t_ns, topics.FRAME_BOX), step=step, predicted=predicted, num_modes=M,
        coords=np.asarray(z, dtype=np.float64).ravel(), box_x=float(box[0]),
        box_y=float(box[1]), reconstruction_rmse=float("nan") if predicted else 0.0,
        num_particles=N_P, model_id="abc")


def make_run_bag(path, delta, track_offset=0.003, pred_offset=0.001, mode=2, box_vel=0.0):
    """Write the synthetic run; return the expected answers. ``box_vel`` [m/s]: BoxState vx
    while the plans run, with x such that its box coordinate x + (T/2) vx is the plan's
    nominal box entry plus BOX_OFFSET."""
    basis, A, rng = _world()
    T = typestore().types
    z_A = basis.project(A)
    frames = range(T_END + 1)
    # plan 0: frames 4..14; plan 1 (re-plan at 9): frames 9..14, different nominal
    z0 = [z_A + 0.05 * (T_END - k) / T_END for k in range(START, T_END + 1)]
    b0 = [np.array([0.5 + 0.01 * k, 0.0]) for k in range(START, T_END + 1)]
    z1 = [z_A + delta * (k - 9) / 5 + 0.01 * (T_END - k) for k in range(9, T_END + 1)]
    b1 = [np.array([0.5 + 0.012 * k, 0.0]) for k in range(9, T_END + 1)]

    def nominal(k):
        if k >= 9:
            return z1[k - 9], b1[k - 9]
        return z0[k - START], b0[k - START]

    e = np.zeros((M, 2))
    e[:, 0] = track_offset  # every reduced particle off by track_offset in x
    walls = np.c_[np.r_[np.full(10, -0.25), np.full(10, 0.25)], np.tile(np.linspace(0, .3, 10), 2)]
    with BagWriter(path) as w:
        w.write_msg(topics.EPISODE_INFO, topics.TOPIC_TYPES[topics.EPISODE_INFO], 0,
                    T["gran_msgs/msg/EpisodeInfo"](
                        header=make_header(0, "world"), episode_id="synthetic-1",
                        material="ngf", num_particles=N_P, num_frames=T_END + 1,
                        settle_frames=C + 1, frame_dt=topics.FRAME_DT, box_width=0.5,
                        box_height=0.3, frequency=0.0, amplitude=0.0, seed=1, config_json="{}"))
        w.write_msg(topics.WALLS, topics.TOPIC_TYPES[topics.WALLS], 0, make_cloud(walls, 0))
        w.write_msg(topics.PLAN, topics.TOPIC_TYPES[topics.PLAN], step_to_ns(START),
                    _plan_msg(START, H, z0, b0, [10.0, 4.0, 2.5, 2.0], step_to_ns(START)))
        w.write_msg(topics.PLAN, topics.TOPIC_TYPES[topics.PLAN], step_to_ns(9),
                    _plan_msg(9, 5, z1, b1, [3.0, 1.0], step_to_ns(9)))
        for k in frames:
            t = step_to_ns(k)
            cloud = A + SHIFT if k == T_END else A + rng.normal(scale=0.01, size=A.shape)
            w.write_msg(topics.CLOUD, topics.TOPIC_TYPES[topics.CLOUD], t, make_cloud(cloud, t))
            if k >= START:
                z_n, b_n = nominal(k)
                w.write_msg(topics.SUBSPACE_STATE, topics.TOPIC_TYPES[topics.SUBSPACE_STATE], t,
                            _subspace(k, z_n + e, b_n, False, t))
                w.write_msg(topics.SUBSPACE_PREDICTION,
                            topics.TOPIC_TYPES[topics.SUBSPACE_PREDICTION], t,
                            _subspace(k, z_n + e + pred_offset, b_n, True, t))
                vx = box_vel
                bx = b_n[0] + BOX_OFFSET - 0.5 * topics.FRAME_DT * vx
            else:
                bx, vx = 0.5, 0.0
            w.write_msg(topics.BOX_STATE, topics.TOPIC_TYPES[topics.BOX_STATE], t,
                        T["gran_msgs/msg/BoxState"](header=make_header(t, "world"), step=k,
                                                    x=bx, y=0.0, vx=vx, vy=0.0, ax=0.0, ay=0.0,
                                                    width=0.5, height=0.3))
            if START <= k < T_END:
                w.write_msg(topics.BOX_COMMAND, topics.TOPIC_TYPES[topics.BOX_COMMAND], t,
                            make_command(k, 0.1 * k, t, mode=mode, feedforward=0.1 * k - 0.01,
                                         feedback=0.01, clipped=k == 6))
    z_C = z_A + delta
    return {"basis": basis, "A": A, "z_C": z_C,
            "rmse_AD": float(np.linalg.norm(SHIFT)),
            "rmse_BC": float(np.linalg.norm(delta) / np.sqrt(N_P)),
            "track": track_offset,  # RMS over reduced particles of a constant x offset
            "pred": pred_offset * np.sqrt(2)}  # offset on x and y of every reduced particle


@pytest.fixture(scope="module")
def run_bag(tmp_path_factory):
    path = tmp_path_factory.mktemp("eval") / "run"
    delta = np.array([[0.01, 0.0], [0.0, -0.02], [0.03, 0.01]])
    return path, make_run_bag(path, delta)


def test_newest_block_layout():
    X = np.arange(2 * 8, dtype=float)  # C = 1, m = 3: blocks of 8
    z, b = newest_block(X, 3, 1)
    np.testing.assert_array_equal(z, [[8, 9], [10, 11], [12, 13]])
    np.testing.assert_array_equal(b, [14, 15])
    with pytest.raises(EvaluationError, match=r"\(C\+1\)\(2m\+2\)"):
        newest_block(np.zeros(15), 3, 1)


def test_basis_projection_round_trip():
    basis, A, _ = _world()
    z = basis.project(A)
    assert z.shape == (M, 2)
    np.testing.assert_allclose(basis.project(basis.reconstruct(z)), z, atol=1e-14)
    # the projection is gran_model.pca.PCABasis (ValueError; EvaluationError subclasses it)
    with pytest.raises(ValueError, match="29 particles|30 particles"):
        basis.project(A[:29])


def test_read_run_recovers_every_topic(run_bag):
    path, _ = run_bag
    run = read_run(path)
    assert sorted(run.clouds) == list(range(T_END + 1))
    assert sorted(run.states) == list(range(START, T_END + 1))
    assert len(run.commands) == H and len(run.plans) == 2
    assert run.plans[1].start_step == 9 and run.plans[1].nominal_states.shape == (6, 5 * 8)
    assert run.walls.shape == (20, 2) and run.info["episode_id"] == "synthetic-1"
    assert run.plan_for(8).index == 0 and run.plan_for(9).index == 1
    assert run.plan_for(3) is None and run.plan_for(15) is None


def test_evaluation_gives_the_known_answers(run_bag):
    path, exp = run_bag
    res = evaluate_bag(path, Target(exp["A"], "synthetic"), exp["basis"])
    m = res.metrics
    assert m["terminal_frame"] == T_END and m["plan_for_C"] == 1
    assert m["A_D"]["rmse"] == pytest.approx(exp["rmse_AD"], rel=1e-6)
    assert m["A_D"]["mse"] == pytest.approx(exp["rmse_AD"] ** 2, rel=2e-6)
    assert m["A_D"]["rmse_x"] == pytest.approx(abs(SHIFT[0]), rel=1e-5)
    assert m["A_D"]["rmse_y"] == pytest.approx(abs(SHIFT[1]), rel=1e-5)
    # a pure shift of 2.2 cm is far larger than nothing else: EMD (W1) of a shift = |shift|
    assert m["A_D"]["emd"] == pytest.approx(exp["rmse_AD"], rel=1e-5)
    assert m["B_C"]["rmse"] == pytest.approx(exp["rmse_BC"], rel=1e-12)
    B = exp["basis"].reconstruct(exp["basis"].project(exp["A"]))
    C = exp["basis"].reconstruct(exp["z_C"])
    assert m["B_C"]["chamfer"] == pytest.approx(metrics.chamfer(B, C), rel=1e-12)
    assert m["B_C"]["emd"] == pytest.approx(metrics.emd(B, C), rel=1e-12)
    assert m["A_B"]["rmse"] == pytest.approx(metrics.rmse(exp["A"], B), rel=1e-12)
    np.testing.assert_allclose(res.shapes["C"], C, atol=1e-14)
    # tracking: constant x offset of every reduced particle, box offset 2 mm
    assert m["tracking"]["rms"] == pytest.approx(exp["track"], rel=1e-9)
    assert m["tracking"]["steps"] == T_END - START + 1
    assert m["tracking"]["box_x_rms"] == pytest.approx(BOX_OFFSET, rel=1e-9)
    assert m["prediction"]["rms"] == pytest.approx(exp["pred"], rel=1e-9)
    assert m["mode"] == "mpc" and m["commands"]["clipped"] == 1
    assert m["plan"]["final_cost"] == 2.0 and m["plan"]["iterations"] == 3


def test_terminal_frame_option_and_missing_inputs(run_bag):
    path, exp = run_bag
    res = evaluate_bag(path, None, None, terminal_frame=8)
    m = res.metrics
    assert m["terminal_frame"] == 8 and "A_D" not in m and "B_C" not in m
    assert any("no target" in n for n in m["notes"])
    assert any("no PCA basis" in n for n in m["notes"])
    with pytest.raises(EvaluationError, match="PCA basis has 29 particles"):
        evaluate_bag(path, None, Basis(np.zeros(29), np.eye(29)[:, :3]))


def test_report_files_and_comparison(run_bag, tmp_path):
    path, exp = run_bag
    res = evaluate_bag(path, Target(exp["A"], "synthetic"), exp["basis"])
    paths = write_report(res, tmp_path / "rep")
    for key in ("metrics", "report", "cost", "box_x", "shapes", "controls", "errors",
                "episode"):
        assert paths[key].is_file() and paths[key].stat().st_size > 500, key
    from PIL import Image
    with Image.open(paths["episode"]) as gif:  # the episode animation, world frame
        assert gif.format == "GIF" and gif.n_frames > 1
    back = json.loads(paths["metrics"].read_text())
    assert back["A_D"]["rmse"] == pytest.approx(exp["rmse_AD"], rel=1e-6)
    text = paths["report"].read_text()
    assert "A-D full space" in text and f"{exp['rmse_AD'] * 1e3:.3f}" in text
    table = compare_runs({"open_loop": back, "mpc": res.metrics})
    rows = table.strip().splitlines()
    assert len(rows) == 4 and rows[2].startswith("| open_loop |")
    assert f"{exp['rmse_AD'] * 1e3:.3f}" in rows[3]
    with pytest.raises(EvaluationError, match="at least one"):
        compare_runs({})


def test_cli_end_to_end_with_two_runs(run_bag, tmp_path):
    path, exp = run_bag
    other = tmp_path / "run_b"
    make_run_bag(other, np.zeros((M, 2)), mode=1)
    np.savez(tmp_path / "target.npz", positions=exp["A"], mean=exp["basis"].mean,
             W=exp["basis"].W, name="synthetic")
    (tmp_path / "model").mkdir()
    (tmp_path / "model" / "metadata.json").write_text(json.dumps(
        {"pca": {"mean": exp["basis"].mean.tolist(), "W": exp["basis"].W.tolist()}}))
    t = load_target(tmp_path / "target.npz")
    assert t.name == "synthetic" and t.basis is not None
    np.testing.assert_array_equal(load_basis(tmp_path / "model").W, exp["basis"].W)
    out = tmp_path / "out"
    rc = evaluate_cli.main([str(path), str(other), "--target", str(tmp_path / "target.npz"),
                            "--model", str(tmp_path / "model"), "--out", str(out),
                            "--labels", "mpc", "feedback", "--no-figures"])
    assert rc == 0
    mb = json.loads((out / "feedback" / "metrics.json").read_text())
    assert mb["B_C"]["rmse"] == pytest.approx(0.0, abs=1e-12)  # delta = 0
    assert mb["mode"] == "feedback"
    assert "| feedback |" in (out / "comparison.md").read_text()
    rc = evaluate_cli.main([str(out / "feedback" / "metrics.json"), str(path), "--out",
                            str(tmp_path / "cmp"), "--no-figures"])
    assert rc == 0
    table = (tmp_path / "cmp" / "comparison.md").read_text()
    assert "| feedback | feedback |" in table and "| run |" in table
    assert evaluate_cli.main([str(path), "--target", str(tmp_path / "nope.npz")]) == 2
    assert evaluate_cli.main([str(tmp_path / "no_bag"), "--out", str(out / "x")]) == 2


def test_targets_of_gran_ddp_load(tmp_path):
    targets = pytest.importorskip("gran_ddp.targets")
    t = load_target("example1")
    ref = targets.load_target("example1")
    assert t.name == ref.name
    np.testing.assert_array_equal(t.positions, ref.positions)
    saved = targets.Target(name="mine", positions=np.ones((4, 2))).save(tmp_path / "mine.npz")
    assert load_target(saved).name == "mine"
    with pytest.raises(EvaluationError, match="does not exist"):
        load_target("no_such_preset")


def test_dataset_episode_without_plan(tmp_path):
    """A dataset episode bag (no plan, no subspace topics) evaluates against a target."""
    from gran_common.bagio import EpisodeData, write_episode
    rng = np.random.default_rng(3)
    F, n = 8, 20
    pos = rng.uniform(-0.2, 0.2, (F, n, 2))
    write_episode(tmp_path / "ep", EpisodeData(
        positions=pos, box_pos=np.c_[np.full(F, 0.5), np.zeros(F)], box_vel=np.zeros((F, 2)),
        accel=np.zeros(F - 1), walls=np.zeros((4, 2)), info={"episode_id": "e", "frame_dt":
                                                              topics.FRAME_DT}))
    target = pos[-1] + [0.0, 0.01]
    m = evaluate_bag(tmp_path / "ep", Target(target)).metrics
    assert m["terminal_frame"] == F - 1 and m["mode"] == "scripted"
    assert m["A_D"]["rmse"] == pytest.approx(0.01, rel=1e-5)  # float32 cloud fields
    assert "tracking" not in m and "B_C" not in m


def test_strip_ros_args():
    assert evaluate_cli.strip_ros_args(["a", "--ros-args", "-r", "x:=y", "--", "b"]) == ["a", "b"]
    assert evaluate_cli.strip_ros_args(["a", "--ros-args", "--log-level", "info"]) == ["a"]


def test_basis_agrees_with_gran_model_pca():
    pca_mod = pytest.importorskip("gran_model.pca")
    rng = np.random.default_rng(4)
    frames = rng.normal(size=(40, N_P, 2))
    pca = pca_mod.fit_pca(frames, num_modes=M)
    ours = Basis(pca.mean, pca.W)
    from gran_eval.evaluation import as_basis
    assert np.array_equal(as_basis(pca).W, pca.W)
    np.testing.assert_allclose(ours.project(frames[0]), pca.project(frames[0]), atol=1e-13)
    z = ours.project(frames[1])
    np.testing.assert_allclose(ours.reconstruct(z), pca.reconstruct(z), atol=1e-13)


def test_box_tracking_compares_box_coordinates(tmp_path):
    """A moving box: the measured BoxState (x, vx) and the plan's box entries are compared as
    box coordinates p = x + (T/2) vx, so the error is the true offset (comparing x with p
    directly gave BOX_OFFSET - 0.005 m here)."""
    delta = np.array([[0.01, 0.0], [0.0, -0.02], [0.03, 0.01]])
    path = tmp_path / "moving"
    make_run_bag(path, delta, box_vel=0.6)
    m = evaluate_bag(path, None, None).metrics
    assert m["tracking"]["box_x_rms"] == pytest.approx(BOX_OFFSET, rel=1e-9)
