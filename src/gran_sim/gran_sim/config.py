"""Configuration of the granular box simulator: frozen dataclasses in SI units.

The scene follows the "MPM Data" section of the paper (Aoyama et al.): a rectangular block
of sand spawned on the floor of an open-top rigid box that translates along x, simulated in
2D (plane strain) with MLS-MPM. All lengths are in m, times in s, stresses in Pa, densities
in kg/m^3. Densities of the continuum are per unit volume; the 2D simulation is per unit
depth (1 m) out of plane.

`SimConfig.from_dict(cfg.to_dict()) == cfg` holds and the dict is JSON-able. Every
constructor validates its fields and raises `ConfigError` naming the bad value and what is
allowed. `substep_plan(cfg)` derives the substep from the stability limits (elastic CFL
with a velocity margin, and for NGF the fluidity diffusion and reaction limits) and
rejects a configuration that cannot be stable before anything runs.

Softened stiffness: real sand has E ~ 1e7-1e8 Pa (Haeri: 1.5e7 Pa; c_p ~ 100-300 m/s,
substeps ~ 1e-5 s). Like the MPM references (Klar et al. 2016: 3.5e5 Pa) we soften the
grains, to E = 2e6 Pa: the largest value for which the 324-episode default dataset still
generates in < 30 min on 2 CPU cores (E = 2e5 Pa before: 75 substeps per frame). The P-wave
modulus is then M = K + 4G/3 = 2.69e6 Pa, the elastic wave speed c_p = 41.0 m/s, the
column mode of the 0.1 m block c_p / 4H = 103 Hz and the static strain at its bottom
rho g h / M = 0.058 %; the CFL substep at the default resolution (dx = 8.9 mm, cfl 0.4,
velocity margin 3 m/s) is 8.1e-5 s: 205 substeps per 1/60 s frame. The NGF fluidity
limits (reaction 1.4e-4 s, diffusion 9.6e-2 s) do not bind at the defaults.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

MATERIALS = ("ngf", "dp")
BLOCK_ALIGN = ("center", "left", "right")
INITIAL_STRESS = ("geostatic", "zero")
ARCHS = ("cpu", "cuda", "gpu", "vulkan", "metal")
SVDS = ("taichi", "exact")  # solver.svd choices (SolverConfig doc)


class ConfigError(ValueError):
    """A configuration value is out of its allowed range or cannot give a stable run."""


def _check_range(name: str, value: float, lo: float | None = None, hi: float | None = None,
                 lo_open: bool = False, hi_open: bool = False) -> None:
    """Raise ConfigError unless lo <(=) value <(=) hi and value is a finite number."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{name} must be a number, got {value!r}")
    if not math.isfinite(value):
        raise ConfigError(f"{name} must be finite, got {value!r}")
    if lo is not None and (value <= lo if lo_open else value < lo):
        raise ConfigError(f"{name} = {value!r} is not allowed: must be {'>' if lo_open else '>='}"
                          f" {lo}")
    if hi is not None and (value >= hi if hi_open else value > hi):
        raise ConfigError(f"{name} = {value!r} is not allowed: must be {'<' if hi_open else '<='}"
                          f" {hi}")


def _check_int(name: str, value: int, lo: int, hi: int | None = None) -> None:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(f"{name} must be an integer, got {value!r}")
    if value < lo or (hi is not None and value > hi):
        raise ConfigError(f"{name} = {value} is not allowed: must be in [{lo}, "
                          f"{'inf' if hi is None else hi}]")


def elastic_moduli(E: float, nu: float) -> tuple[float, float, float]:
    """Return (K, G, lam) in Pa from Young's modulus E [Pa] and Poisson ratio nu."""
    G = E / (2.0 * (1.0 + nu))
    K = E / (3.0 * (1.0 - 2.0 * nu))
    lam = E * nu / ((1.0 + nu) * (1.0 - 2.0 * nu))
    return K, G, lam


