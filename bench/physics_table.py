"""The README physics table, generated from the JSON files of bench/validate_sim.py.

Each row states the default simulator's result, the earlier simulator's (--before, e.g.
pure APIC) in brackets after it, and what the tests require; numbers are rounded as the
README prints them. Out-of-band values are marked bold.

Usage: PYTHONPATH=src/gran_common:src/gran_sim python bench/physics_table.py
       --json bench/results/validate_sim.json [--json more.json ...]
       [--before bench/results/validate_sim_apic.json ...] [--label-before APIC]
Several --json (or --before) files are merged, e.g. the per-material runs of
validate_sim.py --materials ngf / dp. The convergence rows are the consecutive resolutions
of the series (20 -> 40, 40 -> 80).
"""
from __future__ import annotations

import argparse
import json
import math

from gran_sim.validation import collapse_band, slope_band


def _bold(text: str, out: bool) -> str:
    return f"**{text}**" if out else text


def _collapse(doc: dict, m: str, a: float, L0: float) -> dict | None:
    for r in doc.get("collapse", []):
        if r["material"] == m and r["a"] == a and abs(r["L0"] - L0) < 1e-9:
            return r
    return None


def merge(docs: list[dict]) -> dict:
    """One document of several validate_sim.py JSON files (their case lists joined)."""
    lists = ("layer", "collapse", "convergence")
    out: dict = {key: [] for key in lists}
    for d in docs:
        for key, val in d.items():
            if key in lists:
                out[key] += val
            else:
                out.setdefault(key, val)
    return out


def levels(doc: dict) -> list[int]:
    """Resolutions L0/dx of the convergence series in doc, ascending."""
    return sorted({int(r["cells"]) for r in doc.get("convergence", [])})


def _conv(doc: dict, m: str, a: float, c0: int, c1: int) -> tuple[float, float] | None:
    rs = {r["cells"]: r["r"] for r in doc.get("convergence", [])
          if r["material"] == m and r["a"] == a}
    return (rs[c0], rs[c1]) if c0 in rs and c1 in rs else None


def _per_size(doc: dict, m: str, a: float, cell) -> str:
    """cell(row) of the L0 = 0.06 and 0.10 m collapses at aspect ratio a, "-" if missing."""
    rows = (_collapse(doc, m, a, L0) for L0 in (0.06, 0.10))
    return " / ".join("-" if r is None else cell(r) for r in rows)


def runout_cell(doc: dict, m: str, a: float) -> str:
    return _per_size(doc, m, a, lambda r: _bold(f"{r['r']:.2f}",
                                               not r["lube"] <= r["r"] <= r["mu_i"]))


def h_cell(doc: dict, m: str, a: float) -> str:
    def cell(r: dict) -> str:
        dev = r["h_ratio"] / r["a^-0.6"] - 1.0
        return _bold(f"{r['h_ratio']:.3f} ({100 * dev:+.1f} %)", abs(dev) > 0.2)
    return _per_size(doc, m, a, cell)


def slope_cell(doc: dict, m: str, L0: float) -> str:
    vals = []
    for a in (0.5, 1.0, 2.0, 4.0):
        r = _collapse(doc, m, a, L0)
        if r is None:
            vals.append("-")
            continue
        lo, hi = slope_band(m, a)
        vals.append(_bold(f"{r['slope_deg']:.1f}", not lo <= r["slope_deg"] <= hi))
    return " / ".join(vals)


def conv_cell(doc: dict, m: str, a: float, c0: int = 20, c1: int = 40) -> str:
    c = _conv(doc, m, a, c0, c1)
    if c is None:
        return "-"
    ch = c[1] / c[0] - 1.0
    return _bold(f"{c[0]:.3f} -> {c[1]:.3f} ({100 * ch:+.1f} %)", abs(ch) > 0.05)


def _layer(doc: dict, m: str) -> dict | None:
    return next((r for r in doc.get("layer", []) if r["material"] == m), None)


