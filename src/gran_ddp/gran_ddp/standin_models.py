"""Stand-in learned models with the ``predict_reduced`` contract (tests and benchmarks).

They are deterministic (seeded) torch modules, not trained, that stand in for gran_model's
LearnedModel until a trained one exists: same inputs, outputs, attributes and a
GNS-like structure (finite-difference velocities of the C+1 history as inputs, box velocity,
acceleration and command as global features, an acceleration as output, semi-implicit
Euler ``z_{C+1} = z_C + dt (v_C + dt a)``). All ops are plain tensor ops so that
``torch.func.vmap`` traces them.

- :class:`LinearStandIn`: the acceleration is a fixed linear map of the features.
- :class:`MLPStandIn`: an MLP on the flattened features.
- :class:`GNNStandIn`: encode-process-decode over the m reduced particles on a complete
  graph (dense edges), ``mp_steps`` message-passing steps, latent size ``latent``.
"""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["GNNStandIn", "LinearStandIn", "MLPStandIn"]


class _StandIn(nn.Module):
    def __init__(self, num_modes: int, history: int, dt: float, accel_scale: float) -> None:
        super().__init__()
        if num_modes < 1 or history < 2 or dt <= 0:
            raise ValueError(
                f"need num_modes >= 1, history >= 2, dt > 0; got {num_modes}, {history}, {dt}"
            )
        self.num_modes = int(num_modes)
        self.history = int(history)
        self.dt = float(dt)
        self.accel_scale = float(accel_scale)  # [m/s^2] scale of the predicted acceleration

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

    def _integrate(self, z_hist: torch.Tensor, accel: torch.Tensor) -> torch.Tensor:
        v = (z_hist[:, -1] - z_hist[:, -2]) / self.dt
        return z_hist[:, -1] + self.dt * (v + self.dt * self.accel_scale * accel)

    def predict_reduced(
        self, z_hist: torch.Tensor, box_hist: torch.Tensor, u: torch.Tensor
    ) -> torch.Tensor:
        """``z_next`` [B, m, 2] from ``z_hist`` [B, C+1, m, 2], ``box_hist`` [B, C+1, 2],
        ``u`` [B] [m/s^2]."""
        self._check(z_hist, box_hist, u)
        node, glob = self._features(z_hist, box_hist, u)
        return self._integrate(z_hist, self._accel(node, glob))

    def _accel(self, node: torch.Tensor, glob: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError


class LinearStandIn(_StandIn):
    """Acceleration = fixed random linear map of (node features, globals)."""

    def __init__(self, num_modes: int = 3, history: int = 2, dt: float = 1 / 60,
                 seed: int = 0, accel_scale: float = 1.0, dtype: torch.dtype = torch.float64
                 ) -> None:
        super().__init__(num_modes, history, dt, accel_scale)
        g = torch.Generator().manual_seed(seed)
        d_in = num_modes * (2 * history + 2) + 5
        self.weight = nn.Parameter(0.05 * torch.randn(2 * num_modes, d_in, generator=g,
                                                      dtype=dtype))
        self.bias = nn.Parameter(0.01 * torch.randn(2 * num_modes, generator=g, dtype=dtype))

    def _accel(self, node: torch.Tensor, glob: torch.Tensor) -> torch.Tensor:
        feat = torch.cat([node.flatten(1), glob], dim=-1)
        return (feat @ self.weight.T + self.bias).reshape(-1, self.num_modes, 2)


def _mlp(d_in: int, hidden: int, d_out: int, layers: int) -> nn.Sequential:
    mods: list[nn.Module] = []
    d = d_in
    for _ in range(layers):
        mods += [nn.Linear(d, hidden), nn.Tanh()]
        d = hidden
    mods.append(nn.Linear(d, d_out))
    return nn.Sequential(*mods)


class MLPStandIn(_StandIn):
    """Acceleration = MLP(flattened node features, globals); tanh hidden layers."""

    def __init__(self, num_modes: int = 3, history: int = 2, dt: float = 1 / 60,
                 hidden: int = 32, layers: int = 2, seed: int = 0, accel_scale: float = 1.0,
                 dtype: torch.dtype = torch.float64) -> None:
        super().__init__(num_modes, history, dt, accel_scale)
        torch.manual_seed(seed)
        d_in = num_modes * (2 * history + 2) + 5
        self.net = _mlp(d_in, hidden, 2 * num_modes, layers).to(dtype)

    def _accel(self, node: torch.Tensor, glob: torch.Tensor) -> torch.Tensor:
        feat = torch.cat([node.flatten(1), glob], dim=-1)
        return self.net(feat).reshape(-1, self.num_modes, 2)


class GNNStandIn(_StandIn):
    """Encode-process-decode on a complete graph of the m reduced particles (dense edges)."""

    def __init__(self, num_modes: int = 8, history: int = 5, dt: float = 1 / 60,
                 latent: int = 64, mp_steps: int = 5, seed: int = 0, accel_scale: float = 1.0,
                 dtype: torch.dtype = torch.float32) -> None:
        super().__init__(num_modes, history, dt, accel_scale)
        torch.manual_seed(seed)
        d_node = 2 * history + 2 + 5
        self.node_enc = _mlp(d_node, latent, latent, 2)
        self.edge_enc = _mlp(3, latent, latent, 2)
        self.edge_mlps = nn.ModuleList(_mlp(3 * latent, latent, latent, 2)
                                       for _ in range(mp_steps))
        self.node_mlps = nn.ModuleList(_mlp(2 * latent, latent, latent, 2)
                                       for _ in range(mp_steps))
        self.dec = _mlp(latent, latent, 2, 2)
        self.to(dtype)
        self.register_buffer("offdiag", 1.0 - torch.eye(num_modes, dtype=dtype))

    def _accel(self, node: torch.Tensor, glob: torch.Tensor) -> torch.Tensor:
        B, m = node.shape[0], self.num_modes
        pos = node[..., -2:]  # newest reduced positions [B, m, 2]
        h = self.node_enc(torch.cat([node, glob[:, None].expand(B, m, glob.shape[-1])], -1))
        rel = pos[:, :, None] - pos[:, None, :]  # [B, m, m, 2]
        dist = torch.sqrt((rel * rel).sum(-1, keepdim=True) + 1e-8)
        e = self.edge_enc(torch.cat([rel, dist], -1))
        mask = self.offdiag[None, :, :, None]
        for edge_mlp, node_mlp in zip(self.edge_mlps, self.node_mlps):
            hi = h[:, :, None].expand(B, m, m, h.shape[-1])
            hj = h[:, None, :].expand(B, m, m, h.shape[-1])
            e = e + edge_mlp(torch.cat([e, hi, hj], -1))
            agg = (e * mask).sum(2)
            h = h + node_mlp(torch.cat([h, agg], -1))
        return self.dec(h)