@dataclass(frozen=True)
class NGFMaterial:
    """Dynamic nonlocal granular fluidity (Kamrin & Henann 2015), plane strain.

    Defaults (which are whose, and why the changed ones were changed):
    - Haeri et al. 2022's sand (MPM-NGF `excav.py`): mu_s = 0.70, mu_2 = 0.9616,
      I_0 = 0.278, rho_s = 2583 kg/m^3, nu = 0.3, grain size d = 0.3 mm and
      t0 = 1e-4 s. (d = 1 mm and t0 = 2.5e-4 s before: with the stiffer skeleton and the
      geostatic start Haeri's values give a column-collapse runout closer to the published
      band, measured in the README's physics table.)
    - Changed: the nonlocal amplitude A = 2.4 (Haeri and Kamrin & Koval's glass beads:
      0.48). With 0.48 the cooperativity length A d = 0.14 mm lies below every grid cell
      the project can afford, the model is local mu(I) there, its flow localises at the cell
      and the column-collapse runout falls with the cell: -6.7 % on seed means from
      L0/dx = 40 to 80 at a = 1 (A = 0 the same). With A d = 0.72 mm (2.4 d; the
      cooperativity length A d / sqrt|mu - mu_s| of a zone near yield, ~3 mm = 10 d, is
      the width of the shear bands of sands, 10-20 d) that step is -2.3 % on 5 seeds and
      the bulk front does not move (README physics table, bench/collapse_seeds.py --set
      ngf.A=...). A = 1.2 was not enough (-4.7 %, the 90 % front -7 %).
    - Changed: E = 2e6 Pa (Haeri 1.5e7): softened so the dataset fits the time budget
      (module docstring). Packing 0.62 / critical 0.60 (Haeri 0.67 / 0.67): with the
      initial density equal to the critical one any elastic dilation of the resting block
      disconnects it; 0.62 gives rho0 = 1601.5 kg/m^3, the same bulk density as the DP
      default. g_min = 1e-6 1/s (floor of the fluidity, keeps its growth possible; 1e-3
      before let a resting layer creep at G g_min / p ~ 1/s at this stiffness) and
      g_init = 0 (the spawned block starts in its geostatic rest state).
    - The friction convention of NGF is mu(I)'s: mu = tau_bar / p (3D invariants), which
      in plane-strain flow (s_zz = in-plane mean) is tau / p in the plane, so the repose
      angle of an infinite slope in simple shear is arctan(mu_s) = 35 deg.
    The cooperativity length A d = 0.72 mm is well below the 8.9 mm default cell, so the
    nonlocal term matters most at the validation resolutions (L0/dx = 20-80).
    """

    E: float = 2.0e6            # Young's modulus of the (softened) skeleton [Pa]
    nu: float = 0.3             # Poisson ratio [-]
    rho_s: float = 2583.0       # grain (solid) density [kg/m^3]
    packing: float = 0.62       # initial solid fraction; bulk density rho0 = packing rho_s
    critical_packing: float = 0.60  # below rho_c = critical_packing rho_s: disconnected
    mu_s: float = 0.70          # static friction ratio (35.0 deg) [-]
    mu_2: float = 0.9616        # limiting friction ratio (43.9 deg) [-]
    I_0: float = 0.278          # inertial number scale [-]
    A: float = 2.4              # nonlocal amplitude [-] (Haeri 0.48; see the class doc)
    d: float = 3.0e-4           # grain diameter [m] (Haeri)
    t0: float = 1.0e-4          # fluidity relaxation time [s] (Haeri)
    g_min: float = 1.0e-6       # floor of the fluidity (keeps growth possible) [1/s]
    g_init: float = 0.0         # fluidity of the spawned block [1/s] (raised to g_min)

    def __post_init__(self) -> None:
        _check_range("ngf.E", self.E, 1.0, 1e11, lo_open=True)
        _check_range("ngf.nu", self.nu, 0.0, 0.5, hi_open=True)
        _check_range("ngf.rho_s", self.rho_s, 1.0, 2e4)
        _check_range("ngf.packing", self.packing, 0.0, 1.0, lo_open=True)
        _check_range("ngf.critical_packing", self.critical_packing, 0.0, self.packing,
                     lo_open=True)
        _check_range("ngf.mu_s", self.mu_s, 0.0, None, lo_open=True)
        _check_range("ngf.mu_2", self.mu_2, self.mu_s, None, lo_open=True)
        _check_range("ngf.I_0", self.I_0, 0.0, None, lo_open=True)
        _check_range("ngf.A", self.A, 0.0, None)
        _check_range("ngf.d", self.d, 0.0, 0.1, lo_open=True)
        _check_range("ngf.t0", self.t0, 0.0, 1.0, lo_open=True)
        _check_range("ngf.g_min", self.g_min, 0.0, 1.0)
        _check_range("ngf.g_init", self.g_init, 0.0, 1e4)
        bound = self.elastic_consistency_bound
        if self.mu_s <= bound:
            raise ConfigError(
                f"ngf.mu_s = {self.mu_s} is below the elastic-consistency bound "
                f"sqrt(3)(1-2nu)/(1+nu) = {bound:.4f} for nu = {self.nu}: a resting layer "
                "would sit above mu_s and creep. Raise mu_s or nu "
                f"(nu >= {self.min_nu_for_mu_s:.4f} for this mu_s).")

    @property
    def rho0(self) -> float:
        """Initial bulk density [kg/m^3]."""
        return self.packing * self.rho_s

    @property
    def rho_c(self) -> float:
        """Critical bulk density below which the material is disconnected [kg/m^3]."""
        return self.critical_packing * self.rho_s

    @property
    def b(self) -> float:
        """Rate coefficient b = (mu_2 - mu_s) / I_0 of the linear law mu = mu_s + b I."""
        return (self.mu_2 - self.mu_s) / self.I_0

    @property
    def elastic_consistency_bound(self) -> float:
        """tau/p of an elastic uniaxially strained layer at rest: sqrt(3)(1-2nu)/(1+nu)."""
        return math.sqrt(3.0) * (1.0 - 2.0 * self.nu) / (1.0 + self.nu)

    @property
    def min_nu_for_mu_s(self) -> float:
        """Smallest nu for which mu_s exceeds the elastic-consistency bound."""
        s3 = math.sqrt(3.0)
        return (s3 - self.mu_s) / (2.0 * s3 + self.mu_s)

    @property
    def wave_speed(self) -> float:
        """P-wave speed c_p = sqrt((K + 4G/3) / rho0) [m/s]."""
        K, G, _ = elastic_moduli(self.E, self.nu)
        return math.sqrt((K + 4.0 * G / 3.0) / self.rho0)


