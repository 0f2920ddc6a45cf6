"""Seed-to-seed spread of the column-collapse runout, and convergence on seed means.

A column's particles start on a jittered lattice (`sim.reset(seed)`); the collapse
amplifies that jitter, so one run's runout r is a draw. Issue 9's convergence rule (r changes
by <= 5 % from dx to dx/2) compares two draws unless the seed spread is known. For each
(material, a, L0/dx) this runs `gran_sim.validation.column_collapse(material, a, L0, cells,
seed=s)` for every seed; one JSON line per run, then per case the mean, standard deviation
and standard error of r, and per halving the change of the means with its standard error
(sqrt(se1^2 + se2^2) / mean1, independent seeds).

Usage::

    PYTHONPATH=src/gran_common:src/gran_sim python bench/collapse_seeds.py \\
        --materials ngf --a 1 2 --cells 20 40 --seeds 1 2 3 4 5 \\
        [--json bench/results/collapse_seeds.json]
    python bench/collapse_seeds.py --merge A.json B.json   # changes across runs' files

--merge reads the runs of earlier JSON files (e.g. one file per resolution or per group of
seeds, run in parallel), pools each case's seeds across them and prints the change of the
means per halving for every (material, a, L0), without simulating; files of other overrides
are refused.
"""
from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path

import numpy as np
from json_lines import JsonLines
from sim_overrides import parse_overrides

from gran_common.threads import apply_thread_policy

QUANTILES = (0.9, 0.95, 0.98, 0.99, 0.995)


def summarize(rs: list[float]) -> dict:
    """Mean, sample standard deviation and standard error of runouts (>= 2 values)."""
    if len(rs) < 2:
        raise ValueError(f"need >= 2 runouts for a spread, got {len(rs)}")
    mean = statistics.fmean(rs)
    std = statistics.stdev(rs)
    return {"n": len(rs), "mean": mean, "std": std, "se": std / math.sqrt(len(rs)),
            "min": min(rs), "max": max(rs)}


def change(a: dict, b: dict) -> dict:
    """Change of the mean runout from summary a to summary b [%], with its standard error."""
    return {"change_pct": 100.0 * (b["mean"] - a["mean"]) / a["mean"],
            "se_pct": 100.0 * math.hypot(a["se"], b["se"]) / a["mean"]}


