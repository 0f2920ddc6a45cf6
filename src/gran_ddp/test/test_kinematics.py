"""Box kinematics: the simulator and the planner's model agree exactly (no systematic offset).

The simulator integrates the box exactly for an acceleration held over each frame; the
stacked state holds box coordinates p = b + (T/2) v (gran_model.stacked_state), for which the
model's second-difference box rows are the same integration. Tolerance 1e-9 m (float64
round-off over 60 steps; the offset that the old convention had is 1e-3 .. 4e-3 m here).
"""

import numpy as np
import pytest

from gran_ddp.granular_system import GranularSystem
from gran_ddp.standin_models import LinearStandIn
from gran_model.stacked_state import (
    StackedLayout,
    box_coordinate,
    box_position,
    box_velocity,
    next_box_coordinate,
)

T = 1.0 / 60.0
# push to +x, hard stop, reversal, oscillation, stop (m/s^2), after 3 settling frames
COMMANDS = np.concatenate([np.zeros(3), np.full(15, 6.0), np.full(10, -9.0),
                           8.0 * np.sin(np.arange(20) * 0.7), np.full(12, 2.5)])


def _exact_box(accels: np.ndarray, b0: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """The simulator's box integration (gran_sim.solver.Simulator.step), [F, 2] each."""
    b = np.zeros((len(accels) + 1, 2))
    v = np.zeros_like(b)
    b[0, 0] = b0
    for k, a in enumerate(accels):
        b[k + 1] = b[k] + v[k] * T + 0.5 * np.array([a, 0.0]) * T * T
        v[k + 1] = v[k] + np.array([a, 0.0]) * T
    return b, v


def _model_box(system: GranularSystem, p_init: np.ndarray, accels: np.ndarray) -> np.ndarray:
    """Box coordinates [F, 2] of the newest frame along the model's rollout."""
    L = system.layout
    C1 = L.num_frames
    z = np.zeros((C1, L.num_modes, 2))
    X = system.rollout(L.stack(z, p_init[:C1]), accels[C1 - 1:, None])
    return np.concatenate([p_init[: C1 - 1], X[:, L.box_slice(-1)]])


@pytest.fixture(scope="module")
def simulated():
    from gran_sim.config import SimConfig
    from gran_sim.solver import Simulator

    cfg = SimConfig.from_dict({"material": "ngf", "scene": {
        "n_particles": 200, "box_width": 0.3, "wall_height": 0.2}})
    assert cfg.solver.frame_dt == pytest.approx(T)
    sim = Simulator(cfg)
    frames = [sim.reset(0)]
    frames += [sim.step(float(a)) for a in COMMANDS]
    return (np.array([f.box_pos for f in frames]), np.array([f.box_vel for f in frames]))


def test_simulator_box_matches_the_model_rows(simulated):
    b_sim, v_sim = simulated
    b_ref, v_ref = _exact_box(COMMANDS, b_sim[0, 0])
    np.testing.assert_allclose(b_sim, b_ref, atol=1e-12)  # the simulator's own kinematics
    system = GranularSystem(LinearStandIn(num_modes=2, history=2, dt=T))
    p_sim = box_coordinate(b_sim, v_sim, T)
    p_model = _model_box(system, p_sim, COMMANDS)
    assert np.max(np.abs(p_model - p_sim)) < 1e-9
    # positions and velocities read back from the model's state are the simulator's
    np.testing.assert_allclose(box_position(p_model[1:], p_model[:-1]), b_sim[1:], atol=1e-9)
    np.testing.assert_allclose(box_velocity(p_model[1:], p_model[:-1], T), v_sim[1:],
                               atol=1e-7)
    L = system.layout
    X = L.stack(np.zeros((3, 2, 2)), p_model[-3:])
    np.testing.assert_allclose(L.box_position(X), b_sim[-1], atol=1e-9)
    np.testing.assert_allclose(L.box_velocity(X, T), v_sim[-1], atol=1e-7)


def test_the_old_convention_had_the_documented_offset(simulated):
    """Integrating the true positions b with the model rows drifts by T (v_k - v_0) / 2: the
    test above would fail for it (this guards the test's power)."""
    b_sim, v_sim = simulated
    system = GranularSystem(LinearStandIn(num_modes=2, history=2, dt=T))
    b_model = _model_box(system, b_sim, COMMANDS)
    offset = b_model - b_sim
    np.testing.assert_allclose(offset[:, 0], T * (v_sim[:, 0] - v_sim[0, 0]) / 2, atol=1e-9)
    assert np.max(np.abs(offset)) > 1e-3


def test_box_coordinate_round_trip_and_errors():
    rng = np.random.default_rng(0)
    accels = rng.normal(scale=5.0, size=50)
    b, v = _exact_box(accels)
    v[0, 0] = 0.3  # any initial velocity: the recursion is exact, not only from rest
    for k in range(50):
        b[k + 1] = b[k] + v[k] * T + 0.5 * np.array([accels[k], 0.0]) * T * T
        v[k + 1] = v[k] + np.array([accels[k], 0.0]) * T
    p = box_coordinate(b, v, T)
    nxt = next_box_coordinate(p[1:-1], p[:-2], accels[1:], T)
    np.testing.assert_allclose(nxt, p[2:], atol=1e-12)
    np.testing.assert_allclose(box_position(p[1:], p[:-1]), b[1:], atol=1e-12)
    with pytest.raises(ValueError, match="dt must be > 0"):
        box_coordinate(b, v, 0.0)
    with pytest.raises(ValueError, match=r"\[\.\.\., 2\]"):
        box_coordinate(b, v[:, :1], T)


def test_torch_and_numpy_box_rows_agree():
    torch = pytest.importorskip("torch")
    p = np.array([[0.51, 0.0], [0.52, 0.0]])
    u = np.array([3.0, -2.0])
    a = next_box_coordinate(p, p[::-1], u, T)
    t = next_box_coordinate(torch.tensor(p), torch.tensor(p[::-1].copy()), torch.tensor(u), T)
    np.testing.assert_allclose(t.numpy(), a, atol=1e-15)
    L = StackedLayout(2, 1)
    X = L.stack(np.ones((2, 2, 2)), p)
    Xt = L.stack(torch.ones(2, 2, 2, dtype=torch.float64), torch.tensor(p))
    np.testing.assert_array_equal(Xt.numpy(), X)
    zt, bt = L.unstack(Xt)
    assert tuple(zt.shape) == (2, 2, 2) and tuple(bt.shape) == (2, 2)
