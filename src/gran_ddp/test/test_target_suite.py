"""Target suite: motion families end at rest inside the workspace, the suite covers the
families, directions and the design's widths, the tuning set is separate, and generated files
(tiny config: 200 particles) load without unpickling, carry their provenance and are
reachable (re-simulating a target's motion lands on it within 1e-6 m)."""

import json
import zipfile

import numpy as np
import pytest

from gran_ddp.target_suite import (
    EVAL_SUITE,
    TUNING_SET,
    MotionSpec,
    check_motion,
    suite_specs,
)
from gran_ddp.targets import TargetError, load_target
from gran_sim.version import host_signature, simulator_version

DT = 1 / 60
STEPS = 90  # SimConfig().controlled_steps
WIDTHS = {0.30, 0.35, 0.40, 0.45}  # gran_sim.design default widths


def test_every_motion_ends_at_rest_inside_the_workspace():
    for spec in suite_specs("all"):
        a = spec.accels(STEPS, DT)
        info = check_motion(spec, a, DT)
        assert a.shape == (STEPS,)
        assert info["final_speed"] < 1e-9 and info["rest_frames"] >= 20
        assert 0.2 <= info["box_min"] and info["box_max"] <= 0.8


def test_suite_covers_families_directions_widths_and_is_separate_from_tuning():
    assert len(EVAL_SUITE) >= 12 and len(TUNING_SET) >= 4
    fams = {(s.family, s.direction) for s in EVAL_SUITE}
    assert {("push", 1), ("push", -1), ("reversal", 1), ("reversal", -1),
            ("oscillation", 1), ("oscillation", -1), ("stop_and_go", 1)} <= fams
    osc = [(s.params["f"], s.params["d"]) for s in EVAL_SUITE if s.family == "oscillation"]
    assert len({f for f, _ in osc}) >= 3 and len({d for _, d in osc}) >= 3
    stops = {round(s.params["n2"] / s.params["n1"], 2) for s in EVAL_SUITE
             if s.family == "push"}
    assert min(stops) < 0.25 and max(stops) > 0.5  # hard (steep) and soft (mild) stops
    assert {s.width for s in EVAL_SUITE} == WIDTHS
    names = [s.name for s in suite_specs("all")]
    assert len(names) == len(set(names))
    assert not {s.seed for s in EVAL_SUITE} & {s.seed for s in TUNING_SET}
    assert all(s.split == "tuning" for s in TUNING_SET)
    # the tuning set has every family and direction of the suite, with other motions
    assert fams <= {(s.family, s.direction) for s in TUNING_SET}

    def motion(s):
        return s.family, s.direction, tuple(sorted(s.params.items())), s.width

    assert not {motion(s) for s in EVAL_SUITE} & {motion(s) for s in TUNING_SET}
    assert {s.name for s in suite_specs("eval")} >= {"example1", "example2"}
    assert not {s.name for s in suite_specs("tuning")} & {s.name for s in suite_specs("eval")}


