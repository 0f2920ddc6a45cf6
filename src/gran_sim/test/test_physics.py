"""Validation of the solver against known answers, at tiny sizes (CPU).

Accepted bands (and why):
- Column collapse (default sand = NGF with Haeri's parameters, and Drucker-Prager with
  phi = 35 deg), runout r = (L_inf - L0) / L0 in [Lube et al. 2005 (sands),
  mu(I) continuum (Lagree, Staron & Popinet 2011)]: 1.2 a / 2.2 a below a = 1.8 (Lube's
  regime change), 1.9 a^(2/3) / 3.9 a^0.7 above (gran_sim.validation.collapse_band).
  H_inf / H0 within 20 % of a^-0.6 for a >= 2 (Lube). Columns of L0 / dx = 20 cells,
  released stress-free against the left wall on the default floor (wall friction 0.3).
  The fast suite runs one case per material; the slow variants sweep a in {0.5, 1, 2, 4}
  and L0 in {0.06, 0.10} m and check the convergence dx -> dx/2 (<= 5 % at a = 1, 2).
- Deposit slope (mean over 25..75 % of the deposit height): a collapse deposit is
  flow-arrested, so it lies below the static angle theta = arctan(mu_s) (NGF) or phi (DP):
  at most theta + 2 deg. For a <= 1 most of the column stays in place and the failed
  wedge comes to rest when its slope falls below the angle at which the material flows
  steadily, theta_flow (gran_sim.validation.flow_angle_deg): at least theta_flow - 10 deg.
  NGF: theta_flow = arctan(mu_s) = theta = 35 deg. DP: the deviatoric, coaxial flow rule
  shears at tau / sigma_n = sin(phi), so theta_flow = 29.8 deg for phi = 35 deg
  (test_materials.py::test_dp_simple_shear_flows_at_sin_phi), while Mohr-Coulomb's static
  limit is phi. For a >= 2 the whole
  column spreads and the mean slope follows from the published geometry, about
  arctan(H_inf / L_inf) with H_inf = a^0.4 L0 and L_inf = (1 + r) L0: at least
  arctan(0.8 a^0.4 / (1 + r_mu(I)(a))) (11 deg at a = 2, 8 deg at a = 4).
- Settled layer (released stress-free): s_yy = -rho0 g (H0 - y0) (exact, y0 = reference
  height), averaged over the last 0.5 s, within 6 % per 20 mm depth bin below the top bin
  (MPM stresses are noisy within a few cells of the surface; at E = 2e6 Pa the 10 mm bins
  of E = 2e5 Pa scatter by up to 15 %) and a fitted slope within 5 % of 1; drift over
  1.5 s (after 0.5 s of settling, 2 s in all) below 5 % of a cell (0.4 mm).
- Wide settled layer (0.45 m x 0.10 m, the widest design box, default spacing), spawned in
  the geostatic state: max particle speed below 1 mm/s from 1.0 s on, surface oscillation
  (half peak-to-peak of the top 5 % particles' mean height after 0.5 s) below 0.1 mm,
  tracked J within 0.5 % of the volume the interior particles occupy (B-spline density),
  NGF: the plastic volume ratio J / J_e of the dense particles keeps its initial mean
  within 1e-3 (NGF plastic flow is isochoric).
- Steady box acceleration a with beta = arctan(a / g): beta = theta / 2 -> surface flat
  within 1.5 deg and the sand at rest in the box (< 1 cm/s); beta = theta + 15 deg -> the
  surface fails toward the trailing wall (higher at -x for a > 0) with slope in
  [beta - theta - 2, beta - theta + 12] deg (an impulsive start overshoots the quasi-static
  slope beta - theta; measured +3..+5 deg).
"""

import math

import numpy as np
import pytest

from gran_sim.analysis import surface_angle
from gran_sim.config import SimConfig
from gran_sim.solver import Simulator, block_positions
from gran_sim.validation import (
    collapse_band,
    column_collapse,
    held_layer_drift,
    settled_layer,
    sliding_friction,
    slope_band,
)


