"""Time of each stage of one gran_sim substep (P2G, grid update, NGF Laplacian, G2P).

Each stage runs as its own kernel (a subclass of the solver adds one kernel per stage), so
every time includes one kernel launch and sync (the DP row's Laplacian, an empty kernel,
shows that overhead). Each stage is timed in --rounds rounds of --calls calls; the best
round is reported, in microseconds per call, for NGF and DP, with and without the FLIP blend.

Usage: PYTHONPATH=src/gran_common:src/gran_sim python bench/profile_sim_stages.py
       [--particles 8192] [--rounds 6] [--calls 100]
"""

from __future__ import annotations

import argparse
import time

import taichi as ti

from gran_sim.config import SimConfig
from gran_sim.solver import Simulator
from gran_sim.ti_backend import ensure_taichi


@ti.data_oriented
class StagedSimulator(Simulator):
    """The solver with one kernel per stage of its substep."""

    @ti.kernel
    def k_p2g(self):
        self._p2g()

    @ti.kernel
    def k_grid(self):
        self._grid()

    @ti.kernel
    def k_laplacian(self):
        if ti.static(self.is_ngf):
            self._laplacian()

    @ti.kernel
    def k_g2p(self):
        self._g2p()


STAGES = ("k_p2g", "k_grid", "k_laplacian", "k_g2p")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--particles", type=int, default=8192)
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--calls", type=int, default=100)
    args = ap.parse_args()
    if args.particles < 1 or args.rounds < 1 or args.calls < 1:
        raise SystemExit("--particles, --rounds and --calls must be >= 1")
    ensure_taichi("cpu")
    for mat in ("ngf", "dp"):
        for flip in (0.99, 0.0):
            cfg = SimConfig.from_dict({"material": mat, "scene": {"n_particles": args.particles},
                                       "solver": {"flip_ratio": flip}})
            sim = StagedSimulator(cfg)
            sim.reset(0)
            sim.step(0.0)
            for k in STAGES:  # compile
                getattr(sim, k)()
            ti.sync()
            best = {k: float("inf") for k in STAGES}
            for _ in range(args.rounds):
                for k in STAGES:
                    f = getattr(sim, k)
                    t0 = time.perf_counter()
                    for _ in range(args.calls):
                        f()
                    ti.sync()
                    best[k] = min(best[k], (time.perf_counter() - t0) / args.calls)
            total = sum(best.values())
            print(f"{mat} flip_ratio {flip}: serial loops {sim.serial_loops}, grid {sim.nx} x "
                  f"{sim.ny}, " + ", ".join(f"{k[2:]} {1e6 * v:.0f} us" for k, v in best.items())
                  + f"; sum {1e6 * total:.0f} us = {args.particles / total / 1e6:.2f} M "
                  "particle-substeps/s")


if __name__ == "__main__":
    main()
