"""Creep of sand held in the box at a constant acceleration below its friction limit, for
both 2x2 SVDs of the constitutive update (solver.svd) and both materials.

Known answer: none (elastic equilibrium at rest in the box). `ti.svd` ("taichi") takes a
polar shear stretch below 1e-5 for zero, so the near-surface shear that holds the layer
is dropped every substep and the top creeps downstream; `svd2d` ("exact") does not.

Usage: PYTHONPATH=src/gran_common:src/gran_sim python bench/held_layer_creep.py
       [--accel-g 0.15] [--json out.json]
"""
from __future__ import annotations

import argparse
import json
import time

from gran_sim.ti_backend import ensure_taichi
from gran_sim.validation import held_layer_drift
from gran_sim.version import host_signature, simulator_version


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--accel-g", type=float, default=0.15,
                    help="box acceleration [g], below the friction limit tan(35 deg) = 0.70")
    ap.add_argument("--json", default="")
    args = ap.parse_args()
    ensure_taichi("cpu")
    rows = []
    for material in ("ngf", "dp"):
        for svd in ("taichi", "exact"):
            t = time.time()
            mean, worst = held_layer_drift(material, svd, accel_g=args.accel_g)
            rows.append({"material": material, "svd": svd, "top_mean_drift_mm": 1e3 * mean,
                         "max_drift_mm": 1e3 * worst, "wall_s": time.time() - t})
            print(json.dumps(rows[-1]), flush=True)
    print(f"\nsimulator {simulator_version()}, {args.accel_g:g} g, drift over 1.5 s [mm]")
    print("| material | svd | top layer, mean x drift | any particle, max |drift| |")
    print("|---|---|---|---|")
    for r in rows:
        print(f"| {r['material']} | {r['svd']} | {r['top_mean_drift_mm']:.4f} | "
              f"{r['max_drift_mm']:.4f} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"sim_version": simulator_version(), "host": host_signature(),
                       "accel_g": args.accel_g, "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
