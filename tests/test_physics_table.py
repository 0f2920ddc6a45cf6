"""The README physics table is generated from the committed validation results
(bench/physics_table.py over the bench/results/validate_sim*.json files):
it fails when the README and the JSON files disagree, and the generator marks exactly the
out-of-band values (known answers on a hand-made row)."""
from __future__ import annotations

import importlib.util
import json

from rosutil import ROOT


def _module():
    spec = importlib.util.spec_from_file_location("physics_table",
                                                  ROOT / "bench" / "physics_table.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _load(mod, *names):
    res = ROOT / "bench" / "results"
    return mod.merge([json.loads((res / n).read_text()) for n in names])


def test_readme_physics_table_matches_the_committed_results():
    """The default's table at L0/dx = 20, NGF with A = 0.48 (the default before) in
    brackets."""
    mod = _module()
    doc = _load(mod, "validate_sim_exact20_ngf.json", "validate_sim_exact20_dp.json")
    before = _load(mod, "validate_sim_exact20_ngf_A048.json")
    table = mod.table(doc, before, "A = 0.48")
    assert table in (ROOT / "README.md").read_text(), (
        "README physics table differs from `python bench/physics_table.py --json "
        "bench/results/validate_sim_exact20_ngf.json --json bench/results/validate_sim_exact20"
        "_dp.json --before bench/results/validate_sim_exact20_ngf_A048.json --label-before "
        "'A = 0.48'`")
    assert doc["svd"] == before["svd"] == "exact"
    assert doc["flip_ratio"] == before["flip_ratio"] == 0.99
    assert {r["cells"] for r in doc["collapse"]} == {20}
    assert {r["material"] for r in before["collapse"]} == {"ngf"}


def test_readme_40_cell_table_matches_the_committed_results():
    mod = _module()
    doc = _load(mod, "validate_sim_exact_ngf.json", "validate_sim_exact_dp.json")
    before = _load(mod, "validate_sim_exact_ngf_A048.json")
    table = mod.table(doc, before, "A = 0.48")
    assert table in (ROOT / "README.md").read_text(), (
        "README L0/dx = 40 physics table differs from `python bench/physics_table.py --json "
        "bench/results/validate_sim_exact_ngf.json --json bench/results/validate_sim_exact_dp"
        ".json --before bench/results/validate_sim_exact_ngf_A048.json --label-before "
        "'A = 0.48'`")
    assert doc["svd"] == before["svd"] == "exact"
    assert {r["cells"] for r in doc["collapse"]} == {40}
    assert {r["cells"] for r in before["collapse"]} == {40}


def test_default_results_are_of_the_default_nonlocal_amplitude():
    """The files the tables call the default's hold NGF runs with the default A (run on the
    default, or with --set ngf.A equal to it), the bracketed ones A = 0.48."""
    from gran_sim.config import NGFMaterial
    res = ROOT / "bench" / "results"
    for name in ("validate_sim_exact20_ngf.json", "validate_sim_exact_ngf.json"):
        doc = json.loads((res / name).read_text())
        A = doc.get("overrides", {}).get("ngf", {}).get("A", NGFMaterial().A)
        assert A == NGFMaterial().A, f"{name}: A = {A}, default {NGFMaterial().A}"
    for name in ("validate_sim_exact20_ngf_A048.json", "validate_sim_exact_ngf_A048.json"):
        doc = json.loads((res / name).read_text())
        assert "ngf" not in doc.get("overrides", {}), f"{name}: {doc.get('overrides')}"


def test_out_of_band_values_are_bold():
    mod = _module()
    row = {"material": "ngf", "L0": 0.06, "lube": 1.2, "mu_i": 2.2, "h_ratio": 1.0,
           "a^-0.6": 1.0, "slope_deg": 20.0}
    doc = {"collapse": [{**row, "a": 1.0, "r": 1.19}, {**row, "a": 1.0, "L0": 0.10, "r": 1.5}],
           "convergence": [{"material": "dp", "a": 2.0, "cells": 20, "r": 4.0},
                           {"material": "dp", "a": 2.0, "cells": 40, "r": 4.3}]}
    assert mod.runout_cell(doc, "ngf", 1.0) == "**1.19** / 1.50"
    assert mod.conv_cell(doc, "dp", 2.0) == "**4.000 -> 4.300 (+7.5 %)**"
    # NGF theta = arctan(0.7) = 35.0 deg: a = 1 accepts [25.0, 37.0] deg
    assert mod.slope_cell(doc, "ngf", 0.06).startswith("- / **20.0** / -")
    # DP: theta = phi = 35 deg, theta_flow = arctan(sin 35 deg) = 29.8 deg: a = 1 accepts
    # [19.8, 37.0] deg
    dp = [{**row, "material": "dp", "a": 1.0, "slope_deg": s, "L0": L0}
          for s, L0 in ((20.0, 0.06), (19.5, 0.10))]
    doc_dp = {"collapse": dp}
    assert mod.slope_cell(doc_dp, "dp", 0.06) == "- / 20.0 / - / -"
    assert mod.slope_cell(doc_dp, "dp", 0.10) == "- / **19.5** / - / -"


def test_merged_files_and_convergence_series():
    """Per-material JSON files merge into one table; a series 20 / 40 / 80 gives the rows
    20 -> 40 and 40 -> 80."""
    mod = _module()
    conv = [{"material": m, "a": a, "cells": c, "r": r}
            for m in ("ngf", "dp") for a in (1.0, 2.0)
            for c, r in ((20, 1.0), (40, 1.02), (80, 1.10))]
    ngf = {"convergence": [c for c in conv if c["material"] == "ngf"], "svd": "exact"}
    dp = {"convergence": [c for c in conv if c["material"] == "dp"], "svd": "exact"}
    doc = mod.merge([ngf, dp])
    assert mod.levels(doc) == [20, 40, 80] and doc["svd"] == "exact"
    table = mod.table(doc)
    row = "| convergence L0/dx = 20 -> 40, a = 1, L0 = 0.10 m | 1.000 -> 1.020 (+2.0 %) |"
    assert row in table
    assert "**1.020 -> 1.100 (+7.8 %)**" in table
