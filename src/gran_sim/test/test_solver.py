"""Simulator API, conservation, walls, determinism, blow-up detection, episodes, designs."""

import numpy as np
import pytest

from gran_sim.config import ConfigError, SimConfig
from gran_sim.design import default_design, get_design, medium_design, small_design
from gran_sim.episodes import run_episodes
from gran_sim.motions import box_trajectory, peak_acceleration, sinusoid_accels
from gran_sim.solver import SimulationError, Simulator, block_positions, wall_points

TINY = dict(scene=dict(n_particles=200, box_width=0.3, wall_height=0.2))


def tiny(material: str = "ngf", **scene) -> SimConfig:
    d = {"material": material, "scene": dict(TINY["scene"], **scene)}
    return SimConfig.from_dict(d)


def test_block_positions_count_and_bounds():
    cfg = SimConfig()
    p = block_positions(cfg, 0)
    assert p.shape == (1000, 2)
    assert np.all(np.abs(p[:, 0]) <= 0.1 + 1e-12) and np.all(p[:, 1] > 0)
    assert np.all(p[:, 1] <= 0.1 + 1e-12)
    assert not np.array_equal(p, block_positions(cfg, 1))      # seed changes the jitter
    np.testing.assert_array_equal(p, block_positions(cfg, 0))
    # same count for every width of a design
    for w in (0.3, 0.45):
        assert block_positions(cfg, 0, w).shape == (1000, 2)


def test_wall_points_fixed_count():
    cfg = SimConfig()
    a, b = wall_points(cfg, 0.3), wall_points(cfg, 0.45)
    assert a.shape == b.shape == (17 + 2 * 12, 2)
    assert np.isclose(b[:, 0].min(), -0.225) and np.isclose(b[:, 1].max(), 0.25)


@pytest.mark.parametrize("material", ["ngf", "dp"])
def test_frames_mass_walls_and_box(material):
    cfg = tiny(material)
    sim = Simulator(cfg)
    f = sim.reset(0)
    assert f.step == 0 and f.time == 0.0 and f.positions.shape == (200, 2)
    np.testing.assert_allclose(f.box_pos, [0.5, 0.0])
    m_total = 200 * cfg.particle_mass
    # quadratic B-spline weights are a partition of unity: grid mass = particle mass
    np.testing.assert_allclose(sim.grid_mass(), [m_total], rtol=1e-6)
    accels = [0.0, 0.0, 8.0, 8.0, -12.0, -12.0, 3.0, 0.0]
    for a in accels:
        f = sim.step(a)
    np.testing.assert_allclose(sim.grid_mass(), [m_total], rtol=1e-6)
    half = 0.5 * cfg.scene.box_width
    assert np.all(np.abs(f.positions[:, 0]) <= half) and np.all(f.positions[:, 1] >= 0.0)
    assert f.step == len(accels) and f.time == pytest.approx(len(accels) / 60)
    pos, vel = box_trajectory(np.array(accels))
    np.testing.assert_allclose(f.box_pos, pos[-1], atol=1e-12)
    np.testing.assert_allclose(f.box_vel, vel[-1], atol=1e-12)
    np.testing.assert_allclose(f.box_acc, [0.0, 0.0])
    assert sim.wall_particles().shape == (41, 2)


