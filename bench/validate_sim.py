"""Physics validation of gran_sim: the numbers of the README physics table.

Runs (CPU, serial, one JSON line per case on stdout as it finishes, then a markdown table):
1. the wide settled layer (0.45 m x 0.10 m, default spacing) of both materials: time to
   rest (max speed < 1 mm/s for good), max speed after 1 s, surface oscillation after
   0.5 s, J against the occupied volume, NGF J/J_e;
2. column collapses a in {0.5, 1, 2, 4} x L0 in {0.06, 0.10} m at L0/dx = --cells (40, the
   resolution of the slow sweep in test_physics.py): runout r against [Lube, mu(I)],
   H_inf/H0 against a^-0.6, deposit slope;
3. convergence: r at L0/dx = --levels (20, 40, 80; L0 = 0.10 m) for a in {1, 2}.

Usage: PYTHONPATH=src/gran_common:src/gran_sim python bench/validate_sim.py [--quick]
       [--json out.json] [--materials ngf,dp] [--cells 40] [--levels 20,40,80]
       [--flip-ratio 0] [--svd exact] [--set SECTION.FIELD=VALUE ...]
(--quick: only the layer and the L0 = 0.10 m collapses; --flip-ratio / --svd:
solver.flip_ratio / solver.svd of every case, default the simulator's). One process per
material (--materials ngf, --materials dp) runs the two in parallel; bench/physics_table.py
merges their JSON files.
"""

import argparse
import json
import time

from sim_overrides import parse_overrides

from gran_sim.config import SVDS, SimConfig
from gran_sim.ti_backend import ensure_taichi
from gran_sim.validation import collapse_band, column_collapse, settled_layer
from gran_sim.version import host_signature, simulator_version


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--cells", type=int, default=40, help="L0/dx of the collapse sweep")
    ap.add_argument("--levels", default="20,40,80",
                    help="L0/dx of the convergence series (comma-separated, '' for none)")
    ap.add_argument("--json", default="", help="write all results to this JSON file")
    ap.add_argument("--materials", default="ngf,dp")
    ap.add_argument("--flip-ratio", type=float, default=None,
                    help="solver.flip_ratio of every case (default: the simulator's, 0.99; "
                         "0: pure APIC)")
    ap.add_argument("--svd", choices=SVDS, default=None,
                    help="solver.svd of every case (default: the simulator's)")
    ap.add_argument("--set", nargs="+", default=[], metavar="SECTION.FIELD=VALUE",
                    help="further SimConfig overrides of every case, e.g. ngf.A=2.4")
    args = ap.parse_args()
    ensure_taichi("cpu")
    mats = args.materials.split(",")
    solver: dict = {}
    if args.flip_ratio is not None:
        solver["flip_ratio"] = args.flip_ratio
    if args.svd is not None:
        solver["svd"] = args.svd
    ov = parse_overrides(args.set, ap.error)
    if solver:
        ov.setdefault("solver", {}).update(solver)
    cfg = SimConfig.from_dict(ov)
    levels = [int(c) for c in args.levels.split(",") if c.strip()]
    out: dict = {"sim_version": simulator_version(), "overrides": ov,
                 "flip_ratio": cfg.solver.flip_ratio,
                 "svd": cfg.solver.svd, "cells": args.cells, "host": host_signature(),
                 "layer": [], "collapse": [],
                 "convergence": []}

    def emit(kind: str, row: dict) -> None:
        out[kind].append(row)
        print(json.dumps({"kind": kind, **row}), flush=True)
        if args.json:  # after every case: an interrupted run keeps what it measured
            with open(args.json, "w") as f:
                json.dump(out, f, indent=1)

    swept: dict = {}  # (material, a, L0) -> r of the sweep, reused by the convergence

    for m in mats:
        t = time.time()
        res = settled_layer(m, 0.45, 0.10, seconds=1.5, overrides=ov)
        emit("layer", {"material": m, "rest_time_s": res.rest_time(),
                       "max_speed_after_1s_mm_s": 1e3 * float(
                           res.max_speed[res.times > 1.0].max()),
                       "surface_osc_mm": 1e3 * res.surface_amplitude(0.5),
                       "surface_drift_0.5_1.5s_mm": 1e3 * float(
                           res.surface[-1] - res.surface[res.times > 0.5][0]),
                       "j_error": res.j_error, "j_over_je": res.j_over_je,
                       "substeps": res.substeps, "wall_s": time.time() - t})
    sizes = (0.10,) if args.quick else (0.06, 0.10)
    for m in mats:
        for L0 in sizes:
            for a in (0.5, 1.0, 2.0, 4.0):
                t = time.time()
                res = column_collapse(m, a, L0, args.cells, overrides=ov)
                swept[m, a, L0] = res.r
                lo, hi = collapse_band(a)
                emit("collapse", {"material": m, "a": a, "L0": L0, "cells": args.cells,
                                  "r": res.r, "substeps": res.substeps,
                                  "lube": lo, "mu_i": hi, "h_ratio": res.h_ratio,
                                  "a^-0.6": a ** -0.6, "slope_deg": res.slope_deg,
                                  "rest_time_s": res.rest_time, "wall_s": time.time() - t})
    if not args.quick:
        for m in mats:
            for a in (1.0, 2.0):
                rs = []
                for c in levels:
                    t = time.time()
                    if c == args.cells and (m, a, 0.10) in swept:
                        rs.append(swept[m, a, 0.10])
                    else:
                        rs.append(column_collapse(m, a, 0.10, c, overrides=ov).r)
                    emit("convergence", {"material": m, "a": a, "L0": 0.10, "cells": c,
                                         "r": rs[-1], "wall_s": time.time() - t})
    print(f"\nsimulator {out['sim_version']}")
    print("| material | a | L0 [m] | r | [Lube, mu(I)] | H_inf/H0 (a^-0.6) | slope [deg] |")
    print("|---|---|---|---|---|---|---|")
    for r in out["collapse"]:
        print(f"| {r['material']} | {r['a']:g} | {r['L0']:.2f} | {r['r']:.2f} | "
              f"[{r['lube']:.2f}, {r['mu_i']:.2f}] | {r['h_ratio']:.2f} ({r['a^-0.6']:.2f}) | "
              f"{r['slope_deg']:.1f} |")


if __name__ == "__main__":
    main()
