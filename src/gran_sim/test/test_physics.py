"""Validation of the solver against known answers, at tiny sizes (CPU, ~1.5 min total).

Accepted bands (and why):
- Column collapse (L_inf - L0) / L0 = lambda a for a <~ 2 (Lagree, Staron & Popinet 2011,
  Eq. 3.1): published lambda = 1.2 (Lube et al. 2005, sands), 1.8 (Lajeunesse et al. 2005,
  glass beads), 2.2 (mu(I) continuum). Compared materials: NGF with glass-bead parameters
  (Dunatunga's silo set mu_s = 0.3819, mu_2 = 0.6435, I_0 = 0.278, d = 3 mm; nu = 0.36
  for elastic consistency) and Drucker-Prager sand with phi = 35 deg. Accepted:
  0.8 <= lambda <= 2.6, i.e. the published band widened by a third at the low end
  because the columns are only 10-20 cells tall (at twice the resolution the DP lambda
  rises by 15-35 %, measured), and by 15 % at the high end for the material dependence of
  the prefactor (Balmforth & Kerswell 2005). The normalised runout must also grow with a.
  The slow variant (twice the resolution) accepts 1.0 <= lambda <= 2.5. Measured (dx = 5 /
  2.5 mm): NGF 1.50-1.90 / 1.46-1.90, DP 0.90-1.51 / 1.24-1.77.
- Heap slope of the collapse deposit (middle half of its height): within [theta - 10 deg,
  theta + 2 deg] of theta = arctan(mu_s) (NGF) or phi (DP). A deposit is flow-arrested and
  lies below the static angle; measured here 3-8 deg below at dx = 5 mm.
- Settled layer: s_yy = -rho0 g (H0 - y0) (exact, y0 = reference height) within 6 % per
  depth bin below the top bin (MPM stresses are noisy within one cell of the surface) and a
  fitted slope within 5 % of 1; drift over 1.5 s (after 0.5 s of settling, 2 s in all)
  below 5 % of a cell (0.4 mm; measured 0.05 mm).
- Steady box acceleration a with beta = arctan(a / g): beta = theta / 2 -> surface flat
  within 1.5 deg and the sand at rest in the box (< 1 cm/s); beta = theta + 15 deg -> the
  surface fails toward the trailing wall (higher at -x for a > 0) with slope in
  [beta - theta - 2, beta - theta + 12] deg (an impulsive start overshoots the quasi-static
  slope beta - theta; measured +3..+5 deg).
"""

import math

import numpy as np
import pytest

from gran_sim.analysis import runout, surface_angle, surface_heights
from gran_sim.config import SimConfig
from gran_sim.solver import Simulator, block_positions

GLASS = {"mu_s": 0.3819, "mu_2": 0.6435, "I_0": 0.278, "nu": 0.36, "d": 3e-3}
ASPECTS = (0.5, 1.0, 2.0)
AREA = 0.005          # column area [m^2], the same for every aspect ratio (same n)
BOX_W = 0.35


def _collapse(material: str, n: int, seconds: float) -> tuple[SimConfig, np.ndarray]:
    """Columns of aspect ratios ASPECTS against the left wall; final positions [3, n, 2]."""
    extra = {"ngf": GLASS} if material == "ngf" else {"dp": {"friction_angle_deg": 35.0}}
    cfg = SimConfig.from_dict(dict(material=material, scene=dict(
        box_width=BOX_W, block_width=0.05, block_height=0.1, block_align="left",
        n_particles=n, wall_height=0.15), **extra))
    pos = []
    for a in ASPECTS:
        L0 = math.sqrt(AREA / a)
        c = cfg.with_overrides(scene=dict(block_width=L0, block_height=a * L0))
        pos.append(block_positions(c, 1, BOX_W))
    sim = Simulator(cfg, batch=len(ASPECTS))
    f = sim.reset(0, positions=np.stack(pos))
    for _ in range(int(round(seconds * 60))):
        f = sim.step(0.0)
    assert np.abs(f.velocities).max() < 0.02, "collapse has not come to rest"
    return cfg, f.positions


