"""Column-collapse runout against the substep at a fixed cell: is a runout's change under
refinement spatial, or does it come from the time step that the CFL ties to dx?

Issue 9 asks the runout to change by <= 5 % per halving of dx. Every halving also halves the
substep (dt = cfl dx / (c_p + margin)), so a change can come from either. This bench keeps
dx (L0 / cells) and shrinks dt alone, through `solver.cfl` (0.4 is the default; 0.2 doubles
the substeps per frame), optionally with another FLIP blend (`solver.flip_ratio`: every
substep's transfer keeps 1 - flip of the APIC velocity, so the blend's dissipation per second
grows with the substep count; 1 - (1 - 0.99) cfl / 0.4 keeps it per second as at cfl 0.4).
Each case is `gran_sim.validation.column_collapse(material, a, L0, cells, overrides={"solver":
{"cfl": CFL, "flip_ratio": FLIP}})`; one JSON line per case (r, H_inf/H0, substeps, wall
time), then one line per (material, a, cells, flip) with the change of r from the first cfl.

Usage::

    PYTHONPATH=src/gran_common:src/gran_sim python bench/timestep_dependence.py \\
        --materials ngf dp --a 1 --cells 20 40 --cfl 0.4 0.2 [--flip 0.99 keep] \\
        [--json bench/results/timestep_dependence.json]

--flip takes blends or ``keep`` (the blend scaled so that its dissipation per second is the
default's at cfl 0.4).
"""
from __future__ import annotations

import argparse
import sys
import time

from json_lines import JsonLines

from gran_common.threads import apply_thread_policy

DEFAULT_CFL = 0.4
DEFAULT_FLIP = 0.99


def flip_for(flip: str, cfl: float) -> float:
    """The FLIP blend of a case: a number, or ``keep`` (1 - (1 - 0.99) cfl / 0.4)."""
    if flip == "keep":
        return 1.0 - (1.0 - DEFAULT_FLIP) * cfl / DEFAULT_CFL
    value = float(flip)
    if not 0.0 <= value <= 1.0:
        raise ValueError(f"--flip {flip!r}: a blend in [0, 1] or 'keep'")
    return value


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--materials", nargs="+", default=["ngf"], choices=["ngf", "dp"])
    p.add_argument("--a", nargs="+", type=float, default=[1.0], help="aspect ratios H0/L0")
    p.add_argument("--L0", type=float, default=0.10, help="column width [m]")
    p.add_argument("--cells", nargs="+", type=int, default=[20], help="L0/dx")
    p.add_argument("--cfl", nargs="+", type=float, default=[0.4, 0.2],
                   help="solver.cfl values; the first is the reference of the change")
    p.add_argument("--flip", nargs="+", default=[str(DEFAULT_FLIP)],
                   help="solver.flip_ratio values, or 'keep'")
    p.add_argument("--json", default="", help="write every line to this JSON file too")
    args = p.parse_args(argv)
    try:
        for f in args.flip:
            flip_for(f, DEFAULT_CFL)
    except ValueError as err:
        p.error(str(err))
    bad = [c for c in args.cfl if not 0.0 < c <= DEFAULT_CFL]
    if bad:
        p.error(f"--cfl {bad}: values in (0, {DEFAULT_CFL}] (above the default the elastic "
                "CFL limit refuses the substep)")
    apply_thread_policy(1)
    from gran_sim.validation import column_collapse

    out = JsonLines()
    emit = out.emit

    for material in args.materials:
        for a in args.a:
            for cells in args.cells:
                for flip in args.flip:
                    r0 = None
                    for cfl in args.cfl:
                        fr = flip_for(flip, cfl)
                        t0 = time.time()
                        res = column_collapse(material, a, args.L0, cells, overrides={
                            "solver": {"cfl": cfl, "flip_ratio": fr}})
                        emit({"material": material, "a": a, "L0": args.L0, "cells": cells,
                              "cfl": cfl, "flip": fr, "flip_arg": flip,
                              "substeps": res.substeps, "r": res.r,
                              "h_ratio": res.h_ratio, "rest_time_s": res.rest_time,
                              "wall_s": round(time.time() - t0, 1)})
                        if r0 is None:
                            r0 = res.r
                        else:
                            emit({"material": material, "a": a, "cells": cells,
                                  "flip_arg": flip, "cfl": cfl, "from_cfl": args.cfl[0],
                                  "change_pct": 100.0 * (res.r - r0) / r0})
    if args.json:
        out.write(args.json, "timestep_dependence.py", argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
