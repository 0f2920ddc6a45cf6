"""The results builder on synthetic suite results with known answers: best mode, medians and
worst, ratios to do nothing, every must-show criterion passing and failing where it should,
failed and missing runs, the README block spliced and compared, the CLI's files."""
from __future__ import annotations

import copy
import json

import pytest

from gran_eval.results import (
    README_BEGIN,
    README_END,
    ResultsError,
    build_results,
    main,
    readme_block,
    readme_section,
    splice_readme,
)

# A-D [m] per target and mode; do nothing [m] per target
AD = {"t1": {"open_loop": 0.004, "feedback": 0.003, "mpc": 0.002},
      "t2": {"open_loop": 0.006, "feedback": 0.005, "mpc": 0.0025},
      "t3": {"open_loop": 0.010, "feedback": 0.009, "mpc": 0.0044}}
DN = {"t1": 0.020, "t2": 0.030, "t3": 0.040}


def settled(ad: float, speed: float = 0.01, xmax: float = 0.6, umax: float = 7.9) -> dict:
    return {"A_D_final": {"rmse": ad}, "A_D_settled": {"rmse": ad * 1.1},
            "brake_frames": 1, "resim": {"max_dev_final": 0.0, "verified": True},
            "box": {"final_speed": speed, "max_abs_offset": xmax - 0.5, "min_x": 0.45,
                    "max_x": xmax, "max_abs_u": umax}}


def make_suite(ad=AD) -> dict:
    cases = []
    for t, modes in ad.items():
        for mode, v in modes.items():
            cases.append({"case": f"{t}__{mode}", "target": f"/x/eval/{t}.npz", "mode": mode,
                          "success": True, "run_dir": f"/x/runs/{t}__{mode}",
                          "metrics": {"A_D": {"rmse": v}, "B_C": {"rmse": v / 2},
                                      "C_D": {"rmse": v / 3}},
                          "settled": settled(v)})
    return {"model": "/m/reference", "engine": "local", "cases": cases, "num_cases": len(cases)}


def make_baselines(dn=DN) -> dict:
    return {"format": "gran_eval.target_baselines/1", "tolerance_m": 1e-4, "targets": {
        t: {"split": "eval", "family": "push", "width": 0.4, "do_nothing": {"rmse": v},
            "A_B": {"rmse": 0.002}, "own_motion": {"rmse": 0.0, "max_dev": 0.0},
            "reachable": True} for t, v in dn.items()}}


def crit(doc: dict) -> dict[str, bool]:
    return {c["name"].split(" (")[0]: c["pass"] for c in doc["criteria"]}


def test_known_answers_and_all_criteria_pass():
    doc = build_results(make_suite(), make_baselines(), timings={"dataset": 10, "suite": 20})
    assert doc["best_mode"] == "mpc" and doc["modes"] == ["open_loop", "feedback", "mpc"]
    s = doc["summary"]["mpc"]
    assert s["median_A_D_mm"] == pytest.approx(2.5) and s["worst_A_D_mm"] == pytest.approx(4.4)
    assert s["median_ratio"] == pytest.approx(0.1)  # ratios 0.1, 0.0833, 0.11
    assert s["worst_ratio"] == pytest.approx(0.11)
    assert s["median_settled_mm"] == pytest.approx(2.75)
    assert doc["summary"]["open_loop"]["median_C_D_mm"] == pytest.approx(2.0)
    t1 = doc["targets"][0]
    assert t1["name"] == "t1" and t1["do_nothing_mm"] == 20.0 and t1["A_B_mm"] == 2.0
    assert t1["best"]["ratio"] == pytest.approx(0.1) and t1["best"]["max_abs_u"] == 7.9
    assert all(c["pass"] for c in doc["criteria"]), doc["criteria"]
    assert len(doc["criteria"]) == 12  # no model evaluation given