def test_bad_motions_are_refused_naming_the_problem():
    moving = MotionSpec("m", "push", 1, {"a1": 1.0, "n1": 10, "n2": 10})
    a = moving.accels(STEPS, DT)
    with pytest.raises(TargetError, match="ends at 0.167 m/s"):
        check_motion(moving, np.concatenate([a[:10], np.zeros(STEPS - 10)]), DT)
    far = MotionSpec("far", "push", 1, {"a1": 2.0, "n1": 40, "n2": 10})
    with pytest.raises(TargetError, match="box reaches"):
        check_motion(far, far.accels(STEPS, DT), DT)
    hard = MotionSpec("hard", "push", 1, {"a1": 1.0, "n1": 30, "n2": 2})
    with pytest.raises(TargetError, match=r"\|a\| reaches 15"):
        check_motion(hard, hard.accels(STEPS, DT), DT)
    # a stop above u_max only where the spec allows it (as the tuning set's overstops)
    allowed = MotionSpec("hard", "push", 1, {"a1": 1.0, "n1": 30, "n2": 2}, a_max=15.5)
    assert check_motion(allowed, allowed.accels(STEPS, DT), DT)["peak_accel"] == pytest.approx(
        15.0)
    over = [s for s in TUNING_SET if s.a_max > 8.0]
    assert over and all(8.0 < check_motion(s, s.accels(STEPS, DT), DT)["peak_accel"]
                        <= s.a_max for s in over)
    with pytest.raises(TargetError, match="a_max must be finite and > 0 m/s\\^2, got 0"):
        MotionSpec("x", "push", 1, a_max=0.0)
    late = MotionSpec("late", "oscillation", 1, {"f": 1.0, "d": 0.05, "periods": 1})
    with pytest.raises(TargetError, match="rests 0 frames"):
        check_motion(late, late.accels(60, DT), DT)
    with pytest.raises(TargetError, match="needs 60 steps"):
        late.accels(50, DT)
    with pytest.raises(TargetError, match="family"):
        MotionSpec("x", "zigzag", 1)
    with pytest.raises(TargetError, match="unknown target"):
        suite_specs("eval", ["nope"])


@pytest.fixture(scope="module")
def tiny_suite(tmp_path_factory):
    from gran_ddp.targets_cli import main

    out = tmp_path_factory.mktemp("suite")
    rc = main(["--suite", "--out", str(out), "--only", "jab_neg", "tune_osc",
               "--n-particles", "200", "--batch-size", "2"])
    assert rc == 0
    return out


def test_tiny_suite_files_and_provenance(tiny_suite):
    manifest = json.loads((tiny_suite / "suite.json").read_text())
    assert manifest["splits"] == {"eval": ["jab_neg"], "tuning": ["tune_osc"]}
    assert manifest["config"]["scene"]["n_particles"] == 200
    for entry in manifest["targets"]:
        path = tiny_suite / entry["file"]
        with zipfile.ZipFile(path) as z:  # every member is a plain .npy
            assert all(n.endswith(".npy") for n in z.namelist())
        with np.load(path, allow_pickle=False) as f:
            arrays = {k: f[k] for k in f.files}
        assert arrays["positions"].shape == (200, 2)
        assert arrays["initial_box_vel"].shape == (6, 2)
        np.testing.assert_array_equal(arrays["initial_box_vel"], 0.0)  # starts at rest
        t = load_target(path)
        m = t.meta
        assert m["split"] == entry["split"] and m["seed"] == entry["seed"]
        assert m["config"]["scene"]["n_particles"] == 200
        assert m["motion"]["family"] in ("push", "oscillation")
        assert len(m["simulator"]["source_sha256"]) == 64
        assert m["simulator"]["sim_version"] == simulator_version()  # gran_sim's own hash
        assert m["simulator"]["host"] == host_signature()
        assert abs(m["final_box_vel"][0]) < 1e-9  # ends at rest
        spec = next(s for s in suite_specs("all") if s.name == t.name)
        np.testing.assert_array_equal(t.reference_accels, spec.accels(90, DT))
        assert t.box_width == spec.width


def test_tiny_suite_targets_are_reachable(tiny_suite):
    """Re-simulating the recorded motion alone (batch of one) lands on the target."""
    from gran_sim.config import SimConfig
    from gran_sim.episodes import run_episodes

    t = load_target(tiny_suite / "eval" / "jab_neg.npz")
    cfg = SimConfig.from_dict(t.meta["config"])
    full = np.concatenate([np.zeros(cfg.settle_frames - 1), t.reference_accels])
    ep = run_episodes(cfg, full[None], [t.meta["seed"]], widths=[t.box_width],
                      batch_size=1)[0]
    assert np.max(np.abs(ep.positions[-1] - t.positions)) < 1e-6
    np.testing.assert_allclose(ep.box_pos[-1], t.meta["final_box"], atol=1e-12)