def test_violent_shaking_stays_in_box():
    cfg = tiny("ngf")
    sim = Simulator(cfg, batch=2, widths=[0.25, 0.3])
    sim.reset([0, 1])
    for k in range(30):
        f = sim.step([15.0 * (-1) ** (k // 5), -15.0 * (-1) ** (k // 5)])
        for b, w in enumerate((0.25, 0.3)):
            assert np.all(np.abs(f.positions[b, :, 0]) <= w / 2)
            assert np.all(f.positions[b, :, 1] >= 0.0)


def test_determinism_bitwise():
    """Fixed-point grid accumulation: same seed + config -> bitwise identical frames."""
    cfg = tiny("ngf")
    runs = []
    for _ in range(2):
        sim = Simulator(cfg)
        sim.reset(7)
        out = [sim.step(a).positions for a in (0.0, 5.0, 5.0, -5.0, 0.0)]
        runs.append(np.stack(out))
    np.testing.assert_array_equal(runs[0], runs[1])
    sim.reset(8)
    assert not np.array_equal(sim.step(0.0).positions, runs[0][0])


_THREADS_SCRIPT = """
import hashlib, sys
import numpy as np
from gran_sim.config import SimConfig
from gran_sim.solver import Simulator
h = hashlib.sha256()
for mat in ("ngf", "dp"):
    cfg = SimConfig.from_dict({"material": mat, "scene": {"n_particles": 200,
                                                          "box_width": 0.3}})
    sim = Simulator(cfg, batch=2, widths=[0.25, 0.3])
    sim.reset([3, 4])
    for a in (0.0, 6.0, 6.0, -9.0, 2.0):
        f = sim.step([a, -a])
    for arr in (f.positions, f.velocities, sim.J.to_numpy(), sim.Fe.to_numpy()):
        h.update(np.ascontiguousarray(arr).tobytes())
print(sim.serial_loops, h.hexdigest())
"""


def test_serial_loops_are_bitwise_the_parallel_ones():
    """On one CPU thread the P2G, grid update and G2P run as serial loops (the P2G with
    plain integer additions), on more threads as parallel loops (the P2G with atomic ones);
    the fixed-point sums are exact, so both give the same bits (NGF and DP, a batch of two
    widths, accelerated box)."""
    import os
    import subprocess
    import sys

    out = {}
    for threads in ("1", "2"):
        env = dict(os.environ, GRAN_TAICHI_THREADS=threads)
        r = subprocess.run([sys.executable, "-c", _THREADS_SCRIPT], env=env, timeout=300,
                           capture_output=True, text=True)
        assert r.returncode == 0, r.stderr[-2000:]
        out[threads] = r.stdout.split()[-2:]
    assert out["1"][0] == "True" and out["2"][0] == "False", out
    assert out["1"][1] == out["2"][1], out


def test_batch_matches_single():
    cfg = tiny("dp")
    single = Simulator(cfg, widths=[0.3])
    single.reset(3)
    batch = Simulator(cfg, batch=2, widths=[0.3, 0.3])
    batch.reset([3, 4])
    for a in (0.0, 4.0, -4.0):
        fs = single.step(a)
        fb = batch.step([a, 2 * a])
    np.testing.assert_array_equal(fs.positions, fb.positions[0])


def test_blowup_raises_with_frame():
    cfg = tiny("dp")
    sim = Simulator(cfg)
    sim.reset(0)
    sim.step(0.0)
    with pytest.raises(SimulationError, match="frame 2"):
        sim.step(5000.0)


def test_bad_inputs():
    cfg = tiny("ngf")
    with pytest.raises(ConfigError, match="widths"):
        Simulator(cfg, widths=[0.1])               # narrower than the block
    sim = Simulator(cfg, batch=2)
    with pytest.raises(RuntimeError, match="reset"):
        sim.step(0.0)
    with pytest.raises(ValueError, match="seeds"):
        sim.reset([1, 2, 3])
    sim.reset(0)
    with pytest.raises(ValueError, match="finite"):
        sim.step([0.0, np.nan])
    with pytest.raises(ValueError, match="inside the box"):
        sim.reset(0, positions=np.full((200, 2), 5.0))


def test_run_episodes_layout():
    cfg = tiny("dp").replace(controlled_steps=4)
    F = cfg.num_frames
    acc = np.stack([sinusoid_accels(3.0, 0.01, F - 1), sinusoid_accels(2.0, -0.02, F - 1),
                    np.zeros(F - 1)])
    eps = run_episodes(cfg, acc, seeds=[0, 1, 2], widths=[0.25, 0.3, 0.28], batch_size=2)
    assert len(eps) == 3
    for e, a, w in zip(eps, acc, (0.25, 0.3, 0.28)):
        assert e.positions.shape == (F, 200, 2) and e.box_pos.shape == (F, 2)
        assert e.box_vel.shape == (F, 2) and e.accel.shape == (F - 1,)
        np.testing.assert_array_equal(e.accel, a)
        assert e.width == w and e.walls.shape == (41, 2)
        assert np.all(np.abs(e.positions[..., 0]) <= w / 2)
        pos, vel = box_trajectory(a)
        np.testing.assert_allclose(e.box_pos, pos, atol=1e-12)
    # episode 2 (padded batch) equals a standalone run of the same episode
    alone = run_episodes(cfg, acc[2:], seeds=[2], widths=[0.28], batch_size=1)[0]
    np.testing.assert_array_equal(alone.positions, eps[2].positions)


def test_sinusoid_motion():
    f, A, T = 2.0, 0.03, 1.0 / 60.0
    acc = sinusoid_accels(f, A, 95)
    assert acc.shape == (95,) and np.all(acc[:5] == 0.0)
    pos, vel = box_trajectory(acc, T)
    tau = (np.arange(96) - 5) * T
    w = 2 * np.pi * f
    v_ref = np.where(tau > 0, A * w * np.sin(w * tau), 0.0)
    x_ref = 0.5 + np.where(tau > 0, A * (1 - np.cos(w * tau)), 0.0)
    np.testing.assert_allclose(vel[:, 0], v_ref, atol=1e-12)     # velocities exact
    np.testing.assert_allclose(pos[:, 0], x_ref, atol=A * (w * T) ** 3)
    assert np.abs(acc).max() <= peak_acceleration(f, A)
    with pytest.raises(ValueError, match="frequency"):
        sinusoid_accels(3.5, 0.01)


def test_designs():
    d = default_design()
    assert len(d) == 324 and len({e.episode_id for e in d}) == 324
    assert len(medium_design()) == 48 and len(small_design()) == 8
    assert len(get_design("small")) == 8
    assert {round(e.width, 3) for e in d} == {0.3, 0.35, 0.4, 0.45}
    assert max(e.frequency for e in d) == pytest.approx(3.0)
    for e in d:
        assert peak_acceleration(e.frequency, e.amplitude) <= 12.0 + 1e-9
        assert 2 * abs(e.amplitude) <= 0.2 + 1e-12
        pos, _ = box_trajectory(e.accels())
        assert np.abs(pos[:, 0] - 0.5).max() <= 0.2 + 1e-3
    with pytest.raises(ValueError, match="unknown"):
        get_design("huge")
