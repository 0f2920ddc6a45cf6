"""2D MLS-MPM (Hu et al. 2018) of sand in a translating open-top box, batched over episodes.

Pipeline of one substep (all episodes of the batch in one launch per stage):
P2G (quadratic B-splines, APIC/MLS affine momentum, Kirchhoff stress force) -> grid update
(body force g - a_box in the box frame, floor and side walls as static separating Coulomb
boundaries) -> [NGF: 5-point Laplacian of the fluidity on the grid] -> G2P (velocity, affine
matrix, advection, clamping to the box, constitutive update in principal Hencky strain).
The G2P velocity blends FLIP into APIC's with f = cfg.solver.flip_ratio (default 0.99; 0 is
pure APIC): v_p = f (v_p + interpolated grid velocity change of the substep) + (1 - f)
v_APIC, which keeps the sub-cell velocity structure APIC drops once per substep (see
SolverConfig).

The simulation runs in the box frame (origin: bottom centre of the inner floor, axes of the
world): the box only translates, so the frame is non-inertial without Coriolis or
centrifugal terms and the walls are static. The box itself is integrated exactly in the
world frame (float64): with the command a_k held over the frame,
b_{k+1} = b_k + v_k T + a_k T^2 / 2, v_{k+1} = v_k + a_k T, T = frame_dt. (The learned model
and DDP use the finite-difference b_{k+1} = 2 b_k - b_{k-1} + a_k T^2, which the exact
trajectory satisfies up to (a_k - a_{k-1}) T^2 / 2 per frame; frame positions are reported
from the exact integration.)

Determinism: the grid transfers accumulate in fixed point with integer atomics (mass
resolution 6e-8 particle masses, momentum 1e-6 m/s per particle), so the result does not
depend on the order of the atomic additions: same config + seed => bitwise identical
frames on a given backend, for any number of CPU threads.

Precision: positions, velocities and stresses are float32; the deformation (elastic
gradient Fe, Fe_33, total J) and the strain update are float64. At E = 2e6 Pa the elastic
strains are ~1e-4 and a second has ~1.2e4 substeps: float32 rounding of Fe (1e-7 per
substep) drifted the volume ratio J / J_e of a resting NGF layer by 1.3e-3 in 1.5 s and
made it creep by 0.1 mm/s; in float64 both vanish (2.6e-9, 5 um/s) at +3 % run time.

Initial state: a spawned block starts in its geostatic (oedometric) rest state
(`geostatic_strain`, cfg.scene.initial_stress), J = 1 (the spawn lattice gives every
particle exactly its volume block_area / n).

Walls extend up to the top of the grid (`grid_margin` - 2 >= 1 cells above `wall_height`);
a particle that reaches it or ends further than one cell outside a wall (it is clamped
back inside in any case), a NaN, or a particle speed breaking the CFL condition raises
`SimulationError` naming the frame and the episode.
"""


import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import taichi as ti

from .config import ConfigError, SimConfig, elastic_moduli, substep_plan
from .materials import dp_project, kirchhoff, mc_plane_project, ngf_update, svd2d
from .ti_backend import ensure_taichi, single_cpu_thread

# Fixed-point grid accumulators (integer atomics: order-independent, hence deterministic).
# Mass: weight * 2^24 in the low 30 bits, the dense-particle (NGF) part in the bits above.
# Momentum per particle mass: x and y, each weight * v * 2^20 as a signed 32-bit sum, packed
# into one int64 (x + y * 2^32; valid while |sum w v| < 2048 m/s at a node).
MASS_SCALE = float(2 ** 24)
MASS_BITS = 30
MOM_SCALE = float(2 ** 20)
G_SCALE = float(2 ** 24)


class SimulationError(RuntimeError):
    """The simulation became unstable (NaN, particle escaping the box or the grid)."""


@dataclass
class Frame:
    """State of the batch at one frame (batch axis dropped when the simulator has batch=1).

    positions: [n, 2] or [B, n, 2] particle positions in the box frame [m] (float64)
    box_pos, box_vel, box_acc: [2] or [B, 2] box origin in the world frame [m], its velocity
      [m/s], and the acceleration applied from the previous frame to this one [m/s^2]
    velocities: [n, 2] or [B, n, 2] particle velocities relative to the box [m/s]
    stress: None, or [n, 3] / [B, n, 3] Cauchy stress (s_xx, s_yy, s_xy) [Pa], tension > 0
    """

    step: int
    time: float
    positions: np.ndarray
    box_pos: np.ndarray
    box_vel: np.ndarray
    box_acc: np.ndarray
    velocities: np.ndarray
    stress: np.ndarray | None = None


