"""NGF column-collapse runout under refinement with and without the nonlocal term.

NGF's fluidity obeys t0 dg/dt = A^2 d^2 lap(g) - (mu_s - mu) g - b sqrt(rho_s d^2 / p) mu g^2
(gran_sim.materials.ngf_update). On the grid the nonlocal term weighs (A d / dx)^2 against
the local ones: with Haeri's A d = 0.144 mm that is 3.3e-3 at dx = 2.5 mm (L0/dx = 40,
L0 = 0.10 m) and 1.3e-2 at dx = 1.25 mm (L0/dx = 80), and the cooperativity length
xi = A d / sqrt(|mu - mu_s|) grows without bound where mu nears mu_s (the edge of the static
zone). If the runout's change from L0/dx = 40 to 80 comes from the nonlocal term starting to
be resolved, the local model (A = 0, mu(I) with the same fluidity relaxation) converges where
the nonlocal one does not. Each case is `gran_sim.validation.column_collapse("ngf", a, L0,
cells, overrides={"ngf": {"A": A}})`; one JSON line per case, then one per (a, A) with the
change per halving.

Usage::

    PYTHONPATH=src/gran_common:src/gran_sim python bench/nonlocal_resolution.py \\
        --a 1 --cells 40 80 --A 0 [0.48] [--json bench/results/nonlocal_resolution.json]
"""
from __future__ import annotations

import argparse
import sys
import time

from json_lines import JsonLines

from gran_common.threads import apply_thread_policy


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--a", nargs="+", type=float, default=[1.0], help="aspect ratios H0/L0")
    p.add_argument("--L0", type=float, default=0.10, help="column width [m]")
    p.add_argument("--cells", nargs="+", type=int, default=[40, 80], help="L0/dx, ascending")
    p.add_argument("--A", nargs="+", type=float, default=[0.0, 0.48],
                   help="nonlocal amplitudes (0: local)")
    p.add_argument("--json", default="", help="write every line to this JSON file too")
    args = p.parse_args(argv)
    if sorted(args.cells) != args.cells or len(set(args.cells)) != len(args.cells):
        p.error(f"--cells {args.cells}: distinct values in ascending order")
    if any(A < 0 for A in args.A):
        p.error(f"--A {args.A}: amplitudes >= 0")
    apply_thread_policy(1)
    from gran_sim.validation import column_collapse

    out = JsonLines()
    emit = out.emit

    for a in args.a:
        for A in args.A:
            prev = None
            for cells in args.cells:
                t0 = time.time()
                res = column_collapse("ngf", a, args.L0, cells, overrides={"ngf": {"A": A}})
                emit({"a": a, "L0": args.L0, "A": A, "cells": cells, "r": res.r,
                      "h_ratio": res.h_ratio, "substeps": res.substeps,
                      "rest_time_s": res.rest_time, "wall_s": round(time.time() - t0, 1)})
                if prev is not None:
                    emit({"a": a, "A": A, "from_cells": prev[0], "cells": cells,
                          "change_pct": 100.0 * (res.r - prev[1]) / prev[1]})
                prev = (cells, res.r)
    if args.json:
        out.write(args.json, "nonlocal_resolution.py", argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
