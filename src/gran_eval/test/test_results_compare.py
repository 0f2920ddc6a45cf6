"""gran_eval.results_compare on hand-made results files with known answers."""
import json

import pytest

from gran_eval.results_compare import CompareError, _load, compare


def _doc(ad: dict[str, float], cd: float = 1.0, modes=("open_loop", "mpc")) -> dict:
    return {"format": "gran_eval.results/1", "modes": list(modes), "targets": [
        {"name": n, "do_nothing_mm": 10.0, "modes": {m: {
            "success": True, "A_D_mm": v + (1.0 if m == "open_loop" else 0.0),
            "A_D_settled_mm": v + 0.5, "C_D_mm": cd} for m in modes}}
        for n, v in ad.items()]}


def test_known_medians_worst_ratio_and_wins():
    before = _doc({"a": 2.0, "b": 4.0, "c": 6.0, "only_before": 99.0})
    after = _doc({"a": 1.0, "b": 4.001, "c": 8.0, "only_after": 0.0}, cd=2.0)
    table = compare(before, after)
    assert "Over the 3 targets of both files (2 in only one left out)" in table
    mpc = next(r for r in table.splitlines() if r.startswith("| MPC"))
    # medians 4 -> 4.001, worst 6 -> 8, settled 4.5 -> 4.501, ratio 0.4 -> 0.4, C-D 1 -> 2;
    # better after only on "a" (b is a tie within 0.005 mm, c is worse)
    assert mpc == ("| MPC | 4.00 -> 4.00 | 6.00 -> 8.00 | 4.50 -> 4.50 | 0.400 -> 0.400 | "
                   "1.00 -> 2.00 | 1/3 |")
    ol = next(r for r in table.splitlines() if r.startswith("| open loop"))
    assert ol.startswith("| open loop | 5.00 -> 5.00 | 7.00 -> 9.00 |")


def test_failed_runs_are_left_out_of_the_mode():
    before = _doc({"a": 2.0, "b": 4.0})
    after = _doc({"a": 1.0, "b": 3.0})
    after["targets"][1]["modes"]["mpc"]["success"] = False
    mpc = next(r for r in compare(before, after).splitlines() if r.startswith("| MPC"))
    assert mpc.startswith("| MPC | 3.00 -> 1.00 | 4.00 -> 1.00 |") and mpc.endswith("| 1/1 |")


def test_refusals_name_the_problem(tmp_path):
    with pytest.raises(CompareError, match="share no target"):
        compare(_doc({"a": 1.0}), _doc({"b": 1.0}))
    with pytest.raises(CompareError, match="no mode in both files"):
        compare(_doc({"a": 1.0}, modes=("mpc",)), _doc({"a": 1.0}, modes=("feedback",)))
    bad = tmp_path / "x.json"
    bad.write_text(json.dumps({"format": "something/2"}))
    with pytest.raises(CompareError, match="format 'something/2' is not a gran_eval.results"):
        _load(bad)
    bad.write_text("{")
    with pytest.raises(CompareError, match="not a readable results JSON"):
        _load(bad)