def _check_collapse(material: str, a: float, L0: float, cells: int = 20,
                    overrides: dict | None = None):
    res = column_collapse(material, a, L0, cells, overrides=overrides)
    lo, hi = collapse_band(a)
    tag = f"{material} a={a} L0={L0} dx=L0/{cells}{' ' + str(overrides) if overrides else ''}"
    assert lo <= res.r <= hi, f"{tag}: runout r = {res.r:.3f} not in [{lo:.2f}, {hi:.2f}]"
    if a >= 2.0:
        ref = a ** -0.6
        assert abs(res.h_ratio / ref - 1.0) <= 0.2, (
            f"{tag}: H_inf/H0 = {res.h_ratio:.3f} not within 20 % of a^-0.6 = {ref:.3f}")
    s_lo, s_hi = slope_band(material, a)
    assert s_lo <= res.slope_deg <= s_hi, (
        f"{tag}: deposit slope {res.slope_deg:.1f} deg not in [{s_lo:.1f}, {s_hi:.1f}]")
    return res


@pytest.mark.parametrize("material,a", [("ngf", 2.0), ("dp", 2.0)])
def test_column_collapse_band(material, a):
    _check_collapse(material, a, 0.10)


# Cases outside the bands on this simulator at L0/dx = 20 (default: NGF A = 2.4, the exact
# 2x2 SVD and the FLIP blend 0.99; `bench/validate_sim.py --cells 20 --levels '' --materials M
# --json bench/results/validate_sim_exact20_M.json`, gran_sim-01e42c069a68, 25 Dec): strict
# xfail, so a fix turns them into failures until the entry is removed. DP a = 4 at
# L0 = 0.10 m is inside by a hair (H_inf/H0 19.96 % below a^-0.6). With A = 0.48 the same
# 3 were out (bench/results/validate_sim_exact20_ngf_A048.json: NGF a = 0.5 r = 0.527 /
# 0.544); with ti.svd 4 (bench/results/validate_sim.json), with pure APIC 8
# (bench/results/validate_sim_apic.json).
KNOWN_OUT = {
    ("ngf", 0.5, 0.06): "r = 0.530 below Lube's 0.60",
    ("ngf", 0.5, 0.10): "r = 0.547 below Lube's 0.60",
    ("dp", 4.0, 0.06): "H_inf/H0 = 0.346, 20.6 % below a^-0.6 = 0.435",
}
SWEEP = [pytest.param(m, a, L0, marks=pytest.mark.xfail(strict=True, reason=KNOWN_OUT[m, a, L0]))
         if (m, a, L0) in KNOWN_OUT else (m, a, L0)
         for m in ("ngf", "dp") for a in (0.5, 1.0, 2.0, 4.0) for L0 in (0.06, 0.10)]
APIC = {"solver": {"flip_ratio": 0.0}}  # the G2P transfer of the simulator before the blend


@pytest.mark.slow
@pytest.mark.parametrize("material,a,L0", SWEEP)
def test_column_collapse_sweep(material, a, L0):
    _check_collapse(material, a, L0)


# The same sweep at L0/dx = 40, where the runout of both materials changes by <= 5 % to
# L0/dx = 80 (test_column_collapse_convergence) (`bench/validate_sim.py --materials M --json
# bench/results/validate_sim_exact_M.json`: NGF with A = 2.4, 25 Dec; DP, which does not use
# A, 24 Dec). Out: NGF a = 0.5 at L0 = 0.06 m, by 0.07 %; every DP case is inside. With
# A = 0.48 NGF a = 2 was out too (r = 2.966 / 2.956, validate_sim_exact_ngf_A048.json).
KNOWN_OUT_40 = {
    ("ngf", 0.5, 0.06): "r = 0.5996 below Lube's 0.600",
}
SWEEP_40 = [pytest.param(m, a, L0, marks=pytest.mark.xfail(
    strict=True, reason=KNOWN_OUT_40[m, a, L0])) if (m, a, L0) in KNOWN_OUT_40
    else (m, a, L0) for m in ("ngf", "dp") for a in (0.5, 1.0, 2.0, 4.0) for L0 in (0.06, 0.10)]


