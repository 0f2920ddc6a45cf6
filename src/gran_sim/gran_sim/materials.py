"""Constitutive updates of the two sand models, as Taichi functions in principal space.

Both models work on the principal logarithmic (Hencky) elastic strains e = (e1, e2, e3) of
the trial elastic deformation gradient in plane strain: e1, e2 from the SVD of the in-plane
2x2 elastic gradient, e3 = ln Fe_33 (the total F_33 stays 1, but plastic flow changes the
elastic out-of-plane stretch). Stresses are Kirchhoff, isotropic linear in e:
tau_i = 2 G dev(e)_i + K tr(e). Sign convention: tension positive; pressure
p = -tr(tau)/3; equivalent shear stress tau_bar = |dev tau| / sqrt(2); mu = tau_bar / p.

- `ngf_update`: dynamic nonlocal granular fluidity (Kamrin & Henann 2015, as implemented by
  Haeri et al. 2022): t0 dg/dt = A^2 d^2 lap(g) - (mu_s - mu) g - b sqrt(rho_s d^2/p) mu g^2,
  plastic shear rate gamma_p = mu g = g tau_bar / p, return map
  tau_bar = tau_bar_tr p / (p + G dt g); disconnected (stress-free) when rho < rho_c or
  p_tr <= 0, with g = gamma_dot / mu_2 there.
  Time integration of g: the growth term (mu - mu_s) g > 0 is explicit (stability limit
  dt <= t0 / |mu - mu_s|, checked in config.substep_plan), the decay term and the quadratic
  term are implicit (unconditionally stable, positivity preserving), the Laplacian is the
  grid value of the previous substep (limit dt <= dx^2 t0 / (4 A^2 d^2)). mu in the g
  equation is the returned stress ratio of the previous substep, capped at mu_2 - 1e-3.
- `mc_plane_project` (DP material, cone "plane_strain", the default): Mohr-Coulomb in the
  plane, t <= sin(phi) p with in-plane t and p: the plane-strain material of friction
  angle phi, also in its elastic states (a 3D Drucker-Prager cone matched to plane-strain
  flow yields early in the oedometric rest state, where s_zz is not the in-plane mean).
- `dp_project` (cone "klar3d"): Drucker-Prager return map of Klar et al. 2016 (cone tip
  for tr e >= 0), with the 3D coefficient (3 lam + 2G) / (2G) since e has three
  components.
"""


import taichi as ti


@ti.func
def svd2d(F):
    """Singular value decomposition F = U diag(s) V^T of a 2x2 f64 matrix, exact for any
    anisotropy: returns (U, S = diag(s1, s2), V), U and V rotations.

    F = R P with R the rotation nearest F (angle of (F00 + F11, F10 - F01)) and P = R^T F
    symmetric; P = W diag(s) W^T by one Jacobi rotation W (tan of its angle t = b / (tau + w)
    or b / (tau - w), whichever avoids cancellation, with tau = (P00 - P11) / 2, b = P01,
    w = sqrt(tau^2 + b^2)); U = R W, V = W. (`ti.svd` of 2x2 matrices takes |P01| < 1e-5 for
    zero and returns the diagonal of P: a shear stretch below 1e-5 is dropped, so an elastic
    shear strain that grows by less than 1e-5 per substep never builds up.)
    """
    x = F[0, 0] + F[1, 1]
    y = F[1, 0] - F[0, 1]
    h = ti.sqrt(x * x + y * y)
    c, s = ti.cast(1.0, ti.f64), ti.cast(0.0, ti.f64)
    if h > 0.0:
        c, s = x / h, y / h
    R = ti.Matrix([[c, -s], [s, c]], ti.f64)
    P = R.transpose() @ F
    tau = 0.5 * (P[0, 0] - P[1, 1])
    b = 0.5 * (P[0, 1] + P[1, 0])
    w = ti.sqrt(tau * tau + b * b)
    t = ti.cast(0.0, ti.f64)
    if b != 0.0:
        if tau >= 0.0:
            t = b / (tau + w)
        else:
            t = b / (tau - w)
    cw = 1.0 / ti.sqrt(1.0 + t * t)
    sw = t * cw
    W = ti.Matrix([[cw, -sw], [sw, cw]], ti.f64)
    s1 = cw * cw * P[0, 0] + 2.0 * cw * sw * b + sw * sw * P[1, 1]
    s2 = sw * sw * P[0, 0] - 2.0 * cw * sw * b + cw * cw * P[1, 1]
    return R @ W, ti.Matrix([[s1, 0.0], [0.0, s2]], ti.f64), W


