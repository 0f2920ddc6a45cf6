"""bench/collapse_seeds.py --merge: seeds of one case pooled across files, the change of the
means per halving with its standard error (known answers on hand-made runs), and refusals
of a seed in two files and of files of other physics."""
from __future__ import annotations

import importlib.util
import json
import math
import sys

import pytest

from rosutil import ROOT


def _module():
    sys.path.insert(0, str(ROOT / "bench"))  # the script imports its bench/ neighbours
    try:
        spec = importlib.util.spec_from_file_location("collapse_seeds",
                                                      ROOT / "bench" / "collapse_seeds.py")
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
    finally:
        sys.path.remove(str(ROOT / "bench"))
    return mod


def _file(path, runs, overrides=None):
    lines = [{"material": "ngf", "a": 1.0, "L0": 0.1, "cells": c, "seed": s, "r": r,
              "r_q": {"0.9": r / 2}} for c, s, r in runs]
    path.write_text(json.dumps({"overrides": overrides or {}, "flip_ratio": None,
                                "lines": lines}))
    return str(path)


def test_merge_pools_seeds_across_files(tmp_path):
    """L0/dx = 40: seeds 1-3 (r = 1.0, 1.1, 1.2) in one file; L0/dx = 80: seeds 1-2 (0.9,
    1.1) in another and 3 (1.0) in a third. Means 1.1 -> 1.0: -9.09 %; standard errors
    0.1 / sqrt 3 each, so the change's is 100 sqrt(2 * 0.01 / 3) / 1.1 = 7.42 %."""
    mod = _module()
    a = _file(tmp_path / "a.json", [(40, 1, 1.0), (40, 2, 1.1), (40, 3, 1.2)])
    b = _file(tmp_path / "b.json", [(80, 1, 0.9), (80, 2, 1.1)])
    c = _file(tmp_path / "c.json", [(80, 3, 1.0)])
    (row,) = mod.merge([a, b, c])
    assert (row["from_cells"], row["cells"]) == (40, 80)
    assert row["seeds_from"] == [1, 2, 3] and row["seeds"] == [1, 2, 3]
    assert row["change_pct"] == pytest.approx(100.0 * (1.0 / 1.1 - 1.0))
    assert row["se_pct"] == pytest.approx(100.0 * math.sqrt(2 * 0.01 / 3) / 1.1)
    assert row["quantiles"]["0.9"]["change_pct"] == pytest.approx(row["change_pct"])


def test_merge_counts_a_repeated_run_once_and_refuses_other_results(tmp_path):
    mod = _module()
    a = _file(tmp_path / "a.json", [(40, 1, 1.0), (40, 2, 1.1)])
    same = _file(tmp_path / "same.json", [(40, 2, 1.1), (80, 1, 1.0), (80, 2, 1.2)])
    (row,) = mod.merge([a, same])  # seed 2 at L0/dx = 40 twice, the same run: counted once
    assert row["seeds_from"] == [1, 2] and row["mean_from"] == pytest.approx(1.05)
    again = _file(tmp_path / "again.json", [(40, 2, 1.3), (80, 1, 1.0)])
    with pytest.raises(ValueError, match="seed 2 is in two files with different results"):
        mod.merge([a, again])
    other = _file(tmp_path / "other.json", [(80, 1, 1.0), (80, 2, 1.0)],
                  overrides={"ngf": {"A": 2.4}})
    with pytest.raises(ValueError, match="not the same physics"):
        mod.merge([a, other])