@pytest.mark.slow
@pytest.mark.parametrize("material,a,L0", SWEEP_40)
def test_column_collapse_sweep_40_cells(material, a, L0):
    _check_collapse(material, a, L0, 40)


# L0 = 0.10 m, per halving (bench/results/validate_sim_exact_M.json). With A = 0.48 NGF
# a = 1 fell by 7.4 % from L0/40 to L0/80 and a = 2 by 5.2 % from L0/20 to L0/40
# (validate_sim_exact_ngf_A048.json); with ti.svd NGF a = 2 sat at the 5 % line from L0/20
# to L0/40, on one side or the other by the host's rounding.
KNOWN_UNCONVERGED: dict[tuple[str, float, int], str] = {}
CONVERGENCE = [pytest.param(m, a, c, marks=pytest.mark.xfail(
    strict=True, reason=KNOWN_UNCONVERGED[m, a, c]))
    if (m, a, c) in KNOWN_UNCONVERGED else (m, a, c)
    for m in ("ngf", "dp") for a in (1.0, 2.0) for c in (20, 40)]


@pytest.mark.slow
@pytest.mark.timeout(2400)  # L0/80 alone takes up to 15 min a case (pyproject's 900 s)
@pytest.mark.parametrize("material,a,cells", CONVERGENCE)
def test_column_collapse_convergence(material, a, cells):
    """The runout changes by <= 5 % from L0/dx = cells to 2 cells (measured: a = 1: NGF
    1.456 -> 1.507 -> 1.469 (25 Dec), DP 2.039 -> 2.089 -> 2.033 (24 Dec); a = 2: NGF
    3.184 -> 3.059 -> 3.061, DP 4.337 -> 4.244 -> 4.188 at L0/dx = 20 / 40 / 80; L0/80 takes
    4-15 min a case here)."""
    r1 = column_collapse(material, a, 0.10, cells).r
    r2 = column_collapse(material, a, 0.10, 2 * cells).r
    assert abs(r2 / r1 - 1.0) <= 0.05, (
        f"{material} a={a}: r(L0/{cells}) = {r1:.3f}, r(L0/{2 * cells}) = "
        f"{r2:.3f}, change {r2 / r1 - 1:+.1%}")


# One run's runout is a draw: the collapse amplifies the jitter of the particle lattice
# (reset seed). Over 5 seeds (bench/collapse_seeds.py, 25 Dec, AVX-512 AMD EPYC) NGF's r
# has a standard deviation of 0.7 / 1.9 / 0.5 % at L0/dx = 20 / 40 / 80 (a = 1) and 0.6 /
# 0.9 % at 20 / 40 (a = 2): a single pair of runs can differ by a few per cent by the seed.
SEEDS = (1, 2, 3, 4, 5)
SEED_MEAN_CONVERGENCE = [
    # A = 2.4: 3.190 -> 3.058, -4.14 % +- 0.34 (A = 0.48: 3.117 -> 2.987, -4.19 % +- 0.46)
    ("ngf", 2.0, 20),
    # with A = 2.4 (the default since gran_sim-01e42c069a68): 1.505 -> 1.470 (-2.30 % +- 0.30,
    # 5 seeds each); with Haeri's A = 0.48 1.458 -> 1.361 (-6.7 % +- 0.9), the unresolved
    # cooperativity length (test_resolved_cooperativity_length_converges)
    ("ngf", 1.0, 40),
]


