"""Paired comparison of sweep settings (gran_ddp.tuning_stats), the tuning report that merges
sweeps (gran_ddp.tuning_report_cli) and the tuning replicates (gran_ddp.target_suite).

Known answers: the sign test against direct enumeration of the binomial and published
values (9 of 13: p = 0.267; 10 of 10: 2 / 1024), a constant difference has a zero-width
bootstrap interval, a setting better on every one of 10 targets is a clear gain and one
better on 6 of 10 is not."""
from __future__ import annotations

import itertools
import json
import math

import numpy as np
import pytest

from gran_ddp.target_suite import (
    DESIGN_WIDTHS,
    EVAL_SUITE,
    TUNING_REPLICATES,
    TUNING_REPLICATES_MORE,
    TUNING_SET,
    replicate,
    spec_folder,
    suite_specs,
)
from gran_ddp.targets import TargetError
from gran_ddp.tuning_stats import (
    bootstrap_median_ci,
    motion_of,
    paired_comparison,
    replicate_spread,
    scene_consistency,
    share_chance,
    sign_test_p,
    sign_test_power,
)


def _brute_sign_p(better: int, worse: int) -> float:
    n = better + worse
    k = min(better, worse)
    count = sum(1 for signs in itertools.product((0, 1), repeat=n)
                if min(sum(signs), n - sum(signs)) <= k)
    return min(1.0, count / 2 ** n)


def test_sign_test_matches_enumeration_and_known_values():
    assert sign_test_p(9, 4) == pytest.approx(0.2668, abs=1e-4)
    assert sign_test_p(10, 0) == pytest.approx(2 / 1024)
    assert sign_test_p(0, 0) == 1.0 and sign_test_p(3, 3) == 1.0
    for b, w in [(0, 1), (1, 4), (2, 9), (6, 6), (11, 1), (7, 3)]:
        assert sign_test_p(b, w) == pytest.approx(_brute_sign_p(b, w), rel=1e-12)
        assert sign_test_p(b, w) == sign_test_p(w, b)
    with pytest.raises(ValueError, match="counts must be >= 0, got better = -1"):
        sign_test_p(-1, 2)


def test_bootstrap_interval_contains_the_median_and_is_reproducible():
    rng = np.random.default_rng(3)
    d = rng.normal(-0.5, 1.0, size=25)
    lo, hi = bootstrap_median_ci(d)
    assert lo <= np.median(d) <= hi and hi - lo < 2.0
    assert bootstrap_median_ci(d) == (lo, hi)  # fixed seed
    assert bootstrap_median_ci(np.full(7, -1.25)) == (-1.25, -1.25)
    with pytest.raises(ValueError, match="no paired differences"):
        bootstrap_median_ci([])
    with pytest.raises(ValueError, match="level = 1.5"):
        bootstrap_median_ci(d, level=1.5)


def _runs(ad_by_setting: dict[float, list[float]], mode: str = "mpc",
          names: list[str] | None = None) -> list[dict]:
    out = []
    for r, ads in ad_by_setting.items():
        for i, ad in enumerate(ads):
            name = names[i] if names else f"t{i}"
            out.append({"setting": {"control": r}, "target": name, "mode": mode,
                        "A_D_mm": ad, "final_box_speed": 0.01, "box_x_min": 0.4,
                        "box_x_max": 0.6, "peak_u": 8.0, "seconds": 1.0})
    return out


