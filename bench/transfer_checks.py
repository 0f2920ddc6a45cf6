"""The runout figures of test_physics.py's transfer tests, on the default simulator.

For each material, the a = 1 column collapse (L0 = 0.10 m) at L0/dx = 20 with the automatic
substep and with twice the substeps (test_runout_independent_of_substep), and with pure APIC
(solver.flip_ratio = 0) at L0/dx = 20 and 40 (test_apic_runout_unconverged).

Usage: PYTHONPATH=src/gran_common:src/gran_sim python bench/transfer_checks.py
       [--json bench/results/transfer_checks.json]
"""
from __future__ import annotations

import argparse
import json
import time

from gran_sim.validation import column_collapse
from gran_sim.version import host_signature, simulator_version

APIC = {"solver": {"flip_ratio": 0.0}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", default=None, help="write the figures here")
    args = ap.parse_args()
    out: dict = {"sim_version": simulator_version(), "host": host_signature(),
                 "substeps": {}, "apic": {}}
    for m in ("ngf", "dp"):
        t0 = time.perf_counter()
        auto = column_collapse(m, 1.0, 0.10, 20)
        twice = column_collapse(m, 1.0, 0.10, 20,
                                overrides={"solver": {"substeps": 2 * auto.substeps}})
        out["substeps"][m] = {"r": [auto.r, twice.r], "substeps": [auto.substeps,
                                                                    twice.substeps]}
        print(f"{m}: r(a = 1, L0/20) = {auto.r:.4f} at {auto.substeps} substeps, "
              f"{twice.r:.4f} at {twice.substeps} ({twice.r / auto.r - 1:+.2%}; "
              f"{time.perf_counter() - t0:.0f} s)", flush=True)
    for m in ("ngf", "dp"):
        t0 = time.perf_counter()
        r1 = column_collapse(m, 1.0, 0.10, 20, overrides=APIC).r
        r2 = column_collapse(m, 1.0, 0.10, 40, overrides=APIC).r
        out["apic"][m] = {"r": [r1, r2], "cells": [20, 40]}
        print(f"{m} APIC: r(L0/20) = {r1:.3f}, r(L0/40) = {r2:.3f} ({r2 / r1 - 1:+.1%}; "
              f"{time.perf_counter() - t0:.0f} s)", flush=True)
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(out, fh, indent=1)


if __name__ == "__main__":
    main()