@pytest.mark.slow
@pytest.mark.timeout(7200)  # 10 collapses, 15-45 min a case
@pytest.mark.parametrize("material,a,cells", SEED_MEAN_CONVERGENCE)
def test_column_collapse_convergence_of_seed_means(material, a, cells):
    """The mean runout over 5 lattice seeds changes by <= 5 % from L0/dx = cells to 2 cells
    (L0 = 0.10 m; the single-seed test above compares two draws). 15-45 min a case."""
    means = [float(np.mean([column_collapse(material, a, 0.10, c, seed=s).r for s in SEEDS]))
             for c in (cells, 2 * cells)]
    change = means[1] / means[0] - 1.0
    assert abs(change) <= 0.05, (
        f"{material} a={a}: mean r over seeds {SEEDS}: L0/{cells} {means[0]:.3f}, "
        f"L0/{2 * cells} {means[1]:.3f}, change {change:+.1%}")


@pytest.mark.slow
@pytest.mark.timeout(2400)  # about 6 min on an idle core; the L0/80 run is most of it
def test_resolved_cooperativity_length_converges():
    """Why NGF's a = 1 runout falls from L0/dx = 40 to 80 with Haeri's A = 0.48: its
    cooperativity length A d = 0.14 mm is below every cell, so the model is local mu(I)
    there and the flow localises at the cell (the local model, A = 0, falls the same way).
    With A = 2.4 (A d = 0.72 mm) the nonlocal term spreads the flow over a length the grid
    resolves and the same step converges: seed 1 1.507 -> 1.469 (-2.6 %; seed means over
    5 seeds 1.505 -> 1.470, -2.3 % +- 0.3), the 90 % mass front 0.466 -> 0.468, against
    0.424 -> 0.405 with A = 0.48 (bench/collapse_seeds.py --set ngf.A=2.4, 25 Dec, AVX-512
    AMD EPYC). About 6 min."""
    from gran_sim.analysis import runout

    A = {"ngf": {"A": 2.4}}
    res = [column_collapse("ngf", 1.0, 0.10, c, overrides=A) for c in (40, 80)]
    r40, r80 = (x.r for x in res)
    # the 90 % mass front as a runout, (x_0.9 - x_wall - L0) / L0 (r is the 99.5 % one's)
    f40, f80 = ((runout(x.positions, 0.0, 0.9) - runout(x.positions, 0.0)) / 0.10 + x.r
                for x in res)
    msg = (f"A = 2.4: r(L0/40) = {r40:.3f}, r(L0/80) = {r80:.3f} ({r80 / r40 - 1:+.1%}); "
           f"90 % front {f40:.3f} -> {f80:.3f} ({f80 / f40 - 1:+.1%})")
    assert abs(r80 / r40 - 1.0) <= 0.05, msg
    assert abs(f80 / f40 - 1.0) <= 0.03, msg


@pytest.mark.slow
@pytest.mark.parametrize("material", ["ngf", "dp"])
def test_apic_runout_unconverged(material):
    """Why the default blends FLIP in: with pure APIC (flip_ratio = 0) the a = 1 runout
    grows by more than 5 % from L0/dx = 20 to 40 (measured with the exact SVD,
    bench/transfer_checks.py, 24 Dec: NGF 1.221 -> 1.453, +19.0 %; DP 1.832 -> 2.174,
    +18.7 %; with ti.svd NGF 1.21 -> 1.48, +22 %; DP 1.83 -> 2.16, +18 %,
    bench/validate_sim.py --flip-ratio 0)."""
    r1 = column_collapse(material, 1.0, 0.10, 20, overrides=APIC).r
    r2 = column_collapse(material, 1.0, 0.10, 40, overrides=APIC).r
    assert r2 / r1 - 1.0 > 0.10, (
        f"{material} a=1 APIC: r(L0/20) = {r1:.3f}, r(L0/40) = {r2:.3f}, "
        f"change {r2 / r1 - 1:+.1%}, expected > +10 %")