@dataclass(frozen=True)
class DPMaterial:
    """Drucker-Prager elastoplastic sand (Klar et al. 2016), plane strain, cohesionless.

    Return mapping in principal Hencky strain with the out-of-plane stretch tracked
    (F_33 = 1 in total). The yield cone is |dev tau|_F <= 3 alpha p, i.e.
    tau_bar / p <= 3 alpha / sqrt(2). Two matches of alpha to the friction angle phi:
    - "plane_strain" (default): the Mohr-Coulomb material of friction angle phi in plane
      strain. The flow rule is deviatoric (no dilatancy), so in plastic plane-strain flow
      s_zz = 0: p is the in-plane mean and tau_bar = tau = half the in-plane principal
      stress difference, and Mohr-Coulomb's tau / p <= sin(phi) gives
      alpha = sqrt(2) sin(phi) / 3. (tan(phi) before: a 44.4 deg Mohr-Coulomb material for
      nominal 35 deg.)
    - "klar3d": Klar et al.'s triaxial-compression match alpha = sqrt(2/3) 2 sin(phi) /
      (3 - sin(phi)); in plane strain this is much stronger (35 deg behaves like 55 deg).
    Stiffness is softened to 2e6 Pa like the NGF default so both materials run at the same
    substep (Klar et al. used 3.537e5 Pa).
    """

    E: float = 2.0e6              # Young's modulus [Pa]
    nu: float = 0.3               # Poisson ratio [-]
    rho0: float = 1601.5          # bulk density [kg/m^3] (= 0.62 * 2583, as the NGF default)
    friction_angle_deg: float = 35.0  # internal friction angle phi [deg]
    volume_correction: bool = True    # Tampubolon 2017 log-volume correction
    cone: str = "plane_strain"        # alpha match: "plane_strain" or "klar3d"

    def __post_init__(self) -> None:
        _check_range("dp.E", self.E, 1.0, 1e11, lo_open=True)
        _check_range("dp.nu", self.nu, 0.0, 0.5, hi_open=True)
        _check_range("dp.rho0", self.rho0, 1.0, 2e4)
        _check_range("dp.friction_angle_deg", self.friction_angle_deg, 0.0, 60.0, lo_open=True)
        if not isinstance(self.volume_correction, bool):
            raise ConfigError(f"dp.volume_correction must be a bool, got "
                              f"{self.volume_correction!r}")
        if self.cone not in ("plane_strain", "klar3d"):
            raise ConfigError(f"dp.cone = {self.cone!r} is not allowed: choose "
                              "'plane_strain' or 'klar3d'")

    @property
    def alpha(self) -> float:
        """Drucker-Prager cone coefficient alpha of the chosen match (see class doc)."""
        s = math.sin(math.radians(self.friction_angle_deg))
        if self.cone == "plane_strain":
            return math.sqrt(2.0) * s / 3.0
        return math.sqrt(2.0 / 3.0) * 2.0 * s / (3.0 - s)

    @property
    def wave_speed(self) -> float:
        """P-wave speed c_p = sqrt((K + 4G/3) / rho0) [m/s]."""
        K, G, _ = elastic_moduli(self.E, self.nu)
        return math.sqrt((K + 4.0 * G / 3.0) / self.rho0)


