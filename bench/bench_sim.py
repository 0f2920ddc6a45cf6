"""Benchmark of the gran_sim MLS-MPM solver against an mpm88-style reference kernel.

Both run in this one process on the same Taichi backend (CPU by default):
1. particle-substeps per second of a minimal mpm88-style kernel (weakly compressible
   fluid, f32 atomics, one kernel launch per substep; written here, not imported) and of
   the gran_sim solver (NGF and DP, batch 1) at 1000 and 8192 particles, with the ratio.
   The cases are timed in --rounds interleaved rounds (reference, then each solver case,
   repeated) and the best rate of each is compared, so that a load change on a shared
   machine between two cases does not decide the ratio; the per-round ratios are printed;
2. wall time of one default-scene episode (96 frames, batch 1) and the batched throughput
   (episodes per minute at --batch episodes per launch), extrapolated to the 324-episode
   default design.

Usage: PYTHONPATH=src/gran_common:src/gran_sim python bench/bench_sim.py [--arch cpu]
       [--batch 16] [--frames 96] [--rounds 3] [--quick] [--apic] [--parallel]
       [--taichi-svd]
       (--apic: each solver case also with the pure APIC transfer, flip_ratio = 0, to show
       the cost of the default FLIP blend; --parallel: also with the parallel loops and
       atomic P2G of a multi-threaded run, the solver before the serial one-thread loops;
       --taichi-svd: also with solver.svd = "taichi", ti.svd, to show the cost of the
       default exact 2x2 SVD)
"""

import argparse
import time
from collections.abc import Callable

import numpy as np
import taichi as ti

from gran_sim.config import SimConfig
from gran_sim.solver import Simulator
from gran_sim.ti_backend import ensure_taichi


@ti.data_oriented
class Mpm88Reference:
    """Minimal 2D MLS-MPM of a weakly compressible fluid in a unit square (mpm88 layout)."""

    def __init__(self, n_particles: int, n_grid: int) -> None:
        self.n, self.n_grid = n_particles, n_grid
        self.dx = 1.0 / n_grid
        self.inv_dx = float(n_grid)
        self.dt = 2e-4
        self.p_vol = (0.5 * self.dx) ** 2
        self.p_mass = self.p_vol * 1.0
        self.E = 400.0
        self.x = ti.Vector.field(2, ti.f32, n_particles)
        self.v = ti.Vector.field(2, ti.f32, n_particles)
        self.C = ti.Matrix.field(2, 2, ti.f32, n_particles)
        self.J = ti.field(ti.f32, n_particles)
        self.gv = ti.Vector.field(2, ti.f32, (n_grid, n_grid))
        self.gm = ti.field(ti.f32, (n_grid, n_grid))
        rng = np.random.default_rng(0)
        self.x.from_numpy((rng.random((n_particles, 2)) * 0.4 + 0.2).astype(np.float32))
        self.v.fill(0.0)
        self.J.fill(1.0)

    @ti.kernel
    def substep(self):
        for i, j in self.gm:
            self.gv[i, j] = ti.Vector([0.0, 0.0])
            self.gm[i, j] = 0.0
        for p in self.x:
            Xp = self.x[p] * self.inv_dx
            base = ti.cast(Xp - 0.5, ti.i32)
            fx = Xp - ti.cast(base, ti.f32)
            w = [0.5 * (1.5 - fx) ** 2, 0.75 - (fx - 1.0) ** 2, 0.5 * (fx - 0.5) ** 2]
            stress = -self.dt * 4.0 * self.E * self.p_vol * (self.J[p] - 1.0) * self.inv_dx ** 2
            affine = ti.Matrix([[stress, 0.0], [0.0, stress]]) + self.p_mass * self.C[p]
            for i, j in ti.static(ti.ndrange(3, 3)):
                off = ti.Vector([i, j])
                dpos = (ti.cast(off, ti.f32) - fx) * self.dx
                weight = w[i][0] * w[j][1]
                self.gv[base + off] += weight * (self.p_mass * self.v[p] + affine @ dpos)
                self.gm[base + off] += weight * self.p_mass
        for i, j in self.gm:
            if self.gm[i, j] > 0:
                v = self.gv[i, j] / self.gm[i, j]
                v[1] -= self.dt * 9.8
                if i < 3 and v[0] < 0:
                    v[0] = 0.0
                if i > self.n_grid - 3 and v[0] > 0:
                    v[0] = 0.0
                if j < 3 and v[1] < 0:
                    v[1] = 0.0
                if j > self.n_grid - 3 and v[1] > 0:
                    v[1] = 0.0
                self.gv[i, j] = v
        for p in self.x:
            Xp = self.x[p] * self.inv_dx
            base = ti.cast(Xp - 0.5, ti.i32)
            fx = Xp - ti.cast(base, ti.f32)
            w = [0.5 * (1.5 - fx) ** 2, 0.75 - (fx - 1.0) ** 2, 0.5 * (fx - 0.5) ** 2]
            new_v = ti.Vector([0.0, 0.0])
            new_C = ti.Matrix([[0.0, 0.0], [0.0, 0.0]])
            for i, j in ti.static(ti.ndrange(3, 3)):
                off = ti.Vector([i, j])
                dpos = ti.cast(off, ti.f32) - fx
                g_v = self.gv[base + off]
                weight = w[i][0] * w[j][1]
                new_v += weight * g_v
                new_C += 4.0 * self.inv_dx * weight * g_v.outer_product(dpos)
            self.v[p] = new_v
            self.x[p] += self.dt * new_v
            self.J[p] *= 1.0 + self.dt * new_C.trace()
            self.C[p] = new_C