def block_positions(cfg: SimConfig, seed: int, box_width: float | None = None) -> np.ndarray:
    """Spawned rectangular block: jittered lattice of exactly n particles, box frame [n, 2].

    Rows of nx = round(block_width / s) particles (s = sqrt(area / n)) fill the block from
    the floor up, each particle's cell having exactly the particle volume area / n (so the
    tracked volume J = 1 is the volume the particles occupy): full rows of height
    sy = area / (n sx), sx = block_width / nx, and a last, thinner row of the rem = n mod nx
    remaining particles spread evenly over the width. Each particle is jittered uniformly
    by +-jitter/2 of its cell (seeded numpy Generator).
    """
    sc = cfg.scene
    width = sc.box_width if box_width is None else box_width
    n = sc.n_particles
    s = sc.particle_spacing
    vol = sc.particle_volume
    nx = min(n, max(1, int(round(sc.block_width / s))))
    full, rem = divmod(n, nx)
    pts = np.empty((n, 2))
    cell = np.empty((n, 2))
    k = 0
    y0 = 0.0
    for r in range(full + (1 if rem else 0)):
        m = nx if r < full else rem
        sx = sc.block_width / m
        sy = vol / sx
        pts[k:k + m, 0] = (np.arange(m) + 0.5) * sx
        pts[k:k + m, 1] = y0 + 0.5 * sy
        cell[k:k + m] = (sx, sy)
        y0 += sy
        k += m
    rng = np.random.default_rng(seed)
    pts += (rng.random((n, 2)) - 0.5) * sc.jitter * cell
    if sc.block_align == "center":
        x0 = -0.5 * sc.block_width
    elif sc.block_align == "left":
        x0 = -0.5 * width
    else:
        x0 = 0.5 * width - sc.block_width
    pts[:, 0] += x0
    return pts


def wall_points(cfg: SimConfig, box_width: float | None = None) -> np.ndarray:
    """Rigid box particles in the box frame [n_floor + 2 n_wall, 2] (floor, left, right).

    The count does not depend on the width: floor points span the inner width evenly,
    wall points span 0..wall_height evenly above the floor corners.
    """
    sc = cfg.scene
    w = sc.box_width if box_width is None else box_width
    floor = np.stack([np.linspace(-w / 2, w / 2, sc.n_floor_points),
                      np.zeros(sc.n_floor_points)], axis=1)
    ys = np.linspace(0.0, sc.wall_height, sc.n_wall_points + 1)[1:]
    left = np.stack([np.full_like(ys, -w / 2), ys], axis=1)
    right = np.stack([np.full_like(ys, w / 2), ys], axis=1)
    return np.concatenate([floor, left, right], axis=0)


def local_surface(pos: np.ndarray, spacing: float) -> np.ndarray:
    """Free-surface height above each particle [n] [m] of a resting cloud pos [n, 2].

    Bins x with width 2 * spacing; the surface of a bin is its highest particle plus half a
    spacing (the top row's share of the volume).
    """
    pos = np.asarray(pos, dtype=np.float64)
    w = 2.0 * spacing
    idx = np.floor((pos[:, 0] - pos[:, 0].min()) / w).astype(np.int64)
    top = np.full(idx.max() + 1, -np.inf)
    np.maximum.at(top, idx, pos[:, 1])
    return top[idx] + 0.5 * spacing


def geostatic_strain(depth: np.ndarray, rho: float, gravity: float, M: float) -> np.ndarray:
    """Vertical Hencky strain [n] of the uniaxially compressed (oedometric) rest state.

    depth [n] below the free surface [m]; rho bulk density [kg/m^3]; M = K + 4G/3 the
    P-wave (oedometric) modulus [Pa]. The Cauchy stress is s_yy = -rho g depth and
    s_xx = s_zz = K0 s_yy with K0 = nu / (1 - nu) (0.43 for nu = 0.3, the same as Jaky's
    1 - sin(35 deg) = 0.43): the state a layer reaches by settling elastically, so a block
    spawned with it starts in equilibrium instead of ringing at c_p / 4H. Kirchhoff
    tau_yy = M e_yy = J_e s_yy with J_e = exp(e_yy), solved by fixed-point iteration.
    """
    s_yy = -rho * gravity * np.maximum(np.asarray(depth, dtype=np.float64), 0.0)
    e = s_yy / M
    for _ in range(4):
        e = s_yy * np.exp(e) / M
    return e


@ti.func
def _collide(v, n, mu: ti.template()):
    """Separating Coulomb contact with a static wall of inward normal n."""
    vn = v.dot(n)
    out = v
    if vn < 0.0:
        vt = v - vn * n
        vtn = vt.norm()
        scale = 0.0
        if vtn > 1e-12:
            scale = ti.max(vtn + mu * vn, 0.0) / vtn
        out = vt * scale
    return out