def test_paired_comparison_finds_a_clear_gain_and_only_then():
    base = [5.0, 7.0, 3.0, 9.0, 4.0, 6.0, 8.0, 2.0, 5.5, 6.5]
    better = [a - 1.0 for a in base]
    mixed = [a - 1.0 for a in base[:6]] + [a + 1.0 for a in base[6:]]
    runs = _runs({0.03: base, 0.1: better, 0.3: mixed, 1.0: list(base)})
    runs.append({"setting": {"control": 1.0}, "target": "t0", "mode": "mpc",
                 "error": "RuntimeError: x"})  # an errored run is skipped, not compared
    res = {c["setting"]["control"]: c for c in paired_comparison(runs)}
    assert set(res) == {0.1, 0.3, 1.0}
    c = res[0.1]
    assert (c["targets"], c["better"], c["worse"], c["ties"]) == (10, 10, 0, 0)
    assert c["median_diff_mm"] == pytest.approx(-1.0) and c["ci_mm"] == [-1.0, -1.0]
    assert c["sign_test_p"] == pytest.approx(2 / 1024) and c["clear_gain"]
    m = res[0.3]
    assert (m["better"], m["worse"]) == (6, 4) and not m["clear_gain"]
    assert m["sign_test_p"] == pytest.approx(_brute_sign_p(6, 4))
    t = res[1.0]
    assert (t["targets"], t["ties"], t["sign_test_p"], t["clear_gain"]) == (10, 10, 1.0, False)
    # another baseline: the worse setting then is the better one
    flip = {c["setting"]["control"]: c for c in paired_comparison(runs, {"control": 0.1})}
    assert flip[0.03]["median_diff_mm"] == pytest.approx(1.0) and not flip[0.03]["clear_gain"]
    with pytest.raises(ValueError, match=r'baseline setting \{"control": 9.0\} is not among'):
        paired_comparison(runs, {"control": 9.0})


def test_replicate_spread_groups_a_motions_scenes():
    assert motion_of("tune_reversal") == "tune_reversal"
    assert motion_of("tune_reversal_r2") == "tune_reversal"
    names = ["a", "a_r1", "a_r2", "b", "b_r1", "b_r2", "c"]
    runs = _runs({0.03: [1.0, 2.0, 4.0, 5.0, 5.5, 6.0, 9.0]}, names=names)
    (s,) = replicate_spread(runs)
    assert (s["motions"], s["scenes_per_motion"]) == (2, 3)  # "c" has no replicate
    assert s["max_range_mm"] == pytest.approx(3.0) and s["max_range_motion"] == "a"
    assert s["median_range_mm"] == pytest.approx((3.0 + 1.0) / 2)
    assert s["median_std_mm"] == pytest.approx(np.median([np.std([1, 2, 4], ddof=1),
                                                          np.std([5, 5.5, 6], ddof=1)]))
    assert replicate_spread(_runs({0.03: [1.0, 2.0]})) == []


def test_sign_test_power_known_values():
    """n = 6: only 6 of 6 reaches p < 0.05 (p = 0.031; 5 of 6 gives 0.22), so the power is
    q^6; n = 10: 9 or 10 of 10 (p = 0.021, 0.002; 8 of 10 gives 0.11); a fair coin finds a
    gain at most alpha / 2 of the time; power grows with n."""
    for q in (0.5, 0.7, 0.9):
        assert sign_test_power(q, 6) == pytest.approx(q ** 6)
        assert sign_test_power(q, 10) == pytest.approx(10 * q ** 9 * (1 - q) + q ** 10)
    assert sign_test_power(0.5, 40) <= 0.025
    assert sign_test_power(0.65, 39) < sign_test_power(0.65, 90) < sign_test_power(0.65, 200)
    # 5 scenes can never show a gain: 5 of 5 gives p = 2 / 32 = 0.0625
    assert sign_test_power(1.0, 5) == 0.0 and sign_test_power(1.0, 6) == 1.0
    assert sign_test_power(0.0, 30) == 0.0
    with pytest.raises(ValueError, match="q = 1.2"):
        sign_test_power(1.2, 10)


