"""Cloud distances against hand-computed answers and brute-force reference implementations."""
from __future__ import annotations

import itertools

import numpy as np
import pytest

from gran_eval import metrics


def test_rmse_hand_computed():
    a = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 2.0]])
    b = np.array([[3.0, 4.0], [1.0, 0.0], [0.0, 0.0]])
    # squared distances 25, 0, 4 -> mean 29/3
    assert metrics.mse(a, b) == pytest.approx(29 / 3, rel=1e-15)
    assert metrics.rmse(a, b) == pytest.approx(np.sqrt(29 / 3), rel=1e-15)
    # per coordinate: x diffs 3, 0, 0 -> sqrt(9/3); y diffs 4, 0, 2 -> sqrt(20/3)
    np.testing.assert_allclose(metrics.rmse_per_coordinate(a, b),
                               [np.sqrt(3.0), np.sqrt(20 / 3)], rtol=1e-15)
    per = metrics.rmse_per_coordinate(a, b)
    assert np.sum(per ** 2) == pytest.approx(metrics.rmse(a, b) ** 2, rel=1e-14)


def test_rmse_of_a_shift_is_its_length():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(50, 2))
    assert metrics.rmse(a, a + [0.03, -0.04]) == pytest.approx(0.05, rel=1e-12)
    assert metrics.rmse(a, a) == 0.0


def _chamfer_brute(a, b, squared=False):
    d = np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1))
    if squared:
        d = d ** 2
    return 0.5 * (d.min(axis=1).mean() + d.min(axis=0).mean())


def test_chamfer_hand_computed():
    a = np.array([[0.0, 0.0], [2.0, 0.0]])
    b = np.array([[0.0, 1.0]])
    # a->b: 1 and sqrt(5); b->a: 1  => 0.5 * ((1 + sqrt 5)/2 + 1)
    assert metrics.chamfer(a, b) == pytest.approx(0.5 * ((1 + np.sqrt(5)) / 2 + 1), rel=1e-14)
    assert metrics.chamfer(a, b, squared=True) == pytest.approx(0.5 * (3 + 1), rel=1e-14)
    assert metrics.chamfer(a, a) == 0.0


@pytest.mark.parametrize("seed", range(4))
def test_chamfer_matches_brute_force(seed):
    rng = np.random.default_rng(seed)
    a, b = rng.uniform(size=(37, 2)), rng.uniform(size=(23, 2))
    for sq in (False, True):
        assert metrics.chamfer(a, b, sq) == pytest.approx(_chamfer_brute(a, b, sq), rel=1e-12)
        assert metrics.chamfer(a, b, sq) == pytest.approx(metrics.chamfer(b, a, sq), rel=1e-12)


def _emd_brute(a, b, p=1.0):
    best = np.inf
    for perm in itertools.permutations(range(len(b))):
        d = np.linalg.norm(a - b[list(perm)], axis=1)
        best = min(best, np.mean(d ** p))
    return best ** (1 / p)


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("p", [1.0, 2.0])
def test_emd_matches_brute_force_over_all_permutations(seed, p):
    rng = np.random.default_rng(seed)
    a, b = rng.uniform(size=(7, 2)), rng.uniform(size=(7, 2))  # 5040 permutations
    assert metrics.emd(a, b, p) == pytest.approx(_emd_brute(a, b, p), rel=1e-12)


def test_emd_hand_computed_and_permutation_invariant():
    a = np.array([[0.0, 0.0], [1.0, 0.0]])
    b = np.array([[1.0, 1.0], [0.0, 1.0]])  # best: straight up, each distance 1
    assert metrics.emd(a, b) == pytest.approx(1.0, rel=1e-15)
    np.testing.assert_array_equal(metrics.emd_matching(a, b), [1, 0])
    rng = np.random.default_rng(5)
    c = rng.normal(size=(40, 2))
    perm = rng.permutation(40)
    assert metrics.emd(c, c[perm]) == pytest.approx(0.0, abs=1e-15)
    # EMD <= RMSE-style cost of the index correspondence (it minimises over matchings)
    d = c + rng.normal(scale=0.1, size=c.shape)
    assert metrics.emd(c, d[perm]) <= np.mean(np.linalg.norm(c - d, axis=1)) + 1e-12


def test_bad_input_is_rejected_with_a_clear_message():
    a = np.zeros((3, 2))
    with pytest.raises(ValueError, match="same number of points"):
        metrics.rmse(a, np.zeros((4, 2)))
    with pytest.raises(ValueError, match="same number of points"):
        metrics.emd(a, np.zeros((4, 2)))
    with pytest.raises(ValueError, match="dimension"):
        metrics.chamfer(a, np.zeros((3, 3)))
    with pytest.raises(ValueError, match=r"shape \[n >= 1, d >= 1\]"):
        metrics.chamfer(np.zeros((0, 2)), a)
    with pytest.raises(ValueError, match="NaN"):
        metrics.rmse(a, np.full((3, 2), np.nan))
    with pytest.raises(ValueError, match="p must be"):
        metrics.emd(a, a, p=0.5)
