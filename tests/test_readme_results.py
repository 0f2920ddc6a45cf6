"""The README's results block is generated from results/results.json: it must equal
gran_eval.results.readme_block of the committed file (the placeholder while there is none),
and the results file must be one the builder made (its criteria recomputed agree)."""
from __future__ import annotations

import json

from gran_eval.results import FORMAT, criteria, readme_block, readme_section
from rosutil import ROOT

RESULTS = ROOT / "results" / "results.json"
README = ROOT / "README.md"


def test_readme_results_block_matches_results_json():
    doc = json.loads(RESULTS.read_text()) if RESULTS.is_file() else None
    have = readme_section(README.read_text())
    want = readme_block(doc)
    assert have == want, ("README results block and results/results.json disagree: run "
                          "`python scripts/readme_results.py` (numbers are never edited by "
                          "hand)")


def test_results_json_is_consistent():
    if not RESULTS.is_file():
        assert "No results yet" in readme_section(README.read_text())
        return
    doc = json.loads(RESULTS.read_text())
    assert doc["format"] == FORMAT
    assert doc["criteria"] == criteria(doc), "criteria in results.json were not recomputed"
    assert {t["name"] for t in doc["targets"]}, "results.json holds no targets"
