"""The history of a column collapse: front, kinetic energy and dissipation, frame by frame.

`bench/collapse_seeds.py` gives the final runout; this shows *when* two resolutions part.
For each (material, a, L0/dx, seed) it runs `gran_sim.validation.column_collapse` with a
per-frame hook and records, per frame k (time t = k / 60 s):

- the front at the 90 / 99 / 99.5 % mass quantiles of x, as (x_q - L0) / L0 (99.5 % is r);
- the kinetic energy per unit mass, ke = mean(|v|^2) / 2 [J/kg];
- the potential energy released, pe = g (mean y_0 - mean y) [J/kg];
- the mechanical energy dissipated, pe - ke [J/kg] (plastic flow, floor and wall friction
  and the transfers' numerical dissipation together).

All particles have the same mass, so means over particles are per unit mass. One JSON line
per run holds the series; a last line per (material, a, seed) compares each resolution's
series with the coarsest one's at a few times.

Usage::

    PYTHONPATH=src/gran_common:src/gran_sim python bench/collapse_history.py \\
        --a 1 --cells 20 40 80 --seeds 1 [--set ngf.A=4.8] \\
        [--json bench/results/collapse_history.json]
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np
from json_lines import JsonLines
from sim_overrides import parse_overrides

from gran_common.threads import apply_thread_policy

QUANTILES = (0.9, 0.99, 0.995)
COMPARE_FRAMES = (5, 10, 15, 20, 25)


def run_history(material: str, a: float, L0: float, cells: int, seed: int,
                overrides: dict | None) -> dict:
    """One collapse with its per-frame series (see the module docstring)."""
    from gran_sim.config import SceneConfig
    from gran_sim.validation import column_collapse

    rows: dict[str, list] = {"k": [], "ke": [], "pe": [], "dissipated": [],
                             **{f"r_{q}": [] for q in QUANTILES}}
    state: dict = {}
    g = float((overrides or {}).get("scene", {}).get("gravity", SceneConfig.gravity))

    def on_frame(k: int, frame, wall: float) -> None:
        pos = np.asarray(frame.positions, dtype=np.float64)
        vel = np.asarray(frame.velocities, dtype=np.float64)
        if not state:
            # the column is released at rest; one frame's fall is below 1e-3 of the drop
            state["y0"] = float(pos[:, 1].mean())
        ke = 0.5 * float((vel ** 2).sum(axis=1).mean())
        pe = g * (state["y0"] - float(pos[:, 1].mean()))
        rows["k"].append(k)
        rows["ke"].append(ke)
        rows["pe"].append(pe)
        rows["dissipated"].append(pe - ke)
        xq = np.quantile(pos[:, 0], QUANTILES) - wall
        for q, x in zip(QUANTILES, xq):
            rows[f"r_{q}"].append(float(x) / L0 - 1.0)

    t0 = time.time()
    res = column_collapse(material, a, L0, cells, seed=seed, overrides=overrides or None,
                          on_frame=on_frame)
    return {"material": material, "a": a, "L0": L0, "cells": cells, "seed": seed,
            "r": res.r, "rest_time": res.rest_time, "substeps": res.substeps,
            "wall_s": round(time.time() - t0, 1), "series": rows}


def compare(runs: list[dict]) -> dict:
    """Each finer run's series against the coarsest's at COMPARE_FRAMES: r and the
    dissipated energy, in % of the coarsest's value."""
    base = runs[0]["series"]
    out = {}
    for run in runs[1:]:
        s = run["series"]
        per = {}
        for k in COMPARE_FRAMES:
            if k > min(len(base["k"]), len(s["k"])):
                continue
            i = k - 1
            per[str(k)] = {
                "r_pct": 100.0 * (s["r_0.995"][i] / base["r_0.995"][i] - 1.0)
                if abs(base["r_0.995"][i]) > 1e-9 else None,
                "dissipated_pct": 100.0 * (s["dissipated"][i] / base["dissipated"][i] - 1.0)
                if abs(base["dissipated"][i]) > 1e-12 else None,
                "ke_pct": 100.0 * (s["ke"][i] / base["ke"][i] - 1.0)
                if abs(base["ke"][i]) > 1e-12 else None}
        out[str(run["cells"])] = per
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--materials", nargs="+", default=["ngf"], choices=["ngf", "dp"])
    p.add_argument("--a", nargs="+", type=float, default=[1.0])
    p.add_argument("--L0", type=float, default=0.10, help="column width [m]")
    p.add_argument("--cells", nargs="+", type=int, default=[20, 40], help="L0/dx, ascending")
    p.add_argument("--seeds", nargs="+", type=int, default=[1])
    p.add_argument("--set", nargs="+", default=[], metavar="SECTION.FIELD=VALUE",
                   help="SimConfig overrides of every run, e.g. ngf.A=4.8")
    p.add_argument("--json", default="", help="write every line to this JSON file too")
    args = p.parse_args(argv)
    if sorted(args.cells) != args.cells or len(set(args.cells)) != len(args.cells):
        p.error(f"--cells {args.cells}: distinct values in ascending order")
    if any(c < 4 for c in args.cells):
        p.error(f"--cells {args.cells}: L0/dx >= 4")
    overrides = parse_overrides(args.set, p.error)
    apply_thread_policy(1)
    out = JsonLines()
    for material in args.materials:
        for a in args.a:
            for seed in args.seeds:
                runs = []
                for cells in args.cells:
                    run = run_history(material, a, args.L0, cells, seed, overrides)
                    runs.append(run)
                    out.emit(run)
                if len(runs) > 1:
                    out.emit({"material": material, "a": a, "seed": seed,
                              "from_cells": args.cells[0], "against_coarsest": compare(runs)})
    if args.json:
        out.write(args.json, "collapse_history.py", argv, overrides=overrides)
    return 0


if __name__ == "__main__":
    sys.exit(main())
