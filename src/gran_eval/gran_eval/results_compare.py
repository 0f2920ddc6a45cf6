"""Two results files of `gran_eval results`, side by side: per mode, before -> after.

`compare(before, after)` returns a markdown table with one row per mode present in both:
median and worst A-D, median settled A-D, median A-D / do nothing, median C-D (all mm but
the ratio), and on how many of the shared targets the mode's A-D is lower after (ties
within 0.005 mm count as equal). Targets are matched by name; a target of only one file is
left out and counted in the caption.

Command: `ros2 run gran_eval compare_results --before OLD.json --after NEW.json`
(`git show REV:results/results.json > OLD.json` gives a committed earlier file).
"""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from .results import FORMAT, ResultsError, _load_json, _median

MODE_LABEL = {"open_loop": "open loop", "feedback": "feedback", "mpc": "MPC"}
TIE_MM = 0.005  # [mm] A-D differences below this count as equal (results print 0.01 mm)


class CompareError(ValueError):
    """A results file that cannot be compared (the message names it and why)."""


def _load(path: str | Path) -> dict[str, Any]:
    try:
        doc = _load_json(path, "results file")
    except ResultsError as err:
        raise CompareError(f"{path}: not a readable results JSON ({err})") from err
    fmt = doc.get("format")
    if not str(fmt).startswith(FORMAT.split("/")[0] + "/"):
        raise CompareError(f"{path}: format {fmt!r} is not a gran_eval.results file")
    return doc


def _per_target(doc: dict[str, Any], mode: str, key: str) -> dict[str, float]:
    out = {}
    for t in doc.get("targets", []):
        m = t.get("modes", {}).get(mode)
        if m and m.get("success") and m.get(key) is not None:
            out[t["name"]] = float(m[key])
    return out


def _ratio(doc: dict[str, Any], mode: str) -> dict[str, float]:
    ad = _per_target(doc, mode, "A_D_mm")
    dn = {t["name"]: t.get("do_nothing_mm") for t in doc.get("targets", [])}
    return {k: v / dn[k] for k, v in ad.items() if dn.get(k)}


def _fmt(x: float | None, digits: int = 2) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def _med(d: dict[str, float], names: set[str]) -> float | None:
    return _median([d[n] for n in names if n in d])


def _worst(d: dict[str, float], names: set[str]) -> float | None:
    vals = [d[n] for n in names if n in d]
    return max(vals) if vals else None


def compare(before: dict[str, Any], after: dict[str, Any]) -> str:
    """Markdown table of the modes of both files over their shared targets (see module)."""
    names_b = {t["name"] for t in before.get("targets", [])}
    names_a = {t["name"] for t in after.get("targets", [])}
    shared = names_a & names_b
    if not shared:
        raise CompareError("the two results files share no target")
    modes = [m for m in after.get("modes", []) if m in before.get("modes", [])]
    if not modes:
        raise CompareError(f"no mode in both files: before {before.get('modes')}, after "
                           f"{after.get('modes')}")
    rows = [f"Over the {len(shared)} targets of both files"
            + (f" ({len(names_a ^ names_b)} in only one left out)" if names_a ^ names_b else "")
            + "; mm, before -> after.", "",
            "| mode | median A-D | worst A-D | median settled | median A-D / do nothing | "
            "median C-D | better after on |", "|---|---|---|---|---|---|---|"]
    for mode in modes:
        cells = []
        for key, agg, digits in (("A_D_mm", _med, 2), ("A_D_mm", _worst, 2),
                                 ("A_D_settled_mm", _med, 2), (None, _med, 3),
                                 ("C_D_mm", _med, 2)):
            b = _ratio(before, mode) if key is None else _per_target(before, mode, key)
            a = _ratio(after, mode) if key is None else _per_target(after, mode, key)
            cells.append(f"{_fmt(agg(b, shared), digits)} -> {_fmt(agg(a, shared), digits)}")
        ad_b = _per_target(before, mode, "A_D_mm")
        ad_a = _per_target(after, mode, "A_D_mm")
        both = [n for n in shared if n in ad_a and n in ad_b]
        better = sum(ad_a[n] < ad_b[n] - TIE_MM for n in both)
        cells.append(f"{better}/{len(both)}")
        rows.append(f"| {MODE_LABEL.get(mode, mode)} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--before", required=True, help="earlier results.json")
    ap.add_argument("--after", required=True, help="later results.json")
    args = ap.parse_args(argv)
    try:
        print(compare(_load(args.before), _load(args.after)))
    except CompareError as err:
        raise SystemExit(f"compare_results: {err}") from None


if __name__ == "__main__":
    main()
