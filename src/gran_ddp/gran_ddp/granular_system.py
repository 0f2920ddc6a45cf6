"""Granular system on the stacked state: transition F(X, u) and its structured Jacobian.

Paper, section "Learned Dynamics and Optimal Control", eq. (state-space matrix) and
(Jacobian matrix). With the layout of :mod:`gran_model.stacked_state` (C+1 frames oldest first,
each ``[z (2m), box (2)]``) and control ``u = [a_x]`` [m/s^2]::

    X_{k+1}[frame j]        = X_k[frame j+1]                       j = 0..C-1   (shift, M)
    X_{k+1}[C, reduced]     = predict_reduced(z_hist, box_hist, u)              (learned)
    X_{k+1}[C, box]         = 2 p_C - p_{C-1} + [u dt^2, 0]                     (integrator)

(the box entries are box coordinates p = b + (dt/2) v, for which the integrator is the
simulator's exact box kinematics; gran_model.stacked_state owns layout and kinematics).

The Jacobian ``A = dF/dX`` [n, n] and ``B = dF/du`` [n, 1] are assembled from the analytic
shift and integrator blocks; only the 2m rows of the model block are computed by autodiff,
with ``torch.func.jacrev`` vmapped over the horizon (one batched call for all N steps).
A full autodiff Jacobian of F (:meth:`GranularSystem.autodiff_jacobians`) is kept for tests.

The learned model is any object with ``history`` (C), ``num_modes`` (m), ``dt`` [s] and
``predict_reduced(z_hist [B, C+1, m, 2], box_hist [B, C+1, 2], u [B]) -> z_next [B, m, 2]``
(torch, differentiable). This module never imports gran_model.
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np
import torch
from torch.func import jacrev, vmap

from gran_model.stacked_state import BOX_JACOBIAN, StackedLayout, next_box_coordinate

__all__ = ["GranularSystem", "ReducedModel"]


class ReducedModel(Protocol):
    """Contract of the learned model (implemented by gran_model's LearnedModel)."""

    history: int
    num_modes: int
    dt: float

    def predict_reduced(
        self, z_hist: torch.Tensor, box_hist: torch.Tensor, u: torch.Tensor
    ) -> torch.Tensor:
        """``z_next`` [B, m, 2] from ``z_hist`` [B, C+1, m, 2], ``box_hist`` [B, C+1, 2],
        ``u`` [B] (box x acceleration [m/s^2])."""
        ...


def _infer_dtype(model: Any) -> torch.dtype:
    dtype = getattr(model, "dtype", None)
    if isinstance(dtype, torch.dtype):
        return dtype
    params = getattr(model, "parameters", None)
    if callable(params):
        try:
            p = next(iter(params()))
            return p.dtype
        except (StopIteration, TypeError):
            pass
    return torch.float64


class GranularSystem:
    """Dynamics object for :func:`gran_ddp.ilqr.solve` (state_dim n, control_dim 1).

    ``dtype`` is the torch dtype the model is evaluated in (default: ``model.dtype``, else
    that of its parameters, else float64) and ``device`` its device (default:
    ``model.device``, else the CPU); the numpy interface is always float64. ``jacobian_method``:
    ``"vmap"`` (jacrev + vmap), ``"loop"`` (2m reverse passes through one batched forward;
    also for models that vmap cannot trace) or ``"auto"`` (loop on the CPU, where it was
    3.6x faster for gran_model's GNS over a 90-step horizon; elsewhere vmap, falling back to
    loop if vmap cannot trace the model).

    ``fast``: use the model's fused fast path (``model.fast_path(dtype)``, e.g.
    gran_model.gnn_fast.FastGNS: same outputs to float rounding) for steps, rollouts (one
    call per rollout, no Python per step), line-search rollouts (:meth:`rollout_policy`) and
    Jacobians. None (default): when the model has one; True: required; False: the reference
    path through ``predict_reduced`` (the baseline of bench/bench_ddp.py).

    ``rollout_backend``: what evaluates the forward-only calls (:meth:`step`, :meth:`rollout`,
    :meth:`rollout_policy`) on the fast path: ``"numpy"``, the model's ``numpy_path(dtype)``
    (gran_model.gnn_numpy.NumpyGNS: the same network as a fixed sequence of NumPy calls,
    float64 states), or ``"torch"``, the fast path itself. None (default): torch. NumPy is
    faster at the planner's batch sizes (bench/bench_rti_backends.py: RTI forward 1.3x on the
    latent-64 reference model) but not the default yet: its float64 states change float32
    plans (example1 cost 42.5 with torch, 58.0 with numpy after 10 iterations; the optimiser
    is sensitive to rounding), and the suite results in results/ were made with torch.
    Jacobians are always torch.
    """

    control_dim = 1

    def __init__(
        self,
        model: ReducedModel,
        *,
        dtype: torch.dtype | None = None,
        device: str | torch.device | None = None,
        jacobian_method: str = "auto",
        fast: bool | None = None,
        rollout_backend: str | None = None,
    ) -> None:
        for attr in ("history", "num_modes", "dt", "predict_reduced"):
            if not hasattr(model, attr):
                raise TypeError(f"model lacks attribute {attr!r} of the predict_reduced contract")
        if jacobian_method not in ("auto", "vmap", "loop"):
            raise ValueError(
                f"jacobian_method must be 'auto', 'vmap' or 'loop', got {jacobian_method!r}"
            )
        self.model = model
        self.layout = StackedLayout(int(model.num_modes), int(model.history))
        self.dt = float(model.dt)
        if not self.dt > 0:
            raise ValueError(f"model.dt must be > 0, got {model.dt}")
        self.state_dim = self.layout.n
        self.dtype = dtype or _infer_dtype(model)
        if device is None:
            device = getattr(model, "device", None)
            device = device if isinstance(device, (str, torch.device)) else "cpu"
        self.device = torch.device(device)
        self.jacobian_method = jacobian_method
        self._A_const, self._B_const = self._constant_blocks()
        self.fast = None
        if fast is None or fast:
            builder = getattr(model, "fast_path", None)
            if builder is None and fast:
                raise ValueError(f"fast=True needs a model with fast_path(); "
                                 f"{type(model).__name__} has none")
            if builder is not None:
                self.fast = builder(self.dtype)
        if rollout_backend not in (None, "numpy", "torch"):
            raise ValueError(f"rollout_backend must be 'numpy', 'torch' or None, got "
                             f"{rollout_backend!r}")
        self.forward = None  # the NumPy forward path (step, rollout, rollout_policy)
        numpy_builder = getattr(model, "numpy_path", None)
        if self.fast is not None and numpy_builder is not None and rollout_backend == "numpy":
            self.forward = numpy_builder(np.float64 if self.dtype == torch.float64
                                         else np.float32)
        if rollout_backend == "numpy" and self.forward is None:
            raise ValueError(f"rollout_backend='numpy' needs the fast path and a model with "
                             f"numpy_path(); {type(model).__name__} has "
                             f"{'no numpy_path()' if numpy_builder is None else 'fast off'}")

    # ---------------------------------------------------------------- structure
    def _constant_blocks(self) -> tuple[np.ndarray, np.ndarray]:
        """Analytic part of A [n, n] and B [n, 1] (model rows left zero)."""
        L, n = self.layout, self.layout.n
        A = np.zeros((n, n))
        bl = L.block
        for j in range(L.history):  # shift: new frame j = old frame j+1
            A[j * bl : (j + 1) * bl, (j + 1) * bl : (j + 2) * bl] = np.eye(bl)
        new_box, box_c, box_cm1 = L.box_slice(-1), L.box_slice(-1), L.box_slice(-2)
        c_cur, c_prev, c_u = BOX_JACOBIAN
        A[new_box, box_c] = c_cur * np.eye(2)
        A[new_box, box_cm1] = c_prev * np.eye(2)
        B = np.zeros((n, 1))
        B[L.box_x_index(-1), 0] = c_u * self.dt**2
        return A, B

    # ---------------------------------------------------------------- torch transition
    def _tensor(self, a: np.ndarray | torch.Tensor) -> torch.Tensor:
        return torch.as_tensor(a, dtype=self.dtype, device=self.device)

    def _model_rows(self, X: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Predicted newest reduced coordinates [B, 2m] from ``X`` [B, n], ``u`` [B]."""
        L = self.layout
        blocks = X.reshape(X.shape[0], L.num_frames, L.block)
        z_hist = blocks[..., : 2 * L.num_modes].reshape(X.shape[0], L.num_frames, L.num_modes, 2)
        box_hist = blocks[..., 2 * L.num_modes :]
        z_next = self.model.predict_reduced(z_hist, box_hist, u)
        return z_next.reshape(X.shape[0], 2 * L.num_modes)

    def step_torch(self, X: torch.Tensor, U: torch.Tensor) -> torch.Tensor:
        """F(X, u): ``X`` [B, n], ``U`` [B, 1] -> ``X_next`` [B, n] (differentiable)."""
        L = self.layout
        u = U.reshape(X.shape[0])
        z_next = self._model_rows(X, u)
        blocks = X.reshape(X.shape[0], L.num_frames, L.block)
        b_c, b_cm1 = blocks[:, -1, 2 * L.num_modes :], blocks[:, -2, 2 * L.num_modes :]
        b_next = next_box_coordinate(b_c, b_cm1, u, self.dt)
        new_block = torch.cat([z_next, b_next], dim=-1)
        return torch.cat([X[:, L.block :], new_block], dim=-1)

    # ---------------------------------------------------------------- numpy interface
    def _check(self, X: np.ndarray, U: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        X = np.asarray(X, dtype=np.float64)
        U = np.asarray(U, dtype=np.float64)
        if X.ndim != 2 or X.shape[1] != self.state_dim:
            raise ValueError(f"X must have shape [B, {self.state_dim}], got {X.shape}")
        U = U.reshape(X.shape[0], 1) if U.size == X.shape[0] else U
        if U.shape != (X.shape[0], 1):
            raise ValueError(f"U must have shape [{X.shape[0]}, 1], got {U.shape}")
        return X, U

    def step(self, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        """Batched transition: ``X`` [B, n], ``U`` [B, 1] -> [B, n] (float64 numpy)."""
        X, U = self._check(X, U)
        if self.forward is not None:
            return self.forward.step(X, U[:, 0])
        if self.fast is not None:
            return self.fast.step(X, U[:, 0]).cpu().numpy().astype(np.float64)
        with torch.no_grad():
            out = self.step_torch(self._tensor(X), self._tensor(U))
        return out.cpu().numpy().astype(np.float64)

    def f_batch(self, X: np.ndarray, U: np.ndarray, k: int = 0) -> np.ndarray:
        """Batched transition for the line search: [B, n], [B, 1] -> [B, n]."""
        return self.step(X, U)

    def f(self, x: np.ndarray, u: np.ndarray, k: int = 0) -> np.ndarray:
        """One transition: ``x`` [n], ``u`` [1] -> [n] (time-invariant, k unused)."""
        return self.step(np.asarray(x)[None], np.asarray(u).reshape(1, 1))[0]

    def rollout(self, x0: np.ndarray, U: np.ndarray) -> np.ndarray:
        """States [N+1, n] from ``x0`` [n] and controls ``U`` [N, 1]."""
        U = np.asarray(U, dtype=np.float64).reshape(-1, 1)
        if self.forward is not None:
            return self.forward.rollout(np.asarray(x0, dtype=np.float64).reshape(1, -1),
                                        U.reshape(1, -1))[0]
        if self.fast is not None:
            x0 = np.asarray(x0, dtype=np.float64).reshape(1, self.state_dim)
            X = self.fast.rollout(x0, U.reshape(1, -1))[0]
            X = X.cpu().numpy().astype(np.float64)
            X[0] = x0[0]  # exact initial state (not rounded to the model dtype)
            return X
        X = np.empty((U.shape[0] + 1, self.state_dim))
        X[0] = x0
        for k in range(U.shape[0]):
            X[k + 1] = self.f(X[k], U[k], k)
        return X

    def rollout_policy(
        self, X_bar: np.ndarray, U_bar: np.ndarray, k: np.ndarray, K: np.ndarray,
        alphas: np.ndarray, lower: np.ndarray | None, upper: np.ndarray | None,
        speed_clip: tuple[int, int, float, np.ndarray] | None = None,
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """Line-search rollouts of :func:`gran_ddp.ilqr.solve` for all ``alphas`` [S] at once.

        ``u_t = clip(U_bar_t + alpha k_t + K_t (x_t - X_bar_t), lower, upper)``; ``X_bar``
        [N+1, n + e] may carry e = 1 extra column, the previous control (the control-change
        augmentation), whose new value is ``u_t``. ``speed_clip``: the box guard's
        terminal-speed interval applied before the bounds
        (:func:`gran_model.stacked_state.check_speed_clip`). Returns ``(X [S, N+1, n+e],
        U [S, N, 1])`` float64, or None without a fast path (then the solver steps with
        :meth:`f_batch`).
        """
        if self.fast is None:
            return None
        lo = -np.inf if lower is None else float(np.asarray(lower).reshape(-1)[0])
        hi = np.inf if upper is None else float(np.asarray(upper).reshape(-1)[0])
        path = self.forward if self.forward is not None else self.fast
        if speed_clip is None:
            return path.rollout_policy(X_bar, U_bar, k, K, np.asarray(alphas), lo, hi)
        return path.rollout_policy(X_bar, U_bar, k, K, np.asarray(alphas), lo, hi,
                                   speed_clip=speed_clip)

    # ---------------------------------------------------------------- Jacobians
    def model_jacobians(self, X: np.ndarray, U: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Model block ``d z_next / dX`` [N, 2m, n] and ``d z_next / du`` [N, 2m, 1]."""
        X, U = self._check(X, U)
        if self.fast is not None:
            _, jx, ju = self.fast.jacobians(X, U[:, 0])
            return (jx.cpu().numpy().astype(np.float64),
                    ju.cpu().numpy().astype(np.float64)[:, :, None])
        Xt, ut = self._tensor(X), self._tensor(U[:, 0])
        method = self.jacobian_method
        if method == "auto" and self.device.type == "cpu":
            method = "loop"  # measured faster on the CPU (4.7 s vs 16.9 s, GNS, N = 90)
        if method in ("auto", "vmap"):
            try:
                return self._model_jacobians_vmap(Xt, ut)
            except Exception:  # noqa: BLE001 - vmap cannot trace every model; see "loop"
                if method == "vmap":
                    raise
                self.jacobian_method = "loop"
        return self._model_jacobians_loop(Xt, ut)

    def _model_jacobians_vmap(
        self, Xt: torch.Tensor, ut: torch.Tensor
    ) -> tuple[np.ndarray, np.ndarray]:
        def single(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
            return self._model_rows(x[None], u[None])[0]

        jx, ju = vmap(jacrev(single, argnums=(0, 1)))(Xt, ut)
        return (
            jx.detach().cpu().numpy().astype(np.float64),
            ju.detach().cpu().numpy().astype(np.float64)[:, :, None],
        )

    def _model_jacobians_loop(
        self, Xt: torch.Tensor, ut: torch.Tensor
    ) -> tuple[np.ndarray, np.ndarray]:
        # Samples of the batch are independent, so the gradient of sum_b out[b, i] with
        # respect to the inputs holds row i of every sample's Jacobian.
        Xg = Xt.clone().requires_grad_(True)
        ug = ut.clone().requires_grad_(True)
        with torch.enable_grad():
            out = self._model_rows(Xg, ug)
            rows_x, rows_u = [], []
            for i in range(out.shape[1]):
                gx, gu = torch.autograd.grad(out[:, i].sum(), (Xg, ug), retain_graph=True,
                                             allow_unused=True)
                rows_x.append(torch.zeros_like(Xg) if gx is None else gx)
                rows_u.append(torch.zeros_like(ug) if gu is None else gu)
        jx = torch.stack(rows_x, dim=1)
        ju = torch.stack(rows_u, dim=1)
        return (
            jx.detach().cpu().numpy().astype(np.float64),
            ju.detach().cpu().numpy().astype(np.float64)[:, :, None],
        )

    def jacobians(self, X: np.ndarray, U: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Structured ``A`` [N, n, n] and ``B`` [N, n, 1] at ``X`` [N, n], ``U`` [N, 1]."""
        X, U = self._check(X, U)
        jx, ju = self.model_jacobians(X, U)
        N = X.shape[0]
        rows = self.layout.reduced_slice(-1)
        A = np.repeat(self._A_const[None], N, axis=0)
        B = np.repeat(self._B_const[None], N, axis=0)
        A[:, rows, :] = jx
        B[:, rows, :] = ju
        return A, B

    def autodiff_jacobians(self, X: np.ndarray, U: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Full autodiff Jacobian of F (all n rows) [N, n, n], [N, n, 1]; for tests."""
        X, U = self._check(X, U)

        def single(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
            return self.step_torch(x[None], u[None])[0]

        jx, ju = vmap(jacrev(single, argnums=(0, 1)))(self._tensor(X), self._tensor(U))
        return (
            jx.detach().cpu().numpy().astype(np.float64),
            ju.detach().cpu().numpy().astype(np.float64),
        )
