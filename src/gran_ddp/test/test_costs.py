"""Granular costs: values and derivatives against finite differences."""

import numpy as np
import pytest

from gran_ddp.costs import CostWeights, build_cost, newest_frame_particle_weights
from gran_model.stacked_state import StackedLayout

L = StackedLayout(num_modes=3, history=2)
DT = 1 / 60


def _cost(**kw):
    rng = np.random.default_rng(0)
    X_goal = rng.standard_normal(L.n) * 0.1
    x0 = np.zeros(L.n)
    x0[[L.box_x_index(j) for j in range(L.num_frames)]] = 0.5
    w = CostWeights(particle_running=2.0, particle_terminal=30.0, control=0.1,
                    box_velocity_running=0.5, box_velocity_terminal=3.0,
                    box_position_terminal=4.0, workspace_min_x=0.4, workspace_max_x=0.6,
                    workspace_weight=50.0, **kw)
    return build_cost(L, w, X_goal, DT, x0=x0)


def test_newest_frame_weights_only_on_newest_reduced_coordinates():
    d = newest_frame_particle_weights(L, np.array([1.0, 2.0, 3.0]))
    assert np.count_nonzero(d) == 6
    np.testing.assert_array_equal(d[L.reduced_slice(-1)], [1, 1, 2, 2, 3, 3])
    with pytest.raises(ValueError, match="weight"):
        newest_frame_particle_weights(L, -1.0)


def test_cost_value_and_derivatives_match_finite_differences():
    cost, w_change = _cost(control_change=0.25)
    assert w_change == 0.25
    rng = np.random.default_rng(1)
    X = rng.standard_normal((4, L.n)) * 0.1
    X[:, [L.box_x_index(j) for j in range(L.num_frames)]] = rng.uniform(0.3, 0.7, (4, 3))
    U = rng.standard_normal((4, 1))
    d = cost.running_derivatives(X, U)
    h = 1e-6
    for k in range(4):
        fd = np.array([(cost.running(X[k] + h * e, U[k], k) - cost.running(X[k] - h * e, U[k], k))
                       / (2 * h) for e in np.eye(L.n)])
        np.testing.assert_allclose(d.l_x[k], fd, atol=1e-6)
        fdu = (cost.running(X[k], U[k] + h, k) - cost.running(X[k], U[k] - h, k)) / (2 * h)
        np.testing.assert_allclose(d.l_u[k], [fdu], atol=1e-6)
        np.testing.assert_allclose(d.l_uu[k], [[0.1]])
    gx, gxx = cost.terminal_derivatives(X[0])
    fd = np.array([(cost.terminal(X[0] + h * e) - cost.terminal(X[0] - h * e)) / (2 * h)
                   for e in np.eye(L.n)])
    np.testing.assert_allclose(gx, fd, atol=1e-6)
    # Hessian from finite differences of the gradient (piecewise quadratic: exact off kinks).
    fdh = np.array([(cost.terminal_derivatives(X[0] + h * e)[0]
                     - cost.terminal_derivatives(X[0] - h * e)[0]) / (2 * h)
                    for e in np.eye(L.n)])
    np.testing.assert_allclose(gxx, fdh, atol=1e-5)


def test_box_terms_have_the_intended_meaning():
    cost, _ = _cost()
    x = np.zeros(L.n)
    bx = [L.box_x_index(j) for j in range(L.num_frames)]
    x[bx] = 0.5
    base = cost.terminal(x)
    moving = x.copy()
    moving[L.box_x_index(-1)] += 0.01  # 0.6 m/s; box position b = (p_C + p_{C-1}) / 2
    v = 0.01 / DT  # is 0.005 m off the goal (gran_model.stacked_state.box_position)
    # Particle terms do not see box coordinates: only velocity and position terms change.
    assert cost.terminal(moving) - base == pytest.approx(
        0.5 * 3.0 * v**2 + 0.5 * 4.0 * 0.005**2, rel=1e-9)
    outside = x.copy()
    outside[bx] = 0.7  # at rest, 0.1 m beyond the workspace
    assert cost.running(outside, np.zeros(1), 0) - cost.running(x, np.zeros(1), 0) == (
        pytest.approx(0.5 * 50.0 * 0.1**2, rel=1e-9))


def test_bad_weights_raise():
    with pytest.raises(ValueError, match="control"):
        CostWeights(control=-1.0)
    with pytest.raises(ValueError, match="workspace_min_x"):
        CostWeights(workspace_min_x=1.0, workspace_max_x=0.0)
    with pytest.raises(ValueError, match="X_goal"):
        build_cost(L, CostWeights(), np.zeros(3), DT)
