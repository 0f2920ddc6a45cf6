"""The learned model as a differentiable transition on the stacked DDP state.

Stacked state and box kinematics: gran_model.stacked_state owns both (StackedLayout; the
box entry of each frame is the box coordinate p = b + (dt/2) v, for which the recursion below
is the simulator's exact box integration). Per frame j the block is [x_0, y_0, ...,
x_{m-1}, y_{m-1}, p_x, p_y]; X_k stacks frames k-C .. k, oldest first, n = (C+1)(2m+2).
Control u = [a_x] (m/s^2).

    X_{k+1} = F(X_k, u_k) = [blocks 1..C of X_k,
                             [z_{k+1} = GNN(X_k, u_k),  p_{k+1} = 2 p_k - p_{k-1} + [u dt^2, 0]]]

The rigid box particles are constant in the box frame, so they are not part of the state
(the paper's identity block); they are a fixed input of the GNN.

Jacobians: A = dF/dX [n, n] and Bu = dF/du [n, 1]. The shift and box rows are written in
closed form (paper eq. jacobian_matrix_x); the 2m GNN rows come from 2m reverse-mode
passes over the whole batch (e.g. a 90-step horizon), either with plain autograd on one
batched forward pass (default, fastest on the CPU) or with torch.func.vmap(jacrev).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import nn
from torch.func import jacrev, vmap

from gran_model.gnn import GNS, GNSConfig
from gran_model.pca import PCABasis
from gran_model.stacked_state import BOX_JACOBIAN, StackedLayout, next_box_coordinate


class LearnedModel(nn.Module):
    """PCA subspace + GNN + box kinematics.

    Attributes:
        pca: the PCABasis (mean [n], W [n, m]).
        gns: the GNN (with its normalisation buffers).
        box_particles: [n_b, 2] default rigid box particles (box frame, m); replace with
            set_walls() for another box.
        metadata: the metadata dict the model was loaded with (may be empty).
        model_id: identifier (hash) of weights + PCA.
    """

    def __init__(self, gns: GNS, pca: PCABasis, box_particles: np.ndarray,
                 metadata: dict[str, Any] | None = None, model_id: str = "") -> None:
        super().__init__()
        c = gns.config
        if pca.num_modes != c.num_modes:
            raise ValueError(f"PCA has {pca.num_modes} modes, the GNN {c.num_modes}")
        bp = np.asarray(box_particles, dtype=np.float64)
        if bp.shape != (c.num_box_particles, 2):
            raise ValueError(
                f"box_particles must be [{c.num_box_particles}, 2], got {bp.shape}"
            )
        self.gns = gns
        self.pca = pca
        self.register_buffer("box_particles", torch.as_tensor(bp, dtype=torch.float32))
        self.metadata = dict(metadata or {})
        self.model_id = model_id
        self._transition: StackedTransition | None = None
        self._fast: dict[tuple[Any, Any], Any] = {}

    # ------------------------------------------------------------------ properties
    @property
    def config(self) -> GNSConfig:
        return self.gns.config

    @property
    def history(self) -> int:
        """C: number of velocities of history; the state holds C+1 frames."""
        return self.gns.config.history

    @property
    def num_modes(self) -> int:
        return self.gns.config.num_modes

    @property
    def dt(self) -> float:
        """Frame period (s)."""
        return self.gns.config.dt

    @property
    def state_dim(self) -> int:
        """n = (C+1)(2m+2) (gran_model.stacked_state.StackedLayout)."""
        return StackedLayout(self.num_modes, self.history).n

    @property
    def dtype(self) -> torch.dtype:
        return self.gns.pos_mean.dtype

    @property
    def device(self) -> torch.device:
        return self.gns.pos_mean.device

    @property
    def transition(self) -> StackedTransition:
        if self._transition is None:
            self._transition = StackedTransition(self)
        return self._transition

    def set_walls(self, walls: np.ndarray) -> None:
        """Use the (subsampled) wall particles [n_w, 2] of another box as box particles."""
        from gran_model.data import subsample_walls

        bp = subsample_walls(walls, self.config.num_box_particles, self.config.wall_sampling)
        if bp.shape[0] != self.config.num_box_particles:
            raise ValueError(f"walls give {bp.shape[0]} particles, the model needs "
                             f"{self.config.num_box_particles}")
        self.box_particles = torch.as_tensor(bp, dtype=self.dtype, device=self.device)
        self._fast.clear()

    def fast_path(self, dtype: torch.dtype | None = None, script: bool | None = None) -> Any:
        """The fused fast evaluation (gran_model.gnn_fast.FastGNS) of this model's stacked
        transition, built once per (dtype, script) from the current weights and box
        particles (same outputs as step/jacobians; rebuilt after set_walls). dtype: default
        the model's."""
        from gran_model.gnn_fast import FastGNS

        key = (dtype or self.dtype, script is None or bool(script))
        if key not in self._fast:
            self._fast[key] = FastGNS(self.gns, self.box_particles, dtype=key[0],
                                      script=key[1])
        return self._fast[key]

    def numpy_path(self, dtype: Any = None) -> Any:
        """The NumPy forward path (gran_model.gnn_numpy.NumpyGNS: step, rollout,
        rollout_policy; float64 states, layers in ``dtype``, default float32 for a float32
        model, else float64), built once per dtype like :meth:`fast_path`."""
        from gran_model.gnn_numpy import NumpyGNS

        dt = np.dtype(dtype if dtype is not None else
                      (np.float32 if self.dtype == torch.float32 else np.float64))
        key = ("numpy", dt.name)
        if key not in self._fast:
            self._fast[key] = NumpyGNS(self.gns, self.box_particles, dtype=dt)
        return self._fast[key]

    # ------------------------------------------------------------------ prediction
    def _tensor(self, x: Any) -> torch.Tensor:
        return torch.as_tensor(x, dtype=self.dtype, device=self.device)

    def predict_reduced(self, z_hist: Any, box_hist: Any, u: Any,
                        box_particles: Any = None) -> torch.Tensor:
        """Predict the next reduced coordinates (differentiable).

        Args:
            z_hist: [B, C+1, m, 2] reduced coordinates of frames k-C .. k (m).
            box_hist: [B, C+1, 2] box positions of the same frames (world, m).
            u: [B] commanded box x acceleration of step k (m/s^2).
            box_particles: optional [n_b, 2] or [B, n_b, 2]; default self.box_particles.

        Returns:
            z_next: [B, m, 2] reduced coordinates of frame k+1.
        """
        z_hist, box_hist, u = self._tensor(z_hist), self._tensor(box_hist), self._tensor(u)
        bp = self.box_particles if box_particles is None else self._tensor(box_particles)
        self.gns.check_inputs(z_hist, box_hist, u, bp)
        return self.gns(z_hist, box_hist, u, bp)

    def step(self, X: Any, u: Any) -> torch.Tensor:
        """Stacked-state transition X_{k+1} = F(X_k, u_k); see StackedTransition.step."""
        return self.transition.step(X, u)

    def jacobians(self, X: Any, u: Any, method: str = "autograd"
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(X_next, A, Bu); see StackedTransition.jacobians."""
        return self.transition.jacobians(X, u, method)

    @torch.no_grad()
    def rollout_reduced(self, z_init: Any, box: Any, u: Any,
                        box_particles: Any = None) -> np.ndarray:
        """Open-loop rollout in the subspace along a given box trajectory.

        Args:
            z_init: [C+1, m, 2] first C+1 frames (m).
            box: [T, 2] box positions of all frames (world, m), T >= C+2.
            u: [T-1] command of step k (m/s^2).

        Returns:
            [T, m, 2] reduced coordinates; the first C+1 frames are z_init.
        """
        C = self.history
        z_init = self._tensor(z_init)
        box = self._tensor(box)
        u = self._tensor(u).reshape(-1)
        T = box.shape[0]
        if z_init.shape[0] != C + 1 or u.shape[0] != T - 1:
            raise ValueError(f"rollout needs z_init [C+1={C + 1}, m, 2] and u [T-1={T - 1}], "
                             f"got {tuple(z_init.shape)} and {tuple(u.shape)}")
        zs = list(z_init)
        for k in range(C, T - 1):
            hist = torch.stack(zs[k - C: k + 1])[None]
            zs.append(self.predict_reduced(hist, box[None, k - C: k + 1], u[k: k + 1],
                                           box_particles)[0])
        return torch.stack(zs).double().cpu().numpy()


class StackedTransition:
    """Transition F and its Jacobians on the stacked state (see module docstring)."""

    def __init__(self, model: LearnedModel) -> None:
        self.model = model
        self.layout = StackedLayout(model.num_modes, model.history)

    @property
    def state_dim(self) -> int:
        return self.model.state_dim

    @property
    def control_dim(self) -> int:
        return 1

    def unstack(self, X: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """X [B, n] -> (z_hist [B, C+1, m, 2], box_hist [B, C+1, 2])."""
        C, m = self.model.history, self.model.num_modes
        if X.ndim != 2 or X.shape[1] != self.state_dim:
            raise ValueError(f"X must be [B, n={self.state_dim}] ((C+1)(2m+2) with C={C}, "
                             f"m={m}), got {tuple(X.shape)}")
        return self.layout.unstack(X)

    def stack(self, z_hist: torch.Tensor, box_hist: torch.Tensor) -> torch.Tensor:
        """Inverse of unstack: [B, C+1, m, 2], [B, C+1, 2] -> [B, n]."""
        return self.layout.stack(z_hist, box_hist)

    def _check(self, X: Any, u: Any) -> tuple[torch.Tensor, torch.Tensor]:
        X = self.model._tensor(X)
        u = self.model._tensor(u)
        if X.ndim == 1:
            X = X[None]
        if u.ndim <= 1:
            u = u.reshape(-1, 1)
        if u.shape != (X.shape[0], 1):
            raise ValueError(f"u must be [B={X.shape[0]}, 1], got {tuple(u.shape)}")
        return X, u

    def _step(self, X: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Batched transition without input coercion. X [B, n], u [B, 1]."""
        model = self.model
        dt = model.dt
        z_hist, box_hist = self.unstack(X)
        z_next = model.gns(z_hist, box_hist, u[:, 0], model.box_particles)
        b_next = next_box_coordinate(box_hist[:, -1], box_hist[:, -2], u[:, 0], dt)
        new_block = torch.cat([z_next.reshape(X.shape[0], -1), b_next], dim=-1)
        return torch.cat([X[:, self.layout.block:], new_block], dim=-1)

    def step(self, X: Any, u: Any) -> torch.Tensor:
        """X_{k+1} = F(X_k, u_k).

        Args:
            X: [B, n] stacked states (m).
            u: [B, 1] box x accelerations (m/s^2).

        Returns:
            [B, n] next stacked states (differentiable w.r.t. X and u).
        """
        X, u = self._check(X, u)
        return self._step(X, u)

    def _gnn_jacobian(self, X: torch.Tensor, u: torch.Tensor, method: str
                      ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(z_next [B, 2m], dz/dX [B, 2m, n], dz/du [B, 2m, 1]) of the GNN rows."""
        model = self.model
        gns, bp = model.gns, model.box_particles
        if method == "vmap":
            def gnn_out(x: torch.Tensor, uu: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
                z_hist, box_hist = self.unstack(x[None])
                z = gns(z_hist, box_hist, uu, bp).reshape(-1)
                return z, z

            jac = vmap(jacrev(gnn_out, argnums=(0, 1), has_aux=True))
            with torch.no_grad():
                (dz_dx, dz_du), z_next = jac(X.detach(), u.detach())
            return z_next, dz_dx, dz_du
        if method != "autograd":
            raise ValueError(f"jacobian method must be 'autograd' or 'vmap', got {method!r}")
        # one batched forward pass, then one reverse pass per output (the states of the
        # batch are independent, so the gradient of the batch sum of output k holds every
        # sample's row k)
        with torch.enable_grad():
            x = X.detach().clone().requires_grad_(True)
            uu = u.detach().clone().requires_grad_(True)
            z_hist, box_hist = self.unstack(x)
            z = gns(z_hist, box_hist, uu[:, 0], bp).reshape(X.shape[0], -1)
            rows_x, rows_u = [], []
            for k in range(z.shape[1]):
                gx, gu = torch.autograd.grad(z[:, k].sum(), (x, uu),
                                             retain_graph=k + 1 < z.shape[1])
                rows_x.append(gx)
                rows_u.append(gu)
        return z.detach(), torch.stack(rows_x, 1), torch.stack(rows_u, 1)

    def jacobians(self, X: Any, u: Any, method: str = "autograd"
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Next states and Jacobians, batched (e.g. over a horizon).

        Args:
            X: [B, n] stacked states.
            u: [B, 1] controls.
            method: "autograd" (one batched forward, 2m reverse passes; fastest on the
                CPU) or "vmap" (torch.func.vmap over torch.func.jacrev); same result.

        Returns:
            X_next [B, n], A = dX_next/dX [B, n, n], Bu = dX_next/du [B, n, 1]
            (detached tensors in the model's dtype).
        """
        X, u = self._check(X, u)
        model = self.model
        L = self.layout
        C, blk = L.history, L.block
        n = L.n
        z_next, dz_dx, dz_du = self._gnn_jacobian(X, u, method)
        B = X.shape[0]
        dt = model.dt
        A = X.new_zeros(B, n, n)
        idx = torch.arange(C * blk, device=X.device)
        A[:, idx, idx + blk] = 1.0  # shift: new block j = old block j+1
        rows = L.reduced_slice(-1)
        A[:, rows] = dz_dx
        last, prev = L.box_x_index(-1), L.box_x_index(-2)  # box x of frames k and k-1
        c_cur, c_prev, c_u = BOX_JACOBIAN
        for d in range(2):
            A[:, last + d, last + d] = c_cur
            A[:, last + d, prev + d] = c_prev
        Bu = X.new_zeros(B, n, 1)
        Bu[:, rows] = dz_du
        Bu[:, last, 0] = c_u * dt**2
        with torch.no_grad():
            b_next = next_box_coordinate(X[:, last: last + 2], X[:, prev: prev + 2], u[:, 0], dt)
            X_next = torch.cat([X[:, blk:], z_next, b_next], dim=-1)
        return X_next.detach(), A, Bu

    def rollout(self, X0: Any, U: Any) -> torch.Tensor:
        """States X_0 .. X_N for controls U [N, 1] from X0 [n] (no grad); returns [N+1, n]."""
        X = self.model._tensor(X0).reshape(1, -1)
        U = self.model._tensor(U).reshape(-1, 1)
        out = [X[0]]
        with torch.no_grad():
            for k in range(U.shape[0]):
                X = self.step(X, U[k: k + 1])
                out.append(X[0])
        return torch.stack(out)

    def stacked_state(self, z_frames: Any, box_frames: Any) -> torch.Tensor:
        """Build X [n] from z_frames [C+1, m, 2] and box_frames [C+1, 2] (oldest first)."""
        z = self.model._tensor(z_frames)[None]
        b = self.model._tensor(box_frames)[None]
        C, m = self.model.history, self.model.num_modes
        if tuple(z.shape[1:]) != (C + 1, m, 2) or tuple(b.shape[1:]) != (C + 1, 2):
            raise ValueError(f"need z [C+1={C + 1}, m={m}, 2] and box [C+1, 2], got "
                             f"{tuple(z.shape[1:])} and {tuple(b.shape[1:])}")
        return self.stack(z, b)[0]
