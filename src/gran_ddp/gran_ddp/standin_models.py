"""Stand-in learned models with the ``predict_reduced`` contract (tests and benchmarks).

They are deterministic (seeded) torch modules, not trained, that stand in for gran_model's
LearnedModel until a trained one exists: same inputs, outputs, attributes and a
GNS-like structure (finite-difference velocities of the C+1 history as inputs, box velocity,
acceleration and command as global features, an acceleration as output, semi-implicit
Euler ``z_{C+1} = z_C + dt (v_C + dt a)``). ``accel_scale`` scales the network output;
``damping`` and ``inertia`` add ``a -= damping v + inertia [u, 0]`` (settling sand and the
pseudo-force of the accelerated box frame) so that a stand-in can behave plausibly.
All ops are plain tensor ops so that ``torch.func.vmap`` traces them.

- :class:`LinearStandIn`: the acceleration is a fixed linear map of the features.
- :class:`MLPStandIn`: an MLP on the flattened features.
- :class:`GNNStandIn`: encode-process-decode over the m reduced particles and the box
  particles (dense edges), sized like gran_model's GNS defaults.
"""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["GNNStandIn", "LinearStandIn", "MLPStandIn"]


class _StandIn(nn.Module):
    def __init__(self, num_modes: int, history: int, dt: float, accel_scale: float,
                 damping: float = 0.0, inertia: float = 0.0) -> None:
        super().__init__()
        if num_modes < 1 or history < 2 or dt <= 0:
            raise ValueError(
                f"need num_modes >= 1, history >= 2, dt > 0; got {num_modes}, {history}, {dt}"
            )
        self.num_modes = int(num_modes)
        self.history = int(history)
        self.dt = float(dt)
        self.accel_scale = float(accel_scale)  # [m/s^2] scale of the predicted acceleration
        self.damping = float(damping)  # [1/s] a -= damping * v (sand settles)
        self.inertia = float(inertia)  # a_x -= inertia * u (pseudo-force in the box frame)

    def _check(self, z_hist: torch.Tensor, box_hist: torch.Tensor, u: torch.Tensor) -> None:
        F, m = self.history + 1, self.num_modes
        if z_hist.shape[-3:] != (F, m, 2) or box_hist.shape[-2:] != (F, 2):
            raise ValueError(
                f"need z_hist [B, {F}, {m}, 2], box_hist [B, {F}, 2]; got {tuple(z_hist.shape)}, "
                f"{tuple(box_hist.shape)}"
            )
        if u.shape != z_hist.shape[:1]:
            raise ValueError(f"u must have shape [B] = {tuple(z_hist.shape[:1])}, got {u.shape}")

    def _features(
        self, z_hist: torch.Tensor, box_hist: torch.Tensor, u: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Node features [B, m, 2C + 2] (velocities, position) and globals [B, 5]."""
        dt = self.dt
        vel = (z_hist[:, 1:] - z_hist[:, :-1]) / dt  # [B, C, m, 2]
        node = torch.cat([vel.permute(0, 2, 1, 3).flatten(2), z_hist[:, -1]], dim=-1)
        bvel = (box_hist[:, -1] - box_hist[:, -2]) / dt
        bacc = (box_hist[:, -1] - 2 * box_hist[:, -2] + box_hist[:, -3]) / dt**2
        glob = torch.cat([bvel, bacc / 10.0, (u / 10.0)[:, None]], dim=-1)
        return node, glob

    def _integrate(self, z_hist: torch.Tensor, accel: torch.Tensor,
                   u: torch.Tensor) -> torch.Tensor:
        v = (z_hist[:, -1] - z_hist[:, -2]) / self.dt
        a = self.accel_scale * accel - self.damping * v
        if self.inertia != 0.0:
            a = a - self.inertia * torch.stack([u, torch.zeros_like(u)], -1)[:, None]
        return z_hist[:, -1] + self.dt * (v + self.dt * a)

    def predict_reduced(
        self, z_hist: torch.Tensor, box_hist: torch.Tensor, u: torch.Tensor
    ) -> torch.Tensor:
        """``z_next`` [B, m, 2] from ``z_hist`` [B, C+1, m, 2], ``box_hist`` [B, C+1, 2],
        ``u`` [B] [m/s^2]."""
        self._check(z_hist, box_hist, u)
        node, glob = self._features(z_hist, box_hist, u)
        return self._integrate(z_hist, self._accel(node, glob), u)

    def _accel(self, node: torch.Tensor, glob: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError


class LinearStandIn(_StandIn):
    """Acceleration = fixed random linear map of (node features, globals)."""

    def __init__(self, num_modes: int = 3, history: int = 2, dt: float = 1 / 60,
                 seed: int = 0, accel_scale: float = 1.0, dtype: torch.dtype = torch.float64,
                 damping: float = 0.0, inertia: float = 0.0) -> None:
        super().__init__(num_modes, history, dt, accel_scale, damping, inertia)
        g = torch.Generator().manual_seed(seed)
        d_in = num_modes * (2 * history + 2) + 5
        self.weight = nn.Parameter(0.05 * torch.randn(2 * num_modes, d_in, generator=g,
                                                      dtype=dtype))
        self.bias = nn.Parameter(0.01 * torch.randn(2 * num_modes, generator=g, dtype=dtype))

    def _accel(self, node: torch.Tensor, glob: torch.Tensor) -> torch.Tensor:
        feat = torch.cat([node.flatten(1), glob], dim=-1)
        return (feat @ self.weight.T + self.bias).reshape(-1, self.num_modes, 2)


def _mlp(d_in: int, hidden: int, d_out: int, layers: int, norm: bool = False) -> nn.Sequential:
    mods: list[nn.Module] = []
    d = d_in
    for _ in range(layers):
        mods += [nn.Linear(d, hidden), nn.Tanh()]
        d = hidden
    mods.append(nn.Linear(d, d_out))
    if norm:
        mods.append(nn.LayerNorm(d_out))
    return nn.Sequential(*mods)


class MLPStandIn(_StandIn):
    """Acceleration = MLP(flattened node features, globals); tanh hidden layers."""

    def __init__(self, num_modes: int = 3, history: int = 2, dt: float = 1 / 60,
                 hidden: int = 32, layers: int = 2, seed: int = 0, accel_scale: float = 1.0,
                 dtype: torch.dtype = torch.float64, damping: float = 0.0,
                 inertia: float = 0.0) -> None:
        super().__init__(num_modes, history, dt, accel_scale, damping, inertia)
        torch.manual_seed(seed)
        d_in = num_modes * (2 * history + 2) + 5
        self.net = _mlp(d_in, hidden, 2 * num_modes, layers).to(dtype)

    def _accel(self, node: torch.Tensor, glob: torch.Tensor) -> torch.Tensor:
        feat = torch.cat([node.flatten(1), glob], dim=-1)
        return self.net(feat).reshape(-1, self.num_modes, 2)


class _EdgeBlock(nn.Module):
    """Edge update MLP on [e_ij, h_i, h_j] with the first layer split per node (exact)."""

    def __init__(self, latent: int, hidden: int, layers: int) -> None:
        super().__init__()
        self.lin_e = nn.Linear(latent, hidden)
        self.lin_r = nn.Linear(latent, hidden, bias=False)
        self.lin_s = nn.Linear(latent, hidden, bias=False)
        self.rest = nn.Sequential(nn.Tanh(), _mlp(hidden, hidden, latent, layers - 1, norm=True))

    def forward(self, e: torch.Tensor, h: torch.Tensor, recv: torch.Tensor,
                send: torch.Tensor) -> torch.Tensor:
        pre = self.lin_e(e) + self.lin_r(h)[:, recv] + self.lin_s(h)[:, send]
        return self.rest(pre)


class GNNStandIn(_StandIn):
    """Encode-process-decode GNN of the size of gran_model's GNS defaults.

    Nodes: the m reduced particles and ``num_box_particles`` rigid box particles (fixed
    positions in the box frame, zero velocities). Edges: every ordered pair except self
    loops and box-box pairs (184 for m = n_b = 8), as index lists; the receiver sum is a
    product with a fixed one-hot incidence matrix (vmap-friendly). Latent ``latent``, MLPs
    with ``layers`` hidden layers of width ``hidden`` (tanh) and LayerNorm, ``mp_steps``
    residual interaction steps with unshared weights, decoder to the reduced accelerations.
    """

    def __init__(self, num_modes: int = 8, history: int = 5, dt: float = 1 / 60,
                 num_box_particles: int = 8, latent: int = 64, hidden: int = 64,
                 layers: int = 2, mp_steps: int = 3, seed: int = 0, accel_scale: float = 1.0,
                 dtype: torch.dtype = torch.float32, damping: float = 0.0,
                 inertia: float = 0.0) -> None:
        super().__init__(num_modes, history, dt, accel_scale, damping, inertia)
        if layers < 1:
            raise ValueError(f"layers must be >= 1, got {layers}")
        torch.manual_seed(seed)
        m, nb = num_modes, num_box_particles
        d_node = 2 * history + 2 + 1 + 5  # velocities, position, is_box flag, globals
        self.node_enc = _mlp(d_node, hidden, latent, layers, norm=True)
        self.edge_enc = _mlp(3, hidden, latent, layers, norm=True)
        self.edge_blocks = nn.ModuleList(_EdgeBlock(latent, hidden, layers)
                                         for _ in range(mp_steps))
        self.node_mlps = nn.ModuleList(_mlp(2 * latent, hidden, latent, layers, norm=True)
                                       for _ in range(mp_steps))
        self.dec = _mlp(latent, hidden, 2, layers)
        self.to(dtype)
        xs = torch.linspace(-0.2, 0.2, nb, dtype=dtype)
        self.register_buffer("box_pos", torch.stack([xs, torch.zeros_like(xs)], -1))
        total = m + nb
        pairs = [(i, j) for i in range(total) for j in range(total)
                 if i != j and not (i >= m and j >= m)]
        self.register_buffer("recv", torch.tensor([p[0] for p in pairs]))
        self.register_buffer("send", torch.tensor([p[1] for p in pairs]))
        incidence = torch.zeros(total, len(pairs), dtype=dtype)
        incidence[self.recv, torch.arange(len(pairs))] = 1.0
        self.register_buffer("incidence", incidence)  # [nodes, edges], receiver one-hot

    def _accel(self, node: torch.Tensor, glob: torch.Tensor) -> torch.Tensor:
        B, m = node.shape[0], self.num_modes
        nb = self.box_pos.shape[0]
        total = m + nb
        box_node = torch.cat([
            torch.zeros(B, nb, node.shape[-1] - 2, dtype=node.dtype, device=node.device),
            self.box_pos[None].expand(B, nb, 2)], -1)
        nodes = torch.cat([node, box_node], 1)  # [B, m + nb, 2C + 2]
        flag = torch.cat([torch.zeros(m), torch.ones(nb)]).to(node)[None, :, None]
        pos = nodes[..., -2:]
        x = torch.cat([nodes, flag.expand(B, total, 1),
                       glob[:, None].expand(B, total, glob.shape[-1])], -1)
        h = self.node_enc(x)
        rel = pos[:, self.recv] - pos[:, self.send]  # [B, E, 2]
        dist = torch.sqrt((rel * rel).sum(-1, keepdim=True) + 1e-8)
        e = self.edge_enc(torch.cat([rel, dist], -1))
        for edge_block, node_mlp in zip(self.edge_blocks, self.node_mlps):
            e = e + edge_block(e, h, self.recv, self.send)
            agg = self.incidence @ e  # [B, nodes, latent]
            h = h + node_mlp(torch.cat([h, agg], -1))
        return self.dec(h[:, :m])