@dataclass(frozen=True)
class SceneConfig:
    """Box and sand block. Box frame: origin at the bottom centre of the inner floor.

    The block has a fixed size independent of the box width, so every episode of a design
    has the same particle count. Particles sit on a jittered lattice of spacing
    sqrt(block area / n); the grid cell follows from particles_per_cell.
    """

    box_width: float = 0.40        # inner width of the box [m]
    wall_height: float = 0.25      # height of the side walls above the floor [m]
    block_width: float = 0.20      # width of the spawned sand block [m]
    block_height: float = 0.10     # height of the spawned sand block [m]
    block_align: str = "center"    # block placement: "center", "left" or "right" wall
    n_particles: int = 1000        # number of sand particles
    particles_per_cell: float = 4.0  # particles per grid cell (sets dx)
    jitter: float = 0.3            # uniform lattice jitter, fraction of the spacing [-]
    wall_friction: float = 0.3     # Coulomb friction coefficient of floor and walls [-]
    gravity: float = 9.81          # gravitational acceleration (along -y) [m/s^2]
    box_start: tuple[float, float] = (0.5, 0.0)  # world position of the box origin [m]
    n_floor_points: int = 17       # wall particles along the floor (for the learned model)
    n_wall_points: int = 12        # wall particles along each side wall
    initial_stress: str = "geostatic"  # spawned block: "geostatic" (at rest) or "zero"

    def __post_init__(self) -> None:
        _check_range("scene.box_width", self.box_width, 0.0, 10.0, lo_open=True)
        _check_range("scene.wall_height", self.wall_height, 0.0, 10.0, lo_open=True)
        _check_range("scene.block_width", self.block_width, 0.0, self.box_width, lo_open=True)
        _check_range("scene.block_height", self.block_height, 0.0, self.wall_height,
                     lo_open=True)
        if self.block_align not in BLOCK_ALIGN:
            raise ConfigError(f"scene.block_align = {self.block_align!r} is not allowed: "
                              f"choose one of {BLOCK_ALIGN}")
        _check_int("scene.n_particles", self.n_particles, 16, 10_000_000)
        _check_range("scene.particles_per_cell", self.particles_per_cell, 1.0, 16.0)
        _check_range("scene.jitter", self.jitter, 0.0, 0.45)
        _check_range("scene.wall_friction", self.wall_friction, 0.0, 10.0)
        _check_range("scene.gravity", self.gravity, 0.0, 100.0)
        if len(self.box_start) != 2:
            raise ConfigError(f"scene.box_start must have 2 entries, got {self.box_start!r}")
        for i, v in enumerate(self.box_start):
            _check_range(f"scene.box_start[{i}]", v)
        object.__setattr__(self, "box_start", (float(self.box_start[0]),
                                               float(self.box_start[1])))
        _check_int("scene.n_floor_points", self.n_floor_points, 2, 10_000)
        _check_int("scene.n_wall_points", self.n_wall_points, 2, 10_000)
        if self.initial_stress not in INITIAL_STRESS:
            raise ConfigError(f"scene.initial_stress = {self.initial_stress!r} is not allowed: "
                              f"choose one of {INITIAL_STRESS}")

    @property
    def particle_spacing(self) -> float:
        """Lattice spacing of the spawned block [m]."""
        return math.sqrt(self.block_width * self.block_height / self.n_particles)

    @property
    def dx(self) -> float:
        """Grid cell size [m]: particles_per_cell particles per dx^2 in the block."""
        return self.particle_spacing * math.sqrt(self.particles_per_cell)

    @property
    def particle_volume(self) -> float:
        """Reference area of one particle (volume per unit depth) [m^2]."""
        return self.block_width * self.block_height / self.n_particles