def _reference_timer(n: int) -> Callable[[float], float]:
    """A function timing the mpm88-style kernel for `seconds` -> particle-substeps/s."""
    n_grid = max(16, int(round(128 * np.sqrt(n / 8192))))
    ref = Mpm88Reference(n, n_grid)
    for _ in range(20):
        ref.substep()
    ti.sync()

    def rate(seconds: float) -> float:
        steps, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            for _ in range(50):
                ref.substep()
            ti.sync()
            steps += 50
        return n * steps / (time.perf_counter() - t0)
    return rate


def _solver_timer(cfg: SimConfig, batch: int = 1,
                  parallel_loops: bool = False) -> tuple[Callable[[float], float], int]:
    """A function timing whole frames of the solver for `seconds` -> particle-substeps/s,
    and its substeps per frame. parallel_loops: compile the substep with the parallel loops
    (atomic P2G) that a multi-threaded run uses, the solver's only path before the serial
    loops (same bits; the kernels compile per instance, at the first step)."""
    sim = Simulator(cfg, batch=batch)
    if parallel_loops:
        sim.serial_loops = False
    sim.reset(0)
    sim.step(0.0)

    def rate(seconds: float) -> float:
        frames, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            sim.step(0.0)
            frames += 1
        dt = time.perf_counter() - t0
        return batch * cfg.scene.n_particles * sim.substeps * frames / dt
    return rate, sim.substeps


# variant case -> (its label, the name of the default-over-variant ratio)
VARIANTS = {"APIC": ("APIC (flip_ratio 0)", "default / APIC"),
            "parallel": ("parallel loops (atomic P2G)", "serial / parallel"),
            "taichi-svd": ("ti.svd (solver.svd taichi)", "default / ti.svd")}