@ti.func
def _unpack_velocity(packed, inv_m):
    """Grid velocity [m/s] from a packed fixed-point momentum (x + y 2^32) and
    inv_m = MASS_SCALE / (MOM_SCALE * fixed-point mass)."""
    lo = packed & ti.i64(4294967295)
    if lo >= ti.i64(2147483648):
        lo -= ti.i64(4294967296)
    hi = (packed - lo) // ti.i64(4294967296)
    return ti.Vector([ti.cast(ti.cast(lo, ti.f64) * inv_m, ti.f32),
                      ti.cast(ti.cast(hi, ti.f64) * inv_m, ti.f32)])


@ti.data_oriented
class Simulator:
    """Batched 2D MLS-MPM simulator of sand in a translating open-top box.

    Args:
      cfg: SimConfig (material "ngf" or "dp").
      arch: taichi backend, "cpu" (default) or "cuda"/"gpu"/...; initialised once per
        process by `ensure_taichi`.
      batch: number B of independent episodes advanced together (same particle count).
      widths: [B] inner box widths [m] (default: cfg.scene.box_width for all).

    The boundary to the outside is numpy: `reset(seed)` and `step(accel_x)` return `Frame`.
    """

    def __init__(self, cfg: SimConfig, arch: str | None = None, batch: int = 1,
                 widths: Sequence[float] | None = None, with_stress: bool = False) -> None:
        if not isinstance(cfg, SimConfig):
            raise TypeError(f"cfg must be a SimConfig, got {type(cfg).__name__}")
        if isinstance(batch, bool) or not isinstance(batch, int) or batch < 1:
            raise ValueError(f"batch = {batch!r} is not allowed: must be an integer >= 1")
        self.cfg = cfg
        self.batch = batch
        self.with_stress = with_stress
        ensure_taichi(arch or cfg.solver.arch)
        sc = cfg.scene
        if widths is None:
            widths = [sc.box_width] * batch
        widths = np.asarray(widths, dtype=np.float64).reshape(-1)
        if widths.shape[0] != batch:
            raise ValueError(f"widths has {widths.shape[0]} entries, batch is {batch}")
        if np.any(widths < sc.block_width) or not np.all(np.isfinite(widths)):
            raise ConfigError(f"box widths {widths.tolist()} must be finite and >= "
                              f"block_width = {sc.block_width} m")
        self.widths = widths
        self.max_width = float(widths.max())
        plan = substep_plan(cfg)
        self.plan = plan
        self.n = sc.n_particles
        self.dx = sc.dx
        self.inv_dx = 1.0 / self.dx
        self.dt = plan.dt
        self.substeps = plan.substeps
        m = cfg.solver.grid_margin
        w_max = float(widths.max())
        # Grid node (i, j) sits at box-frame position ((i - ox) dx, (j - oy) dx): the box
        # centre and the floor are always on nodes, so results do not depend on the grid
        # size (bitwise), only on the episode's own width.
        self.ox = int(math.ceil(0.5 * w_max / self.dx)) + m
        self.oy = m
        self.nx = 2 * self.ox + 1
        self.ny = int(math.ceil(sc.wall_height / self.dx)) + 2 * m + 1
        # highest particle position whose stencil stays on the grid (>= wall_height + dx)
        self.ceiling_y = float((self.ny - 1 - m - 2) * self.dx)
        self.rho0 = cfg.rho0
        self.vol0 = sc.particle_volume
        self.mu_w = float(sc.wall_friction)
        self.flip = float(cfg.solver.flip_ratio)
        self.exact_svd = cfg.solver.svd == "exact"
        # one CPU thread: P2G, grid update and G2P as serial loops (no task dispatch; the P2G
        # with plain, non-atomic integer additions); the fixed-point sums are exact and no
        # other arithmetic changes, so the result is the same bit for bit
        self.serial_loops = single_cpu_thread()
        self.gravity = float(sc.gravity)
        self.stress_coef = self.dt * 4.0 * self.inv_dx ** 2 / self.rho0
        self.is_ngf = cfg.material == "ngf"
        mat = cfg.ngf if self.is_ngf else cfg.dp
        self.K, self.G, self.lam = elastic_moduli(mat.E, mat.nu)
        self.c_p = mat.wave_speed
        if self.is_ngf:
            ng = cfg.ngf
            self.rho_c, self.rho_s = ng.rho_c, ng.rho_s
            self.mu_s, self.mu_2, self.b_coef = ng.mu_s, ng.mu_2, ng.b
            self.A2d2 = (ng.A * ng.d) ** 2
            self.d_grain, self.t0, self.g_min = ng.d, ng.t0, ng.g_min
        else:
            self.alpha = cfg.dp.alpha
            self.plane_mc = cfg.dp.cone == "plane_strain"
            self.sin_phi = math.sin(math.radians(cfg.dp.friction_angle_deg))
            self.vol_corr = cfg.dp.volume_correction
        self._allocate()
        self.set_widths(widths)
        self.frame_index = -1
        self.time = 0.0
        self.box_pos = np.zeros((batch, 2))
        self.box_vel = np.zeros((batch, 2))
        self.box_acc = np.zeros((batch, 2))

    def set_widths(self, widths: Sequence[float]) -> None:
        """Set the inner box widths [B] [m] (<= the largest width given at construction,
        which sized the grid); takes effect for the next reset()."""
        w = np.asarray(widths, dtype=np.float64).reshape(-1)
        sc = self.cfg.scene
        if w.shape[0] != self.batch:
            raise ValueError(f"widths has {w.shape[0]} entries, batch is {self.batch}")
        if (not np.all(np.isfinite(w)) or np.any(w < sc.block_width)
                or np.any(w > self.max_width * (1 + 1e-12))):
            raise ConfigError(f"box widths {w.tolist()} must lie in [block_width = "
                              f"{sc.block_width}, grid width {self.max_width}] m")
        self.widths = w
        self.wall_lo.from_numpy((-0.5 * w).astype(np.float32))
        self.wall_hi.from_numpy((0.5 * w).astype(np.float32))
        self.frame_index = -1

    # ------------------------------------------------------------------ fields
    def _allocate(self) -> None:
        B, n, nx, ny = self.batch, self.n, self.nx, self.ny
        f32, i64 = ti.f32, ti.i64
        self.x = ti.Vector.field(2, f32, shape=(B, n))       # position in box frame [m]
        self.v = ti.Vector.field(2, f32, shape=(B, n))       # velocity in box frame [m/s]
        self.C = ti.Matrix.field(2, 2, f32, shape=(B, n))    # affine velocity [1/s]
        f64 = ti.f64  # deformation in double: strains ~1e-4 over ~1e4 substeps per second
        self.Fe = ti.Matrix.field(2, 2, f64, shape=(B, n))   # in-plane elastic gradient
        self.fe33 = ti.field(f64, shape=(B, n))              # out-of-plane elastic stretch
        self.J = ti.field(f64, shape=(B, n))                 # total volume ratio
        self.tau = ti.Matrix.field(2, 2, f32, shape=(B, n))  # in-plane Kirchhoff [Pa]
        self.aux = ti.field(f32, shape=(B, n))   # NGF: fluidity g [1/s]; DP: log-volume corr.
        self.mu = ti.field(f32, shape=(B, n))    # NGF: stress ratio; DP: unused
        self.dense = ti.field(ti.i32, shape=(B, n))
        self.gm = ti.field(i64, shape=(B, nx, ny))   # packed fixed-point mass (all | dense)
        self.gp = ti.field(i64, shape=(B, nx, ny))   # packed fixed-point momentum / m_p
        self.gv = ti.Vector.field(2, f32, shape=(B, nx, ny))  # grid velocity [m/s]
        if self.flip > 0.0:
            # flip_ratio > 0: packed momentum / m_p without the stress term, and the grid
            # velocity change of the substep (body force, stress, boundaries) [m/s]
            self.gp0 = ti.field(i64, shape=(B, nx, ny))
            self.gdv = ti.Vector.field(2, f32, shape=(B, nx, ny))
        if self.is_ngf:
            self.ggm = ti.field(i64, shape=(B, nx, ny))      # fluidity * dense mass
            self.gg = ti.field(f32, shape=(B, nx, ny))       # grid fluidity (-1: empty)
            self.glap = ti.field(f32, shape=(B, nx, ny))     # Laplacian of g
        self.body = ti.Vector.field(2, f32, shape=B)          # g - a_box [m/s^2]
        self.wall_lo = ti.field(f32, shape=B)                 # box x of the left wall [m]
        self.wall_hi = ti.field(f32, shape=B)                 # box x of the right wall [m]
        self.escaped = ti.field(ti.i32, shape=B)              # particles escaping this frame

    # ------------------------------------------------------------------ kernels
    @ti.func
    def _p2g(self):
        ti.loop_config(serialize=self.serial_loops)
        for b, p in ti.ndrange(self.batch, self.n):
            X = self.x[b, p] * self.inv_dx
            base = ti.cast(ti.floor(X - 0.5), ti.i32)
            fx = X - ti.cast(base, ti.f32)
            w = [0.5 * (1.5 - fx) ** 2, 0.75 - (fx - 1.0) ** 2, 0.5 * (fx - 0.5) ** 2]
            affine = self.C[b, p] - self.stress_coef * self.tau[b, p]
            vp = self.v[b, p]
            gval = 0.0
            is_dense = 0
            if ti.static(self.is_ngf):
                gval = self.aux[b, p]
                is_dense = self.dense[b, p]
            for i, j in ti.static(ti.ndrange(3, 3)):
                dpos = (ti.Vector([i, j], ti.f32) - fx) * self.dx
                weight = w[i][0] * w[j][1]
                mom = weight * (vp + affine @ dpos)
                I0, I1 = base[0] + self.ox + i, base[1] + self.oy + j
                wi = ti.cast(ti.round(weight * MASS_SCALE), ti.i64)
                mq = ti.cast(ti.round(mom * MOM_SCALE), ti.i64)
                self.gp[b, I0, I1] += mq[0] + mq[1] * ti.i64(4294967296)
                if ti.static(self.flip > 0.0):
                    mq0 = ti.cast(ti.round(weight * (vp + self.C[b, p] @ dpos) * MOM_SCALE),
                                  ti.i64)
                    self.gp0[b, I0, I1] += mq0[0] + mq0[1] * ti.i64(4294967296)
                if ti.static(self.is_ngf):
                    if is_dense:
                        self.gm[b, I0, I1] += wi + wi * ti.i64(1 << MASS_BITS)
                        self.ggm[b, I0, I1] += ti.cast(ti.round(weight * gval * G_SCALE),
                                                       ti.i64)
                    else:
                        self.gm[b, I0, I1] += wi
                else:
                    self.gm[b, I0, I1] += wi

    @ti.func
    def _grid(self):
        ti.loop_config(serialize=self.serial_loops)
        for b, i, j in ti.ndrange(self.batch, self.nx, self.ny):
            packed_m = self.gm[b, i, j]
            mi = packed_m & ti.i64((1 << MASS_BITS) - 1)
            v = ti.Vector([0.0, 0.0])
            v0 = ti.Vector([0.0, 0.0])   # flip_ratio > 0: transferred velocity, no stress
            if mi > 0:
                inv_m = MASS_SCALE / (MOM_SCALE * ti.cast(mi, ti.f64))
                v = _unpack_velocity(self.gp[b, i, j], inv_m)
                if ti.static(self.flip > 0.0):
                    v0 = _unpack_velocity(self.gp0[b, i, j], inv_m)
                v += self.dt * self.body[b]
                X = (i - self.ox) * self.dx
                Y = (j - self.oy) * self.dx
                if Y <= 1e-4 * self.dx:
                    v = _collide(v, ti.Vector([0.0, 1.0]), self.mu_w)
                if X <= self.wall_lo[b]:
                    v = _collide(v, ti.Vector([1.0, 0.0]), self.mu_w)
                if X >= self.wall_hi[b]:
                    v = _collide(v, ti.Vector([-1.0, 0.0]), self.mu_w)
            self.gv[b, i, j] = v
            self.gm[b, i, j] = 0
            self.gp[b, i, j] = 0
            if ti.static(self.flip > 0.0):
                dv = ti.Vector([0.0, 0.0])
                if mi > 0:
                    dv = v - v0
                self.gdv[b, i, j] = dv
                self.gp0[b, i, j] = 0
            if ti.static(self.is_ngf):
                md = packed_m >> ti.i64(MASS_BITS)
                gval = -1.0
                if md > 0:
                    gval = ti.cast(ti.cast(self.ggm[b, i, j], ti.f64) * (MASS_SCALE / G_SCALE)
                                   / ti.cast(md, ti.f64), ti.f32)
                self.gg[b, i, j] = gval
                self.ggm[b, i, j] = 0

    @ti.func
    def _laplacian(self):
        for b, i, j in self.gg:  # struct-for: a range-for here rounds differently (measured)
            c = self.gg[b, i, j]
            lap = 0.0
            if c >= 0.0:
                s = 0.0
                for k in ti.static(range(4)):
                    ii = i + ti.static((1, -1, 0, 0)[k])
                    jj = j + ti.static((0, 0, 1, -1)[k])
                    nb = c
                    if 0 <= ii < self.nx and 0 <= jj < self.ny:
                        t = self.gg[b, ii, jj]
                        if t >= 0.0:
                            nb = t
                    s += nb
                lap = (s - 4.0 * c) * self.inv_dx ** 2
            self.glap[b, i, j] = lap

    @ti.func
    def _g2p(self):
        ti.loop_config(serialize=self.serial_loops)
        for b, p in ti.ndrange(self.batch, self.n):
            X = self.x[b, p] * self.inv_dx
            base = ti.cast(ti.floor(X - 0.5), ti.i32)
            fx = X - ti.cast(base, ti.f32)
            w = [0.5 * (1.5 - fx) ** 2, 0.75 - (fx - 1.0) ** 2, 0.5 * (fx - 0.5) ** 2]
            new_v = ti.Vector([0.0, 0.0])
            dv_flip = ti.Vector([0.0, 0.0])
            new_C = ti.Matrix([[0.0, 0.0], [0.0, 0.0]])
            lap_g = 0.0
            for i, j in ti.static(ti.ndrange(3, 3)):
                dpos = ti.Vector([i, j], ti.f32) - fx
                weight = w[i][0] * w[j][1]
                I0, I1 = base[0] + self.ox + i, base[1] + self.oy + j
                gv = self.gv[b, I0, I1]
                new_v += weight * gv
                if ti.static(self.flip > 0.0):
                    dv_flip += weight * self.gdv[b, I0, I1]
                new_C += (4.0 * self.inv_dx * weight) * gv.outer_product(dpos)
                if ti.static(self.is_ngf):
                    lap_g += weight * self.glap[b, I0, I1]
            if ti.static(self.flip > 0.0):
                self.v[b, p] = (self.flip * (self.v[b, p] + dv_flip)
                                + (1.0 - self.flip) * new_v)
            else:
                self.v[b, p] = new_v
            self.C[b, p] = new_C
            # ---- advection and clamping to the box
            xn = self.x[b, p] + self.dt * new_v
            lo = self.wall_lo[b] + 1e-4 * self.dx
            hi = self.wall_hi[b] - 1e-4 * self.dx
            fl = 1e-4 * self.dx
            out = ((xn[0] < lo - self.dx) | (xn[0] > hi + self.dx) | (xn[1] < fl - self.dx)
                   | (xn[1] > self.ceiling_y))
            if out:
                self.escaped[b] += 1
            xn[0] = ti.min(ti.max(xn[0], lo), hi)
            xn[1] = ti.min(ti.max(xn[1], fl), self.ceiling_y)
            self.x[b, p] = xn
            # ---- constitutive update (plane strain, principal Hencky strain)
            dF = ti.Matrix.identity(ti.f64, 2) + self.dt * ti.cast(new_C, ti.f64)
            Fe = dF @ self.Fe[b, p]
            J = self.J[b, p] * dF.determinant()
            self.J[b, p] = J
            U, sig, V = ti.Matrix.zero(ti.f64, 2, 2), ti.Matrix.zero(ti.f64, 2, 2), \
                ti.Matrix.zero(ti.f64, 2, 2)
            if ti.static(self.exact_svd):
                U, sig, V = svd2d(Fe)
            else:
                U, sig, V = ti.svd(Fe, ti.f64)
            e = ti.Vector([ti.log(ti.max(sig[0, 0], 1e-3)), ti.log(ti.max(sig[1, 1], 1e-3)),
                           ti.log(self.fe33[b, p])])
            e_new = e
            tau = ti.Vector([0.0, 0.0, 0.0])
            if ti.static(self.is_ngf):
                D = 0.5 * (new_C + new_C.transpose())
                tr3 = (D[0, 0] + D[1, 1]) / 3.0
                d0 = ((D[0, 0] - tr3) ** 2 + (D[1, 1] - tr3) ** 2 + tr3 ** 2
                      + 2.0 * D[0, 1] ** 2)
                gamma_dot = ti.sqrt(2.0 * d0)
                rho = self.rho0 / J
                lap_use = lap_g
                if self.dense[b, p] == 0:
                    lap_use = 0.0
                e_new, tau, g_new, mu_new, dense = ngf_update(
                    e, gamma_dot, self.aux[b, p], self.mu[b, p], lap_use, rho, self.dt,
                    self.K, self.G, self.rho_c, self.rho_s, self.mu_s, self.mu_2,
                    self.b_coef, self.A2d2, self.d_grain, self.t0, self.g_min)
                self.aux[b, p] = g_new
                self.mu[b, p] = mu_new
                self.dense[b, p] = dense
            else:
                vc = self.aux[b, p]
                e_in = e
                if ti.static(self.vol_corr):
                    e_in = e + vc / 3.0
                if ti.static(self.plane_mc):
                    e_new = mc_plane_project(e_in, self.G, self.lam, self.sin_phi)
                else:
                    e_new = dp_project(e_in, self.G, self.lam, self.alpha)
                if ti.static(self.vol_corr):
                    self.aux[b, p] = ti.cast(vc + (e[0] + e[1] + e[2])
                                             - (e_new[0] + e_new[1] + e_new[2]), ti.f32)
                tau = ti.cast(kirchhoff(e_new, self.K, self.G), ti.f32)
            S = ti.Matrix([[ti.exp(e_new[0]), 0.0], [0.0, ti.exp(e_new[1])]], ti.f64)
            self.Fe[b, p] = U @ S @ V.transpose()
            self.fe33[b, p] = ti.exp(e_new[2])
            Uf = ti.cast(U, ti.f32)
            T = ti.Matrix([[tau[0], 0.0], [0.0, tau[1]]])
            self.tau[b, p] = Uf @ T @ Uf.transpose()

    @ti.kernel
    def _substep(self):
        """One substep of every episode: the four stages as top-level (parallel) loops."""
        self._p2g()
        self._grid()
        if ti.static(self.is_ngf):
            self._laplacian()
        self._g2p()

    @ti.kernel
    def _p2g_only(self):
        self._p2g()

    @ti.kernel
    def _grid_only(self):
        self._grid()

    @ti.kernel
    def _init_state(self, g0: ti.f32):
        for b, p in self.x:
            self.v[b, p] = ti.Vector([0.0, 0.0])
            self.C[b, p] = ti.Matrix([[0.0, 0.0], [0.0, 0.0]])
            self.Fe[b, p] = ti.Matrix.identity(ti.f32, 2)
            self.tau[b, p] = ti.Matrix([[0.0, 0.0], [0.0, 0.0]])
            self.fe33[b, p] = 1.0
            self.J[b, p] = 1.0
            self.aux[b, p] = g0
            self.mu[b, p] = 0.0
            self.dense[b, p] = 0

    # ------------------------------------------------------------------ python API
    def reset(self, seed: int | Sequence[int] = 0, positions: np.ndarray | None = None,
              initial_stress: str | None = None) -> Frame:
        """Spawn the block(s) at rest and return frame 0.

        seed: int (the same seed for every episode) or [B] ints (one per episode).
        positions: optional initial positions in the box frame [n, 2] or [B, n, 2] [m]
          replacing the spawned block (each particle keeps the volume block_area / n).
        initial_stress: "geostatic" (the oedometric rest state of `geostatic_strain`, depth
          below the block top, or below the local surface of `local_surface` for given
          positions: only for material resting on the floor) or "zero" (stress-free, the
          block first settles under gravity). None: cfg.scene.initial_stress for a spawned
          block, "zero" for given positions.
        """
        B, n = self.batch, self.n
        if initial_stress is None:
            initial_stress = self.cfg.scene.initial_stress if positions is None else "zero"
        if initial_stress not in ("geostatic", "zero"):
            raise ValueError(f"initial_stress = {initial_stress!r} is not allowed: choose "
                             "'geostatic' or 'zero'")
        if positions is None:
            seeds = [int(seed)] * B if np.isscalar(seed) else [int(s) for s in seed]
            if len(seeds) != B:
                raise ValueError(f"got {len(seeds)} seeds for batch {B}")
            pos = np.stack([block_positions(self.cfg, s, w)
                            for s, w in zip(seeds, self.widths)])
        else:
            pos = np.asarray(positions, dtype=np.float64)
            if pos.ndim == 2:
                pos = np.broadcast_to(pos, (B,) + pos.shape)
            if pos.shape != (B, n, 2):
                raise ValueError(f"positions must have shape [{n}, 2] or [{B}, {n}, 2], got "
                                 f"{pos.shape}")
            half = 0.5 * self.widths[:, None]
            if (np.any(pos[..., 0] < -half) or np.any(pos[..., 0] > half)
                    or np.any(pos[..., 1] < 0.0)
                    or np.any(pos[..., 1] > self.ceiling_y)):
                raise ValueError("initial positions must lie inside the box")
        self.x.from_numpy(pos.astype(np.float32))
        self._init_state(float(self.cfg.ngf.g_init) if self.is_ngf else 0.0)
        if initial_stress == "geostatic":
            self._set_geostatic(pos, from_block=positions is None)
        self.frame_index = 0
        self.time = 0.0
        start = np.asarray(self.cfg.scene.box_start, dtype=np.float64)
        self.box_pos = np.tile(start, (B, 1))
        self.box_vel = np.zeros((B, 2))
        self.box_acc = np.zeros((B, 2))
        return self._frame()

    def _set_geostatic(self, pos: np.ndarray, from_block: bool) -> None:
        """Write the oedometric rest state (elastic strain, stress, J, NGF stress ratio)."""
        sc = self.cfg.scene
        B, n = self.batch, self.n
        if from_block:
            depth = sc.block_height - pos[..., 1]
        else:
            depth = np.stack([local_surface(pos[b], sc.particle_spacing) - pos[b, :, 1]
                              for b in range(B)])
        M = self.K + 4.0 * self.G / 3.0
        e = geostatic_strain(depth, self.rho0, self.gravity, M)
        Fe = np.zeros((B, n, 2, 2))
        Fe[..., 0, 0] = 1.0
        Fe[..., 1, 1] = np.exp(e)
        tau = np.zeros((B, n, 2, 2))
        tau[..., 0, 0] = self.lam * e
        tau[..., 1, 1] = M * e
        self.Fe.from_numpy(Fe)
        self.tau.from_numpy(tau.astype(np.float32))
        if self.is_ngf:
            # stress ratio tau_bar / p of the oedometric state (the g equation's mu)
            p = -(2.0 * self.lam + M) * e / 3.0
            dev = np.stack([self.lam * e, M * e, self.lam * e]) + p
            tau_bar = np.sqrt(0.5 * (dev ** 2).sum(axis=0))
            ratio = np.where(p > 0.0, tau_bar / np.maximum(p, 1e-30), 0.0)
            self.mu.from_numpy(ratio.astype(np.float32))

    def step(self, accel_x: float | Sequence[float] | np.ndarray = 0.0) -> Frame:
        """Advance every episode by one frame with box x acceleration accel_x [m/s^2].

        accel_x: scalar (all episodes) or [B]; held constant over the frame.
        Raises SimulationError (naming frame and episode) on NaN or escaping particles.
        """
        if self.frame_index < 0:
            raise RuntimeError("call reset(seed) before step()")
        a = np.broadcast_to(np.asarray(accel_x, dtype=np.float64), (self.batch,)).copy()
        if not np.all(np.isfinite(a)):
            raise ValueError(f"accel_x must be finite, got {a.tolist()}")
        body = np.stack([-a, np.full(self.batch, -self.gravity)], axis=1)
        self.body.from_numpy(body.astype(np.float32))
        self.escaped.fill(0)
        for _ in range(self.substeps):
            self._substep()
        T = self.cfg.solver.frame_dt
        acc = np.stack([a, np.zeros(self.batch)], axis=1)
        self.box_pos = self.box_pos + self.box_vel * T + 0.5 * acc * T * T
        self.box_vel = self.box_vel + acc * T
        self.box_acc = acc
        self.frame_index += 1
        self.time = self.frame_index * T
        frame = self._frame()
        self._check(frame)
        return frame

    def _check(self, frame: Frame) -> None:
        esc = self.escaped.to_numpy()
        pos = frame.positions.reshape(self.batch, self.n, 2)
        vel = frame.velocities.reshape(self.batch, self.n, 2)
        bad = ~np.isfinite(pos).all(axis=(1, 2)) | ~np.isfinite(vel).all(axis=(1, 2))
        for b in range(self.batch):
            if bad[b]:
                raise SimulationError(f"NaN in episode {b} at frame {self.frame_index}")
            if esc[b] > 0:
                raise SimulationError(
                    f"{esc[b]} particle(s) of episode {b} left the box or reached the grid "
                    f"top at frame {self.frame_index}")
        vmax = float(np.sqrt((vel ** 2).sum(-1)).max())
        if (self.c_p + vmax) * self.dt > self.dx:
            raise SimulationError(
                f"particle speed {vmax:.2f} m/s at frame {self.frame_index} breaks the CFL "
                f"condition (c_p + v) dt <= dx; raise solver.velocity_margin")

    def _frame(self) -> Frame:
        pos = self.x.to_numpy().astype(np.float64)
        vel = self.v.to_numpy().astype(np.float64)
        stress = self.stress() if self.with_stress else None
        one = self.batch == 1
        return Frame(step=self.frame_index, time=self.time,
                     positions=pos[0] if one else pos,
                     box_pos=self.box_pos[0].copy() if one else self.box_pos.copy(),
                     box_vel=self.box_vel[0].copy() if one else self.box_vel.copy(),
                     box_acc=self.box_acc[0].copy() if one else self.box_acc.copy(),
                     velocities=vel[0] if one else vel,
                     stress=None if stress is None else (stress[0] if one else stress))

    def stress(self) -> np.ndarray:
        """Cauchy stress per particle [B, n, 3] = (s_xx, s_yy, s_xy) [Pa], tension > 0."""
        tau = self.tau.to_numpy().astype(np.float64)
        Fe = self.Fe.to_numpy().astype(np.float64)
        Je = np.linalg.det(Fe) * self.fe33.to_numpy().astype(np.float64)
        sig = tau / Je[..., None, None]
        return np.stack([sig[..., 0, 0], sig[..., 1, 1], sig[..., 0, 1]], axis=-1)

    def grid_mass(self) -> np.ndarray:
        """Total mass on the grid after a P2G of the current state [B] [kg per m depth].

        Diagnostic (mass conservation of the transfer): runs P2G, sums the fixed-point mass
        and clears the grid again; particle state is unchanged.
        """
        self._p2g_only()
        packed = self.gm.to_numpy()
        total = (packed & ((1 << MASS_BITS) - 1)).sum(axis=(1, 2)).astype(np.float64)
        self._grid_only()
        return total / MASS_SCALE * self.rho0 * self.vol0

    def fluidity(self) -> np.ndarray:
        """NGF fluidity per particle [B, n] [1/s] (DP: raises)."""
        if not self.is_ngf:
            raise RuntimeError("fluidity is defined for the NGF material only")
        return self.aux.to_numpy().astype(np.float64)

    def wall_particles(self, episode: int = 0) -> np.ndarray:
        """Rigid box particles of an episode in the box frame [n_b, 2] [m]."""
        return wall_points(self.cfg, float(self.widths[episode]))
