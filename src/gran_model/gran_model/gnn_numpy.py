"""NumPy forward path of a trained GNS: the stacked transition without torch's per-op cost.

At the planner's sizes (16 graph nodes, latent 32-64, batch 1-4) a torch op costs more in
dispatch than in arithmetic, even TorchScripted (gran_model.gnn_fast). This module evaluates
the same function as :class:`gran_model.gnn_fast.FastGNS` (and so as the reference
:class:`gran_model.gnn.GNS`) with a short, fixed sequence of NumPy calls on preallocated
buffers: every product is one 2-D BLAS call and every elementwise op runs in place over a
contiguous array (about 100 calls per step for 2 message-passing steps of 2-layer MLPs).
Forward only: the Jacobians stay in torch. At latent 64 and batch 4 a step is mostly
arithmetic (about 60 MFLOP), so the gain over torch shrinks with size and batch
(bench/bench_rti_backends.py measures both side by side).

Packing (from gran_model.gnn_fast's float64 kernel, folded further once, in float64):

- layout: feature-major, node arrays ``[features, B, N]`` and edge arrays ``[features, B, E]``
  (as 2-D ``[features, B N]``), so that an MLP layer is one product ``W [out, in] @ x`` and
  every elementwise op is one contiguous pass. Graph gathers and sums are products with
  constant 0/1 matrices (exact, like the reference's indexing): ``x [F B, N] @ D [N, E]`` for
  the edges, ``e [L B, E] @ incidence^T [E, N]`` for the sum over senders. The edges into
  reduced particles come first: the last message-passing step updates only those (all that
  the reduced nodes, and so the decoder, read);
- biases: each activation carries an extra row that is 1 before the activation (act(1) after
  it); the next weight matrix holds the bias (divided by act(1)) in that column. The node
  stream is ``[1, in-degree, v, agg]``, so the node MLP's first layer is one product;
- first edge-MLP layer per node (as gnn_fast): ``W [e_ij, v_i, v_j] = W_e e_ij + (W_r v)_i +
  (W_s v)_j``, ``[W_r; W_s] v`` one product per node, gathered onto the edges by BLAS
  accumulation (``beta = 1``); the edge encoder's ``W [d_ij, |d_ij|] + b`` is one product on
  the gathered ``[d, 1, |d|]``;
- LayerNorm: centring and the 1/sqrt(L) of the variance are folded into the layer before;
  the LayerNorm shifts are folded into the consumers of the streams (biases of the next
  layers; through the in-degree row, the sum over senders), so a LayerNorm with its residual
  is a column sum of squares and three passes;
- input: ``[X, u, 1] @ M_feat`` gives the normalised node features (differences and
  normalisation folded, float64), a product with the shared first node-encoder weights (and
  the identity on the positions), one product for the globals and per-node constants;
- output: the de-normalisation of the accelerations, the history shift and the box
  integrator are one float64 product ``[X, u, 1, a] @ M_out`` that writes ``[u, X_next]``
  straight into the next row of the trajectory buffer (the control becomes the next
  "previous control" of the line search's augmented state).

The state path (inputs, outputs, the policy) is float64; the layers between them run in
``dtype`` (float32 default: faster). float64 reproduces the reference's function to rounding
(tests: 1e-10); float32 stays within 1e-5 of it (and closer to the float64 reference than the
float32 torch paths, whose states are float32). Works for any GNSConfig (activation, latent,
hidden width, layer counts including 0, message-passing steps including 0, box-box edges,
per-mode or shared types).
"""

from __future__ import annotations

import copy
import threading
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from scipy.linalg import blas
from scipy.special import expit

from gran_model.gnn import GNS
from gran_model.gnn_fast import _Kernel, _Rest
from gran_model.stacked_state import check_speed_clip

__all__ = ["NumpyGNS"]

_EPS = 1e-5  # LayerNorm eps (gnn_fast checks that the trained model uses it)

Act = Callable[[np.ndarray, np.ndarray], None]


def _relu(x: np.ndarray, out: np.ndarray) -> None:
    np.maximum(x, 0.0, out=out)


def _tanh(x: np.ndarray, out: np.ndarray) -> None:
    np.tanh(x, out=out)


def _silu(x: np.ndarray, out: np.ndarray) -> None:
    np.multiply(x, expit(x), out=out)


_ACTS: dict[str, Act] = {"relu": _relu, "silu": _silu, "tanh": _tanh}


def _binder(name: str, dtype: np.dtype) -> Callable[[tuple[int, ...]], Act]:
    """``bind(shape)`` -> the activation for arrays of that shape (ReLU against a zero array
    of the shape: a contiguous binary op, faster than against a broadcast scalar)."""
    if name != "relu":
        fn = _ACTS[name]
        return lambda shape: fn

    def bind(shape: tuple[int, ...]) -> Act:
        zeros = np.zeros(shape, dtype=dtype)
        return lambda x, out: np.maximum(x, zeros, out=out)

    return bind


