"""Validation scenes of the simulator against known answers (used by the tests, the README
physics table and bench/validate_sim.py).

- `collapse_band`: published runout band of a granular column collapse of aspect ratio a,
  r = (L_inf - L0) / L0 between Lube et al. 2005 (sands) and the mu(I) continuum (Lagree,
  Staron & Popinet 2011), each a linear law below a = 1.8 and a power law above.
- `column_collapse`: a column of width L0 and height a L0 against the left wall, released
  stress-free and run until it rests; returns runout r, H_inf / H0 and the deposit slope.
- `settled_layer`: a layer filling the box, spawned in its geostatic rest state; returns
  per-frame max speed, surface height and the volume bookkeeping (J against a grid density
  estimate, NGF J / J_e).
- `volume_ratio_estimate`: the volume the particles occupy, from a B-spline density.
- `sliding_friction`: a thin block dragged over the floor by a box acceleration above the
  friction limit; returns the effective floor friction coefficient (known answer mu_w).
- `held_layer_drift`: a layer held at a box acceleration below its friction limit; returns
  how far it creeps (known answer: it rests in the box).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from .analysis import runout, surface_heights
from .config import SimConfig

TRANSITION_A = 1.8  # aspect ratio of the regime change of both runout laws (Lube et al.)


def _config(base: dict[str, Any], overrides: dict[str, dict[str, Any]] | None) -> SimConfig:
    """SimConfig of a validation scene: `base` sections updated by `overrides` (e.g.
    {"solver": {"svd": "exact"}}), key by key within each section."""
    for key, vals in (overrides or {}).items():
        base.setdefault(key, {}).update(vals)
    return SimConfig.from_dict(base)


def lube_runout(a: float) -> float:
    """Lube et al. 2005 (sands): r = 1.2 a for a < 1.8, 1.9 a^(2/3) above [-]."""
    return 1.2 * a if a < TRANSITION_A else 1.9 * a ** (2.0 / 3.0)


def mu_i_runout(a: float) -> float:
    """mu(I) continuum (Lagree et al. 2011): r = 2.2 a for a < 1.8, 3.9 a^0.7 above [-]."""
    return 2.2 * a if a < TRANSITION_A else 3.9 * a ** 0.7


def collapse_band(a: float) -> tuple[float, float]:
    """(lower, upper) normalised runout r accepted for aspect ratio a [-]."""
    if not a > 0.0:
        raise ValueError(f"aspect ratio a = {a!r} must be > 0")
    return lube_runout(a), mu_i_runout(a)


@dataclass
class CollapseResult:
    """Final state of a column collapse (lengths normalised by L0 or H0 = a L0)."""

    a: float               # aspect ratio H0 / L0 [-]
    L0: float              # initial column width [m]
    dx: float              # grid cell [m]
    r: float               # (L_inf - L0) / L0 [-]
    h_ratio: float         # H_inf / H0 [-]
    slope_deg: float       # deposit slope where its height is 25..75 % of H_inf [deg]
    rest_time: float       # time until max |v| < rest_speed [s]
    positions: np.ndarray  # final positions [n, 2] [m]
    substeps: int          # substeps per frame


def static_angle_deg(cfg: SimConfig) -> float:
    """Static friction angle theta [deg]: arctan(mu_s) (NGF) or phi (Drucker-Prager)."""
    return (math.degrees(math.atan(cfg.ngf.mu_s)) if cfg.material == "ngf"
            else cfg.dp.friction_angle_deg)


def flow_angle_deg(cfg: SimConfig) -> float:
    """Friction angle of steady plane-strain shear flow [deg]: arctan(tau / sigma_n) on the
    shear plane when the material flows at a vanishing rate.

    NGF: arctan(mu_s) (|dev tau| / p -> mu_s as I -> 0; in simple shear with s_zz = p,
    |dev tau| = tau). Drucker-Prager: the flow rule is deviatoric and coaxial, so in steady
    simple shear the principal axes lie at 45 deg to the shear plane, sigma_n = p and
    tau = tau_bar: tau / sigma_n = 3 alpha / sqrt(2), i.e. sin(phi) for the "plane_strain"
    cone (29.8 deg for phi = 35 deg; Mohr-Coulomb's static limit phi holds only for stress
    states at rest, non-coaxial with any flow).
    """
    if cfg.material == "ngf":
        return math.degrees(math.atan(cfg.ngf.mu_s))
    return math.degrees(math.atan(3.0 * cfg.dp.alpha / math.sqrt(2.0)))


def slope_band(material: str, a: float) -> tuple[float, float]:
    """(lower, upper) deposit slope [deg] accepted for a collapse of aspect ratio a of the
    default `material`: at most theta + 2 with theta the static angle (a flow-arrested
    deposit lies below it); for a <= 1 at least theta_flow - 10 with theta_flow the angle
    of steady shear flow (`flow_angle_deg`; the failed wedge comes to rest when its slope
    falls below the angle at which it can flow: NGF theta_flow = theta = 35 deg, DP 29.8
    deg); for a >= 2 at least arctan(0.8 a^0.4 / (1 + r_mu(I)(a))) (the spread deposit's
    H_inf / L_inf)."""
    cfg = SimConfig(material=material)
    lo = (flow_angle_deg(cfg) - 10.0 if a <= 1.0
          else math.degrees(math.atan(0.8 * a ** 0.4 / (1.0 + mu_i_runout(a)))))
    return lo, static_angle_deg(cfg) + 2.0


def deposit_slope(pos: np.ndarray, x_lo: float, x_hi: float, dx: float) -> float:
    """Slope [deg] of a deposit surface where its height is 25..75 % of its maximum
    (positive: falling toward +x). pos [n, 2] [m]; bins of 2 dx between x_lo and x_hi."""
    xc, h = surface_heights(pos, np.arange(x_lo, x_hi + 1e-12, 2.0 * dx))
    ok = np.isfinite(h)
    hm = np.nanmax(h)
    sel = ok & (h > 0.25 * hm) & (h < 0.75 * hm)
    if sel.sum() < 3:
        raise ValueError(f"only {int(sel.sum())} surface bins between 25 and 75 % of the "
                         "deposit height: the deposit is too flat or too coarse to fit")
    return -math.degrees(math.atan(np.polyfit(xc[sel], h[sel], 1)[0]))


def column_collapse(material: str, a: float, L0: float, cells: int = 20,
                    overrides: dict[str, dict[str, Any]] | None = None,
                    rest_speed: float = 5e-3, t_max: float = 3.0,
                    seed: int = 1, fit_slope: bool = True,
                    on_frame: Callable[[int, Any, float], None] | None = None
                    ) -> CollapseResult:
    """Collapse of a column (width L0 [m], height a L0) released stress-free at the left
    wall of a box wide enough for the mu(I) runout; dx = L0 / cells, 4 particles per cell.

    Runs until the max particle speed falls below rest_speed [m/s] (after >= 0.5 s) or
    t_max [s]. overrides: sections of SimConfig fields (e.g. {"ngf": {"d": 1e-3}}).
    fit_slope=False skips the deposit-slope fit (slope_deg = NaN), for deposits too flat to
    fit (a frictionless floor). on_frame(k, frame, back_wall_x) is called after every frame
    k = 1, 2, ... with the solver's `Frame` (box frame) and the left wall's x [m], e.g. to
    record the collapse's history (bench/collapse_history.py).
    """
    dx = L0 / cells
    n = int(round(4.0 * a * L0 * L0 / dx ** 2))
    width = L0 * (1.0 + 1.3 * mu_i_runout(a)) + 4.0 * dx
    d: dict[str, Any] = {"material": material, "scene": {
        "box_width": width, "block_width": L0, "block_height": a * L0, "block_align": "left",
        "n_particles": n, "wall_height": a * L0 + 6.0 * dx}}
    cfg = _config(d, overrides)
    from .solver import Simulator  # taichi only when a simulation runs
    sim = Simulator(cfg)
    frame = sim.reset(seed, initial_stress="zero")
    fps = 1.0 / cfg.solver.frame_dt
    k = 0
    while True:
        frame = sim.step(0.0)
        k += 1
        if on_frame is not None:
            on_frame(k, frame, -width / 2)
        vmax = float(np.abs(frame.velocities).max())
        if (k >= 0.5 * fps and vmax < rest_speed) or k >= t_max * fps:
            break
    pos = frame.positions
    r = (runout(pos, -width / 2) - L0) / L0
    _, h = surface_heights(pos, np.arange(-width / 2, width / 2 + 1e-12, 2.0 * dx))
    return CollapseResult(a=a, L0=L0, dx=dx, r=r, h_ratio=float(np.nanmax(h)) / (a * L0),
                          slope_deg=(deposit_slope(pos, -width / 2, width / 2, dx)
                                     if fit_slope else float("nan")),
                          rest_time=k / fps, positions=pos, substeps=sim.substeps)


def sliding_friction(material: str, dx: float, thickness: float, accel_g: float = 0.6,
                     wall_friction: float = 0.3, width: float = 0.10, settle: int = 10,
                     frames: int = 12, seed: int = 0) -> float:
    """Effective Coulomb coefficient of the floor felt by a sliding block [-].

    A block `width` x `thickness` [m] (4 particles per cell of size dx [m]) rests for
    `settle` frames in a 0.4 m box, then the box accelerates at accel_g * g (above the
    friction limit wall_friction * g) for `frames` frames. A rigid Coulomb slider has the
    relative velocity v = -(a - mu_w g) t, so mu_eff = (a + v / t) / g with v the mean
    particle x velocity relative to the box at t = frames * frame_dt.
    """
    n = int(round(4.0 * width * thickness / dx ** 2))
    cfg = SimConfig.from_dict({"material": material, "scene": {
        "box_width": 0.4, "block_width": width, "block_height": thickness,
        "wall_height": thickness + 0.04, "n_particles": n, "wall_friction": wall_friction}})
    from .solver import Simulator
    sim = Simulator(cfg)
    sim.reset(seed)
    for _ in range(settle):
        sim.step(0.0)
    g = cfg.scene.gravity
    a = accel_g * g
    for _ in range(frames):
        frame = sim.step(a)
    t = frames * cfg.solver.frame_dt
    v = float(frame.velocities[:, 0].mean())
    return (a + v / t) / g


def held_layer_drift(material: str, svd: str, accel_g: float = 0.15, seed: int = 0,
                     overrides: dict[str, dict[str, Any]] | None = None
                     ) -> tuple[float, float]:
    """Creep of sand held at a constant box acceleration below its friction limit [m].

    A 0.20 m x 0.05 m layer filling a 0.20 m box (800 particles, geostatic start) rests for
    0.5 s, is held at accel_g * g for 0.5 s and then measured over the next 1.5 s: returns
    (mean x drift of the top 20 % of the particles in the middle half, max |drift| of any
    particle). Known answer: 0 (elastic equilibrium at rest in the box). svd: solver.svd.
    """
    d: dict[str, Any] = {"material": material, "solver": {"svd": svd}, "scene": {
        "box_width": 0.2, "block_width": 0.2, "block_height": 0.05, "wall_height": 0.08,
        "n_particles": 800}}
    cfg = _config(d, overrides)
    from .solver import Simulator
    sim = Simulator(cfg)
    sim.reset(seed, initial_stress="geostatic")
    for _ in range(30):
        sim.step(0.0)
    a = accel_g * cfg.scene.gravity
    for _ in range(30):
        frame = sim.step(a)
    p0 = frame.positions.copy()
    for _ in range(90):
        frame = sim.step(a)
    dp = frame.positions - p0
    top = (p0[:, 1] > np.quantile(p0[:, 1], 0.8)) & (np.abs(p0[:, 0]) < 0.05)
    return float(dp[top, 0].mean()), float(np.abs(dp).max())


def volume_ratio_estimate(pos: np.ndarray, dx: float, vol0: float) -> np.ndarray:
    """Occupied volume per particle / vol0 [n] from a quadratic B-spline density.

    The particle count is spread to the nodes with the MPM weights and interpolated back;
    for a uniform cloud of vol0 per particle this is 1 (partition of unity), so J should
    equal 1 / (this) away from free surfaces and walls (within ~2 cells it is biased low).
    pos [n, 2] [m]; dx grid cell [m]; vol0 reference volume per particle [m^2].
    """
    X = np.asarray(pos, dtype=np.float64) / dx
    base = np.floor(X - 0.5).astype(np.int64)
    fx = X - base
    w = [0.5 * (1.5 - fx) ** 2, 0.75 - (fx - 1.0) ** 2, 0.5 * (fx - 0.5) ** 2]
    off = base.min(axis=0)
    grid = np.zeros(tuple(base.max(axis=0) - off + 3))
    for i in range(3):
        for j in range(3):
            np.add.at(grid, (base[:, 0] - off[0] + i, base[:, 1] - off[1] + j),
                      w[i][:, 0] * w[j][:, 1])
    fill = np.zeros(len(X))
    for i in range(3):
        for j in range(3):
            fill += w[i][:, 0] * w[j][:, 1] * grid[base[:, 0] - off[0] + i,
                                                   base[:, 1] - off[1] + j]
    return 1.0 / (fill * vol0 / dx ** 2)


@dataclass
class LayerResult:
    """Time series of a settled layer (frames 1..F at frame_dt)."""

    times: np.ndarray        # [F] [s]
    max_speed: np.ndarray    # [F] max particle speed [m/s]
    surface: np.ndarray      # [F] mean height of the initially top 5 % particles [m]
    j_error: float           # |mean(J * occupied fraction) - 1| of interior particles, end
    j_over_je: float         # NGF: max over frames of |mean(J_p / J_p0) - 1|, J_p = J / J_e,
    #                          interior particles (> 2 cells from the walls and the surface
    #                          at the start) dense at every frame so far (J_p0 = 1 / J_e of
    #                          the geostatic start; a disconnection resets J_e, a dilation)
    substeps: int            # substeps per frame

    def rest_time(self, speed: float = 1e-3) -> float:
        """Time after which max speed stays below `speed` [m/s] (0: from the start) [s]."""
        late = np.nonzero(self.max_speed >= speed)[0]
        return float(self.times[late[-1]]) if late.size else 0.0

    def surface_amplitude(self, after: float = 0.5) -> float:
        """Half the peak-to-peak surface height after `after` seconds [m]."""
        s = self.surface[self.times > after]
        return 0.5 * float(s.max() - s.min())


def _elastic_j(sim) -> np.ndarray:
    """J_e = det(Fe) Fe_33 of episode 0 [n]."""
    return (np.linalg.det(sim.Fe.to_numpy()[0].astype(np.float64))
            * sim.fe33.to_numpy()[0].astype(np.float64))


def settled_layer(material: str, width: float = 0.45, height: float = 0.10,
                  seconds: float = 1.5, seed: int = 3,
                  overrides: dict[str, dict[str, Any]] | None = None) -> LayerResult:
    """Layer filling a box of `width` [m] to `height` [m] at the default particle spacing,
    spawned in the default (geostatic) initial state and left alone for `seconds`."""
    base = SimConfig().scene
    n = int(round(width * height / base.particle_volume))
    d: dict[str, Any] = {"material": material, "scene": {
        "box_width": width, "block_width": width, "block_height": height,
        "wall_height": height + 0.05, "n_particles": n}}
    cfg = _config(d, overrides)
    from .solver import Simulator
    sim = Simulator(cfg)
    frame = sim.reset(seed)
    top = np.argsort(frame.positions[:, 1])[-max(1, n // 20):]
    jp0 = 1.0 / _elastic_j(sim)   # initial plastic volume ratio J / J_e (J = 1 at spawn)
    frames = int(round(seconds / cfg.solver.frame_dt))
    vmax, surf, jje = [], [], []
    dx = cfg.scene.dx
    p0 = frame.positions
    always_dense = ((np.abs(p0[:, 0]) < width / 2 - 2 * dx) & (p0[:, 1] > 2 * dx)
                    & (p0[:, 1] < height - 2 * dx))   # interior, and dense at every frame
    for _ in range(frames):
        frame = sim.step(0.0)
        vmax.append(float(np.sqrt((frame.velocities ** 2).sum(-1)).max()))
        surf.append(float(frame.positions[top, 1].mean()))
        if material == "ngf":
            J = sim.J.to_numpy()[0].astype(np.float64)
            jp = J / _elastic_j(sim)
            always_dense &= sim.dense.to_numpy()[0] == 1
            sel = always_dense
            jje.append(abs(float(np.mean(jp[sel] / jp0[sel])) - 1.0))
    pos = frame.positions
    J = sim.J.to_numpy()[0].astype(np.float64)
    occ = volume_ratio_estimate(pos, dx, cfg.scene.particle_volume)
    inner = ((np.abs(pos[:, 0]) < width / 2 - 2 * dx) & (pos[:, 1] > 2 * dx)
             & (pos[:, 1] < height - 2 * dx))
    j_err = abs(float(np.mean(J[inner] / occ[inner])) - 1.0)
    times = np.arange(1, frames + 1) * cfg.solver.frame_dt
    return LayerResult(times=times, max_speed=np.array(vmax), surface=np.array(surf),
                       j_error=j_err, j_over_je=max(jje) if jje else float("nan"),
                       substeps=sim.substeps)