def test_share_chance_is_the_binomial_tail():
    assert share_chance(1.0, 16) == 1.0 and share_chance(0.0, 16) == 0.0
    # >= 90 % of 16 is >= 15 of 16: 16 q^15 (1 - q) + q^16
    q = 0.67
    assert share_chance(q, 16) == pytest.approx(16 * q ** 15 * (1 - q) + q ** 16)
    assert share_chance(0.5, 10, share=0.5) == pytest.approx(
        sum(math.comb(10, k) for k in range(5, 11)) / 1024)
    with pytest.raises(ValueError, match="q = 1.5 must lie in"):
        share_chance(1.5, 16)


def test_scene_consistency_counts_motions_whose_scenes_agree():
    names = ["a", "a_r1", "b", "b_r1", "c", "c_r1"]
    runs = []
    for mode, ads in {"open_loop": [5, 5, 5, 5, 5, 5],
                      "feedback": [4, 4, 6, 6, 4, 6]}.items():  # a: both better, b: both
        for name, ad in zip(names, ads):                       # worse, c: one of each
            runs.append({"setting": {}, "target": name, "mode": mode, "A_D_mm": float(ad),
                         "final_box_speed": 0.01})
    (c,) = scene_consistency(runs, "feedback")
    assert (c["motions"], c["scenes"], c["consistent"]) == (3, 6, 2)
    assert c["no_worse_rate"] == pytest.approx(0.5)
    assert c["expected_if_independent"] == pytest.approx(3 * (0.25 + 0.25))
    assert c["chance_90pct_of_suite"] == pytest.approx(share_chance(0.5, 16))
    assert scene_consistency(runs[:1], "feedback") == []
    # MPC swept alone (another setting's key): compared with the defaults' open loop
    mpc = [{"setting": {"mpc_control_weight": 0.1}, "target": n, "mode": "mpc",
            "A_D_mm": 4.0, "final_box_speed": 0.01} for n in names]
    assert scene_consistency(runs + mpc, "mpc") == []
    (m,) = scene_consistency(runs + mpc, "mpc", against_setting={})
    assert m["setting"] == {"mpc_control_weight": 0.1}
    assert (m["consistent"], m["no_worse_rate"]) == (3, 1.0)
    from gran_ddp.tuning import summarise
    rows = {(json.dumps(r["setting"]), r["mode"]): r
            for r in summarise(runs + mpc, open_loop_setting={})}
    assert rows[(json.dumps({"mpc_control_weight": 0.1}), "mpc")][
        "no_worse_than_open_loop"] == "6/6"
    assert rows[(json.dumps({}), "feedback")]["no_worse_than_open_loop"] == "3/6"


def test_tuning_replicates_are_the_tuning_motions_in_other_scenes():
    assert len(TUNING_REPLICATES) == 2 * len(TUNING_SET)
    assert suite_specs("replicates") == list(TUNING_REPLICATES)
    assert not {s.name for s in TUNING_REPLICATES} & {s.name for s in suite_specs("all")}
    base = {s.name: s for s in TUNING_SET}
    eval_seeds = {s.seed for s in EVAL_SUITE}
    for s in TUNING_REPLICATES:
        b = base[s.replicate_of]
        assert s.name.startswith(b.name + "_r") and motion_of(s.name) == b.name
        assert (s.family, s.direction, s.params, s.a_max, s.split) == (
            b.family, b.direction, b.params, b.a_max, "tuning")
        assert s.width in DESIGN_WIDTHS and s.width != b.width
        assert s.seed not in eval_seeds | {t.seed for t in TUNING_SET}
        assert spec_folder(s) == "tuning_replicates" and spec_folder(b) == "tuning"
    for b in TUNING_SET:  # the two replicates of a motion differ from each other too
        r1, r2 = (s for s in TUNING_REPLICATES if s.replicate_of == b.name)
        assert r1.width != r2.width and r1.seed != r2.seed
    with pytest.raises(TargetError, match="only tuning motions are replicated"):
        replicate(EVAL_SUITE[0], 1)
    with pytest.raises(TargetError, match=r"split must be one of \['eval', 'tuning', 'all', "
                       r"'replicates', 'replicates_more', 'oscillations'\], got 'x'"):
        suite_specs("x")