@ti.func
def kirchhoff(e, K: ti.template(), G: ti.template()):
    """Principal Kirchhoff stress [Pa] of principal Hencky strain e."""
    ev = e[0] + e[1] + e[2]
    dev = e - ev / 3.0
    return 2.0 * G * dev + K * ev


@ti.func
def ngf_update(e, gamma_dot, g, mu_prev, lap_g, rho, dt: ti.template(), K: ti.template(),
               G: ti.template(),
               rho_c: ti.template(), rho_s: ti.template(), mu_s: ti.template(),
               mu_2: ti.template(), b_coef: ti.template(), A2d2: ti.template(),
               d: ti.template(), t0: ti.template(), g_min: ti.template()):
    """One NGF update of a particle.

    Args: e trial principal Hencky strain [-]; gamma_dot = sqrt(2)|D0| [1/s]; g fluidity
    [1/s]; mu_prev previous stress ratio [-]; lap_g Laplacian of g [1/(s m^2)]; rho current
    bulk density [kg/m^3]; the rest are material constants (see NGFMaterial).
    Returns (e_new vec3, tau vec3 principal Kirchhoff [Pa], g_new [1/s], mu_new [-],
    dense flag 1/0).
    """
    ev = e[0] + e[1] + e[2]
    dev = e - ev / 3.0
    p = ti.cast(-K * ev, ti.f32)
    tau_bar_tr = ti.cast(G * ti.sqrt(2.0 * dev.dot(dev)), ti.f32)
    e_new = e * 0.0
    tau = ti.Vector([0.0, 0.0, 0.0])
    g_new = gamma_dot / mu_2
    mu_new = 0.0
    dense = 0
    if rho >= rho_c and p > 0.0:
        dense = 1
        mu = ti.min(mu_prev, mu_2 - 1e-3)
        rate = dt / t0
        grow = ti.max(mu - mu_s, 0.0)
        decay = ti.max(mu_s - mu, 0.0)
        quad = b_coef * ti.sqrt(rho_s * d * d / p) * mu
        num = g + rate * (A2d2 * lap_g + grow * g)
        g_new = ti.max(num / (1.0 + rate * (decay + quad * g)), g_min)
        tau_bar = tau_bar_tr * p / (p + G * dt * g_new)
        scale = 1.0
        if tau_bar_tr > 0.0:
            scale = tau_bar / tau_bar_tr
        dev_new = dev * scale
        e_new = dev_new + ev / 3.0
        tau = ti.cast(2.0 * G * dev_new, ti.f32) - p
        mu_new = tau_bar / p
    return e_new, tau, g_new, mu_new, dense


@ti.func
def dp_project(e, G: ti.template(), lam: ti.template(), alpha: ti.template()):
    """Drucker-Prager projection of principal Hencky strain e (cohesionless cone)."""
    ev = e[0] + e[1] + e[2]
    e_new = e * 0.0
    if ev < 0.0:
        dev = e - ev / 3.0
        dn = ti.sqrt(dev.dot(dev))
        dgam = dn + (3.0 * lam + 2.0 * G) / (2.0 * G) * ev * alpha
        e_new = e
        if dgam > 0.0:
            e_new = e - dgam / ti.max(dn, 1e-20) * dev
    return e_new


@ti.func
def mc_plane_project(e, G: ti.template(), lam: ti.template(), sin_phi: ti.template()):
    """Plane-strain Mohr-Coulomb projection of principal Hencky strain e (cohesionless).

    The in-plane Kirchhoff stresses tau_i = lam tr(e) + 2 G e_i (i = 1, 2) give the in-plane
    mean p = -(tau_1 + tau_2) / 2 and the half difference t = |tau_1 - tau_2| / 2 =
    G |e_1 - e_2|; yield is t <= sin(phi) p (Mohr-Coulomb in the plane; the out-of-plane
    stress stays the intermediate one, tau_3 = lam tr(e) at e_3 = 0). The return keeps
    e_1 + e_2 and e_3 (isochoric in-plane plastic shear, no dilatancy) and shrinks
    |e_1 - e_2| onto the surface; p <= 0 projects to the stress-free tip e = 0.
    """
    ev = e[0] + e[1] + e[2]
    s12 = e[0] + e[1]
    p = -(lam * ev + G * s12)
    e_new = e * 0.0
    if p > 0.0:
        e_new = e
        diff = e[0] - e[1]
        t = G * ti.abs(diff)
        t_max = sin_phi * p
        if t > t_max:
            half = 0.5 * t_max / G * ti.select(diff >= 0.0, 1.0, -1.0)
            e_new = ti.Vector([0.5 * s12 + half, 0.5 * s12 - half, e[2]])
    return e_new
