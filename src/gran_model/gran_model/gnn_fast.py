"""Fast evaluation of a trained GNS: same outputs as gran_model.gnn, fewer and fused ops.

The reference :class:`gran_model.gnn.GNS` is written for training (modules, feature
concatenation, normalisation at every call). At the size of the planner's graph (16 nodes,
184 edges, latent 32) its cost is per-op overhead, not arithmetic, so this module rebuilds the
same function from the trained weights with everything that does not depend on the state
computed once, at construction:

- node encoder, first layer: the features [normalised position, C normalised velocities,
  normalised globals, type embedding] are affine in (z_hist of the node, the last three box
  positions and u), so W_1 [features] + b_1 = Wz_i zflat_i + Wq q + c_i with per-node
  matrices Wz_i [2(C+1), H] (normalisation and finite differences folded in), one shared
  Wq [7, H] on q = [b_{k-2}, b_{k-1}, b_k, u] and per-node constants c_i (type embedding,
  bias, normalisation offsets; the box nodes are constant apart from Wq q);
- edge encoder, first layer: W [d_ij, |d_ij|] = (W_d P)_i - (W_d P)_j + w |d_ij| with the
  per-node product W_d P computed once per node instead of once per edge;
- processor edge MLPs, first layer: W [e_ij, v_i, v_j] = W_e e_ij + (W_r v)_i + (W_s v)_j with
  [W_r; W_s] v one product per node (as the reference's EdgeMLP);
- processor node MLPs, first layer: W [v, agg] = W_v v + W_a agg (no concatenation);
- the last message-passing step updates only the edges into reduced particles and only the
  reduced nodes (the decoder reads nothing else), which is exact;
- all weights are contiguous float32 (or float64) tensors without autograd bookkeeping.

Three entry points (all batched; n = (C+1)(2m+2) stacked state of gran_model.transition):

- :meth:`FastGNS.step` X [B, n], u [B] -> X_next [B, n] (eager; differentiable);
- :meth:`FastGNS.rollout` X0 [B, n], U [B, T] -> [B, T+1, n] in one TorchScript call (no
  Python per step), and :meth:`FastGNS.rollout_policy`, the iLQR line-search rollout
  u_t = clip(u_bar_t + alpha k_t + K_t (x_t - x_bar_t)) for several alphas at once;
- :meth:`FastGNS.jacobians` X [B, n], u [B] -> (z_next, dz/dX [B, 2m, n], dz/du [B, 2m]):
  one batched forward pass and 2m reverse passes for input gradients only (or one reverse
  pass vmapped over the 2m output cotangents with torch.func, measured slower on the CPU).

TorchScript is used for the per-step paths only where it was measured faster than eager at
batch 1 (bench/bench_model.py prints both); the Jacobians run eager (torch.func cannot trace
TorchScript and at batch 90 x 16 the arithmetic dominates). Works for any GNSConfig
(activation, layer counts, box-box edges, per-mode or shared types).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from torch.func import vjp, vmap

from gran_model.gnn import GNS
from gran_model.stacked_state import BOX_JACOBIAN, check_speed_clip

__all__ = ["FastGNS"]


def _act_id(name: str) -> int:
    return {"relu": 0, "silu": 1, "tanh": 2}[name]


def _activation(x: torch.Tensor, act: int) -> torch.Tensor:
    """ReLU (0), SiLU (1) or tanh (2), the ids of _act_id."""
    if act == 0:
        return torch.relu(x)
    if act == 1:
        return F.silu(x)
    return torch.tanh(x)


def _linears(seq: nn.Sequential) -> tuple[list[nn.Linear], nn.LayerNorm | None]:
    lins = [mod for mod in seq if isinstance(mod, nn.Linear)]
    norms = [mod for mod in seq if isinstance(mod, nn.LayerNorm)]
    return lins, (norms[0] if norms else None)


class _Kernel(nn.Module):
    """The fused network (TorchScript-able): weights as buffers, forward on raw inputs."""

    def __init__(self, gns: GNS, box_particles: torch.Tensor, dtype: torch.dtype) -> None:
        super().__init__()
        c = gns.config
        m, nb, C = c.num_modes, c.num_box_particles, c.history
        N = m + nb
        self.m, self.nb, self.C, self.N = m, nb, C, N
        self.blk = 2 * m + 2
        self.n = (C + 1) * self.blk
        self.act = _act_id(c.activation)
        self.eps = 1e-5
        self.dt = float(c.dt)
        f64 = torch.float64

        def buf(name: str, t: torch.Tensor) -> None:
            self.register_buffer(name, t.detach().to(dtype).contiguous(), persistent=False)

        with torch.no_grad():
            st = {k: getattr(gns, k).detach().to(f64) for k in (
                "pos_mean", "pos_std", "vel_mean", "vel_std", "acc_mean", "acc_std",
                "bp_mean", "bp_std", "glob_mean", "glob_std")}
            bp = box_particles.detach().to(f64)
            Pb = (bp - st["bp_mean"]) / st["bp_std"]  # [nb, 2] normalised box particles
            emb = gns.type_embedding(gns.node_types).detach().to(f64)  # [N, T]
            # ---- node encoder, first layer folded onto raw inputs
            lins, norm = _linears(gns.node_encoder)
            W1 = lins[0].weight.detach().to(f64)  # [H, node_in]
            b1 = lins[0].bias.detach().to(f64)
            cP = slice(0, 2)
            cG, cE = slice(2 + 2 * C, 9 + 2 * C), slice(9 + 2 * C, None)
            # the reduced nodes' [pos (2), vel (2C)] features are normalised per node from
            # [z_k (2), dz_0 .. dz_{C-1} (2C)] before the product (differences first, then
            # the scaling, as in the reference: folding the scaling into the weights lost
            # float32 digits to cancellation)
            scale = torch.cat([1.0 / st["pos_std"], (1.0 / st["vel_std"]).repeat(1, C)], 1)
            offset = torch.cat([-st["pos_mean"] / st["pos_std"],
                                (-st["vel_mean"] / st["vel_std"]).repeat(1, C)], 1)
            Wz = W1[:, : 2 + 2 * C].T.contiguous()  # [2+2C, H]
            Wq = W1[:, cG].T.contiguous()  # [7, H] on normalised globals
            const = b1[None, :] + emb @ W1[:, cE].T  # [N, H]
            const[m:] += Pb @ W1[:, cP].T
            buf("enc_wz", Wz)
            buf("enc_wq", Wq)
            buf("enc_c", const)
            buf("box_pos", Pb)
            # ---- edge graph
            recv, send = gns.receivers.clone(), gns.senders.clone()
            self.register_buffer("recv", recv, persistent=False)
            self.register_buffer("send", send, persistent=False)
            buf("incidence", gns.incidence)
            last = torch.nonzero(recv < m).reshape(-1)
            self.register_buffer("last_sel", last, persistent=False)
            buf("incidence_last", gns.incidence[:m][:, last])
            # ---- edge encoder (first layer split into the per-node displacement part)
            elins, enorm = _linears(gns.edge_encoder)
            We = elins[0].weight.detach().to(f64)  # [H, 3]
            buf("edge_b", elins[0].bias)
            buf("edge_w", We)  # [H, 3] on [d_x, d_y, |d|]
            # ---- constant linear maps of the stacked state (entries 0, +-1, +-2, dt^2, so
            # the products round exactly like the reference's subtractions)
            n, blk, F_, dt = self.n, self.blk, 2 + 2 * C, self.dt
            self.F = F_
            D_in = torch.zeros(n + 1, m * F_ + 7, dtype=f64)
            for i in range(m):
                for d in range(2):
                    D_in[C * blk + 2 * i + d, i * F_ + d] = 1.0
                    for k in range(C):
                        D_in[(k + 1) * blk + 2 * i + d, i * F_ + 2 + 2 * k + d] = 1.0
                        D_in[k * blk + 2 * i + d, i * F_ + 2 + 2 * k + d] = -1.0
            g0, bx = m * F_, 2 * m
            for d in range(2):
                D_in[C * blk + bx + d, g0 + d] = 1.0
                D_in[C * blk + bx + d, g0 + 2 + d] = 1.0
                D_in[(C - 1) * blk + bx + d, g0 + 2 + d] = -1.0
                D_in[C * blk + bx + d, g0 + 4 + d] = 1.0
                D_in[(C - 1) * blk + bx + d, g0 + 4 + d] = -2.0
                D_in[(C - 2) * blk + bx + d, g0 + 4 + d] = 1.0
            D_in[n, g0 + 6] = 1.0
            gmask = gns.glob_mask.detach().to(f64)  # GNSConfig.box_position_feature
            gscale = torch.tensor([1.0, 1.0, 1 / dt, 1 / dt, 1 / dt**2, 1 / dt**2, 1.0],
                                  dtype=f64) / st["glob_std"] * gmask
            buf("in_map", D_in)
            buf("in_scale", torch.cat([scale.reshape(-1), gscale]))
            buf("in_offset", torch.cat([offset.reshape(-1),
                                        -st["glob_mean"] / st["glob_std"] * gmask]))
            D_next = torch.zeros(n + 1, n, dtype=f64)
            D_next[torch.arange(blk, n), torch.arange(0, n - blk)] = 1.0  # shift
            zc = C * blk + torch.arange(2 * m)
            D_next[zc, zc] = 2.0
            D_next[zc - blk, zc] = -1.0
            c_cur, c_prev, c_u = BOX_JACOBIAN  # box rows: gran_model.stacked_state
            for d in range(2):
                D_next[C * blk + bx + d, C * blk + bx + d] = c_cur
                D_next[(C - 1) * blk + bx + d, C * blk + bx + d] = c_prev
            D_next[n, C * blk + bx] = c_u * dt**2
            c_next = torch.zeros(n, dtype=f64)
            c_next[zc] = st["acc_mean"].reshape(-1)
            E_acc = torch.zeros(2 * m, n, dtype=f64)
            E_acc[torch.arange(2 * m), zc] = st["acc_std"].reshape(-1)
            buf("next_map", D_next)
            buf("next_const", c_next)
            buf("acc_map", E_acc)
            buf("z_map", D_next[:, zc])
            buf("z_const", c_next[zc])
            buf("acc_std_flat", st["acc_std"].reshape(-1))
            D_edge = torch.zeros(len(recv), N, dtype=f64)
            D_edge[torch.arange(len(recv)), recv] = 1.0
            D_edge[torch.arange(len(recv)), send] = -1.0
            buf("edge_map", D_edge)
            both = torch.cat([2 * recv, 2 * send + 1])
            self.register_buffer("pair_index", both, persistent=False)
            self.register_buffer("pair_index_last", torch.cat([2 * recv[last],
                                                               2 * send[last] + 1]),
                                 persistent=False)
        self.node_rest = _pack_rest(lins[1:], norm, dtype, self.act)
        self.edge_rest = _pack_rest(elins[1:], enorm, dtype, self.act)
        # ---- processor blocks
        blocks = []
        for block in gns.processor:
            em = block.edge_mlp
            erl, ern = _linears(em.rest)
            nl, nn_ = _linears(block.node_mlp)
            blocks.append(_Block(
                em.lin_e.weight, em.lin_e.bias,
                torch.cat([em.lin_r.weight, em.lin_s.weight], 0),
                _pack_rest(erl, ern, dtype, self.act),
                nl[0].weight, nl[0].bias,
                _pack_rest(nl[1:], nn_, dtype, self.act), dtype))
        self.blocks = nn.ModuleList(blocks[:-1])
        self.last_block = nn.ModuleList(blocks[-1:])  # empty when mp_steps = 0
        dl, _ = _linears(gns.decoder)
        self.decoder = _pack_rest(dl, None, dtype, self.act, leading_act=False)

    # -------------------------------------------------------------- network
    def accel(self, xu: torch.Tensor) -> torch.Tensor:
        """Normalised accelerations [B, 2m] of the network from xu = [X, u] [B, n+1]."""
        B = xu.shape[0]
        m, nb, F_ = self.m, self.nb, self.F
        feats = torch.addcmul(self.in_offset, torch.mm(xu, self.in_map), self.in_scale)
        feat = feats[:, : m * F_].reshape(B, m, F_)  # [pos (2), vel (2C)] normalised
        q = feats[:, m * F_:]  # normalised globals [B, 7]
        # node encoder: first layer per node, globals shared
        h = torch.cat([torch.matmul(feat, self.enc_wz) + self.enc_c[:m],
                       self.enc_c[m:].expand(B, nb, -1)], 1)
        v = self.node_rest(h + torch.mm(q, self.enc_wq)[:, None, :])
        # edge encoder on [d_ij, |d_ij|] of the normalised positions
        P = torch.cat([feat[:, :, :2], self.box_pos.expand(B, nb, 2)], 1)  # [B, N, 2]
        disp = torch.matmul(self.edge_map, P)  # [B, E, 2], receiver - sender
        dist = torch.sqrt((disp * disp).sum(-1, keepdim=True) + 1e-12)
        e = self.edge_rest(F.linear(torch.cat([disp, dist], -1), self.edge_w, self.edge_b))
        for block in self.blocks:
            v, e = block(v, e, self.pair_index, self.incidence)
        for block in self.last_block:
            v = block.last(v, e, self.last_sel, self.pair_index_last, self.incidence_last, m)
        return self.decoder(v[:, :m]).reshape(B, 2 * m)

    def z_next(self, X: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Predicted reduced coordinates z_{k+1} [B, m, 2] from X [B, n], u [B]."""
        xu = torch.cat([X, u.reshape(-1, 1)], 1)
        z = torch.addmm(self.z_const, xu, self.z_map) + self.accel(xu) * self.acc_std_flat
        return z.reshape(X.shape[0], self.m, 2)

    def step(self, X: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Stacked transition X_{k+1} [B, n] from X [B, n], u [B] (box: next_box_coordinate)."""
        xu = torch.cat([X, u.reshape(-1, 1)], 1)
        lin = torch.addmm(self.next_const, xu, self.next_map)  # shift, 2 z_k - z_{k-1}, box
        return torch.addmm(lin, self.accel(xu), self.acc_map)

    @torch.jit.export
    def rollout(self, X0: torch.Tensor, U: torch.Tensor) -> torch.Tensor:
        """X0 [B, n], U [B, T] -> states [B, T+1, n]."""
        out = [X0]
        x = X0
        for t in range(U.shape[1]):
            x = self.step(x, U[:, t])
            out.append(x)
        return torch.stack(out, 1)

    @torch.jit.export
    def rollout_policy(self, X_bar: torch.Tensor, U_bar: torch.Tensor, k: torch.Tensor,
                       K: torch.Tensor, alphas: torch.Tensor, lower: float, upper: float,
                       extra: int, clip_on: bool, i_new: int, i_prev: int, T_box: float,
                       reach: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Line-search rollouts of S step sizes at once (see FastGNS.rollout_policy; with
        ``clip_on`` its speed clip ``(i_new, i_prev, T_box, reach [T])``).

        Policy and states in the dtype of the inputs (float64 from the solver); only the
        network step runs in the model's dtype."""
        S = alphas.shape[0]
        T = U_bar.shape[0]
        n = self.n
        dtype = self.next_map.dtype
        x = X_bar[0].expand(S, X_bar.shape[1]).contiguous()
        xs = [x]
        us = []
        a = alphas[:, None]
        for t in range(T):
            u = U_bar[t] + a * k[t] + torch.matmul(x - X_bar[t], K[t].T)  # [S, 1]
            if clip_on:
                v = (x[:, i_new: i_new + 1] - x[:, i_prev: i_prev + 1]) / T_box
                u = torch.minimum(torch.maximum(u, (-reach[t] - v) / T_box),
                                  (reach[t] - v) / T_box)
            u = torch.clamp(u, lower, upper)
            xn = self.step(x[:, :n].to(dtype), u[:, 0].to(dtype)).to(x.dtype)
            if extra > 0:
                xn = torch.cat([xn, u], 1)
            us.append(u)
            xs.append(xn)
            x = xn
        return torch.stack(xs, 1), torch.stack(us, 1)

    def forward(self, X: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return self.step(X, u)


class _Lin(nn.Module):
    """A linear layer on buffers (no autograd bookkeeping for the weights)."""

    def __init__(self, w: torch.Tensor, b: torch.Tensor) -> None:
        super().__init__()
        self.register_buffer("w", w.contiguous(), persistent=False)
        self.register_buffer("b", b.contiguous(), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.linear(x, self.w, self.b)


class _Rest(nn.Module):
    """The layers after an MLP's first linear layer: [act,] lin, act, ..., lin, [LayerNorm].

    With ``leading_act`` the input is a first layer's pre-activation (act first, skipped when
    there is no further linear layer, as in the reference MLP); else a plain input.
    """

    def __init__(self, weights: list[torch.Tensor], biases: list[torch.Tensor],
                 ln_w: torch.Tensor | None, ln_b: torch.Tensor | None, act: int,
                 leading_act: bool) -> None:
        super().__init__()
        self.num = len(weights)
        self.leading_act = leading_act and self.num > 0
        self.lins = nn.ModuleList(_Lin(w, b) for w, b in zip(weights, biases))
        self.has_norm = ln_w is not None
        self.has_hidden = self.num > 0
        self.register_buffer("ln_w", ln_w if ln_w is not None else torch.ones(1),
                             persistent=False)
        self.register_buffer("ln_b", ln_b if ln_b is not None else torch.zeros(1),
                             persistent=False)
        self.act = act

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.leading_act:
            x = _activation(x, self.act)
        for i, lin in enumerate(self.lins):
            x = lin(x)
            if i + 1 < self.num:
                x = _activation(x, self.act)
        if self.has_norm:
            x = F.layer_norm(x, (self.ln_w.shape[0],), self.ln_w, self.ln_b, 1e-5)
        return x


def _pack_rest(lins: list[nn.Linear], norm: nn.LayerNorm | None, dtype: torch.dtype,
               act: int, leading_act: bool = True) -> _Rest:
    """_Rest from linear layers (detached copies in dtype)."""
    ws = [lin.weight.detach().to(dtype) for lin in lins]
    bs = [lin.bias.detach().to(dtype) for lin in lins]
    lw = None if norm is None else norm.weight.detach().to(dtype)
    lb = None if norm is None else norm.bias.detach().to(dtype)
    if norm is not None and norm.eps != 1e-5:
        raise ValueError(f"LayerNorm eps {norm.eps} differs from the fused path's 1e-5")
    return _Rest(ws, bs, lw, lb, act, leading_act)


class _Block(nn.Module):
    """One interaction step with the first layers split per node (see module docstring)."""

    def __init__(self, w_e: torch.Tensor, b_e: torch.Tensor, w_rs: torch.Tensor,
                 edge_rest: _Rest, w_n: torch.Tensor, b_n: torch.Tensor, node_rest: _Rest,
                 dtype: torch.dtype) -> None:
        super().__init__()
        for name, t in (("w_e", w_e), ("b_e", b_e), ("w_rs", w_rs), ("w_n", w_n),
                        ("b_n", b_n)):
            self.register_buffer(name, t.detach().to(dtype).contiguous(), persistent=False)
        self.width = int(w_e.shape[0])
        self.edge_rest = edge_rest
        self.node_rest = node_rest

    def _pre(self, v: torch.Tensor, e: torch.Tensor, pairs: torch.Tensor) -> torch.Tensor:
        """First edge layer W_e e + (W_r v)_recv + (W_s v)_send, node terms gathered."""
        B, N = v.shape[0], v.shape[1]
        H = self.width
        vrs = F.linear(v, self.w_rs).reshape(B, 2 * N, H)  # rows: (r, s) of node 0, ...
        nodes = torch.index_select(vrs, 1, pairs).reshape(B, 2, e.shape[1], H).sum(1)
        return F.linear(e, self.w_e, self.b_e) + nodes

    def forward(self, v: torch.Tensor, e: torch.Tensor, pairs: torch.Tensor,
                incidence: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        e = e + self.edge_rest(self._pre(v, e, pairs))
        agg = torch.matmul(incidence, e)  # [B, N, L]
        v = v + self.node_rest(F.linear(torch.cat([v, agg], -1), self.w_n, self.b_n))
        return v, e

    @torch.jit.export
    def last(self, v: torch.Tensor, e: torch.Tensor, sel: torch.Tensor, pairs: torch.Tensor,
             incidence_last: torch.Tensor, m: int) -> torch.Tensor:
        """Last step: edges into reduced nodes (sel) and the m reduced nodes only."""
        es = e[:, sel]
        es = es + self.edge_rest(self._pre(v, es, pairs))
        agg = torch.matmul(incidence_last, es)  # [B, m, L]
        vm = v[:, :m]
        return vm + self.node_rest(F.linear(torch.cat([vm, agg], -1), self.w_n, self.b_n))


class FastGNS:
    """Fast path of a LearnedModel's stacked transition (same outputs; see module docstring).

    Args:
        gns: the trained reference network (its weights are copied, not shared: rebuild
            after changing them).
        box_particles: [n_b, 2] rigid box particles (box frame, m).
        dtype: evaluation dtype (float32 default; float64 for tight comparisons).
        script: compile the per-step paths (step, rollout, rollout_policy) with TorchScript;
            None = yes (measured faster at batch 1 on the CPU, bench/bench_model.py).
    """

    def __init__(self, gns: GNS, box_particles: torch.Tensor | np.ndarray,
                 dtype: torch.dtype = torch.float32, script: bool | None = None) -> None:
        if dtype not in (torch.float32, torch.float64):
            raise ValueError(f"dtype must be torch.float32 or torch.float64, got {dtype}")
        c = gns.config
        bp = torch.as_tensor(np.asarray(box_particles, dtype=np.float64)
                             if not isinstance(box_particles, torch.Tensor)
                             else box_particles.detach().cpu().double())
        if tuple(bp.shape) != (c.num_box_particles, 2):
            raise ValueError(f"box_particles must be [{c.num_box_particles}, 2], got "
                             f"{tuple(bp.shape)}")
        device = gns.pos_mean.device
        self.config = c
        self.dtype = dtype
        self.device = device
        self.kernel = _Kernel(gns, bp.to(device), dtype).to(device)
        self.n = self.kernel.n
        self.num_modes = c.num_modes
        self.history = c.history
        self.dt = float(c.dt)
        self.scripted = None
        if script is None or script:
            self.scripted = torch.jit.script(self.kernel)

    # -------------------------------------------------------------- helpers
    def _t(self, x: object) -> torch.Tensor:
        return torch.as_tensor(x, dtype=self.dtype, device=self.device)

    def _check_state(self, X: torch.Tensor, name: str = "X") -> None:
        if X.ndim != 2 or X.shape[1] != self.n:
            raise ValueError(f"{name} must be [B, n={self.n}] stacked states, got "
                             f"{tuple(X.shape)}")

    # -------------------------------------------------------------- API
    def z_next(self, X: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Next reduced coordinates [B, m, 2] from X [B, n] (m), u [B] (m/s^2); eager,
        differentiable."""
        X, u = self._t(X), self._t(u).reshape(-1)
        self._check_state(X)
        return self.kernel.z_next(X, u)

    def step(self, X: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """X_{k+1} [B, n] from X [B, n], u [B] or [B, 1] (no grad; scripted if enabled)."""
        X, u = self._t(X), self._t(u).reshape(-1)
        self._check_state(X)
        if u.shape[0] != X.shape[0]:
            raise ValueError(f"u must have B={X.shape[0]} entries, got {u.shape[0]}")
        with torch.no_grad():
            return (self.scripted or self.kernel).step(X, u)

    def rollout(self, X0: torch.Tensor, U: torch.Tensor) -> torch.Tensor:
        """Batched open-loop rollout: X0 [B, n], U [B, T] (m/s^2) -> [B, T+1, n]."""
        X0, U = self._t(X0), self._t(U)
        if X0.ndim == 1:
            X0 = X0[None]
        self._check_state(X0, "X0")
        if U.ndim == 1:
            U = U[None]
        if U.ndim == 3 and U.shape[2] == 1:
            U = U[..., 0]
        if U.ndim != 2 or U.shape[0] != X0.shape[0]:
            raise ValueError(f"U must be [B={X0.shape[0]}, T], got {tuple(U.shape)}")
        with torch.no_grad():
            return (self.scripted or self.kernel).rollout(X0, U.contiguous())

    def rollout_policy(self, X_bar: np.ndarray, U_bar: np.ndarray, k: np.ndarray,
                       K: np.ndarray, alphas: np.ndarray, lower: float, upper: float,
                       speed_clip: tuple[int, int, float, np.ndarray] | None = None,
                       ) -> tuple[np.ndarray, np.ndarray]:
        """iLQR line-search rollouts for S step sizes at once, float64 numpy in and out
        (policy and states in float64, the network step in the model's dtype).

        u_t = clip(U_bar_t + alpha k_t + K_t (x_t - X_bar_t), lower, upper); the state may
        be augmented with the previous control (x~ = [x, u_{t-1}], n + 1 columns), then the
        new state's extra column is u_t.

        Args:
            X_bar: [T+1, n or n+1] nominal states; X_bar[0] is the initial state.
            U_bar: [T, 1]; k: [T, 1]; K: [T, 1, n or n+1]; alphas: [S].
            lower, upper: control bounds (m/s^2; use +-inf for none).
            speed_clip: ``(i_new, i_prev, T_box, reach [T])`` of
                :func:`gran_model.stacked_state.check_speed_clip`: before the bounds, u_t is
                clipped to the box guard's terminal-speed interval; None: no such clip.

        Returns:
            (X [S, T+1, n(+1)], U [S, T, 1]) float64.
        """
        extra = X_bar.shape[1] - self.n
        if extra not in (0, 1) or U_bar.ndim != 2 or U_bar.shape[1] != 1:
            raise ValueError(f"rollout_policy needs X_bar [T+1, {self.n}(+1)] and U_bar "
                             f"[T, 1], got {X_bar.shape}, {U_bar.shape}")
        def t(a: np.ndarray) -> torch.Tensor:
            return torch.as_tensor(np.asarray(a, dtype=np.float64), device=self.device)

        clip = check_speed_clip(speed_clip, self.n, U_bar.shape[0])
        on = clip is not None
        i_new, i_prev, T_box, reach = clip if on else (0, 1, 1.0, np.zeros(0))
        with torch.no_grad():
            Xs, Us = (self.scripted or self.kernel).rollout_policy(
                t(X_bar), t(U_bar), t(k), t(K), t(alphas), float(lower), float(upper),
                int(extra), on, i_new, i_prev, T_box, t(reach))
        return Xs.cpu().numpy(), Us.cpu().numpy()

    def jacobians(self, X: torch.Tensor, u: torch.Tensor, method: str = "auto"
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """GNN rows of the stacked Jacobian, batched (e.g. over a horizon).

        Args:
            X: [B, n] stacked states (m); u: [B] or [B, 1] controls (m/s^2).
            method: "loop" (one batched forward pass, then 2m reverse passes through it,
                input gradients only; fastest on the CPU for a horizon: 0.19 s vs 0.40 s for
                "vmap" over 90 steps of the reference model, bench/bench_model.py),
                "replicate" (each state repeated 2m times, one forward and one reverse pass
                with one-hot cotangents: fewer, larger ops, for a few states such as the RTI
                refresh), "vmap" (one reverse pass vmapped over the 2m output cotangents,
                torch.func) or "auto" (replicate for B <= 8 states, else loop).

        Returns:
            z_next [B, 2m], dz/dX [B, 2m, n], dz/du [B, 2m] (detached, self.dtype).
        """
        X = self._t(X).detach()
        u = self._t(u).reshape(-1).detach()
        self._check_state(X)
        if u.shape[0] != X.shape[0]:
            raise ValueError(f"u must have B={X.shape[0]} entries, got {u.shape[0]}")
        B = X.shape[0]
        k = self.kernel
        two_m = 2 * self.num_modes
        if method == "vmap":
            def f(x: torch.Tensor, uu: torch.Tensor) -> torch.Tensor:
                return k.z_next(x, uu).reshape(B, two_m)

            with torch.enable_grad():
                z, pullback = vjp(f, X, u)
                eye = torch.eye(two_m, dtype=self.dtype, device=self.device)
                gx, gu = vmap(pullback)(eye[:, None, :].expand(two_m, B, two_m))
            return z.detach(), gx.permute(1, 0, 2).contiguous(), gu.T.contiguous()
        if method == "auto":
            method = "replicate" if B <= 8 else "loop"
        if method == "replicate":
            with torch.enable_grad():
                x = X.repeat_interleave(two_m, 0).requires_grad_(True)
                uu = u.repeat_interleave(two_m, 0).requires_grad_(True)
                z = k.z_next(x, uu).reshape(B * two_m, two_m)
                eye = torch.eye(two_m, dtype=self.dtype, device=self.device).repeat(B, 1)
                gx, gu = torch.autograd.grad(z, (x, uu), eye)
            return (z.detach()[::two_m], gx.reshape(B, two_m, self.n),
                    gu.reshape(B, two_m))
        if method != "loop":
            raise ValueError(f"jacobian method must be 'auto', 'loop', 'replicate' or 'vmap', "
                             f"got {method!r}")
        # the samples are independent: the gradient of the batch sum of output i holds
        # row i of every sample's Jacobian
        with torch.enable_grad():
            x = X.clone().requires_grad_(True)
            uu = u.clone().requires_grad_(True)
            z = k.z_next(x, uu).reshape(B, two_m)
            gx = torch.empty(B, two_m, self.n, dtype=self.dtype, device=self.device)
            gu = torch.empty(B, two_m, dtype=self.dtype, device=self.device)
            for i in range(two_m):
                rx, ru = torch.autograd.grad(z[:, i].sum(), (x, uu),
                                             retain_graph=i + 1 < two_m)
                gx[:, i] = rx
                gu[:, i] = ru
        return z.detach(), gx, gu