def _np(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().double().numpy().copy()


def _view(a: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """``a`` reshaped without a copy (raises if its strides do not allow it)."""
    v = a.view()
    v.shape = shape
    return v


def _centre(width: int) -> np.ndarray:
    """[L, L] map of a layer's output onto its centred, 1/sqrt(L)-scaled value (LayerNorm:
    the column sum of squares of the result is the variance)."""
    return (np.eye(width) - 1.0 / width) / np.sqrt(width)


class _Chain:
    """Linear layers after an MLP's first layer, in the augmented form (see module docs).

    ``lins``: (w [out, in], b [out]) float64; each input carries the extra row act(1) =
    ``alpha``; every output but the last gets the extra row 1 (for the next activation).
    ``centre``: fold the LayerNorm centring into the last layer and give it an extra output
    row sqrt(eps) (so that the column sum of squares of its output is var + eps).
    """

    def __init__(self, lins: list[tuple[np.ndarray, np.ndarray]], alpha: float,
                 centre: bool, dtype: np.dtype) -> None:
        self.mats = []
        for i, (w, b) in enumerate(lins):
            last = i == len(lins) - 1
            W = np.concatenate([w, (b / alpha)[:, None]], 1)
            if last and centre:
                row = np.zeros((1, W.shape[1]))
                row[0, -1] = np.sqrt(_EPS) / alpha
                W = np.concatenate([_centre(w.shape[0]) @ W, row], 0)
            if not last:
                row = np.zeros((1, W.shape[1]))
                row[0, -1] = 1.0 / alpha
                W = np.concatenate([W, row], 0)
            self.mats.append(np.ascontiguousarray(W.astype(dtype)))

    @property
    def aug(self) -> int:
        """1 when the first layer's output needs the extra row (another layer follows)."""
        return 1 if self.mats else 0


def _rest(rest: _Rest, what: str) -> tuple[list[tuple[np.ndarray, np.ndarray]], np.ndarray,
                                           np.ndarray]:
    """Linear layers (w [out, in], b [out]) and LayerNorm (gain, shift) of a _Rest, float64."""
    if not rest.has_norm:
        raise ValueError(f"the {what} has no LayerNorm; gran_model.gnn.GNS always has one")
    return [(_np(lin.w), _np(lin.b)) for lin in rest.lins], _np(rest.ln_w), _np(rest.ln_b)


class NumpyGNS:
    """NumPy forward path of a LearnedModel's stacked transition (see module docstring).

    Args:
        gns: the trained reference network (weights are copied: rebuild after changing them).
        box_particles: [n_b, 2] rigid box particles (box frame, m).
        dtype: dtype of the network layers, np.float32 (default) or np.float64; the states,
            the input features and the output map are float64 either way.

    Entry points, float64 numpy in and out, batched, with the shapes and semantics of the
    same methods of gran_model.gnn_fast.FastGNS (n = (C+1)(2m+2), the stacked state of
    gran_model.transition): :meth:`step`, :meth:`rollout`, :meth:`rollout_policy`.
    Thread-safe: each thread gets its own buffers (reused between its calls).
    """

    def __init__(self, gns: GNS, box_particles: torch.Tensor | np.ndarray,
                 dtype: Any = np.float32) -> None:
        dtype = np.dtype(dtype)
        if dtype not in (np.dtype(np.float32), np.dtype(np.float64)):
            raise ValueError(f"dtype must be np.float32 or np.float64, got {dtype}")
        c = gns.config
        bp = torch.as_tensor(np.asarray(box_particles, dtype=np.float64)
                             if not isinstance(box_particles, torch.Tensor)
                             else box_particles.detach().cpu().double())
        if tuple(bp.shape) != (c.num_box_particles, 2):
            raise ValueError(f"box_particles must be [{c.num_box_particles}, 2], got "
                             f"{tuple(bp.shape)}")
        if gns.pos_mean.device.type != "cpu":
            gns = copy.deepcopy(gns).cpu()
        with torch.no_grad():
            k = _Kernel(gns, bp, torch.float64)
        self.config = c
        self.dtype = dtype
        self.m, self.nb, self.C, self.N = k.m, k.nb, k.C, k.N
        self.n, self.F, self.latent = k.n, k.F, c.latent
        self.num_modes, self.history, self.dt = c.num_modes, c.history, float(c.dt)
        self.act = _ACTS[c.activation]
        one = np.ones(1, dtype=dtype)
        self.act(one, one)
        self.alpha = float(one[0])  # act(1): the extra row after an activation
        self.bind_act = _binder(c.activation, dtype)
        self._pack(k)
        self._work: dict[tuple[int, int], _Workspace] = {}  # (thread, B) -> buffers

    @classmethod
    def from_model(cls, model: Any, dtype: Any = np.float32) -> NumpyGNS:
        """From a gran_model.transition.LearnedModel (its gns and box particles)."""
        return cls(model.gns, model.box_particles, dtype)

    # -------------------------------------------------------------- packing
    def _pack(self, k: _Kernel) -> None:
        m, N, n, F, L, dt, alpha = self.m, self.N, self.n, self.F, self.latent, self.dtype, \
            self.alpha
        # ---- input features: [X, u, 1] @ M_in -> [feat (m F), q (7), 1]
        in_map, sc, off = _np(k.in_map), _np(k.in_scale), _np(k.in_offset)
        M_in = np.zeros((n + 2, m * F + 8))
        M_in[: n + 1, : m * F + 7] = in_map * sc[None]
        M_in[n + 1, : m * F + 7] = off
        M_in[n + 1, m * F + 7] = 1.0
        self.M_feat = np.ascontiguousarray(M_in[:, : m * F])  # [n+2, m F]
        M_q = M_in[:, m * F:]  # [n+2, 8]: [q, 1]
        # ---- node encoder, first layer, per node [pre (H1), extra row, P_x, P_y]:
        #      feat_i @ W_z (reduced nodes) + [q, 1] @ W_q + const_i
        nl, ng, ns = _rest(k.node_rest, "node encoder")
        self.node_enc = _Chain(nl, alpha, True, dt)
        wz, wq, const = _np(k.enc_wz), _np(k.enc_wq), _np(k.enc_c)  # [F, H1], [7, H1], [N, H1]
        H1 = wz.shape[1]
        if not nl:  # the first layer is the last: fold the LayerNorm centring
            P = _centre(H1)
            wz, wq, const = wz @ P, wq @ P, const @ P
        a = self.node_enc.aug
        K = H1 + a + 2
        W_z = np.zeros((F, K))
        W_z[:, :H1] = wz
        W_z[0, H1 + a], W_z[1, H1 + a + 1] = 1.0, 1.0  # normalised positions
        W_q = np.zeros((8, K))
        W_q[:7, :H1] = wq
        W_q[7, H1: H1 + a] = 1.0
        C_n = np.zeros((N, K))
        C_n[:, :H1] = const
        C_n[m:, H1 + a:] = _np(k.box_pos)
        self.W_z, self.C_n, self.K_node, self.H1_node = W_z, C_n, K, H1 + a
        self.W_q = M_q @ W_q  # [n+2, K]: the globals' part, straight from [X, u, 1]
        self.node_gain = (ng * np.sqrt(L)).astype(dt)
        c_v = ns.copy()  # LayerNorm shifts of the node stream v, folded into its consumers
        # ---- edge encoder: [H1 (+1), 5] @ [d_x, d_y, 1e-6, 1, |d|] per edge
        el, eg, es = _rest(k.edge_rest, "edge encoder")
        self.edge_enc = _Chain(el, alpha, True, dt)
        ew, eb = _np(k.edge_w), _np(k.edge_b)  # [H, 3] on [d_x, d_y, |d|], [H]
        He = ew.shape[0]
        W_enc = np.zeros((He + self.edge_enc.aug, 5))
        W_enc[:He, 0:2], W_enc[:He, 3], W_enc[:He, 4] = ew[:, :2], eb, ew[:, 2]
        if not el:
            W_enc[:He] = _centre(He) @ W_enc[:He]
        if self.edge_enc.aug:
            W_enc[He, 3] = 1.0
        self.W_enc = W_enc.astype(dt)
        self.edge_gain = (eg * np.sqrt(L)).astype(dt)
        c_e = es.copy()  # LayerNorm shifts of the edge stream, folded into its consumers
        # ---- graph: edges into reduced particles first (the last step's edges)
        recv, send = k.recv.cpu().numpy(), k.send.cpu().numpy()
        order = np.argsort(recv >= m, kind="stable")
        recv, send = recv[order], send[order]
        E = len(recv)
        self.E, self.E_last = E, int(np.sum(recv < m))
        cols = np.arange(E)
        D_pos = np.zeros((N, E), dtype=dt)  # positions -> d = p_recv - p_send
        D_pos[recv, cols] += 1.0
        D_pos[send, cols] -= 1.0
        self.D_pos = D_pos
        D_rs = np.zeros((2 * N, E), dtype=dt)  # [W_r v; W_s v] per node -> per edge
        D_rs[recv, cols] = 1.0
        D_rs[N + send, cols] = 1.0
        self.D_r, self.D_s = D_rs[:N], D_rs[N:]  # [N, E] each
        self.D_r_last = np.ascontiguousarray(D_rs[:N, : self.E_last])
        self.D_s_last = np.ascontiguousarray(D_rs[N:, : self.E_last])
        inc_T = np.zeros((E, N), dtype=dt)  # sum over the senders of each receiver
        inc_T[cols, recv] = 1.0
        self.inc_T = inc_T
        self.inc_T_last = np.ascontiguousarray(inc_T[: self.E_last, :m])
        self.in_degree = inc_T.sum(0)
        # ---- processor blocks (node stream rows: 1, in-degree, v, agg)
        self.blocks = []
        for block in list(k.blocks) + list(k.last_block):
            w_e, b_e, w_rs = _np(block.w_e), _np(block.b_e), _np(block.w_rs)
            w_n, b_n = _np(block.w_n), _np(block.b_n)
            Hb = w_e.shape[0]
            bl, bg, bs = _rest(block.edge_rest, "processor edge MLP")
            echain = _Chain(bl, alpha, True, dt)
            ae = echain.aug
            W_r = np.zeros((Hb + ae, 2 + L))
            W_s = np.zeros((Hb + ae, 2 + L))
            W_e = np.zeros((Hb + ae, L))
            W_r[:Hb, 0] = b_e + w_e @ c_e + w_rs[:Hb] @ c_v
            W_s[:Hb, 0] = w_rs[Hb:] @ c_v
            W_r[:Hb, 2:], W_s[:Hb, 2:], W_e[:Hb] = w_rs[:Hb], w_rs[Hb:], w_e
            if not bl:
                P = _centre(Hb)
                W_r[:Hb], W_s[:Hb], W_e[:Hb] = P @ W_r[:Hb], P @ W_s[:Hb], P @ W_e[:Hb]
            if ae:
                W_r[Hb, 0] = 1.0
            c_e = c_e + bs  # the stream after this edge update, which the sum reads
            nl2, ng2, ns2 = _rest(block.node_rest, "processor node MLP")
            nchain = _Chain(nl2, alpha, True, dt)
            an = nchain.aug
            W_n = np.zeros((Hb + an, 2 + 2 * L))
            W_n[:Hb, 0], W_n[:Hb, 1] = b_n + w_n[:, :L] @ c_v, w_n[:, L:] @ c_e
            W_n[:Hb, 2:] = w_n
            if not nl2:
                W_n[:Hb] = _centre(Hb) @ W_n[:Hb]
            if an:
                W_n[Hb, 0] = 1.0
            self.blocks.append(dict(
                W_r=W_r.astype(dt), W_s=W_s.astype(dt), W_e=W_e.astype(dt),
                W_n=W_n.astype(dt), echain=echain, nchain=nchain,
                edge_gain=(bg * np.sqrt(L)).astype(dt),
                node_gain=(ng2 * np.sqrt(L)).astype(dt)))
            c_v = c_v + ns2
        # ---- decoder on the node stream [1, in-degree, v] of the reduced nodes
        lins = [(_np(lin.w), _np(lin.b)) for lin in k.decoder.lins]
        w0, b0 = lins[0]
        self.dec_chain = _Chain(lins[1:], alpha, False, dt)
        W0 = np.zeros((w0.shape[0] + self.dec_chain.aug, 2 + L))
        W0[: w0.shape[0], 0], W0[: w0.shape[0], 2:] = b0 + w0 @ c_v, w0
        if self.dec_chain.aug:
            W0[w0.shape[0], 0] = 1.0
        self.dec_first = W0.astype(dt)
        # ---- output: [X, u, 1, a (2m, the normalised accelerations)] @ M_out -> [u, X_next]
        next_map, next_const = _np(k.next_map), _np(k.next_const)
        M_out = np.zeros((n + 2 + 2 * m, n + 1))
        M_out[n, 0] = 1.0  # the control becomes the next "previous control" column
        M_out[: n + 1, 1:] = next_map
        M_out[n + 1, 1:] = next_const
        M_out[n + 2:, 1:] = _np(k.acc_map)  # [2m, n]: acc_std into the newest frame's rows
        self.M_out = M_out
        self.width = n + 3 + 2 * m  # trajectory row: [u_prev, X, u, 1, a]

    # -------------------------------------------------------------- evaluation
    def _workspace(self, B: int) -> _Workspace:
        key = (threading.get_ident(), B)
        ws = self._work.get(key)
        if ws is None:
            ws = self._work[key] = _Workspace(self, B)
        return ws

    def _trajectory(self, B: int, T: int) -> np.ndarray:
        """Trajectory buffer [T+1, B, width] with the constant column set."""
        TR = np.empty((T + 1, B, self.width))
        TR[:, :, self.n + 2] = 1.0
        return TR

    def _run(self, TR: np.ndarray, T: int,
             policy: tuple[np.ndarray, np.ndarray, float, float] | None,
             speed_clip: tuple[int, int, float, np.ndarray] | None = None) -> None:
        """Steps 0..T-1 on the trajectory buffer TR [T+1, B, width], in place.

        Row t holds [u_{t-1}, X_t, u_t, 1, a_t]; step t reads X_t, u_t and writes
        [u_t, X_{t+1}] into row t+1. With ``policy`` = (Kp [T, n+1, 1], c [T, B, 1], lower,
        upper), first u_t = clip([u_{t-1}, X_t] @ Kp_t + c_t, lower, upper); with
        ``speed_clip`` (see :meth:`rollout_policy`) u_t is clipped to its interval before
        the bounds."""
        B = TR.shape[1]
        ws = self._workspace(B)
        n = self.n
        XIN = TR[:, :, 1: n + 3]
        SRC = TR[:, :, 1:]
        DST = TR[:, :, : n + 1]
        UCOL = TR[:, :, n + 1: n + 2]
        ACC = _view(TR[:, :, n + 3:], (T + 1, B, self.m, 2)).transpose(0, 3, 1, 2)
        matmul, M_out, step = np.matmul, self.M_out, ws.step
        if policy is not None:
            Kp, cpol, lower, upper = policy
            lo_on, hi_on = bool(np.isfinite(lower)), bool(np.isfinite(upper))
        if speed_clip is not None:
            i_new, i_prev, T_box, reach = speed_clip
            i_new, i_prev = i_new + 1, i_prev + 1  # DST row t is [u_{t-1}, X_t]
        for t in range(T):
            if policy is not None:
                u = UCOL[t]
                matmul(DST[t], Kp[t], out=u)
                np.add(u, cpol[t], out=u)
                if speed_clip is not None:
                    v = (DST[t, :, i_new: i_new + 1] - DST[t, :, i_prev: i_prev + 1]) / T_box
                    np.maximum(u, (-reach[t] - v) / T_box, out=u)
                    np.minimum(u, (reach[t] - v) / T_box, out=u)
                if lo_on:
                    np.maximum(u, lower, out=u)
                if hi_on:
                    np.minimum(u, upper, out=u)
            step(XIN[t], ACC[t])
            matmul(SRC[t], M_out, out=DST[t + 1])

    # -------------------------------------------------------------- API
    def _states(self, X: Any, name: str) -> np.ndarray:
        X = np.asarray(X, dtype=np.float64)
        if X.ndim != 2 or X.shape[1] != self.n:
            raise ValueError(f"{name} must be [B, n={self.n}] stacked states, got "
                             f"{tuple(X.shape)}")
        return X

    def step(self, X: Any, u: Any) -> np.ndarray:
        """X_{k+1} [B, n] (float64) from X [B, n] (m) and u [B] or [B, 1] (m/s^2)."""
        X = self._states(X, "X")
        u = np.asarray(u, dtype=np.float64).reshape(-1)
        if u.shape[0] != X.shape[0]:
            raise ValueError(f"u must have B={X.shape[0]} entries, got {u.shape[0]}")
        n = self.n
        TR = self._trajectory(X.shape[0], 1)
        TR[0, :, 1: n + 1] = X
        TR[0, :, n + 1] = u
        self._run(TR, 1, None)
        return TR[1, :, 1: n + 1].copy()

    def rollout(self, X0: Any, U: Any) -> np.ndarray:
        """Batched open-loop rollout: X0 [B, n] or [n], U [B, T], [B, T, 1] or [T] (m/s^2)
        -> states [B, T+1, n] float64 (X0 first, exactly)."""
        X0 = np.asarray(X0, dtype=np.float64)
        if X0.ndim == 1:
            X0 = X0[None]
        X0 = self._states(X0, "X0")
        U = np.asarray(U, dtype=np.float64)
        if U.ndim == 1:
            U = U[None]
        if U.ndim == 3 and U.shape[2] == 1:
            U = U[..., 0]
        if U.ndim != 2 or U.shape[0] != X0.shape[0]:
            raise ValueError(f"U must be [B={X0.shape[0]}, T], got {tuple(U.shape)}")
        B, T = U.shape
        n = self.n
        TR = self._trajectory(B, T)
        TR[0, :, 1: n + 1] = X0
        TR[:T, :, n + 1] = U.T
        self._run(TR, T, None)
        return np.ascontiguousarray(TR[:, :, 1: n + 1].transpose(1, 0, 2))

    def rollout_policy(self, X_bar: np.ndarray, U_bar: np.ndarray, k: np.ndarray,
                       K: np.ndarray, alphas: np.ndarray, lower: float, upper: float,
                       speed_clip: tuple[int, int, float, np.ndarray] | None = None,
                       ) -> tuple[np.ndarray, np.ndarray]:
        """iLQR line-search rollouts for S step sizes at once (as FastGNS.rollout_policy).

        u_t = clip(U_bar_t + alpha k_t + K_t (x_t - X_bar_t), lower, upper); the state may
        be augmented with the previous control (x~ = [x, u_{t-1}], n + 1 columns), then the
        new state's extra column is u_t.

        Args:
            X_bar: [T+1, n or n+1] nominal states; X_bar[0] is the initial state.
            U_bar: [T, 1]; k: [T, 1]; K: [T, 1, n or n+1]; alphas: [S].
            lower, upper: control bounds (m/s^2; use +-inf for none).
            speed_clip: ``(i_new, i_prev, T_box, reach [T])``: before the bounds, u_t is
                clipped to ``[(-reach_t - v_t) / T_box, (reach_t - v_t) / T_box]`` with
                ``v_t = (x_t[i_new] - x_t[i_prev]) / T_box`` (m/s; gran_ddp.box_guard's
                terminal-speed interval, indices < n); None: no such clip.

        Returns:
            (X [S, T+1, n(+1)], U [S, T, 1]) float64.
        """
        X_bar = np.asarray(X_bar, dtype=np.float64)
        U_bar = np.asarray(U_bar, dtype=np.float64)
        n = self.n
        extra = X_bar.shape[1] - n if X_bar.ndim == 2 else -1
        if extra not in (0, 1) or U_bar.ndim != 2 or U_bar.shape[1] != 1:
            raise ValueError(f"rollout_policy needs X_bar [T+1, {n}(+1)] and U_bar "
                             f"[T, 1], got {X_bar.shape}, {U_bar.shape}")
        T = U_bar.shape[0]
        if X_bar.shape[0] != T + 1:
            raise ValueError(f"X_bar must have T+1={T + 1} rows, got {X_bar.shape[0]}")
        k = np.asarray(k, dtype=np.float64).reshape(T, 1)
        K = np.asarray(K, dtype=np.float64).reshape(T, n + extra)
        a = np.asarray(alphas, dtype=np.float64).reshape(-1)
        S = a.shape[0]
        # u_t = [u_{t-1}, x_t] @ Kp_t + c_t with c_t = U_bar_t + alpha k_t - K_t X_bar_t
        Kp = np.zeros((T, n + 1, 1))
        Kp[:, 1:, 0] = K[:, :n]
        if extra:
            Kp[:, 0, 0] = K[:, n]
        cpol = (U_bar - np.einsum("ti,ti->t", K, X_bar[:T])[:, None]) + k * a[None]
        TR = self._trajectory(S, T)
        TR[0, :, 0] = X_bar[0, n] if extra else 0.0
        TR[0, :, 1: n + 1] = X_bar[0, :n]
        self._run(TR, T, (Kp, cpol[:, :, None], float(lower), float(upper)),
                  check_speed_clip(speed_clip, n, T))
        Xs = np.empty((S, T + 1, n + extra))
        Xs[:, :, :n] = TR[:, :, 1: n + 1].transpose(1, 0, 2)
        if extra:
            Xs[:, :, n] = TR[:, :, 0].T
        Us = np.ascontiguousarray(TR[:T, :, n + 1].T)[:, :, None]
        return Xs, Us


class _LayerNorm:
    """LayerNorm of a centred, 1/sqrt(L)-scaled z [L, R] (in place) without its shift (folded
    into the stream's consumers): ``stream (+)= z g / sqrt(var + eps)``. The gain is held as a
    full [L, R] array (a contiguous pass: faster than broadcasting a column)."""

    def __init__(self, R: int, gain: np.ndarray, residual: bool, dtype: np.dtype,
                 eps_row: bool) -> None:
        self.s = np.empty(R, dtype=dtype)
        self.L = gain.shape[0]
        self.gain = np.ascontiguousarray(np.broadcast_to(gain[:, None], (self.L, R)))
        self.residual = residual
        self.eps_row = eps_row

    def __call__(self, z: np.ndarray, stream: np.ndarray | None) -> None:
        """Normalise z [L, R] (with ``eps_row``, [L+1, R] whose last row is sqrt(eps)); add
        it to (``residual``) or write it into ``stream`` [L, R]; with ``stream`` None leave
        the result in z[:L]."""
        s = self.s
        np.einsum("ij,ij->j", z, z, out=s)
        if self.eps_row:
            z = z[: self.L]
        else:
            np.add(s, _EPS, out=s)
        np.sqrt(s, out=s)
        np.reciprocal(s, out=s)
        np.multiply(z, self.gain, out=z)
        if stream is not None and not self.residual:
            np.multiply(z, s, out=stream)
            return
        np.multiply(z, s, out=z)
        if stream is not None:
            np.add(stream, z, out=stream)


class _MLPRun:
    """The layers after an MLP's first layer on R columns: act, product, ..., LayerNorm."""

    def __init__(self, chain: _Chain | None, R: int, dtype: np.dtype,
                 bind: Callable[[tuple[int, ...]], Act], norm: _LayerNorm | None,
                 activated: bool = False) -> None:
        self.steps = [] if chain is None else [
            (bind((W.shape[1], R)) if i or not activated else None, W,
             np.empty((W.shape[0], R), dtype=dtype))
            for i, W in enumerate(chain.mats)]
        self.norm = norm

    def __call__(self, x: np.ndarray, stream: np.ndarray | None) -> np.ndarray:
        """x: the first layer's output [H1(+1), R] (overwritten; already activated when
        built with ``activated``); returns the last layer's output, after normalising it
        into ``stream`` when there is a LayerNorm."""
        for act, W, out in self.steps:
            if act is not None:
                act(x, x)
            np.matmul(W, x, out=out)
            x = out
        if self.norm is not None:
            self.norm(x, stream)
        return x


class _Workspace:
    """Buffers and the per-step evaluation of one batch size B (feature-major; every product
    is one 2-D BLAS call)."""

    def __init__(self, g: NumpyGNS, B: int) -> None:
        dt, act = g.dtype, g.bind_act
        m, N, L, E, El = g.m, g.N, g.latent, g.E, g.E_last
        RN, RE, REl = N * B, E * B, El * B
        self.g, self.B = g, B
        gemm = blas.get_blas_funcs("gemm", dtype=dt)

        def acc(A: np.ndarray, Bm: np.ndarray, C: np.ndarray) -> Callable[[], None]:
            """C += A @ Bm in place (C-ordered arrays, as Fortran transposes)."""
            def run() -> None:
                gemm(1.0, Bm.T, A.T, 1.0, C.T, overwrite_c=True)

            probe = gemm(0.0, Bm.T, A.T, 1.0, C.T, overwrite_c=True)
            if not np.shares_memory(probe, C):
                raise RuntimeError("BLAS gemm did not update its output in place")
            return run

        # ---- inputs and the node encoder's first layer (float64)
        self.FEAT = np.empty((B, g.M_feat.shape[1]))  # = [B m, F]
        self.FEAT2 = _view(self.FEAT, (B * m, g.F))
        K = g.K_node
        self.NZ = np.empty((B * m, K))
        self.NZ3 = _view(self.NZ, (B, m, K))
        self.Q = np.empty((B, K))
        self.Q3 = self.Q[:, None, :]
        self.NB = np.empty((B, N, K))
        self.NB_m = self.NB[:, :m]
        NBT = self.NB.transpose(2, 0, 1)  # [K, B, N]
        H1n = g.H1_node
        self.NBT_pre, self.NBT_pos = NBT[:H1n], NBT[H1n:]
        self.X1 = np.empty((H1n, B, N), dtype=dt)
        self.X1_2 = _view(self.X1, (H1n, RN))
        self.first_act = act((H1n, B, N)) if g.node_enc.mats else _copy
        # ---- node stream [1, in-degree, v, agg] and edge stream
        V = np.zeros((2 + 2 * L, B, N), dtype=dt)
        V[0] = 1.0
        V[1] = g.in_degree[None, :]
        V2 = _view(V, (2 + 2 * L, RN))
        self.V2, self.Vin = V2, V2[: 2 + L]
        self.v = V2[2: 2 + L]
        e = np.empty((L, B, E), dtype=dt)
        e2 = _view(e, (L, RE))
        self.node_enc = _MLPRun(g.node_enc, RN, dt, act,  # first_act activates
                                _LayerNorm(RN, g.node_gain, False, dt,
                                           bool(g.node_enc.mats)), True)
        # ---- edge encoder
        self.P32 = np.empty((2, B, N), dtype=dt)
        self.P32_2 = _view(self.P32, (2 * B, N))
        Z = np.empty((5, B, E), dtype=dt)
        Z[2], Z[3] = np.sqrt(1e-12), 1.0  # |d| = sqrt(d^2 + 1e-12) as the reference
        self.Z2 = _view(Z, (5, RE))
        self.Zd = _view(Z[:2], (2 * B, E))
        self.Z3, self.Zn = self.Z2[:3], self.Z2[4]
        self.EP = np.empty((g.W_enc.shape[0], RE), dtype=dt)
        self.e2 = e2
        self.edge_enc = _MLPRun(g.edge_enc, RE, dt, act,
                                _LayerNorm(RE, g.edge_gain, False, dt,
                                           bool(g.edge_enc.mats)))
        # ---- processor (the last step: edges into reduced nodes, a contiguous copy of them)
        self.blocks = []
        nb = len(g.blocks)
        for j, blk in enumerate(g.blocks):
            last = j == nb - 1
            Hr = blk["W_r"].shape[0]
            Eb, Re = (El, REl) if last else (E, RE)
            RS = np.empty((2 * Hr, RN), dtype=dt)
            P = np.empty((Hr, Re), dtype=dt)
            P_G = _view(P, (Hr * B, Eb))
            RS_r, RS_s = _view(RS[:Hr], (Hr * B, N)), _view(RS[Hr:], (Hr * B, N))
            D_r, D_s = (g.D_r_last, g.D_s_last) if last else (g.D_r, g.D_s)
            Hn = blk["W_n"].shape[0]
            NP = np.empty((Hn, RN), dtype=dt)
            run = dict(
                W_rs=np.concatenate([blk["W_r"], blk["W_s"]], 0), W_e=blk["W_e"],
                W_n=blk["W_n"], RS=RS, P=P, gather=(acc(RS_r, D_r, P_G), acc(RS_s, D_s, P_G)),
                edge=_MLPRun(blk["echain"], Re, dt, act,
                             _LayerNorm(Re, blk["edge_gain"], True, dt,
                                        bool(blk["echain"].mats))),
                node=_MLPRun(blk["nchain"], RN, dt, act,
                             _LayerNorm(RN, blk["node_gain"], True, dt,
                                        bool(blk["nchain"].mats))),
                NP=NP, last=last)
            agg = _view(V[2 + L:], (L * B, N))
            if last:
                EL = np.empty((L, B, El), dtype=dt)
                steps = run["edge"].steps
                y = steps[-1][2][:L] if steps else P  # the edge MLP's output [L, B El]
                run.update(e_src=e[:, :, :El], EL=EL, ein=_view(EL, (L, REl)), y=y,
                           agg_in=_view(y, (L * B, El)), inc=g.inc_T_last, agg=agg[:, :m])
            else:
                run.update(ein=e2, agg_in=_view(e, (L * B, E)), inc=g.inc_T, agg=agg)
            self.blocks.append(run)
        # ---- decoder, on all nodes (the reduced ones are copied into the trajectory row)
        mats = g.dec_chain.mats
        H0 = g.dec_first.shape[0]
        D1 = np.empty((H0, RN), dtype=dt)
        self.D1 = D1
        self.dec_mid = []
        x = D1
        for W in mats[:-1]:
            self.dec_mid.append((act(x.shape), W, np.empty((W.shape[0], RN), dtype=dt)))
            x = self.dec_mid[-1][2]
        self.dec_act = act(x.shape) if mats else None
        self.dec_last = mats[-1] if mats else None
        A = np.empty((2, B, N), dtype=dt)
        self.A2 = _view(A, (2, RN))

    def step(self, xin: np.ndarray, acc: np.ndarray) -> None:
        """One network evaluation: xin [B, n+2] = [X, u, 1] -> acc [2, B, m] (a view of the
        trajectory row): the normalised accelerations of the reduced particles."""
        g, matmul = self.g, np.matmul
        # ---- node encoder
        matmul(xin, g.M_feat, out=self.FEAT)
        matmul(self.FEAT2, g.W_z, out=self.NZ)
        matmul(xin, g.W_q, out=self.Q)
        np.add(self.Q3, g.C_n, out=self.NB)
        np.add(self.NB_m, self.NZ3, out=self.NB_m)
        self.first_act(self.NBT_pre, self.X1)
        np.copyto(self.P32, self.NBT_pos)
        self.node_enc(self.X1_2, self.v)
        # ---- edge encoder
        matmul(self.P32_2, g.D_pos, out=self.Zd)
        np.einsum("kr,kr->r", self.Z3, self.Z3, out=self.Zn)
        np.sqrt(self.Zn, out=self.Zn)
        matmul(g.W_enc, self.Z2, out=self.EP)
        self.edge_enc(self.EP, self.e2)
        # ---- processor
        for b in self.blocks:
            matmul(b["W_rs"], self.Vin, out=b["RS"])  # [W_r v + b; W_s v] per node
            if b["last"]:
                np.copyto(b["EL"], b["e_src"])
            matmul(b["W_e"], b["ein"], out=b["P"])
            for gather in b["gather"]:  # + the receiver and sender terms per edge
                gather()
            if b["last"]:
                b["edge"](b["P"], None)  # normalised, left in y
                np.add(b["y"], b["ein"], out=b["y"])  # the updated edges into reduced nodes
            else:
                b["edge"](b["P"], self.e2)
            matmul(b["agg_in"], b["inc"], out=b["agg"])  # sum over senders
            matmul(b["W_n"], self.V2, out=b["NP"])
            b["node"](b["NP"], self.v)
        # ---- decoder
        matmul(g.dec_first, self.Vin, out=self.D1)
        if self.dec_last is None:  # a single linear layer
            x = self.D1
        else:
            x = self.D1
            for act, W, out in self.dec_mid:
                act(x, x)
                matmul(W, x, out=out)
                x = out
            self.dec_act(x, x)
            matmul(self.dec_last, x, out=self.A2)
            x = self.A2
        np.copyto(acc, _view(x, (2, self.B, g.N))[:, :, : g.m])


def _copy(x: np.ndarray, out: np.ndarray) -> None:
    np.copyto(out, x)