# variants that change a solver option -> (their command-line flag, their solver section)
SOLVER_VARIANTS = {"APIC": ("apic", {"flip_ratio": 0.0}),      # the pure APIC transfer
                   "taichi-svd": ("taichi_svd", {"svd": "taichi"})}  # ti.svd, the one before


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arch", default="cpu")
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--frames", type=int, default=96)
    ap.add_argument("--rounds", type=int, default=3,
                    help="interleaved timing rounds per case (best of them is reported)")
    ap.add_argument("--quick", action="store_true", help="shorter timing windows")
    ap.add_argument("--apic", action="store_true",
                    help="also time each case with the pure APIC transfer (flip_ratio = 0)")
    ap.add_argument("--parallel", action="store_true",
                    help="also time each default case with the parallel loops (atomic P2G)")
    ap.add_argument("--taichi-svd", action="store_true",
                    help="also time each case with solver.svd = 'taichi' (ti.svd)")
    args = ap.parse_args()
    if args.rounds < 1:
        raise SystemExit(f"--rounds {args.rounds} is not allowed: must be >= 1")
    ensure_taichi(args.arch)
    win = 1.0 if args.quick else 3.0
    print(f"arch={args.arch}; {args.rounds} interleaved rounds of {win:.0f} s per case, "
          "best rate of each case; ratio = best / best reference (per-round ratios in [])")
    for n in (1000, 8192):
        cases: dict[str, tuple[Callable[[float], float], int]] = {}
        for mat in ("ngf", "dp"):
            cfg = SimConfig.from_dict({"material": mat, "scene": {"n_particles": n}})
            cases[mat] = _solver_timer(cfg)
            if args.parallel:  # the same solver with the loops of a multi-threaded run
                cases[mat + " parallel"] = _solver_timer(cfg, parallel_loops=True)
            for variant, (flag, solver) in SOLVER_VARIANTS.items():  # one option changed
                if getattr(args, flag):
                    cases[f"{mat} {variant}"] = _solver_timer(SimConfig.from_dict(
                        {"material": mat, "scene": {"n_particles": n}, "solver": solver}))
        ref_timer = _reference_timer(n)
        ref_rates: list[float] = []
        rates: dict[str, list[float]] = {k: [] for k in cases}
        for _ in range(args.rounds):  # interleaved: a load change hits every case alike
            ref_rates.append(ref_timer(win))
            for name, (timer, _sub) in cases.items():
                rates[name].append(timer(win))
        ref = max(ref_rates)
        print(f"n={n:5d} mpm88-style reference: {ref / 1e6:6.2f} M particle-substeps/s")
        for name, (_timer, sub) in cases.items():
            best = max(rates[name])
            per = " ".join(f"{r / q:4.2f}" for r, q in zip(rates[name], ref_rates))
            mat, _, variant = name.partition(" ")
            if variant:  # a variant beside the default case of its material
                what, vs = VARIANTS[variant]
                label = f"gran_sim {mat:3s} {what}"
                extra = f"  ({vs} {max(rates[mat]) / best:4.2f})"
            else:
                label, extra = f"gran_sim {mat:3s} (batch 1, {sub} substeps/frame)", ""
            print(f"n={n:5d} {label}: {best / 1e6:6.2f} M particle-substeps/s  ratio "
                  f"{best / ref:5.2f} [{per}]{extra}")
    cfg = SimConfig()
    sim = Simulator(cfg)
    sim.reset(0)
    sim.step(0.0)
    t0 = time.perf_counter()
    for _ in range(args.frames - 1):
        sim.step(0.0)
    t_ep = (time.perf_counter() - t0) * (95 / max(1, args.frames - 1))
    print(f"default scene (NGF, n={cfg.scene.n_particles}, {sim.substeps} substeps/frame): "
          f"{t_ep:.2f} s per 1.5 s episode (batch 1)")
    B = args.batch
    simb = Simulator(cfg, batch=B, widths=np.linspace(0.3, 0.45, B))
    simb.reset(list(range(B)))
    simb.step(0.0)
    t0 = time.perf_counter()
    for k in range(args.frames - 1):
        simb.step(np.linspace(-5.0, 5.0, B) * np.sin(0.3 * k))
    t_b = (time.perf_counter() - t0) * (95 / max(1, args.frames - 1))
    per_min = 60.0 * B / t_b
    print(f"batched (B={B}): {t_b:.1f} s per batch of 96 frames, {per_min:.1f} episodes/min, "
          f"324-episode default design ~ {324 / per_min:.1f} min")


if __name__ == "__main__":
    main()
