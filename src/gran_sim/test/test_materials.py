"""Constitutive updates at a single material point (Taichi kernels on the CPU).

DP "plane_strain" (Mohr-Coulomb in the plane): after the return, the in-plane half
difference t and mean p of the Kirchhoff stress satisfy t / p = sin(phi) (within 1e-5) on
yield, trial states inside the surface are unchanged, and the oedometric rest state
(K0 = nu / (1 - nu)) is inside with t / p = (1 - K0) / (1 + K0) = 0.40 for nu = 0.3 < 0.574.
NGF: the return map is isochoric (tr e unchanged to 1e-12 in float64).
"""

import math

import numpy as np
import taichi as ti

from gran_sim.config import SimConfig, elastic_moduli
from gran_sim.materials import kirchhoff, mc_plane_project, ngf_update
from gran_sim.ti_backend import ensure_taichi


def _mc(strains: np.ndarray, phi_deg: float) -> np.ndarray:
    ensure_taichi("cpu")
    cfg = SimConfig(material="dp")
    K, G, lam = elastic_moduli(cfg.dp.E, cfg.dp.nu)
    s = math.sin(math.radians(phi_deg))
    n = len(strains)
    e_in = ti.Vector.field(3, ti.f64, shape=n)
    tau_out = ti.Vector.field(3, ti.f64, shape=n)
    e_in.from_numpy(strains)

    @ti.kernel
    def run():
        for i in range(n):
            tau_out[i] = kirchhoff(mc_plane_project(e_in[i], G, lam, s), K, G)

    run()
    return tau_out.to_numpy()


def test_mc_plane_strain_yield_surface():
    rng = np.random.default_rng(0)
    n = 200
    ev = -rng.uniform(1e-4, 1e-3, n)            # compressive volumetric strain
    d = rng.uniform(-2e-3, 2e-3, n)             # in-plane shear strain (e1 - e2)
    e3 = rng.uniform(-2e-4, 2e-4, n)
    e12 = ev - e3
    strains = np.stack([0.5 * (e12 + d), 0.5 * (e12 - d), e3], axis=1)
    tau = _mc(strains, 35.0)
    t = 0.5 * np.abs(tau[:, 0] - tau[:, 1])
    p = -0.5 * (tau[:, 0] + tau[:, 1])
    assert np.all(p > 0)
    ratio = t / p
    s = math.sin(math.radians(35.0))
    assert ratio.max() <= s + 1e-5, f"t/p = {ratio.max():.6f} above sin(35) = {s:.6f}"
    cfg = SimConfig(material="dp")
    K, G, lam = elastic_moduli(cfg.dp.E, cfg.dp.nu)
    trial = G * np.abs(d) / (-(lam * ev + G * e12))
    yielded = trial > s
    assert yielded.sum() > 20 and (~yielded).sum() > 20
    np.testing.assert_allclose(ratio[yielded], s, atol=1e-5)
    np.testing.assert_allclose(tau[~yielded], _elastic(strains[~yielded], K, G), rtol=1e-6)
    # oedometric rest state: e = (0, e_yy, 0)
    oed = _mc(np.array([[0.0, -5e-4, 0.0]]), 35.0)[0]
    k0 = oed[0] / oed[1]
    assert abs(k0 - cfg.dp.nu / (1 - cfg.dp.nu)) < 1e-6
    assert abs((oed[0] - oed[1]) / -(oed[0] + oed[1]) - (1 - k0) / (1 + k0)) < 1e-6
    # tension: stress-free tip
    assert np.abs(_mc(np.array([[1e-4, 1e-4, 0.0]]), 35.0)).max() == 0.0


def _elastic(e: np.ndarray, K: float, G: float) -> np.ndarray:
    ev = e.sum(axis=1, keepdims=True)
    return 2 * G * (e - ev / 3) + K * ev


def test_ngf_return_is_isochoric():
    ensure_taichi("cpu")
    m = SimConfig().ngf
    K, G, _ = elastic_moduli(m.E, m.nu)
    n = 64
    rng = np.random.default_rng(1)
    e = np.stack([rng.uniform(-1e-3, 0, n), rng.uniform(-1e-3, 0, n),
                  rng.uniform(-1e-4, 1e-4, n)], axis=1)
    e_in = ti.Vector.field(3, ti.f64, shape=n)
    e_out = ti.Vector.field(3, ti.f64, shape=n)
    e_in.from_numpy(e)

    @ti.kernel
    def run():
        for i in range(n):
            en, _tau, _g, _mu, _dense = ngf_update(
                e_in[i], 50.0, 10.0, 0.8, 0.0, m.rho0, 1e-4, K, G, m.rho_c, m.rho_s, m.mu_s,
                m.mu_2, m.b, (m.A * m.d) ** 2, m.d, m.t0, m.g_min)
            e_out[i] = en

    run()
    out = e_out.to_numpy()
    np.testing.assert_allclose(out.sum(axis=1), e.sum(axis=1), atol=1e-12)
    assert np.abs(out - e).max() > 1e-6  # the return did shrink the deviator