@dataclass(frozen=True)
class SolverConfig:
    """Time stepping and backend.

    The substep is frame_dt / n with the smallest n that satisfies every stability limit
    (see `substep_plan`); `dt` or `substeps` force it instead and are checked against the
    limits. `velocity_margin` is the largest particle speed relative to the box the elastic
    CFL allows for: dt <= cfl dx / (c_p + velocity_margin).

    `flip_ratio` blends the particle velocity update of G2P: v_p = flip_ratio (v_p + grid
    velocity change) + (1 - flip_ratio) APIC velocity (the affine matrix C stays APIC's).
    The default 0.99 (the dataset's and the reference model's since simulator
    gran_sim-470bb3655d6c) is the first blend under which the column-collapse runout
    converged for both materials, within 3.4 % from L0/dx = 20 to 40 at a = 1 and a = 2
    (bench/flip_convergence.py 0.99, 15 Dec); NGF a = 2 is marginal and host-dependent
    (-5.5 % on another CPU, bench/results/validate_sim.json). 0 is pure APIC, the simulator
    before: each APIC transfer removes the sub-cell part of the velocity field, which a
    frictional floor creates in the basal layer every substep; with the elastic CFL's 367
    substeps per frame that dissipation shortens a runout at a fixed cell (r(a = 1, DP)
    1.95 / 1.84 / 1.71 at 196 / 367 / 734 substeps) and makes it converge slowly (+18-22 %
    from L0/dx = 20 to 40).

    `svd` chooses the 2x2 singular value decomposition of the elastic deformation gradient in
    the constitutive update. "exact" (the default, the dataset's and the reference model's,
    from gran_sim-1156e80d8924 on) is `gran_sim.materials.svd2d`, exact for every anisotropy.
    "taichi" is `ti.svd`, the simulator before (gran_sim-470bb3655d6c): it takes a polar
    stretch whose off-diagonal is below 1e-5 (absolute) for diagonal and returns its
    diagonal, so each substep drops an elastic shear stretch below 1e-5: an elastic shear
    strain that grows by less than 1e-5 per substep (shear rates below about 0.2 1/s at the
    default substep) never builds up, up to 2 G 1e-5 = 15 Pa of shear stress is lost
    (gran_sim/test/test_materials.py), and sand held below its friction limit creeps
    (bench/svd_effect.py; the README's "The 2x2 SVD").
    """

    frame_dt: float = 1.0 / 60.0   # time between recorded frames [s]
    cfl: float = 0.4               # CFL number of the elastic limit [-]
    velocity_margin: float = 3.0   # expected max particle speed in the box frame [m/s]
    dt: float | None = None        # forced substep [s] (None: automatic)
    substeps: int | None = None    # forced substeps per frame (None: automatic)
    max_substeps: int = 4000       # refuse configurations needing more substeps per frame
    grid_margin: int = 3           # grid cells outside the walls and below the floor
    arch: str = "cpu"              # taichi backend: "cpu" (default) or "cuda"/"gpu"/...
    flip_ratio: float = 0.99       # FLIP share of the G2P velocity update (0: pure APIC)
    svd: str = "exact"             # 2x2 SVD of Fe: "exact" (svd2d) or "taichi" (ti.svd)

    def __post_init__(self) -> None:
        _check_range("solver.frame_dt", self.frame_dt, 0.0, 1.0, lo_open=True)
        _check_range("solver.cfl", self.cfl, 0.0, 1.0, lo_open=True)
        _check_range("solver.velocity_margin", self.velocity_margin, 0.0, 1e3)
        if self.dt is not None:
            _check_range("solver.dt", self.dt, 0.0, self.frame_dt, lo_open=True)
        if self.substeps is not None:
            _check_int("solver.substeps", self.substeps, 1)
        if self.dt is not None and self.substeps is not None:
            raise ConfigError("solver.dt and solver.substeps are both set: set at most one")
        _check_int("solver.max_substeps", self.max_substeps, 1, 1_000_000)
        _check_int("solver.grid_margin", self.grid_margin, 3, 64)
        _check_range("solver.flip_ratio", self.flip_ratio, 0.0, 1.0, hi_open=True)
        if self.arch not in ARCHS:
            raise ConfigError(f"solver.arch = {self.arch!r} is not allowed: choose one of "
                              f"{ARCHS}")
        if self.svd not in SVDS:
            raise ConfigError(f"solver.svd = {self.svd!r} is not allowed: choose one of "
                              f"{SVDS}")