def _deposit_slope(pos: np.ndarray, dx: float) -> float:
    """Slope [deg] of the deposit surface where its height is 25..75 % of the maximum."""
    xc, h = surface_heights(pos, np.arange(-BOX_W / 2, BOX_W / 2, 2 * dx))
    ok = np.isfinite(h)
    hm = np.nanmax(h)
    sel = ok & (h > 0.25 * hm) & (h < 0.75 * hm)
    assert sel.sum() >= 3
    return -math.degrees(math.atan(np.polyfit(xc[sel], h[sel], 1)[0]))


def _check_collapse(cfg: SimConfig, pos: np.ndarray, lo: float, hi: float) -> None:
    norm = []
    for b, a in enumerate(ASPECTS):
        L0 = math.sqrt(AREA / a)
        r = (runout(pos[b], -BOX_W / 2) - L0) / L0
        lam = r / a
        assert lo <= lam <= hi, f"{cfg.material} a={a}: lambda = {lam:.2f} not in [{lo}, {hi}]"
        norm.append(r)
    assert np.all(np.diff(norm) > 0), f"runout does not grow with aspect ratio: {norm}"
    theta = (math.degrees(math.atan(cfg.ngf.mu_s)) if cfg.material == "ngf"
             else cfg.dp.friction_angle_deg)
    for b in range(len(ASPECTS)):
        slope = _deposit_slope(pos[b], cfg.scene.dx)
        assert theta - 10.0 <= slope <= theta + 2.0, (
            f"{cfg.material}: heap slope {slope:.1f} deg vs friction angle {theta:.1f} deg")


@pytest.mark.parametrize("material", ["ngf", "dp"])
def test_column_collapse_runout_and_heap(material):
    cfg, pos = _collapse(material, 800, 0.6)
    _check_collapse(cfg, pos, 0.8, 2.6)


@pytest.mark.slow
@pytest.mark.parametrize("material", ["ngf", "dp"])
def test_column_collapse_fine(material):
    """Twice the resolution: the published band with 15 % margins."""
    cfg, pos = _collapse(material, 3200, 0.7)
    _check_collapse(cfg, pos, 1.0, 2.5)


@pytest.mark.parametrize("material", ["ngf", "dp"])
def test_settled_layer_stress_and_rest(material):
    H0, W = 0.08, 0.1
    cfg = SimConfig.from_dict(dict(material=material, scene=dict(
        box_width=W, block_width=W, block_height=H0, wall_height=0.12, n_particles=500)))
    sim = Simulator(cfg, with_stress=True)
    f0 = sim.reset(3)
    for _ in range(30):
        f = sim.step(0.0)
    p_settled = f.positions.copy()
    for _ in range(90):
        f = sim.step(0.0)
    drift = np.abs(f.positions - p_settled).max()
    assert drift < 0.05 * cfg.scene.dx, f"layer drifted {drift:.2e} m in 1.5 s"
    ref = -cfg.rho0 * cfg.scene.gravity * (H0 - f0.positions[:, 1])
    s_yy = f.stress[:, 1]
    slope = np.polyfit(ref, s_yy, 1)[0]
    assert abs(slope - 1.0) < 0.05, f"s_yy / (rho g depth) slope {slope:.3f}"
    edges = np.linspace(0.0, H0, 9)
    depth = H0 - f0.positions[:, 1]
    for k in range(1, 8):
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
    (MPM applies the friction on the floor nodes only; measured 4 %)."""
    mu_w = 0.3
    cfg = SimConfig.from_dict(dict(material=material, scene=dict(
        box_width=0.3, block_width=0.1, block_height=0.03, wall_height=0.1, n_particles=300,
        wall_friction=mu_w)))
    sim = Simulator(cfg, batch=2)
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
    assert abs(v[1]) < 0.003 and abs(disp[1]) < 5e-4, "block slid below the friction limit"