def layer_cell(doc: dict, m: str) -> str:
    r = _layer(doc, m)
    if r is None:
        return "-"
    return (f"rest from {r['rest_time_s']:.2f} s, {r['max_speed_after_1s_mm_s']:.2f} "
            f"mm/s after 1 s, oscillation {r['surface_osc_mm']:.4f} mm")


def volume_cell(doc: dict, m: str) -> str:
    r = _layer(doc, m)
    if r is None:
        return "-"
    je = r.get("j_over_je")
    extra = f", J/J_e {je:.1e}" if je is not None and not math.isnan(je) else ""
    return f"J {r['j_error']:.1e}{extra}"


def table(doc: dict, before: dict | None = None, label: str = "before") -> str:
    """Markdown table: one row per check, the default's result first, then --before's."""
    def both(fn, *args) -> str:
        now = fn(doc, *args)
        then = None if before is None else fn(before, *args)
        # a check --before does not hold ("-", "- / -", ...) gets no brackets
        missing = then is None or set(then.replace("/", " ").split()) == {"-"}
        return now if missing else f"{now} [{label}: {then}]"

    cells = sorted({int(r.get("cells", 20)) for r in doc.get("collapse", [])})
    at = f", L0/dx = {'/'.join(map(str, cells))}" if cells else ""
    rows = ["| check | NGF | DP | required |", "|---|---|---|---|"]
    rows.append(f"| wide settled layer, 0.45 m x 0.10 m (geostatic start) | "
                f"{both(layer_cell, 'ngf')} | {both(layer_cell, 'dp')} | "
                f"< 1 mm/s within 1 s; < 0.1 mm after 0.5 s |")
    rows.append(f"| volume: tracked J vs occupied volume (same layer); NGF J/J_e | "
                f"{both(volume_cell, 'ngf')} | {both(volume_cell, 'dp')} | 5e-3; 1e-3 |")
    for a in (0.5, 1.0, 2.0, 4.0):
        lo, hi = collapse_band(a)
        rows.append(f"| runout r, a = {a:g}, L0 = 0.06 / 0.10 m{at} | "
                    f"{both(runout_cell, 'ngf', a)} | {both(runout_cell, 'dp', a)} | "
                    f"[{lo:.2f}, {hi:.2f}] |")
    for a in (2.0, 4.0):
        rows.append(f"| H_inf/H0, a = {a:g} (a^-0.6 = {a ** -0.6:.3f}), L0 = 0.06 / 0.10 m{at} | "
                    f"{both(h_cell, 'ngf', a)} | {both(h_cell, 'dp', a)} | within 20 % |")
    for L0 in (0.06, 0.10):
        rows.append(f"| deposit slope [deg], a = 0.5 / 1 / 2 / 4, L0 = {L0:.2f} m{at} | "
                    f"{both(slope_cell, 'ngf', L0)} | {both(slope_cell, 'dp', L0)} | "
                    "a <= 1: [theta_flow - 10, theta + 2]; a >= 2: [arctan(0.8 a^0.4 / "
                    "(1 + r_mu(I))), theta + 2] |")
    lv = levels(doc)
    for c0, c1 in zip(lv[:-1], lv[1:]):
        for a in (1.0, 2.0):
            rows.append(f"| convergence L0/dx = {c0} -> {c1}, a = {a:g}, L0 = 0.10 m | "
                        f"{both(conv_cell, 'ngf', a, c0, c1)} | "
                        f"{both(conv_cell, 'dp', a, c0, c1)} | <= 5 % |")
    return "\n".join(rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", required=True, action="append",
                    help="validate_sim.py JSON (repeat to merge)")
    ap.add_argument("--before", action="append", default=[],
                    help="validate_sim.py JSON to compare with (repeat to merge)")
    ap.add_argument("--label-before", default="APIC")
    args = ap.parse_args()
    def load(paths: list[str]) -> dict:
        docs = []
        for path in paths:
            with open(path) as f:
                docs.append(json.load(f))
        return merge(docs)

    doc = load(args.json)
    before = load(args.before) if args.before else None
    print(table(doc, before, args.label_before))


if __name__ == "__main__":
    main()
