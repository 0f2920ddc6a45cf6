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
from gran_sim.materials import kirchhoff, mc_plane_project, ngf_update, svd2d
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


def _dp_simple_shear(phi_deg: float, strain0: float, dgamma: float, steps: int) -> np.ndarray:
    """Kirchhoff stress (tau_xx, tau_yy, tau_xy) [Pa] of one DP ("plane_strain") material
    point after `steps` increments dgamma of simple shear (dF = [[1, dgamma], [0, 1]]) from
    the in-plane isotropic state Fe = exp(strain0) I (strain0 < 0: compression). The update
    is the solver's with solver.svd = "exact": trial Fe = dF Fe, SVD, return in principal
    Hencky strain, Fe rebuilt (with ti.svd the shear increments of 1e-5 would be dropped)."""
    ensure_taichi("cpu")
    cfg = SimConfig(material="dp")
    K, G, lam = elastic_moduli(cfg.dp.E, cfg.dp.nu)
    s = math.sin(math.radians(phi_deg))
    l0 = math.exp(strain0)
    out = ti.Vector.field(3, ti.f64, shape=())

    @ti.kernel
    def run():
        for _ in range(1):
            Fe = ti.Matrix([[l0, 0.0], [0.0, l0]], ti.f64)
            f33 = ti.cast(1.0, ti.f64)
            T = ti.Matrix.zero(ti.f64, 2, 2)
            for _k in range(steps):
                Fe = ti.Matrix([[1.0, dgamma], [0.0, 1.0]], ti.f64) @ Fe
                U, sig, V = svd2d(Fe)
                e = ti.Vector([ti.log(sig[0, 0]), ti.log(sig[1, 1]), ti.log(f33)])
                en = mc_plane_project(e, G, lam, s)
                tau = kirchhoff(en, K, G)
                Fe = U @ ti.Matrix([[ti.exp(en[0]), 0.0], [0.0, ti.exp(en[1])]],
                                   ti.f64) @ V.transpose()
                f33 = ti.exp(en[2])
                T = U @ ti.Matrix([[tau[0], 0.0], [0.0, tau[1]]], ti.f64) @ U.transpose()
            out[None] = ti.Vector([T[0, 0], T[1, 1], T[0, 1]])

    run()
    return out.to_numpy()


def test_dp_simple_shear_flows_at_sin_phi():
    """Known answer behind the DP deposit-slope band (gran_sim.validation.flow_angle_deg):
    the plastic flow is deviatoric and coaxial, so in steady simple shear the principal
    stress axes lie at 45 deg to the shear plane and the stress ratio on that plane is
    tau_xy / sigma_yy = t / p = sin(phi) (0.574 for 35 deg: a flow angle of 29.8 deg), not
    Mohr-Coulomb's static tan(phi) (0.700). Sheared to gamma = 0.05, 17x the yield strain
    tau / G = 2.9e-3; measured 0.5726 (-0.16 %), sigma_xx / sigma_yy - 1 = -0.33 %."""
    from gran_sim.validation import flow_angle_deg

    tau = _dp_simple_shear(35.0, -1e-3, 1e-5, 5000)
    ratio = abs(tau[2]) / -tau[1]
    s = math.sin(math.radians(35.0))
    assert tau[1] < 0 and abs(ratio / s - 1.0) < 5e-3, (
        f"steady simple shear: tau_xy / sigma_yy = {ratio:.4f}, sin(35 deg) = {s:.4f}")
    assert abs(tau[0] / tau[1] - 1.0) < 5e-3, (
        f"sigma_xx / sigma_yy = {tau[0] / tau[1]:.4f}: principal axes not at 45 deg")
    flow = flow_angle_deg(SimConfig(material="dp"))
    assert abs(math.degrees(math.atan(ratio)) - flow) < 0.2, (
        f"measured flow angle {math.degrees(math.atan(ratio)):.2f} deg, "
        f"flow_angle_deg {flow:.2f} deg")


def _svds(mats: np.ndarray, exact: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    ensure_taichi("cpu")
    n = len(mats)
    A = ti.Matrix.field(2, 2, ti.f64, shape=n)
    U = ti.Matrix.field(2, 2, ti.f64, shape=n)
    S = ti.Matrix.field(2, 2, ti.f64, shape=n)
    V = ti.Matrix.field(2, 2, ti.f64, shape=n)
    A.from_numpy(mats)

    @ti.kernel
    def run():
        for i in range(n):
            if ti.static(exact):
                U[i], S[i], V[i] = svd2d(A[i])
            else:
                U[i], S[i], V[i] = ti.svd(A[i], ti.f64)

    run()
    return U.to_numpy(), S.to_numpy(), V.to_numpy()


def test_svd2d_is_exact_for_every_anisotropy():
    """svd2d (solver.svd = "exact") reconstructs F = U S V^T to 1e-15 with rotations U, V
    and numpy's singular values, also for shear stretches of 1e-9..1e-5, where ti.svd
    (solver.svd = "taichi") returns the diagonal of the polar stretch and loses the shear."""
    rng = np.random.default_rng(3)
    n = 400
    scale = 10.0 ** rng.uniform(-9, -1, n)           # size of the deviation from a rotation
    th = rng.uniform(-np.pi, np.pi, n)
    rot = np.stack([np.stack([np.cos(th), -np.sin(th)], -1),
                    np.stack([np.sin(th), np.cos(th)], -1)], -2)
    dev = rng.normal(size=(n, 2, 2)) * scale[:, None, None]
    F = rot @ (np.exp(rng.uniform(-2e-3, 0, n))[:, None, None] * np.eye(2) + dev)
    F[:4] = [np.eye(2), np.diag([0.999, 0.998]), [[1.0, 1e-6], [0.0, 1.0]],
             [[0.999, 0.0], [0.0, 0.999]]]
    U, S, V = _svds(F, exact=True)
    rec = U @ S @ np.swapaxes(V, 1, 2)
    assert np.abs(rec - F).max() < 1e-15, f"reconstruction error {np.abs(rec - F).max():.2e}"
    for Q in (U, V):
        np.testing.assert_allclose(Q @ np.swapaxes(Q, 1, 2), np.broadcast_to(np.eye(2), Q.shape),
                                   atol=1e-15)
        np.testing.assert_allclose(np.linalg.det(Q), 1.0, atol=1e-14)
    ref = np.linalg.svd(F, compute_uv=False)
    np.testing.assert_allclose(np.sort(np.diagonal(S, axis1=1, axis2=2), 1), np.sort(ref, 1),
                               atol=1e-15)
    # ti.svd: a simple shear of 1e-6 comes back as the identity
    shear = np.array([[[1.0, 1e-6], [0.0, 1.0]]])
    Ut, St, Vt = _svds(shear, exact=False)
    lost = np.abs(Ut @ St @ np.swapaxes(Vt, 1, 2) - shear).max()
    assert lost > 4e-7, f"ti.svd now keeps a 1e-6 shear (error {lost:.1e}): revisit solver.svd"