def test_each_criterion_fails_where_it_should():
    ad = copy.deepcopy(AD)
    ad["t3"]["mpc"] = 0.0065  # worst > 6 mm, ratio 0.1625 <= 0.25
    c = crit(build_results(make_suite(ad), make_baselines()))
    assert not c["worst A-D <= 6 mm in the best mode"]
    assert c["median A-D <= 3 mm in the best mode"]
    dn = dict(DN, t2=0.008)  # 2.5 mm / 8 mm = 0.31 > 0.25
    doc = build_results(make_suite(), make_baselines(dn))
    assert not crit(doc)["A-D <= 0.25 x do nothing on every target"]
    every = next(x for x in doc["criteria"] if x["name"].startswith("A-D <= 0.25"))
    assert every["value"].endswith("bound below the A-B floor on none")  # 2 mm floor
    dn = dict(DN, t2=0.006)  # 0.25 x 6 mm = 1.5 mm < the 2 mm floor: unreachable
    every = next(x for x in build_results(make_suite(), make_baselines(dn))["criteria"]
                 if x["name"].startswith("A-D <= 0.25"))
    assert every["value"].endswith("bound below the A-B floor on 1 (t2)"), every["value"]
    ad = copy.deepcopy(AD)
    ad["t1"]["feedback"] = 0.0041  # worse than open loop on 1 of 3 targets
    c = crit(build_results(make_suite(ad), make_baselines()))
    assert not c["feedback no worse than open loop on >= 90% of targets"]
    assert c["MPC no worse than open loop on >= 90% of targets"]
    suite = make_suite()
    suite["cases"][0]["settled"]["box"]["final_speed"] = 0.021
    suite["cases"][1]["settled"]["box"]["max_x"] = 0.81
    suite["cases"][2]["settled"]["box"]["max_abs_u"] = 8.001
    suite["cases"][3]["settled"]["resim"]["verified"] = False
    c = crit(build_results(suite, make_baselines()))
    assert not c["final box speed <= 0.02 m/s in every run"]
    assert not c["box inside the workspace [0.2, 0.8] m in every run"]
    assert not c["|u| <= u_max = 8 m/s^2 in every run"]
    assert not c["re-simulated terminal cloud equals the bag's in every run"]
    base = make_baselines()
    base["targets"]["t2"]["own_motion"]["max_dev"] = 2e-4
    assert not crit(build_results(make_suite(), base))[
        "every target's own motion re-simulated lands within 0.1 mm"]
    ev = {"models": {"gnn": {"rollout": {"aggregate": {"full_rmse_mean": {"mean": 0.006}}}},
                     "linear": {"rollout": {"aggregate": {"full_rmse_mean": {"mean": 0.013}}}}}}
    doc = build_results(make_suite(), make_baselines(), model_eval=ev)
    assert doc["model_eval"]["linear_over_gnn"] == pytest.approx(13 / 6)
    assert crit(doc)["model: held-out rollout error >= 2x lower than the linear baseline"]
    ev["models"]["gnn"]["rollout"]["aggregate"]["full_rmse_mean"]["mean"] = 0.007
    assert not crit(build_results(make_suite(), make_baselines(), model_eval=ev))[
        "model: held-out rollout error >= 2x lower than the linear baseline"]


def test_failed_and_missing_runs_and_tuning_targets():
    suite = make_suite()
    bad = suite["cases"][8]  # t3 mpc
    bad.update(success=False, failure="planner exited")
    bad.pop("metrics")
    bad.pop("settled")
    doc = build_results(suite, make_baselines())
    assert doc["best_mode"] == "feedback"  # mpc did not complete every target
    c = crit(doc)
    assert not c["every run succeeded"] and not c["final box speed <= 0.02 m/s in every run"]
    assert not c["MPC no worse than open loop on >= 90% of targets"]
    block = readme_block(doc)
    assert "FAIL" in block and "planner exited" not in block  # failures are in RESULTS.md
    base = make_baselines()
    base["targets"]["t3"]["split"] = "tuning"
    suite = make_suite()
    suite["cases"][8]["metrics"]["A_D"]["rmse"] = 0.5  # tuning: outside the criteria
    doc = build_results(suite, base)
    assert doc["summary"]["mpc"]["targets"] == 2 and all(x["pass"] for x in doc["criteria"])
    assert "t3 (tuning)" in readme_block(doc)
    with pytest.raises(ResultsError, match=r"no entry for target\(s\) \['t3'\]"):
        build_results(make_suite(), make_baselines({"t1": 0.02, "t2": 0.03}))
    with pytest.raises(ResultsError, match="no 'cases'"):
        build_results({"cases": []}, make_baselines())