@pytest.mark.parametrize("material", ["ngf", "dp"])
def test_runout_independent_of_substep(material):
    """The default blend solver.flip_ratio = 0.99 makes the runout independent of the
    substep count: twice the substeps change r(a = 1, L0/dx = 20) by <= 2 % (measured with
    the exact SVD, bench/transfer_checks.py, 24 Dec: 1.4446 -> 1.4432 NGF, 2.0393 ->
    2.0299 DP at 367 / 734 substeps; with ti.svd 1.4306 -> 1.4345 NGF, 2.0334 -> 2.0296 DP;
    at the blend 0.98 1.4315 -> 1.4265 NGF, 2.0207 -> 2.0347 DP). With pure APIC every
    transfer removes the sub-cell velocity structure a frictional floor makes in the basal
    layer, once per substep, so at a fixed cell the runout falls with the substep count
    (DP: r = 1.95 / 1.84 / 1.71 at 196 / 367 / 734 substeps, -7.8 % per doubling; unchanged
    on a frictionless floor, 3.0556 / 3.0554; bench/floor_friction.py)."""
    auto = column_collapse(material, 1.0, 0.10, 20)
    twice = column_collapse(material, 1.0, 0.10, 20,
                            overrides={"solver": {"substeps": 2 * auto.substeps}})
    assert abs(twice.r / auto.r - 1.0) <= 0.02, (
        f"{material} a=1: r = {auto.r:.4f} at {auto.substeps} substeps, "
        f"{twice.r:.4f} at {twice.substeps} ({twice.r / auto.r - 1:+.1%})")


@pytest.mark.parametrize("material", ["ngf", "dp"])
def test_floor_friction_resolution_consistent(material):
    """Known answer: a 5 mm block dragged over the floor (box at 0.6 g, mu_w = 0.3) feels
    mu_eff = mu_w at dx = 5 mm and 2.5 mm (measured 0.2994 / 0.2992 NGF, 0.2993 / 0.2991
    DP, bench/floor_friction.py). The grid-node Coulomb floor is consistent for a sliding
    layer, also one thinner than a cell, so the unconverged APIC a = 1 runout
    (test_apic_runout_unconverged) is not a wrong sliding friction."""
    mu_w = 0.3
    coarse = sliding_friction(material, 5e-3, 5e-3, wall_friction=mu_w)
    fine = sliding_friction(material, 2.5e-3, 5e-3, wall_friction=mu_w)
    for dx, mu in ((5e-3, coarse), (2.5e-3, fine)):
        assert abs(mu / mu_w - 1.0) < 0.02, (
            f"{material} dx = {dx * 1e3} mm: effective floor friction {mu:.4f}, mu_w = {mu_w}")
    assert abs(fine / coarse - 1.0) < 0.01, (
        f"{material}: effective floor friction {coarse:.4f} (dx 5 mm) -> {fine:.4f} (2.5 mm)")


@pytest.mark.parametrize("material", ["ngf", "dp"])
def test_wide_settled_layer_comes_to_rest(material):
    res = settled_layer(material, 0.45, 0.10, seconds=1.5)
    late = float(res.max_speed[res.times > 1.0].max())
    assert res.rest_time() <= 1.0 and late < 1e-3, (
        f"{material}: max speed {late * 1e3:.2f} mm/s after 1 s, rest (< 1 mm/s) from "
        f"{res.rest_time():.2f} s")
    amp = res.surface_amplitude(0.5)
    assert amp < 1e-4, f"{material}: surface oscillation {amp * 1e3:.3f} mm after 0.5 s"
    assert res.j_error < 5e-3, (
        f"{material}: tracked J off the occupied volume by {res.j_error:.2e}")
    if material == "ngf":
        assert res.j_over_je < 1e-3, f"NGF J/J_e drifted by {res.j_over_je:.2e}"


