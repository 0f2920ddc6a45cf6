"""Runout convergence L0/dx = 20 -> 40 (L0 = 0.10 m) at one FLIP blend, NGF and DP, a = 2, 1.

Issue 9 asks for <= 5 % change of the column-collapse runout per halving of dx at a = 1 and
2. With pure APIC (flip_ratio 0, the default) a = 1 changes by +18-22 %; the FLIP blend
(`solver.flip_ratio`) fixes a = 1 but not NGF at a = 2. This probes one blend: every case is
`gran_sim.validation.column_collapse(material, a, 0.10, cells, overrides={"solver":
{"flip_ratio": FLIP}})`, one JSON line per run, then one per (material, a) with the change in
per cent. About 15 min on one core.

Usage::

    PYTHONPATH=src/gran_common:src/gran_sim python bench/flip_convergence.py 0.95
"""
from __future__ import annotations

import argparse
import json
import time

from gran_common.threads import apply_thread_policy


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("flip_ratio", type=float, help="solver.flip_ratio in [0, 1]")
    args = p.parse_args(argv)
    apply_thread_policy(1)
    from gran_sim.validation import column_collapse

    for material in ("ngf", "dp"):
        for a in (2.0, 1.0):
            r = {}
            for cells in (20, 40):
                t0 = time.time()
                res = column_collapse(material, a, 0.10, cells,
                                      overrides={"solver": {"flip_ratio": args.flip_ratio}})
                r[cells] = res.r
                print(json.dumps({"flip": args.flip_ratio, "material": material, "a": a,
                                  "cells": cells, "r": res.r, "h_ratio": res.h_ratio,
                                  "slope_deg": res.slope_deg, "wall_s": time.time() - t0}),
                      flush=True)
            print(json.dumps({"flip": args.flip_ratio, "material": material, "a": a,
                              "change_pct": 100.0 * (r[40] - r[20]) / r[20]}), flush=True)


if __name__ == "__main__":
    main()