def test_more_replicates_cover_every_width_with_new_seeds():
    """Replicates 3 and 4: with replicates 1 and 2 and the motion itself, every motion is in
    all four design widths (r = 3 in its own width with another seed), no seed repeats."""
    assert suite_specs("replicates_more") == list(TUNING_REPLICATES_MORE)
    assert len(TUNING_REPLICATES_MORE) == 2 * len(TUNING_SET)
    everything = [*suite_specs("all"), *TUNING_REPLICATES, *TUNING_REPLICATES_MORE]
    seeded = [s for s in everything if s.family != "preset"]  # the presets share seed 0
    assert len({s.seed for s in seeded}) == len(seeded)
    assert len({s.name for s in everything}) == len(everything)
    for b in TUNING_SET:
        scenes = [b] + [s for s in (*TUNING_REPLICATES, *TUNING_REPLICATES_MORE)
                        if s.replicate_of == b.name]
        assert [s.name for s in scenes[3:]] == [f"{b.name}_r3", f"{b.name}_r4"]
        assert len(scenes) == 5 and set(s.width for s in scenes) == set(DESIGN_WIDTHS)
        assert scenes[3].width == b.width and scenes[3].seed == b.seed + 300
        assert all(spec_folder(s) == "tuning_replicates" for s in scenes[1:])



def test_oscillation_tuning_motions_weight_the_tuning_set_as_the_suite():
    """The 5 added oscillation motions (3 scenes each) are valid, new and held out: they end
    at rest inside the workspace within u_max, no name, seed or (f, d, periods) repeats a
    suite or tuning target's, and with them the tuning motions oscillate in about the share
    the evaluation suite does (7 of 18 against 5 of 16)."""
    from gran_ddp.target_suite import (
        TUNING_OSCILLATION_SCENES,
        TUNING_OSCILLATIONS,
        check_motion,
    )

    assert suite_specs("oscillations") == list(TUNING_OSCILLATION_SCENES)
    assert len(TUNING_OSCILLATION_SCENES) == 3 * len(TUNING_OSCILLATIONS) == 15
    others = [*suite_specs("all"), *TUNING_REPLICATES, *TUNING_REPLICATES_MORE]
    seeded = [s for s in [*others, *TUNING_OSCILLATION_SCENES] if s.family != "preset"]
    assert len({s.seed for s in seeded}) == len(seeded)
    assert not {s.name for s in TUNING_OSCILLATION_SCENES} & {s.name for s in others}
    params = {tuple(sorted(s.params.items())) for s in others if s.family == "oscillation"}
    for s in TUNING_OSCILLATION_SCENES:
        assert s.family == "oscillation" and s.split == "tuning"
        assert tuple(sorted(s.params.items())) not in params
        info = check_motion(s, s.accels(90, 1 / 60), 1 / 60)
        assert info["final_speed"] < 1e-9 and info["peak_accel"] <= 8.0
        assert spec_folder(s) == ("tuning_replicates" if s.replicate_of else "tuning")
    for b in TUNING_OSCILLATIONS:
        widths = {s.width for s in TUNING_OSCILLATION_SCENES if motion_of(s.name) == b.name}
        assert len(widths) == 3
    osc_tuning = sum(s.family == "oscillation" for s in [*TUNING_SET, *TUNING_OSCILLATIONS])
    osc_eval = sum(s.family == "oscillation" for s in suite_specs("eval"))
    n_tuning, n_eval = len(TUNING_SET) + len(TUNING_OSCILLATIONS), len(suite_specs("eval"))
    assert (osc_tuning, n_tuning, osc_eval, n_eval) == (7, 18, 5, 16)
    assert abs(osc_tuning / n_tuning - osc_eval / n_eval) < 0.1