def test_readme_splice_roundtrip_and_disagreement():
    doc = build_results(make_suite(), make_baselines())
    readme = f"# X\n\n## Results\n\n{README_BEGIN}\nold\n{README_END}\n\nafter\n"
    new = splice_readme(readme, doc)
    assert readme_section(new) == readme_block(doc)
    assert new.endswith("\n\nafter\n") and new.startswith("# X\n\n## Results\n\n")
    assert "| t2 | 30.00 | 2.00 | 0.0000 | 6.00 | 5.00 | 2.50 | 2.75 | 0.083 |" in new
    edited = new.replace("| 6.00 |", "| 5.99 |")
    assert readme_section(edited) != readme_block(doc)
    assert splice_readme(new, doc) == new  # idempotent
    with pytest.raises(ResultsError, match="exactly one"):
        splice_readme("# no markers\n", doc)
    assert "No results yet" in readme_block(None)


def test_cli_writes_json_markdown_and_figures(tmp_path):
    (tmp_path / "s").mkdir()
    (tmp_path / "s" / "suite_results.json").write_text(json.dumps(make_suite()))
    (tmp_path / "b.json").write_text(json.dumps(make_baselines()))
    (tmp_path / "t.json").write_text(json.dumps({"dataset": 12.5, "suite": 30}))
    out = tmp_path / "results"
    assert main(["--suite", str(tmp_path / "s"), "--baselines", str(tmp_path / "b.json"),
                 "--timings", str(tmp_path / "t.json"), "--out", str(out)]) == 0
    doc = json.loads((out / "results.json").read_text())
    assert doc["best_mode"] == "mpc" and doc["timings"] == {"dataset": 12.5, "suite": 30}
    md = (out / "RESULTS.md").read_text()
    assert "**PASS** median A-D <= 3 mm" in md and "| dataset | 12 |" in md
    for png in ("ad_per_target.png", "settled.png"):
        assert (out / png).read_bytes()[:4] == b"\x89PNG"
    assert main(["--suite", str(tmp_path / "s"), "--baselines", str(tmp_path / "t.json"),
                 "--out", str(out)]) == 2


def test_model_on_own_motion_column():
    own = {"format": "gran_ddp.own_motion/1", "model": "abc", "targets": {
        "t1": {"model_vs_target": 0.004}, "t2": {"model_vs_target": 0.008},
        "t3": {"model_vs_target": 0.012}}}
    doc = build_results(make_suite(), make_baselines(), model_own_motion=own)
    assert [t["model_own_motion_mm"] for t in doc["targets"]] == [4.0, 8.0, 12.0]
    assert doc["model_own_motion"] == {"model": "abc", "median_mm": pytest.approx(8.0)}
    md = readme_block(doc)
    assert "model on own motion" in md and "| t3 | 40.00 | 2.00 | 0.0000 | 12.00 |" in md, md
    plain = build_results(make_suite(), make_baselines())
    assert plain["model_own_motion"] is None
    assert "model on own motion" not in readme_block(plain)
    partial = copy.deepcopy(own)
    del partial["targets"]["t2"]
    doc = build_results(make_suite(), make_baselines(), model_own_motion=partial)
    assert doc["targets"][1]["model_own_motion_mm"] is None
    assert doc["model_own_motion"]["median_mm"] == pytest.approx(8.0)  # of 4 and 12
    with pytest.raises(ResultsError, match="own motion"):
        build_results(make_suite(), make_baselines(), model_own_motion={"targets": []})
