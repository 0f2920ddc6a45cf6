"""Diagnostics of the floor friction and the unconverged a = 1 column-collapse runout.

Runs (CPU, serial, one JSON line per case on stdout as it finishes):
1. sliding: `sliding_friction` (a block dragged over the floor by a box acceleration of
   0.6 g, mu_w = 0.3; known answer mu_eff = mu_w) at dx = 5 and 2.5 mm, block thickness
   5 and 20 mm, per material;
2. collapse: a = 1, L0 = 0.10 m (`column_collapse`), separating the grid cell from the
   substep: L0/dx = 20 with the automatic substep, with 2x the substeps (dt / 2 at the same
   dx) and L0/dx = 40 (automatic: dx / 2 and dt / 2), for floor/wall friction mu_w in
   {0, 0.15, 0.3, 5} with the APIC transfer (solver.flip_ratio = 0, the default) and for
   mu_w = 0.3 with flip_ratio = 0.98; with the deposit's x quantiles (0.9 ... 0.995) [mm
   from the wall].

What it showed on gran_sim-d08de9fa2f5c (DP; see the README physics section):
- the node Coulomb floor gives mu_eff = 0.296-0.299 at both resolutions, also for a layer
  thinner than a cell: the sliding friction is resolution-consistent;
- mu_w = 0 and 0.15 (the whole column slides) converge within 1.5 %; mu_w = 0.3, 0.7 and 5
  (no-slip in effect) all grow +18-23 % from L0/dx = 20 to 40, so the Coulomb law is not
  the cause; the deposits agree up to where they are ~3 cells thick, the difference is the
  thin front sheet;
- at a fixed cell, more substeps shorten the runout with mu_w = 0.3 (r = 1.95, 1.84, 1.71
  at 196, 367, 734 substeps per frame) and leave it unchanged without friction: the
  dissipation is per transfer (APIC drops the sub-cell velocity structure the frictional
  floor makes in the basal layer every substep). Friction applied to the particles in
  contact instead of the nodes (same total) changed nothing once no friction was lost;
- FLIP blend 0.98 (solver.flip_ratio): DP 2.021 -> 2.081 (+3.0 %), NGF 1.432 -> 1.487
  (+3.8 %) from L0/dx = 20 to 40; 2x substeps at L0/dx = 20: +0.7 % DP, -0.4 % NGF.

Usage: PYTHONPATH=src/gran_common:src/gran_sim python bench/floor_friction.py
       [--materials dp,ngf] [--quick]   (--quick: only mu_w = 0.3, no sliding cases)
(DP, full: about 25 min on one idle core.)
"""

import argparse
import json
import time

import numpy as np

from gran_sim.ti_backend import ensure_taichi
from gran_sim.validation import column_collapse, sliding_friction
from gran_sim.version import simulator_version

QUANTILES = (0.9, 0.95, 0.99, 0.995)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--materials", default="dp")
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    ensure_taichi("cpu")
    mats = args.materials.split(",")
    print(json.dumps({"sim_version": simulator_version()}), flush=True)
    if not args.quick:
        for m in mats:
            for dx in (5e-3, 2.5e-3):
                for h in (5e-3, 20e-3):
                    t = time.time()
                    mu = sliding_friction(m, dx, h)
                    print(json.dumps({"kind": "sliding", "material": m, "dx_mm": dx * 1e3,
                                      "thickness_mm": h * 1e3, "mu_w": 0.3, "mu_eff": mu,
                                      "wall_s": round(time.time() - t, 1)}), flush=True)
    cases = [(0.3, 0.0), (0.3, 0.98)]
    if not args.quick:
        cases += [(0.0, 0.0), (0.15, 0.0), (5.0, 0.0)]
    for m in mats:
        for mu_w, flip in cases:
            for cells, dt_factor in ((20, 1), (20, 2), (40, 1)):
                ov: dict = {"scene": {"wall_friction": mu_w}, "solver": {"flip_ratio": flip}}
                if dt_factor != 1:
                    # the automatic substep count of this cell, times dt_factor
                    auto = column_collapse(m, 1.0, 0.10, cells, overrides=ov, t_max=1 / 60,
                                           fit_slope=False).substeps
                    ov["solver"]["substeps"] = auto * dt_factor
                t = time.time()
                res = column_collapse(m, 1.0, 0.10, cells, overrides=ov, fit_slope=False)
                x = res.positions[:, 0] - res.positions[:, 0].min()
                print(json.dumps({
                    "kind": "collapse", "material": m, "a": 1.0, "L0": 0.10, "cells": cells,
                    "mu_w": mu_w, "flip_ratio": flip, "substeps": res.substeps, "r": res.r,
                    "h_ratio": res.h_ratio, "rest_time_s": res.rest_time,
                    "x_quantiles_mm": {str(q): round(1e3 * float(np.quantile(x, q)), 1)
                                       for q in QUANTILES},
                    "wall_s": round(time.time() - t, 1)}), flush=True)


if __name__ == "__main__":
    main()