def _write_sweep(path, runs, **fields):
    path.mkdir(parents=True, exist_ok=True)
    (path / "tuning.json").write_text(json.dumps({**fields, "runs": runs}))
    return path


def test_tuning_report_merges_sweeps_and_refuses_mixed_models(tmp_path, capsys):
    from gran_ddp.tuning_report_cli import main

    base = [5.0, 7.0, 3.0, 9.0, 4.0, 6.0]
    runs = _runs({0.03: base, 0.1: [a - 0.5 for a in base]})
    a = _write_sweep(tmp_path / "a", runs[:9], model="models/m")
    b = _write_sweep(tmp_path / "b", runs[6:], model="models/m")  # overlaps a by 3 runs
    out = tmp_path / "out"
    assert main(["--sweeps", str(a), str(b / "tuning.json"), "--baseline", "control=0.03",
                 "--out", str(out)]) == 0
    data = json.loads((out / "tuning.json").read_text())
    assert len(data["runs"]) == 12 and data["model"] == "models/m"
    (c,) = data["paired"]
    assert (c["better"], c["worse"], c["median_diff_mm"]) == (6, 0, pytest.approx(-0.5))
    assert "| 6 / 0 / 0 |" in (out / "tuning.md").read_text()
    assert "p = 0.031" in capsys.readouterr().out
    # a run whose A-D differs between two sweeps: not the same code or model
    bad = [dict(r) for r in runs[6:]]
    bad[0]["A_D_mm"] += 1.0
    c2 = _write_sweep(tmp_path / "c", bad, model="models/m")
    assert main(["--sweeps", str(a), str(c2), "--out", str(out)]) == 2
    assert "not the same code, model or host kind" in capsys.readouterr().err
    d = _write_sweep(tmp_path / "d", runs, model="models/other")
    assert main(["--sweeps", str(a), str(d), "--out", str(out)]) == 2
    assert "different models" in capsys.readouterr().err
    e = _write_sweep(tmp_path / "e", runs, model="models/m", model_sha256="1" * 64)
    f = _write_sweep(tmp_path / "f", runs, model="models/m", model_sha256="2" * 64)
    assert main(["--sweeps", str(e), str(f), "--out", str(out)]) == 2
    assert "different models (model_sha256" in capsys.readouterr().err
    assert main(["--sweeps", str(e), str(d), "--out", str(out)]) == 2  # one without a hash
    assert "not all record a model_sha256" in capsys.readouterr().err
    h1 = _write_sweep(tmp_path / "h1", runs[:9], model="models/m", hosts=["x86_64/A/avx2"])
    h2 = _write_sweep(tmp_path / "h2", runs[6:], model="models/m", hosts=["x86_64/A/avx512f"])
    assert main(["--sweeps", str(h1), str(h2), "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "warning: the sweeps ran on 2 host kind(s)" in err
    assert json.loads((out / "tuning.json").read_text())["hosts"] == [
        "x86_64/A/avx2", "x86_64/A/avx512f"]
    h3 = _write_sweep(tmp_path / "h3", bad, model="models/m", hosts=["x86_64/A/avx512f"])
    assert main(["--sweeps", str(h1), str(h3), "--out", str(out)]) == 2
    assert "other host kinds, which round differently" in capsys.readouterr().err
    assert main(["--sweeps", str(h1), str(b), "--out", str(out)]) == 0
    assert "record none" in capsys.readouterr().err
    assert main(["--sweeps", str(tmp_path / "nope"), "--out", str(out)]) == 2
    assert "no tuning.json there" in capsys.readouterr().err
    g = _write_sweep(tmp_path / "g", [{"setting": {}, "target": "t0", "mode": "mpc"}],
                     model="models/m")
    assert main(["--sweeps", str(g), "--out", str(out)]) == 2
    assert "run 0 lacks ['A_D_mm', 'final_box_speed']" in capsys.readouterr().err
    assert main(["--sweeps", str(a), "--baseline", "control", "--out", str(out)]) == 2
    assert "--baseline 'control' must be NAME=VALUE" in capsys.readouterr().err
    assert main(["--sweeps", str(a), "--open-loop-setting", "x=y", "--out", str(out)]) == 2
    assert "--open-loop-setting 'x=y' must be NAME=VALUE" in capsys.readouterr().err
    assert math.isfinite(data["paired"][0]["sign_test_p"])


def test_between_reports_how_far_two_sweeps_runs_differ(tmp_path, capsys):
    from gran_ddp.tuning_report_cli import main
    from gran_ddp.tuning_stats import run_differences

    base = [5.0, 7.0, 3.0, 9.0, 4.0, 6.0]
    runs = _runs({0.03: base, 0.1: base})
    moved = [dict(r) for r in runs]
    for i, r in enumerate(moved):
        r["A_D_mm"] += [0.0, 0.5, -1.0, 2.0, 0.0, -0.25][i % 6] if r["setting"] == {
            "control": 0.03} else 0.0
    (row,) = run_differences(runs, moved, {"control": 0.03})
    assert (row["runs"], row["identical"]) == (6, 2)
    assert row["median_abs_diff_mm"] == pytest.approx(0.375)
    assert (row["max_abs_diff_mm"], row["max_target"]) == (pytest.approx(2.0), "t3")
    assert (row["better"], row["worse"], row["ties"]) == (2, 2, 2)  # B - A signed
    assert row["median_diff_mm"] == pytest.approx(0.0) and not row["clear_gain"]
    assert row["sign_test_p"] == pytest.approx(1.0)
    (gain,) = run_differences(runs, [{**r, "A_D_mm": r["A_D_mm"] - 1.0} for r in runs],
                              {"control": 0.03})  # B 1 mm better on all 6: p = 1/32
    assert (gain["better"], gain["sign_test_p"]) == (6, pytest.approx(2 / 64))
    assert gain["clear_gain"] and gain["ci_mm"] == [pytest.approx(-1.0)] * 2
    (whole,) = run_differences(runs, moved)  # both settings: the 0.1 runs are identical
    assert (whole["runs"], whole["identical"]) == (12, 8)
    a = _write_sweep(tmp_path / "a", runs, model="models/m")
    b = _write_sweep(tmp_path / "b", moved, model="models/m", hosts=["x86_64/A/avx512f"])
    assert main(["--between", str(a), str(b), "--baseline", "control=0.03"]) == 0
    out = capsys.readouterr().out
    assert "median 0.38 mm, largest 2.00 mm (t3)" in out and "['x86_64/A/avx512f']" in out
    assert "B better / worse / tied 2/2/2" in out
    c = _write_sweep(tmp_path / "c", moved[:6], model="models/m")  # B as two sweeps
    d = _write_sweep(tmp_path / "d", moved[6:], model="models/m")
    assert main(["--between", str(a), f"{c},{d}"]) == 0
    assert "12 runs in both, 8 identical" in capsys.readouterr().out
    assert main(["--between", str(a), str(b), "--baseline", "control=9"]) == 2
    assert "share no run of setting control=9" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # --sweeps without --out
        main(["--sweeps", str(a)])


def test_between_by_motion_averages_each_motions_scenes(tmp_path, capsys):
    """Scenes of one motion count once: motion m0 (3 scenes) 1 mm better in each, m1 (3
    scenes) 3 mm worse in one and unchanged in two, m2 (its only scene) 0.5 mm better. By
    scene that is 4 better / 1 worse / 2 tied; by motion the means are -1, +1 and -0.5:
    2 better / 1 worse, median -0.5 mm, sign-test p = 1 (exact, 3 motions)."""
    from gran_ddp.tuning_report_cli import main
    from gran_ddp.tuning_stats import run_differences

    names = ["m0", "m0_r1", "m0_r2", "m1", "m1_r1", "m1_r2", "m2"]
    runs = _runs({0.03: [5.0] * 7}, names=names)
    moved = [{**r, "A_D_mm": r["A_D_mm"] + d}
             for r, d in zip(runs, [-1.0, -1.0, -1.0, 3.0, 0.0, 0.0, -0.5])]
    (row,) = run_differences(runs, moved)
    assert (row["better"], row["worse"], row["ties"]) == (4, 1, 2)
    m = row["by_motion"]
    assert m["motions"] == 3 and (m["better"], m["worse"], m["ties"]) == (2, 1, 0)
    assert m["median_diff_mm"] == pytest.approx(-0.5)
    assert m["sign_test_p"] == pytest.approx(1.0) and not m["clear_gain"]
    a = _write_sweep(tmp_path / "a", runs, model="models/m")
    b = _write_sweep(tmp_path / "b", moved, model="models/m")
    assert main(["--between", str(a), str(b)]) == 0
    assert "by motion (B - A averaged over each motion's scenes, 3 motions): B better / " \
           "worse / tied 2/1/0, median -0.50 mm" in capsys.readouterr().out
    # --targets keeps the matching targets only: m1 and its replicates are 1 worse / 2 tied
    assert main(["--between", str(a), str(b), "--targets", "m1*"]) == 0
    out = capsys.readouterr().out
    assert "3 runs in both" in out and "B better / worse / tied 0/1/2" in out
    assert main(["--between", str(a), str(b), "--targets", "m2", "m0"]) == 0
    assert "2 runs in both" in capsys.readouterr().out  # m0 (not its replicates) and m2
    assert main(["--between", str(a), str(b), "--targets", "zz*"]) == 2
    assert "share no run of a target matching ['zz*']" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # --targets needs --between
        main(["--sweeps", str(a), "--out", str(tmp_path / "o"), "--targets", "m1*"])


def test_between_widths_keeps_the_targets_of_those_boxes(tmp_path, capsys):
    """--widths reads each target's box width from the files the sweeps list: B is 1 mm
    worse on the two 0.30 m targets and 1 mm better on the two 0.40 m ones, so the 0.30 m
    runs alone are 0/2/0 better / worse / tied and the 0.40 m ones 2/0/0; a sweep that does
    not list its targets' files is refused, naming the target."""
    from gran_ddp.targets import Target
    from gran_ddp.tuning_report_cli import main

    names = ["t0", "t1", "t2", "t3"]
    files = []
    for name, width in zip(names, [0.30, 0.30, 0.40, 0.40]):
        t = Target(name=name, positions=np.zeros((4, 2)), box_width=width)
        files.append(str(t.save(tmp_path / f"{name}.npz")))
    runs = _runs({0.03: [5.0] * 4}, names=names)
    moved = [{**r, "A_D_mm": r["A_D_mm"] + d} for r, d in zip(runs, [1.0, 1.0, -1.0, -1.0])]
    a = _write_sweep(tmp_path / "a", runs, model="models/m", targets=files)
    b = _write_sweep(tmp_path / "b", moved, model="models/m", targets=files)
    assert main(["--between", str(a), str(b), "--widths", "0.3"]) == 0
    out = capsys.readouterr().out
    assert "2 runs in both" in out and "B better / worse / tied 0/2/0" in out
    assert main(["--between", str(a), str(b), "--widths", "0.40"]) == 0
    assert "B better / worse / tied 2/0/0" in capsys.readouterr().out
    assert main(["--between", str(a), str(b), "--widths", "0.35"]) == 2
    assert "of a target of width [0.35] m" in capsys.readouterr().err
    c = _write_sweep(tmp_path / "c", moved, model="models/m")  # lists no target files
    assert main(["--between", str(a), str(c), "--widths", "0.3"]) == 2
    assert "width of target 't0' is unknown" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # --widths needs --between
        main(["--sweeps", str(a), "--out", str(tmp_path / "o"), "--widths", "0.3"])
