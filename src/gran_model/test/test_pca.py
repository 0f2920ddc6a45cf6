"""PCA: the paper's data matrix, mean, covariance, projection and reconstruction."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from gran_model.pca import PCABasis, data_matrix, fit_pca, plot_cumulative_variance


def _random_frames(frames: int = 30, n: int = 12, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.normal(size=(frames, n, 2)) * np.linspace(0.1, 1.0, n)[None, :, None]


def test_data_matrix_rows_are_x_then_y_per_frame():
    q = _random_frames(3, 5)
    X = data_matrix(q)
    assert X.shape == (6, 5)
    for i in range(3):
        np.testing.assert_array_equal(X[2 * i], q[i, :, 0])
        np.testing.assert_array_equal(X[2 * i + 1], q[i, :, 1])


def test_mean_covariance_and_loadings_follow_the_paper():
    q = _random_frames()
    basis = fit_pca(q, num_modes=5)
    X = data_matrix(q)
    m_o = q.shape[0]
    # mean over all 2 m_o rows (x and y rows together), one entry per particle
    np.testing.assert_allclose(basis.mean, X.mean(axis=0), rtol=0, atol=1e-14)
    assert basis.mean.shape == (q.shape[1],)
    S = (X - basis.mean).T @ (X - basis.mean) / m_o  # the paper's 1/m_o
    evals = np.sort(np.linalg.eigvalsh(S))[::-1]
    np.testing.assert_allclose(basis.eigenvalues, evals, rtol=1e-10, atol=1e-12)
    assert basis.W.shape == (q.shape[1], 5)
    np.testing.assert_allclose(basis.W.T @ basis.W, np.eye(5), atol=1e-12)
    # columns are eigenvectors of S: S w = lambda w
    np.testing.assert_allclose(S @ basis.W, basis.W * evals[:5], atol=1e-10)
    # projection z = (q - mu) W row by row, x and y separately
    z = basis.project(q)
    for f in (0, 7):
        np.testing.assert_allclose(z[f, :, 0], (q[f, :, 0] - basis.mean) @ basis.W, atol=1e-13)
        np.testing.assert_allclose(z[f, :, 1], (q[f, :, 1] - basis.mean) @ basis.W, atol=1e-13)


def test_reconstruction_exact_with_all_modes():
    q = _random_frames()
    basis = fit_pca(q, num_modes=q.shape[1])
    # W orthogonal (W^T = W^-1): the reconstruction is exact up to round-off
    np.testing.assert_allclose(basis.reconstruct(basis.project(q)), q, atol=1e-12)
    held_out = _random_frames(4, seed=5)
    np.testing.assert_allclose(basis.reconstruct(basis.project(held_out)), held_out, atol=1e-12)


def test_rank_structure_of_synthetic_episodes_is_recovered(episodes):
    # positions = base + K modes in (x, y): the x and y rows span at most 2K + 1 centred
    # directions, so 2K + 1 = 7 modes reconstruct held-out episodes exactly.
    basis = fit_pca([e.positions for e in episodes[:6]], num_modes=7)
    for e in episodes[6:]:
        assert basis.reconstruction_rmse(e.positions).max() < 1e-12
    assert basis.retained_variance() == pytest.approx(1.0, abs=1e-12)
    fewer = basis.truncated(3)
    assert fewer.reconstruction_rmse(episodes[7].positions).max() > 1e-6


def test_variance_fraction_selects_smallest_count():
    q = _random_frames()
    full = fit_pca(q, num_modes=q.shape[1])
    cum = full.cumulative_variance()
    k = fit_pca(q, variance=0.9).num_modes
    assert cum[k - 1] >= 0.9 and (k == 1 or cum[k - 2] < 0.9)
    assert fit_pca(q, variance=1.0).num_modes <= q.shape[1]
    np.testing.assert_allclose(cum[-1], 1.0)
    assert np.all(np.diff(cum) >= -1e-15)


def test_sign_convention_is_deterministic_and_order_independent():
    q = _random_frames()
    a = fit_pca(q, num_modes=4)
    b = fit_pca(q[::-1].copy(), num_modes=4)  # other frame order: same S
    np.testing.assert_allclose(a.W, b.W, atol=1e-10)
    idx = np.argmax(np.abs(a.W), axis=0)
    assert np.all(a.W[idx, np.arange(4)] > 0)


def test_svd_path_matches_eigh_path():
    # fewer rows (2 m_o = 6) than particles (n = 10): the thin-SVD branch
    q = _random_frames(3, 10)
    basis = fit_pca(q, num_modes=3)
    X = data_matrix(q)
    S = (X - basis.mean).T @ (X - basis.mean) / 3
    evals, evecs = np.linalg.eigh(S)
    order = np.argsort(evals)[::-1][:3]
    np.testing.assert_allclose(basis.eigenvalues[:3], evals[order], rtol=1e-10)
    ref = evecs[:, order]
    ref *= np.sign(ref[np.argmax(np.abs(ref), axis=0), np.arange(3)])
    np.testing.assert_allclose(basis.W, ref, atol=1e-10)


def test_torch_and_numpy_agree_and_torch_is_differentiable():
    q = _random_frames()
    basis = fit_pca(q, num_modes=4)
    qt = torch.tensor(q, requires_grad=True)
    z = basis.project(qt)
    np.testing.assert_allclose(z.detach().numpy(), basis.project(q), atol=1e-13)
    z.sum().backward()
    assert qt.grad is not None
    np.testing.assert_allclose(basis.reconstruct(z).detach().numpy(),
                               basis.reconstruct(basis.project(q)), atol=1e-13)


def test_save_load_round_trip(tmp_path):
    basis = fit_pca(_random_frames(), num_modes=6)
    basis.save_npz(tmp_path / "pca.npz")
    for other in (PCABasis.load_npz(tmp_path / "pca.npz"), PCABasis.from_dict(basis.to_dict())):
        np.testing.assert_array_equal(other.mean, basis.mean)
        np.testing.assert_array_equal(other.W, basis.W)
        np.testing.assert_array_equal(other.eigenvalues, basis.eigenvalues)
        assert other.num_frames == basis.num_frames
    out = plot_cumulative_variance(basis, tmp_path / "energy.png")
    assert out.stat().st_size > 1000


def test_bad_input_is_rejected():
    with pytest.raises(ValueError, match="same particle count"):
        fit_pca([_random_frames(5, 10), _random_frames(5, 11)])
    with pytest.raises(ValueError, match="num_modes"):
        fit_pca(_random_frames(), num_modes=0)
    with pytest.raises(ValueError, match="variance"):
        fit_pca(_random_frames(), variance=1.5)
    with pytest.raises(ValueError, match=r"\[frames, n_particles, 2\]"):
        fit_pca(np.zeros((4, 5, 3)))
    basis = fit_pca(_random_frames(), num_modes=2)
    with pytest.raises(ValueError, match="project expects"):
        basis.project(np.zeros((3, 2)))
    with pytest.raises(ValueError, match="format"):
        PCABasis.from_dict({"format": "other"})