@pytest.mark.parametrize("material", ["ngf", "dp"])
def test_settled_layer_stress_and_rest(material):
    H0, W = 0.08, 0.1
    cfg = SimConfig.from_dict(dict(material=material, scene=dict(
        box_width=W, block_width=W, block_height=H0, wall_height=0.12, n_particles=500,
        initial_stress="zero")))
    sim = Simulator(cfg, with_stress=True)
    f0 = sim.reset(3)
    for _ in range(30):
        f = sim.step(0.0)
    p_settled = f.positions.copy()
    s_yy = np.zeros(cfg.scene.n_particles)
    for k in range(90):
        f = sim.step(0.0)
        if k >= 60:  # the static stress: mean of the last 30 frames (0.5 s); a snapshot
            s_yy += f.stress[:, 1] / 30  # carries the elastic noise rho c_p v ~ 30 Pa
    drift = np.abs(f.positions - p_settled).max()
    assert drift < 0.05 * cfg.scene.dx, f"layer drifted {drift:.2e} m in 1.5 s"
    ref = -cfg.rho0 * cfg.scene.gravity * (H0 - f0.positions[:, 1])
    slope = np.polyfit(ref, s_yy, 1)[0]
    assert abs(slope - 1.0) < 0.05, f"s_yy / (rho g depth) slope {slope:.3f}"
    edges = np.linspace(0.0, H0, 5)
    depth = H0 - f0.positions[:, 1]
    for k in range(1, 4):
        sel = (depth >= edges[k]) & (depth < edges[k + 1])
        err = abs(s_yy[sel].mean() / ref[sel].mean() - 1.0)
        assert err < 0.06, f"depth bin {k}: s_yy off by {err:.1%}"


@pytest.mark.parametrize("material", ["ngf", "dp"])
def test_box_acceleration_friction_limit(material):
    W, H = 0.16, 0.04
    cfg = SimConfig.from_dict(dict(material=material, scene=dict(
        box_width=W, block_width=W, block_height=H, wall_height=0.12, n_particles=640)))
    theta = (math.degrees(math.atan(cfg.ngf.mu_s)) if material == "ngf"
             else cfg.dp.friction_angle_deg)
    betas = [0.5 * theta, theta + 15.0]
    acc = [cfg.scene.gravity * math.tan(math.radians(b)) for b in betas]
    sim = Simulator(cfg, batch=2)
    f = sim.reset(1)
    for _ in range(12):
        f = sim.step(0.0)
    before = f.positions.copy()
    for _ in range(42):
        f = sim.step(acc)
    win = (-W / 2 + 0.1 * W, W / 2 - 0.1 * W, 2 * cfg.scene.dx)
    flat = surface_angle(f.positions[0], *win)
    assert abs(flat) < 1.5, f"surface tilted by {flat:.2f} deg below the friction limit"
    assert np.abs(f.velocities[0]).max() < 0.01
    assert np.abs(f.positions[0] - before[0]).max() < 0.002
    failed = surface_angle(f.positions[1], *win)
    expected = betas[1] - theta
    assert failed < 0.0, "surface must rise toward the trailing (-x) wall"
    assert expected - 2.0 <= -failed <= expected + 12.0, (
        f"failed slope {-failed:.1f} deg, quasi-static prediction {expected:.1f} deg")


@pytest.mark.parametrize("material", ["ngf", "dp"])
def test_held_layer_rests_in_the_box_with_the_exact_svd(material):
    """Known answer: sand held at a constant box acceleration below its friction limit
    (0.15 g; tan(35 deg) = 0.70) is in elastic equilibrium, at rest in the box. With
    solver.svd = "exact" the top layer drifts by < 1e-3 mm in 1.5 s (measured 2e-4 mm NGF,
    1e-4 mm DP; any particle < 0.01 mm). With "taichi" (ti.svd drops shear stretches below
    1e-5, the 15 Pa near the surface that hold it) it creeps downstream: NGF 0.37 mm mean,
    0.94 mm max; DP 0.03 / 0.33 mm (24 Dec, AVX2-only AMD EPYC). How far it creeps depends on
    the host's arithmetic (an AVX-512 AMD EPYC, 24 Dec: NGF 0.090 mm mean, 0.59 mm max), so
    the check of the ti.svd creep asks for 20x the exact bound in the mean (0.02 mm) and
    0.1 mm for some particle: what no creep-free solver gives, on either host."""
    mean, worst = held_layer_drift(material, "exact")
    assert abs(mean) < 1e-6 and worst < 2e-5, (
        f"{material}, exact SVD: top layer drift {mean * 1e3:.4f} mm, any particle "
        f"{worst * 1e3:.4f} mm in 1.5 s at 0.15 g")
    if material == "ngf":
        mean_ti, worst_ti = held_layer_drift(material, "taichi")
        assert mean_ti < -2e-5 and worst_ti > 1e-4, (
            f"ti.svd no longer makes the held NGF layer creep (mean drift "
            f"{mean_ti * 1e3:.4f} mm, max {worst_ti * 1e3:.4f} mm): revisit solver.svd")


