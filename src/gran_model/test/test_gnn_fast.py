"""The fast path (gran_model.gnn_fast) against the reference GNS: outputs and Jacobians.

On the committed reference model (models/reference) and on small untrained models of other
architectures (activation, layer counts, box-box edges, shared types), so that any model
saved by model_io is covered. float64: the same function to rounding (1e-10); float32:
within 1e-5 relative of the float32 reference, outputs and Jacobians.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from gran_model.gnn_fast import FastGNS
from gran_model.transition import LearnedModel

REFERENCE = Path(__file__).resolve().parents[3] / "models" / "reference"


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    """max |a - b| / max |b| over the whole tensor."""
    return float((a.double() - b.double()).abs().max() / b.double().abs().max())


def _reference_model() -> LearnedModel:
    from gran_model.model_io import load_model

    if not (REFERENCE / "model.pt").is_file():
        pytest.skip(f"no committed reference model at {REFERENCE}")
    return load_model(REFERENCE)


def _trajectory_states(model: LearnedModel, steps: int = 40, seed: int = 0
                       ) -> tuple[torch.Tensor, torch.Tensor]:
    """States of an open-loop reference rollout from rest under a smooth random command."""
    C, m = model.history, model.num_modes
    rng = np.random.default_rng(seed)
    z = np.repeat(1e-2 * rng.standard_normal((1, m, 2)), C + 1, axis=0)  # at rest
    box = np.tile([0.5, 0.0], (C + 1, 1))
    X0 = model.transition.stacked_state(z, box)
    t = np.arange(steps) / 60.0
    U = torch.as_tensor(4.0 * np.sin(2 * np.pi * 1.5 * t + rng.uniform(0, 6)),
                        dtype=model.dtype)[:, None]
    Xs = model.transition.rollout(X0, U)[:-1]
    return Xs, U


def _compare(model: LearnedModel, X: torch.Tensor, U: torch.Tensor, tol: float) -> None:
    fast = FastGNS(model.gns, model.box_particles, dtype=model.dtype, script=True)
    ref_next = model.step(X, U)
    assert _rel(fast.step(X, U[:, 0]), ref_next) < tol
    assert _rel(fast.scripted.step(X, U[:, 0]), ref_next) < tol  # TorchScript path
    assert _rel(fast.z_next(X, U).reshape(X.shape[0], -1),
                ref_next[:, model.history * (2 * model.num_modes + 2):][:, :-2]) < tol
    _, A, Bu = model.jacobians(X, U)
    z, gx, gu = fast.jacobians(X, U)
    rows = slice(model.history * (2 * model.num_modes + 2),
                 model.history * (2 * model.num_modes + 2) + 2 * model.num_modes)
    assert _rel(gx, A[:, rows]) < tol
    assert _rel(gu, Bu[:, rows, 0]) < tol
    for method in ("vmap", "replicate", "auto"):
        z_m, gx_v, gu_v = fast.jacobians(X, U, method=method)
        assert _rel(gx_v, A[:, rows]) < tol and _rel(gu_v, Bu[:, rows, 0]) < tol, method
        assert _rel(z_m, z) < tol
    # rollouts: batched, no Python per step, same as the reference's sequential steps
    R = fast.rollout(X[:2], U[:6, 0].reshape(1, 6).repeat(2, 1))
    ref = [X[:2]]
    for k in range(6):
        ref.append(model.step(ref[-1], U[k: k + 1].repeat(2, 1)))
    assert _rel(R, torch.stack(ref, 1)) < 10 * tol


def test_reference_model_float64_is_the_same_function():
    model = _reference_model().double()
    X, U = _trajectory_states(model)
    _compare(model, X, U, 1e-10)


def test_reference_model_float32_within_1e5():
    model = _reference_model()
    X, U = _trajectory_states(model)
    _compare(model, X, U, 1e-5)


def test_policy_rollout_matches_the_line_search_recursion():
    model = _reference_model()
    fast = model.fast_path()
    X, U = _trajectory_states(model, steps=12)
    n = model.state_dim
    T = 11
    Xb = np.asarray(X[: T + 1].double())
    Ub = np.asarray(U[:T].double())
    rng = np.random.default_rng(3)
    k = rng.standard_normal((T, 1))
    K = 1e-2 * rng.standard_normal((T, 1, n))
    alphas = np.array([1.0, 0.5, 0.25])
    Xs, Us = fast.rollout_policy(Xb, Ub, k, K, alphas, -2.0, 2.0)
    assert Xs.shape == (3, T + 1, n) and Us.shape == (3, T, 1)
    for s, a in enumerate(alphas):
        x = Xb[0]
        for t in range(T):
            u = np.clip(Ub[t] + a * k[t] + K[t] @ (x - Xb[t]), -2.0, 2.0)
            np.testing.assert_allclose(Us[s, t], u, rtol=1e-5, atol=1e-5)
            x = model.step(torch.as_tensor(x[None], dtype=torch.float32),
                           torch.as_tensor(Us[s, t][None], dtype=torch.float32))[0]
            x = x.detach().double().numpy()
            np.testing.assert_allclose(Xs[s, t + 1], x, rtol=1e-5, atol=1e-6)
    # augmented state (previous control as the last column)
    Xa = np.concatenate([Xb, np.zeros((T + 1, 1))], 1)
    Ka = np.concatenate([K, np.zeros((T, 1, 1))], 2)
    Xs_a, _ = fast.rollout_policy(Xa, Ub, k, Ka, alphas, -2.0, 2.0)
    np.testing.assert_allclose(Xs_a[:, :, :n], Xs, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(Xs_a[:, 1:, n], Us[:, :, 0], rtol=0, atol=1e-6)


@pytest.mark.parametrize("cfg", [
    dict(activation="silu", mlp_layers=1, mp_steps=3, box_box_edges=True),
    dict(activation="tanh", mlp_layers=0, mp_steps=1, per_mode_types=False),
    dict(activation="relu", mlp_layers=2, mp_steps=0),
    dict(activation="silu", mlp_layers=2, mp_steps=2, box_position_feature=False),
])
def test_other_architectures_float64(make_small_model, cfg):
    model, X, u = make_small_model(**cfg)
    _compare(model, torch.tensor(X), torch.tensor(u)[:, None], 1e-10)


def test_fast_path_rejects_bad_inputs():
    model = _reference_model()
    fast = model.fast_path(script=False)
    with pytest.raises(ValueError, match="X must be"):
        fast.step(torch.zeros(2, model.state_dim + 1), torch.zeros(2))
    with pytest.raises(ValueError, match="u must have"):
        fast.step(torch.zeros(2, model.state_dim), torch.zeros(3))
    with pytest.raises(ValueError, match="jacobian method"):
        fast.jacobians(torch.zeros(2, model.state_dim), torch.zeros(2), method="fd")
    with pytest.raises(ValueError, match="dtype"):
        FastGNS(model.gns, model.box_particles, dtype=torch.float16)
