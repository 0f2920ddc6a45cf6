"""What the 2x2 SVD of the constitutive update (solver.svd: "taichi" = ti.svd, "exact" =
gran_sim.materials.svd2d) changes, for both materials.

1. Creep of sand held in the box at a constant acceleration below its friction limit.
   Known answer: none (elastic equilibrium at rest in the box). `ti.svd` takes a polar
   shear stretch below 1e-5 for zero, so the near-surface shear that holds the layer is
   dropped every substep and the top creeps downstream; `svd2d` does not.
2. Dataset episodes (default sand, 1000 particles, the augmented design): RMS distance
   between the particles of the two simulations at the end of the settling (frame 6),
   at frame 50 and at the final frame.

Usage: PYTHONPATH=src/gran_common:src/gran_sim python bench/svd_effect.py
       [--accel-g 0.15] [--json out.json]
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np

from gran_sim.config import SimConfig
from gran_sim.design import augmented_design
from gran_sim.episodes import run_episodes
from gran_sim.ti_backend import ensure_taichi
from gran_sim.validation import held_layer_drift
from gran_sim.version import host_signature, simulator_version

# two sinusoids and one planner-like episode of each of three widths/families
EPISODES = ("ep0040_w300_f180_a4", "ep0202_w400_f180_a4", "ep0320_w450_f300_a5",
            "pl0006_w300_bangbang0", "pl0060_w400_stop0", "pl0090_w450_dither0")


def episode_deviation() -> list[dict]:
    """RMS particle distance [mm] between the "taichi" and "exact" simulations of EPISODES
    at frames 6, 50 and the last one."""
    specs = {s.episode_id: s for s in augmented_design()}
    pick = [specs[e] for e in EPISODES]
    acc = np.stack([s.accels() for s in pick])
    runs = {svd: run_episodes(SimConfig.from_dict({"solver": {"svd": svd}}), acc,
                              [s.seed for s in pick], [s.width for s in pick],
                              batch_size=len(pick))
            for svd in ("taichi", "exact")}
    rows = []
    for i, s in enumerate(pick):
        a, b = runs["taichi"][i].positions, runs["exact"][i].positions
        rms = 1e3 * np.sqrt(((a - b) ** 2).sum(-1).mean(-1))
        rows.append({"episode": s.episode_id, "rms_frame6_mm": float(rms[6]),
                     "rms_frame50_mm": float(rms[50]), "rms_final_mm": float(rms[-1])})
    return rows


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
    t = time.time()
    eps = episode_deviation()
    print(f"\ndataset episodes, RMS particle distance taichi vs exact [mm] "
          f"({time.time() - t:.0f} s)")
    print("| episode | frame 6 | frame 50 | final frame |")
    print("|---|---|---|---|")
    for r in eps:
        print(f"| {r['episode']} | {r['rms_frame6_mm']:.3f} | {r['rms_frame50_mm']:.3f} | "
              f"{r['rms_final_mm']:.3f} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"sim_version": simulator_version(), "host": host_signature(),
                       "accel_g": args.accel_g, "creep": rows, "episodes": eps}, f, indent=1)


if __name__ == "__main__":
    main()