def merge(paths: list[str]) -> list[dict]:
    """Changes of the mean runout between consecutive resolutions of every (material, a, L0)
    over the runs of ``paths`` (collapse_seeds JSON files): the runs of one case and
    resolution are pooled across files (e.g. seeds 1-3 in one, 4-5 in another), their mean
    and standard error taken anew; a run two files hold with the same result counts once.
    ValueError naming the file: a (case, L0/dx, seed) run in two files with different
    results, or files whose overrides / flip_ratio differ (other physics)."""
    runs: dict[tuple, dict[int, dict]] = {}  # (material, a, L0, cells) -> seed -> run line
    setting = None
    for path in paths:
        data = json.loads(Path(path).read_text())
        this = (data.get("overrides") or {}, data.get("flip_ratio"))
        if setting is None:
            setting = (path, this)
        elif this != setting[1]:
            raise ValueError(f"{path}: overrides / flip_ratio {this} differ from {setting[0]}'s "
                             f"{setting[1]}: these runs are not the same physics")
        for line in data["lines"]:
            if "seed" not in line or "r" not in line:
                continue
            key = (line["material"], line["a"], line.get("L0", 0.10), line["cells"])
            seen = runs.setdefault(key, {}).get(line["seed"])
            if seen is not None:
                # the same run twice (the simulator is deterministic): it counts once
                if seen["r"] == line["r"] and seen.get("r_q") == line.get("r_q"):
                    continue
                raise ValueError(f"{path}: {key[:3]} at L0/dx = {key[3]}, seed {line['seed']} "
                                 "is in two files with different results")
            runs[key][line["seed"]] = line
    by_case: dict[tuple, dict[int, list[dict]]] = {}
    for (material, a, L0, cells), seeds in runs.items():
        by_case.setdefault((material, a, L0), {})[cells] = list(seeds.values())
    out = []
    for (material, a, L0), by_cells in sorted(by_case.items()):
        cells = sorted(c for c, rs in by_cells.items() if len(rs) >= 2)
        for c1, c2 in zip(cells, cells[1:]):
            s1 = summarize([r["r"] for r in by_cells[c1]])
            s2 = summarize([r["r"] for r in by_cells[c2]])
            row = {"material": material, "a": a, "L0": L0, "from_cells": c1, "cells": c2,
                   "seeds_from": sorted(r["seed"] for r in by_cells[c1]),
                   "seeds": sorted(r["seed"] for r in by_cells[c2]),
                   "mean_from": s1["mean"], "mean": s2["mean"], **change(s1, s2)}
            qs = sorted(set.intersection(*(set(r.get("r_q", {})) for r in
                                           by_cells[c1] + by_cells[c2])))
            if qs:  # the front at each mass quantile: seed means and their change
                row["quantiles"] = {}
                for q in qs:
                    m1 = statistics.fmean(r["r_q"][q] for r in by_cells[c1])
                    m2 = statistics.fmean(r["r_q"][q] for r in by_cells[c2])
                    row["quantiles"][q] = {"mean_from": m1, "mean": m2,
                                           "change_pct": 100.0 * (m2 / m1 - 1.0)}
            out.append(row)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--materials", nargs="+", default=["ngf"], choices=["ngf", "dp"])
    p.add_argument("--a", nargs="+", type=float, default=[1.0, 2.0])
    p.add_argument("--L0", type=float, default=0.10, help="column width [m]")
    p.add_argument("--cells", nargs="+", type=int, default=[20, 40], help="L0/dx, ascending")
    p.add_argument("--seeds", nargs="+", type=int, default=[1, 2, 3, 4, 5])
    p.add_argument("--json", default="", help="write every line to this JSON file too")
    p.add_argument("--flip-ratio", type=float, default=None,
                   help="solver.flip_ratio of every run (default: the simulator's, 0.99)")
    p.add_argument("--set", nargs="+", default=[], metavar="SECTION.FIELD=VALUE",
                   help="further SimConfig overrides of every run, e.g. scene.wall_friction=0.15")
    p.add_argument("--positions", default="",
                   help="save every run's final positions [n, 2] [m] to DIR/<case>.npz")
    p.add_argument("--merge", nargs="+", metavar="FILE",
                   help="only print the changes across these files' summaries")
    args = p.parse_args(argv)
    if args.merge:
        try:
            for d in merge(args.merge):
                print(json.dumps(d))
        except (OSError, ValueError, KeyError) as err:
            print(f"collapse_seeds: {err}", file=sys.stderr)
            return 2
        return 0
    if len(set(args.seeds)) != len(args.seeds):
        p.error(f"--seeds {args.seeds}: distinct seeds (two or more for a spread)")
    if sorted(args.cells) != args.cells or len(set(args.cells)) != len(args.cells):
        p.error(f"--cells {args.cells}: distinct values in ascending order")
    apply_thread_policy(1)
    from gran_sim.analysis import runout
    from gran_sim.validation import column_collapse

    overrides = parse_overrides(args.set, p.error)
    if args.flip_ratio is not None:
        overrides.setdefault("solver", {})["flip_ratio"] = args.flip_ratio
    out = JsonLines()
    emit = out.emit

    for material in args.materials:
        for a in args.a:
            prev = None
            for cells in args.cells:
                rs = []
                for seed in args.seeds:
                    t0 = time.time()
                    res = column_collapse(material, a, args.L0, cells, seed=seed,
                                          overrides=overrides or None)
                    rs.append(res.r)
                    # the left wall, from r itself (r is the 99.5 % quantile's runout)
                    wall = runout(res.positions, 0.0) - (1.0 + res.r) * args.L0
                    emit({"material": material, "a": a, "L0": args.L0, "cells": cells,
                          "seed": seed, "r": res.r, "h_ratio": res.h_ratio,
                          # the front at other mass quantiles (r uses 0.995)
                          "r_q": {str(q): runout(res.positions, wall, q) / args.L0 - 1.0
                                  for q in QUANTILES},
                          "wall_s": round(time.time() - t0, 1)})
                    if args.positions:
                        Path(args.positions).mkdir(parents=True, exist_ok=True)
                        np.savez_compressed(
                            Path(args.positions) / f"{material}_a{a:g}_c{cells}_s{seed}.npz",
                            positions=res.positions, dx=res.dx, L0=args.L0, a=a)
                if len(rs) < 2:  # one seed: no spread, no summary; the change of its r
                    if prev is not None:
                        emit({"material": material, "a": a, "from_cells": prev[0],
                              "cells": cells, "change_pct": 100.0 * (rs[0] / prev[1] - 1.0)})
                    prev = (cells, rs[0])
                    continue
                s = summarize(rs)
                emit({"material": material, "a": a, "cells": cells, "summary": s})
                if prev is not None:
                    emit({"material": material, "a": a, "from_cells": prev[0],
                          "cells": cells, **change(prev[1], s)})
                prev = (cells, s)
    if args.json:
        out.write(args.json, "collapse_seeds.py", argv, flip_ratio=args.flip_ratio,
                    overrides=overrides)
    return 0


if __name__ == "__main__":
    sys.exit(main())