@dataclass(frozen=True)
class SimConfig:
    """Complete simulator configuration (material choice, both materials, scene, solver).

    settle_frames = C+1 uncontrolled frames, controlled_steps = N (see ARCHITECTURE.md):
    an episode has settle_frames + controlled_steps frames.
    """

    material: str = "ngf"          # "ngf" (default, the paper's MPM-NGF) or "dp"
    ngf: NGFMaterial = field(default_factory=NGFMaterial)
    dp: DPMaterial = field(default_factory=DPMaterial)
    scene: SceneConfig = field(default_factory=SceneConfig)
    solver: SolverConfig = field(default_factory=SolverConfig)
    settle_frames: int = 6
    controlled_steps: int = 90

    def __post_init__(self) -> None:
        if self.material not in MATERIALS:
            raise ConfigError(f"material = {self.material!r} is not allowed: choose one of "
                              f"{MATERIALS}")
        for name, typ in (("ngf", NGFMaterial), ("dp", DPMaterial), ("scene", SceneConfig),
                          ("solver", SolverConfig)):
            if not isinstance(getattr(self, name), typ):
                raise ConfigError(f"{name} must be a {typ.__name__}, got "
                                  f"{type(getattr(self, name)).__name__}")
        _check_int("settle_frames", self.settle_frames, 1, 10_000)
        _check_int("controlled_steps", self.controlled_steps, 0, 1_000_000)
        substep_plan(self)  # raises ConfigError if no stable substep exists

    @property
    def num_frames(self) -> int:
        """Frames per episode F = settle_frames + controlled_steps."""
        return self.settle_frames + self.controlled_steps

    @property
    def rho0(self) -> float:
        """Initial bulk density of the selected material [kg/m^3]."""
        return self.ngf.rho0 if self.material == "ngf" else self.dp.rho0

    @property
    def particle_mass(self) -> float:
        """Mass of one particle per unit depth [kg/m]."""
        return self.rho0 * self.scene.particle_volume

    def replace(self, **changes: Any) -> SimConfig:
        """Return a copy with top-level fields replaced (validated again)."""
        return dataclasses.replace(self, **changes)

    def with_overrides(self, **sections: dict[str, Any]) -> SimConfig:
        """Return a copy with fields of sections replaced, e.g. scene={"n_particles": 500}."""
        d = self.to_dict()
        for sec, vals in sections.items():
            if sec not in d:
                raise ConfigError(f"unknown config section {sec!r}: choose one of {list(d)}")
            if isinstance(d[sec], dict):
                d[sec].update(vals)
            else:
                d[sec] = vals
        return SimConfig.from_dict(d)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able nested dict (tuples become lists)."""
        d = dataclasses.asdict(self)
        d["scene"]["box_start"] = list(d["scene"]["box_start"])
        return d

    @staticmethod
    def from_dict(d: dict[str, Any]) -> SimConfig:
        """Build from a (possibly partial) nested dict; unknown keys raise ConfigError."""
        if not isinstance(d, dict):
            raise ConfigError(f"SimConfig.from_dict needs a dict, got {type(d).__name__}")
        sections = {"ngf": NGFMaterial, "dp": DPMaterial, "scene": SceneConfig,
                    "solver": SolverConfig}
        top = {f.name for f in dataclasses.fields(SimConfig)}
        kwargs: dict[str, Any] = {}
        for key, val in d.items():
            if key not in top:
                raise ConfigError(f"unknown config key {key!r}: allowed {sorted(top)}")
            if key in sections:
                cls = sections[key]
                if not isinstance(val, dict):
                    raise ConfigError(f"config section {key!r} must be a dict, got {val!r}")
                names = {f.name for f in dataclasses.fields(cls)}
                bad = set(val) - names
                if bad:
                    raise ConfigError(f"unknown keys {sorted(bad)} in section {key!r}: "
                                      f"allowed {sorted(names)}")
                val = dict(val)
                if key == "scene" and "box_start" in val:
                    val["box_start"] = tuple(val["box_start"])
                kwargs[key] = cls(**val)
            else:
                kwargs[key] = val
        return SimConfig(**kwargs)


@dataclass(frozen=True)
class SubstepPlan:
    """Substep chosen for a configuration and the limits it was checked against [s]."""

    dt: float                      # substep [s]
    substeps: int                  # substeps per frame
    limits: dict[str, float]       # name -> largest stable substep [s]

    @property
    def binding(self) -> str:
        """Name of the most restrictive limit."""
        return min(self.limits, key=self.limits.get)


def stability_limits(cfg: SimConfig, box_width: float | None = None) -> dict[str, float]:
    """Largest stable substep [s] for each limit of the configuration.

    - elastic_cfl: cfl dx / (c_p + velocity_margin), c_p = sqrt((K + 4G/3)/rho0).
    - ngf_diffusion: dx^2 t0 / (4 A^2 d^2), explicit 5-point Laplacian in 2D.
    - ngf_reaction: t0 / max|mu - mu_s| with mu in [0, mu_2]; the growth term of the
      fluidity equation is explicit (decay and the quadratic term are implicit).
    """
    del box_width  # the limits do not depend on the box width
    dx = cfg.scene.dx
    mat = cfg.ngf if cfg.material == "ngf" else cfg.dp
    c_p = mat.wave_speed
    limits = {"elastic_cfl": cfg.solver.cfl * dx / (c_p + cfg.solver.velocity_margin)}
    if cfg.material == "ngf":
        m = cfg.ngf
        if m.A > 0.0:
            limits["ngf_diffusion"] = dx * dx * m.t0 / (4.0 * m.A ** 2 * m.d ** 2)
        limits["ngf_reaction"] = m.t0 / max(m.mu_s, m.mu_2 - m.mu_s)
    return limits


def substep_plan(cfg: SimConfig) -> SubstepPlan:
    """Choose the substep (frame_dt / integer) and check it against every stability limit.

    Raises ConfigError naming the violated limit when a forced dt or substep count is above
    a limit, or when the automatic choice would need more than solver.max_substeps.
    """
    s = cfg.solver
    limits = stability_limits(cfg)
    dt_max = min(limits.values())
    binding = min(limits, key=limits.get)
    if s.dt is not None:
        n = max(1, round(s.frame_dt / s.dt))
        if abs(n * s.dt - s.frame_dt) > 1e-9 * s.frame_dt:
            raise ConfigError(f"solver.dt = {s.dt} does not divide frame_dt = {s.frame_dt}: "
                              f"use frame_dt / integer (e.g. {s.frame_dt / n!r})")
    elif s.substeps is not None:
        n = s.substeps
    else:
        n = max(1, math.ceil(s.frame_dt / dt_max * (1.0 - 1e-12)))
    dt = s.frame_dt / n
    if n > s.max_substeps:
        raise ConfigError(f"{n} substeps per frame needed (limit {binding} = {dt_max:.3e} s) "
                          f"exceeds solver.max_substeps = {s.max_substeps}")
    broken = [f"{name} = {lim:.3e} s" for name, lim in limits.items()
              if dt > lim * (1.0 + 1e-9)]
    if broken:
        raise ConfigError(f"substep dt = {dt:.3e} s breaks the stability limit(s) "
                          f"{', '.join(broken)}: use at least "
                          f"{math.ceil(s.frame_dt / dt_max)} substeps per frame")
    return SubstepPlan(dt=dt, substeps=n, limits=limits)