@pytest.mark.parametrize("material", ["ngf", "dp"])
def test_free_fall_in_accelerating_box(material):
    """Body force g - a_box: a detached block falls as a rigid body, x = -a t^2/2,
    y = y0 - g t^2/2, stress-free. Semi-implicit Euler lags by g t dt / 2 (< 1e-4 m)."""
    cfg = SimConfig.from_dict(dict(material=material, scene=dict(
        box_width=0.3, block_width=0.1, block_height=0.03, wall_height=0.2, n_particles=300)))
    sim = Simulator(cfg, with_stress=True)
    p0 = block_positions(cfg, 0) + np.array([0.0, 0.06])
    sim.reset(0, positions=p0)
    a = 2.0
    for _ in range(5):
        f = sim.step(a)
    t = 5 / 60
    g = cfg.scene.gravity
    expected = p0 + np.array([-0.5 * a * t * t, -0.5 * g * t * t])
    tol = 0.5 * math.hypot(a, g) * t * sim.dt + 1e-5
    assert np.abs(f.positions - expected).max() < tol
    np.testing.assert_allclose(f.velocities, np.broadcast_to([-a * t, -g * t], (300, 2)),
                               atol=1e-4)
    assert np.abs(f.stress).max() < 1.0


@pytest.mark.parametrize("material", ["ngf", "dp"])
def test_wall_friction_coulomb(material):
    """A flat block on the floor: below mu_w g it rides with the box; above, it slides with
    relative acceleration -(a - mu_w g) (Coulomb). Accepted: 8 % on the sliding velocity
    (MPM applies the friction on the floor nodes only; measured 4 %). Below the limit the
    block fills its box (episode 1, width 0.1 m) and stays in its geostatic K0 state: a
    block with free sides spreads until it is at active Mohr-Coulomb failure throughout
    (DP), so any tilt arctan(a / g) of the apparent gravity makes it flow (measured with
    free sides: 4.8 mm/s at 0.1 g).)"""
    mu_w = 0.3
    cfg = SimConfig.from_dict(dict(material=material, scene=dict(
        box_width=0.3, block_width=0.1, block_height=0.03, wall_height=0.1, n_particles=300,
        wall_friction=mu_w)))
    sim = Simulator(cfg, batch=2, widths=[0.3, 0.1])
    f = sim.reset(0)
    for _ in range(30):
        f = sim.step(0.0)
    x0 = f.positions[:, :, 0].mean(axis=1)
    g = cfg.scene.gravity
    acc = [0.5 * g, 0.1 * g]
    for _ in range(10):
        f = sim.step(acc)
    t = 10 / 60
    v_slide = -(acc[0] - mu_w * g) * t
    v = f.velocities[:, :, 0].mean(axis=1)
    disp = f.positions[:, :, 0].mean(axis=1) - x0
    assert abs(v[0] / v_slide - 1.0) < 0.08, f"sliding velocity {v[0]:.3f} vs {v_slide:.3f}"
    assert abs(disp[0] / (0.5 * v_slide * t) - 1.0) < 0.12
    assert abs(v[1]) < 0.003 and abs(disp[1]) < 5e-4, (
        f"block slid below the friction limit: v = {v[1]:.4f} m/s, disp = {disp[1]:.2e} m")
