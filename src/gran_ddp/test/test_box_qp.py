"""Projected-Newton box QP against exact enumeration of the active sets."""

import numpy as np

from gran_ddp.ilqr import box_qp
from gran_ddp.ilqr_reference import box_qp_enumerate


def test_box_qp_matches_enumeration():
    rng = np.random.default_rng(0)
    n_clamped = 0
    for _ in range(200):
        m = int(rng.integers(1, 5))
        L = rng.standard_normal((m, m))
        H = L @ L.T + 0.1 * np.eye(m)
        g = 3.0 * rng.standard_normal(m)
        lower = -rng.uniform(0.1, 2.0, m)
        upper = rng.uniform(0.1, 2.0, m)
        x0 = rng.uniform(lower, upper)
        res = box_qp(H, g, lower, upper, x0)
        ref = box_qp_enumerate(H, g, lower, upper)
        assert ref is not None
        assert res.status in ("converged", "all_clamped")
        assert np.all(res.x >= lower) and np.all(res.x <= upper)
        # Both are exact for the correct active set: agreement to rounding (cond(H) < 1e4).
        np.testing.assert_allclose(res.x, ref[0], atol=1e-9)
        np.testing.assert_array_equal(res.free, ref[1])
        n_clamped += int((~res.free).sum())
    assert n_clamped > 50  # the test exercised active bounds


def test_box_qp_unbounded_is_newton_step_and_detects_indefinite():
    H = np.array([[2.0, 0.5], [0.5, 1.0]])
    g = np.array([1.0, -1.0])
    res = box_qp(H, g, np.full(2, -np.inf), np.full(2, np.inf))
    np.testing.assert_allclose(res.x, -np.linalg.solve(H, g), atol=1e-12)
    assert res.free.all()
    bad = box_qp(-H, g, np.full(2, -1.0), np.full(2, 1.0))
    assert bad.status == "not_positive_definite"
