"""Config validation, (de)serialisation and the substep plan (no Taichi needed)."""

import json
import math

import pytest

from gran_sim.config import (
    ConfigError,
    DPMaterial,
    NGFMaterial,
    SceneConfig,
    SimConfig,
    SolverConfig,
    elastic_moduli,
    stability_limits,
    substep_plan,
)


def test_roundtrip_json():
    cfg = SimConfig(material="dp", scene=SceneConfig(n_particles=500, box_width=0.35))
    d = json.loads(json.dumps(cfg.to_dict()))
    assert SimConfig.from_dict(d) == cfg
    assert SimConfig.from_dict({}) == SimConfig()


def test_defaults_match_scene():
    cfg = SimConfig()
    assert cfg.material == "ngf"
    assert cfg.scene.box_start == (0.5, 0.0)
    assert cfg.scene.n_particles == 1000
    assert cfg.solver.frame_dt == pytest.approx(1.0 / 60.0)
    assert cfg.solver.arch == "cpu"
    assert cfg.num_frames == 96
    # dx from 4 particles per cell in a 0.2 x 0.1 m block of 1000 particles
    assert cfg.scene.dx == pytest.approx(math.sqrt(4 * 0.02 / 1000))


def test_substep_from_elastic_cfl():
    cfg = SimConfig()
    plan = substep_plan(cfg)
    K, G, _ = elastic_moduli(cfg.ngf.E, cfg.ngf.nu)
    c_p = math.sqrt((K + 4 * G / 3) / cfg.ngf.rho0)
    lim = cfg.solver.cfl * cfg.scene.dx / (c_p + cfg.solver.velocity_margin)
    assert plan.limits["elastic_cfl"] == pytest.approx(lim)
    assert plan.dt <= min(plan.limits.values())
    assert plan.dt * plan.substeps == pytest.approx(cfg.solver.frame_dt)
    # the smallest integer count: one substep fewer would break the binding limit
    assert cfg.solver.frame_dt / (plan.substeps - 1) > min(plan.limits.values())
    assert 5e-5 < plan.dt < 2e-4  # E = 2e6 Pa: c_p = 41 m/s, 205 substeps per frame


def test_ngf_limits_present():
    lim = stability_limits(SimConfig())
    m = NGFMaterial()
    assert lim["ngf_reaction"] == pytest.approx(m.t0 / max(m.mu_s, m.mu_2 - m.mu_s))
    assert lim["ngf_diffusion"] == pytest.approx(SimConfig().scene.dx ** 2 * m.t0
                                                 / (4 * m.A ** 2 * m.d ** 2))


@pytest.mark.parametrize("solver, match", [
    (SolverConfig(dt=1.0 / 60.0 / 10), "elastic_cfl"),     # forced dt above the CFL limit
    (SolverConfig(substeps=5), "elastic_cfl"),
    (SolverConfig(max_substeps=10), "max_substeps"),       # too many substeps needed
])
def test_unstable_solver_rejected(solver, match):
    with pytest.raises(ConfigError, match=match):
        SimConfig(solver=solver)


def test_reaction_limit_rejected():
    with pytest.raises(ConfigError, match="ngf_reaction"):
        SimConfig(ngf=NGFMaterial(t0=1e-4), solver=SolverConfig(substeps=80))


def test_elastic_consistency_bound():
    # glass beads mu_s = 0.3819 with nu = 0.3: bound 0.533 -> rejected, nu >= 0.351 works
    with pytest.raises(ConfigError, match="elastic-consistency"):
        NGFMaterial(mu_s=0.3819, mu_2=0.6435, nu=0.3)
    m = NGFMaterial(mu_s=0.3819, mu_2=0.6435, nu=0.36)
    assert m.mu_s > m.elastic_consistency_bound
    assert m.min_nu_for_mu_s == pytest.approx(0.351, abs=1e-3)


@pytest.mark.parametrize("kwargs, match", [
    (dict(material="water"), "material"),
    (dict(scene=dict(n_particles=5)), "n_particles"),
    (dict(scene=dict(block_width=0.5)), "block_width"),
    (dict(scene=dict(wall_friction=-1.0)), "wall_friction"),
    (dict(scene=dict(block_align="top")), "block_align"),
    (dict(solver=dict(arch="tpu")), "arch"),
    (dict(dp=dict(friction_angle_deg=70.0)), "friction_angle"),
    (dict(ngf=dict(mu_2=0.5)), "mu_2"),
    (dict(scene=dict(colour=1)), "unknown"),
    (dict(speed=3), "unknown"),
])
def test_bad_values_raise(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        SimConfig.from_dict(kwargs)


def test_flip_ratio_option():
    """solver.flip_ratio: default 0.99 (the dataset's transfer; 0 is pure APIC), values in [0, 1)
    accepted, anything else names itself and the allowed range."""
    assert SimConfig().solver.flip_ratio == 0.99
    cfg = SimConfig.from_dict(dict(solver=dict(flip_ratio=0.9)))
    assert SimConfig.from_dict(cfg.to_dict()).solver.flip_ratio == 0.9
    for bad, rule in ((1.0, "< 1.0"), (-0.1, ">= 0.0")):
        with pytest.raises(ConfigError, match=rf"solver.flip_ratio = {bad} is not allowed: "
                                              rf"must be {rule}"):
            SimConfig.from_dict(dict(solver=dict(flip_ratio=bad)))
    with pytest.raises(ConfigError, match="solver.flip_ratio must be a number"):
        SimConfig.from_dict(dict(solver=dict(flip_ratio="apic")))


def test_svd_option():
    """solver.svd: default "exact" (the dataset's), "taichi" accepted and kept through
    to_dict/from_dict, anything else names itself and the choices."""
    assert SimConfig().solver.svd == "exact"
    cfg = SimConfig.from_dict(dict(solver=dict(svd="taichi")))
    assert SimConfig.from_dict(cfg.to_dict()).solver.svd == "taichi"
    with pytest.raises(ConfigError, match=r"solver.svd = 'jacobi' is not allowed: choose one "
                                          r"of \('taichi', 'exact'\)"):
        SimConfig.from_dict(dict(solver=dict(svd="jacobi")))


def test_dp_cone_match():
    plane = DPMaterial()
    klar = DPMaterial(cone="klar3d")
    # plane strain (Mohr-Coulomb in the plane): tau_bar / p limit 3 alpha / sqrt(2) = sin(phi)
    s = math.sin(math.radians(35.0))
    assert 3 * plane.alpha / math.sqrt(2) == pytest.approx(s)
    assert klar.alpha == pytest.approx(math.sqrt(2 / 3) * 2 * s / (3 - s))


def test_particle_count_range():
    for n in (100, 1000, 100_000):
        cfg = SimConfig(scene=SceneConfig(n_particles=n))
        plan = substep_plan(cfg)
        assert cfg.scene.particle_volume * n == pytest.approx(0.02)
        assert plan.substeps <= cfg.solver.max_substeps
    with pytest.raises(ConfigError, match="max_substeps"):
        SimConfig(scene=SceneConfig(n_particles=2_000_000))
