"""The NumPy forward path (gran_model.gnn_numpy) against the torch reference GNS.

Ground truth is the reference network in float64 (``model.double()``): the float64 NumPy path
is the same function to rounding (1e-10), the float32 one (layers in float32, states in
float64) within 1e-5. Errors are relative to what the network predicts, so that a wrong
network cannot hide behind the large box coordinates: for a step, the predicted
accelerations z_{k+1} - 2 z_k + z_{k-1}; for a rollout, the states' departure from X_0.
Checked on the committed reference model (models/reference; any size) and on small untrained
models of other architectures with random LayerNorm gains and shifts (the path folds both
into other weights). Mutated copies (residual, LayerNorm, input normalisation, sum over
senders dropped) must fail the same comparison.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from gran_model.gnn_numpy import NumpyGNS
from gran_model.stacked_state import StackedLayout
from gran_model.transition import LearnedModel

REFERENCE = Path(__file__).resolve().parents[3] / "models" / "reference"


def _accel_rel(out: np.ndarray, ref: np.ndarray, X: np.ndarray, model: LearnedModel) -> float:
    """Error of the predicted accelerations [B, 2m] of next states out vs ref (both [B, n])
    from X [B, n], relative to the largest reference acceleration."""
    L = StackedLayout(model.num_modes, model.history)
    new, cur, prev = L.reduced_slice(-1), L.reduced_slice(-1), L.reduced_slice(-2)
    a_out = out[:, new] - 2 * X[:, cur] + X[:, prev]
    a_ref = ref[:, new] - 2 * X[:, cur] + X[:, prev]
    return float(np.abs(a_out - a_ref).max() / np.abs(a_ref).max())


def _range_rel(R: np.ndarray, ref: np.ndarray) -> float:
    """Error of trajectories R vs ref [..., T+1, n] relative to ref's largest departure from
    its initial state."""
    return float(np.abs(R - ref).max() / np.abs(ref - ref[..., :1, :]).max())


@pytest.fixture(scope="module")
def reference() -> tuple[LearnedModel, LearnedModel]:
    """(float32 model as loaded, float64 copy of the same weights)."""
    from gran_model.model_io import load_model

    if not (REFERENCE / "model.pt").is_file():
        pytest.skip(f"no committed reference model at {REFERENCE}")
    return load_model(REFERENCE), load_model(REFERENCE).double()


def _trajectory(model: LearnedModel, steps: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """States [steps+1, n] of a float64 reference rollout from rest under a smooth command
    U [steps] (m/s^2) that crosses +-3 (so that a +-2 m/s^2 clip is active)."""
    C, m = model.history, model.num_modes
    rng = np.random.default_rng(seed)
    z = np.repeat(1e-2 * rng.standard_normal((1, m, 2)), C + 1, axis=0)
    box = np.tile([0.5, 0.0], (C + 1, 1))
    X0 = model.transition.stacked_state(z, box).double()
    t = np.arange(steps) / 60.0
    U = 4.0 * np.sin(2 * np.pi * 1.5 * t + rng.uniform(0, 6))
    Xs = model.transition.rollout(X0, torch.as_tensor(U)[:, None])
    return Xs.detach().numpy(), U


def _policy_reference(step, Xb, Ub, k, K, alphas, lo, hi):  # noqa: ANN001, ANN202
    """The line-search recursion with the reference step (float64), state maybe augmented."""
    n = step.n
    extra = Xb.shape[1] - n
    Xs = np.empty((len(alphas),) + Xb.shape)
    Us = np.empty((len(alphas),) + Ub.shape)
    for s, a in enumerate(alphas):
        x = Xb[0].copy()
        Xs[s, 0] = x
        for t in range(Ub.shape[0]):
            u = np.clip(Ub[t] + a * k[t] + K[t] @ (x - Xb[t]), lo, hi)
            xn = step(x[None, :n], u[None])[0]
            x = np.concatenate([xn, u]) if extra else xn
            Xs[s, t + 1], Us[s, t] = x, u
    return Xs, Us


class _RefStep:
    def __init__(self, model: LearnedModel) -> None:
        self.model, self.n = model, model.state_dim

    def __call__(self, X: np.ndarray, u: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return self.model.step(torch.as_tensor(X), torch.as_tensor(u).reshape(-1, 1)
                                   ).numpy()


@pytest.mark.parametrize("dtype, tol", [(np.float64, 1e-10), (np.float32, 1e-5)])
def test_reference_model_step_and_90_step_rollout(reference, dtype, tol):
    m32, m64 = reference
    g = NumpyGNS.from_model(m32, dtype)
    Xs, U = _trajectory(m64, 90)
    X = Xs[:-1]
    with torch.no_grad():
        ref = m64.step(torch.as_tensor(X), torch.as_tensor(U)[:, None]).numpy()
    for sel in (slice(0, 1), slice(10, 14), slice(None)):  # batch 1, 4, 90
        assert _accel_rel(g.step(X[sel], U[sel]), ref[sel], X[sel], m64) < tol
    assert g.step(X[:4], U[:4, None]).shape == (4, m64.state_dim)
    # against the float32 torch reference too (its own rounding: 1e-5 of the state scale)
    with torch.no_grad():
        ref32 = m32.step(torch.as_tensor(X, dtype=torch.float32),
                         torch.as_tensor(U, dtype=torch.float32)[:, None]).double().numpy()
    assert np.abs(g.step(X, U) - ref32).max() / np.abs(ref32).max() < 1e-5
    # 90-step rollouts, batch 2 (the second one under the negated command), batch 1
    X0 = np.stack([Xs[0], Xs[0]])
    R = g.rollout(X0, np.stack([U, -U]))
    ref_neg = m64.transition.rollout(torch.as_tensor(Xs[0]), torch.as_tensor(-U)[:, None])
    assert R.shape == (2, 91, m64.state_dim)
    assert _range_rel(R[0], Xs) < tol
    assert _range_rel(R[1], ref_neg.detach().numpy()) < tol
    np.testing.assert_array_equal(R[:, 0], X0)  # the exact initial state
    assert _range_rel(g.rollout(Xs[0], U), Xs[None]) < tol  # [n] and [T] inputs


@pytest.mark.parametrize("dtype, tol", [(np.float64, 1e-10), (np.float32, 1e-5)])
def test_reference_model_policy_rollout_matches_the_line_search_recursion(reference, dtype,
                                                                          tol):
    m32, m64 = reference
    g = NumpyGNS.from_model(m32, dtype)
    Xs, U = _trajectory(m64, 30, seed=2)
    T, n = 30, m64.state_dim
    rng = np.random.default_rng(3)
    k = rng.standard_normal((T, 1))
    K = 1e-2 * rng.standard_normal((T, 1, n))
    alphas = np.array([1.0, 0.5, 0.25, 0.0])
    ref_step = _RefStep(m64)
    for extra in (0, 1):
        Xb = np.concatenate([Xs, 0.3 * np.ones((T + 1, 1))], 1) if extra else Xs
        Kx = np.concatenate([K, np.full((T, 1, 1), 0.2)], 2) if extra else K
        Ub = U[:, None]
        X_np, U_np = g.rollout_policy(Xb, Ub, k, Kx, alphas, -2.0, 2.0)
        X_ref, U_ref = _policy_reference(ref_step, Xb, Ub, k, Kx, alphas, -2.0, 2.0)
        assert X_np.shape == (4, T + 1, n + extra) and U_np.shape == (4, T, 1)
        assert np.any(np.abs(U_ref) == 2.0)  # the clip is active
        np.testing.assert_allclose(U_np, U_ref, rtol=0, atol=tol * 4)
        assert _range_rel(X_np[:, :, :n], X_ref[:, :, :n]) < tol
        if extra:
            np.testing.assert_array_equal(X_np[:, 1:, n], U_np[:, :, 0])
            np.testing.assert_array_equal(X_np[:, 0], np.repeat(Xb[:1], 4, 0))
    # unbounded: the same as the torch fast path's line-search rollouts
    fast = m64.fast_path(torch.float64, script=False)
    X_f, U_f = fast.rollout_policy(Xs, U[:, None], k, K, alphas, -np.inf, np.inf)
    X_np, U_np = g.rollout_policy(Xs, U[:, None], k, K, alphas, -np.inf, np.inf)
    assert _range_rel(X_np, X_f) < tol
    np.testing.assert_allclose(U_np, U_f, rtol=0, atol=tol * 4)


ARCHITECTURES = [
    dict(activation="relu", mlp_layers=2, mp_steps=2),
    dict(activation="silu", mlp_layers=1, mp_steps=3, box_box_edges=True),
    dict(activation="tanh", mlp_layers=0, mp_steps=1, per_mode_types=False),
    dict(activation="relu", mlp_layers=2, mp_steps=0),
    dict(activation="tanh", mlp_layers=3, mp_steps=1, latent=8, mlp_hidden=20),
    dict(activation="relu", mlp_layers=2, mp_steps=2, box_position_feature=False),
]


@pytest.mark.parametrize("cfg", ARCHITECTURES)
def test_other_architectures_float64(make_small_model, cfg):
    model, X, u = make_small_model(layernorm_noise=True, **cfg)
    g = NumpyGNS.from_model(model, np.float64)
    ref = _RefStep(model)(X, u)
    assert _accel_rel(g.step(X, u), ref, X, model) < 1e-10
    for B in (1, 3):
        assert _accel_rel(g.step(X[:B], u[:B]), ref[:B], X[:B], model) < 1e-10
    U = np.linspace(-3, 3, 12)
    U_rev = U[::-1].copy()
    R = g.rollout(X[:2], np.stack([U, U_rev]))
    for b, Ub in enumerate((U, U_rev)):
        ref_R = model.transition.rollout(torch.as_tensor(X[b]), torch.as_tensor(Ub)[:, None])
        assert _range_rel(R[b], ref_R.detach().numpy()) < 1e-10
    fast = model.fast_path(torch.float64, script=False)
    Xb = fast.rollout(torch.as_tensor(X[:1]), torch.as_tensor(U)[None])[0].numpy()
    k = np.full((12, 1), 0.5)
    K = 1e-2 * np.random.default_rng(0).standard_normal((12, 1, model.state_dim))
    a = np.array([1.0, 0.5])
    X_f, U_f = fast.rollout_policy(Xb, U[:, None], k, K, a, -2.5, 2.5)
    X_np, U_np = g.rollout_policy(Xb, U[:, None], k, K, a, -2.5, 2.5)
    assert _range_rel(X_np, X_f) < 1e-10
    np.testing.assert_allclose(U_np, U_f, rtol=0, atol=1e-10)


def _drop_edge_residual(g: NumpyGNS, ws) -> None:  # noqa: ANN001
    ws.blocks[0]["edge"].norm.residual = False


def _drop_node_residual(g: NumpyGNS, ws) -> None:  # noqa: ANN001
    ws.blocks[-1]["node"].norm.residual = False


def _drop_layer_norm(g: NumpyGNS, ws) -> None:  # noqa: ANN001
    ws.edge_enc.norm = lambda z, stream: np.copyto(stream, z[: stream.shape[0]])


def _drop_input_normalisation(g: NumpyGNS, ws) -> None:  # noqa: ANN001
    g.M_feat[-1] = 0.0  # the feature offsets (normalisation means)


def _drop_sum_over_senders(g: NumpyGNS, ws) -> None:  # noqa: ANN001
    ws.blocks[0]["inc"] = np.zeros_like(ws.blocks[0]["inc"])


@pytest.mark.parametrize("mutate", [_drop_edge_residual, _drop_node_residual, _drop_layer_norm,
                                    _drop_input_normalisation, _drop_sum_over_senders])
def test_the_comparison_catches_a_mutated_network(make_small_model, mutate):
    model, X, u = make_small_model(layernorm_noise=True)
    ref = _RefStep(model)(X, u)
    g = NumpyGNS.from_model(model, np.float64)
    assert _accel_rel(g.step(X, u), ref, X, model) < 1e-10
    bad = NumpyGNS.from_model(model, np.float64)
    mutate(bad, bad._workspace(X.shape[0]))  # this thread's buffers
    assert _accel_rel(bad.step(X, u), ref, X, model) > 1e-3


def test_threads_use_their_own_buffers(small_model):
    """Concurrent rollouts on one instance (BLAS releases the GIL) give the serial results."""
    from concurrent.futures import ThreadPoolExecutor

    model, _ = small_model
    g = NumpyGNS.from_model(model, np.float64)
    rng = np.random.default_rng(0)
    X0 = model.transition.stacked_state(np.zeros((6, 4, 2)), np.tile([0.5, 0.0], (6, 1)))
    X0 = X0.numpy()[None]
    Us = [rng.uniform(-3, 3, (1, 40)) for _ in range(8)]
    serial = [g.rollout(X0, U) for U in Us]
    with ThreadPoolExecutor(4) as pool:
        parallel = list(pool.map(lambda U: g.rollout(X0, U), Us))
    for a, b in zip(serial, parallel):
        np.testing.assert_array_equal(a, b)


def test_rejects_bad_inputs(small_model):
    model, _ = small_model
    g = model.numpy_path()
    assert g is model.numpy_path() and g.dtype == np.float64  # float64 model, cached
    n = model.state_dim
    with pytest.raises(ValueError, match="X must be"):
        g.step(np.zeros((2, n + 1)), np.zeros(2))
    with pytest.raises(ValueError, match="u must have"):
        g.step(np.zeros((2, n)), np.zeros(3))
    with pytest.raises(ValueError, match="U must be"):
        g.rollout(np.zeros((2, n)), np.zeros((3, 5)))
    with pytest.raises(ValueError, match="rollout_policy needs"):
        g.rollout_policy(np.zeros((4, n + 2)), np.zeros((3, 1)), np.zeros((3, 1)),
                         np.zeros((3, 1, n)), np.ones(1), -1.0, 1.0)
    with pytest.raises(ValueError, match="T\\+1=4 rows"):
        g.rollout_policy(np.zeros((5, n)), np.zeros((3, 1)), np.zeros((3, 1)),
                         np.zeros((3, 1, n)), np.ones(1), -1.0, 1.0)
    with pytest.raises(ValueError, match="dtype"):
        NumpyGNS(model.gns, model.box_particles, dtype=np.float16)
    with pytest.raises(ValueError, match="box_particles"):
        NumpyGNS(model.gns, np.zeros((3, 2)))
