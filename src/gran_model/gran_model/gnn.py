"""Graph network simulator of the reduced granular dynamics (encode-process-decode).

After Sanchez-Gonzalez et al. 2020, "Learning to simulate complex physics with graph
networks" (GNS), as used by the paper on PCA-reduced particles. Pipeline:

1. preprocess: nodes = m reduced particles + n_b rigid box particles (box frame, constant),
   fully connected without a radius (the paper notes that subspace relations are not
   proximity based): every ordered pair i != j is an edge, except box-box pairs unless
   GNSConfig.box_box_edges (see there). Node features: normalised position,
   C normalised finite-difference velocities (zero for the box), a learned type embedding
   (type 0 = box; reduced particles: one type per mode, or one shared "sand" type) and the
   normalised global features [box position, velocity, acceleration, commanded u].
   Edge features: displacement p_i - p_j of the receiver i from the sender j in normalised
   node coordinates and its length.
2. encode: node and edge MLPs to a latent of size L.
3. process: M interaction-network steps with residual connections and unshared weights,
   e_ij += phi_e([e_ij, v_i, v_j]);  v_i += phi_v([v_i, sum_j e_ij]) (sum over senders j).
4. decode: an MLP gives the normalised acceleration label of every reduced particle.
5. postprocess: a = out * acc_std + acc_mean (= z_{k+1} - 2 z_k + z_{k-1}); semi-implicit
   Euler with dt absorbed: z_{k+1} = z_k + (z_k - z_{k-1}) + a.

MLPs: `mlp_layers` hidden layers of width `mlp_hidden`, ReLU, LayerNorm on the output of
the encoders and processor MLPs (not the decoder), as in GNS.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np
import torch
from torch import nn

from gran_model.features import NormStats


@dataclass(frozen=True)
class GNSConfig:
    """Architecture of the GNN (all sizes are counts).

    Attributes:
        num_modes: m, reduced particles.
        history: C, velocities of history (C+1 positions).
        num_box_particles: n_b, rigid box nodes.
        latent: L, latent size of nodes and edges.
        mlp_hidden: width of the MLP hidden layers.
        mlp_layers: hidden layers per MLP.
        mp_steps: M, message-passing steps.
        type_embedding: size of the particle type embedding.
        per_mode_types: one type per mode (True) or one shared type for reduced particles.
        box_box_edges: also connect box particles with each other (the complete graph).
            Off by default: the box is rigid, so box-box displacements are constant and
            every reduced particle already exchanges messages with every box particle and
            every other reduced particle; leaving them out cuts the edges from N(N-1) to
            N(N-1) - n_b(n_b-1) (240 -> 184 for m = 8, n_b = 8; 552 -> 312 for n_b = 16).
        activation: hidden-layer nonlinearity, one of ACTIVATIONS ("relu" as GNS; "silu"
            or "tanh" give a smooth model with continuous Jacobians).
        wall_sampling: how the box nodes are picked from the wall particles
            (gran_model.data.subsample_walls: "contour" or "fps").
        dt: frame period (s), for the global box velocity and acceleration features.
        box_position_feature: give the network the box's world position as a global
            feature (GNS: every global). False holds it at the training mean (normalised
            0): the reduced particles are in the box frame, where the dynamics do not depend
            on where the box stands, so the feature can only carry correlations of the
            training design (a sinusoid's position tells its phase) and lets a planner move
            the box to positions the data never held for their effect on the prediction.
            A model trained with True runs with False when its metadata says so (its network
            then sees the box at the data's mean position;
            models/candidates/pinned_reference/COMMAND).
    """

    num_modes: int = 8
    history: int = 5
    num_box_particles: int = 8
    latent: int = 64
    mlp_hidden: int = 64
    mlp_layers: int = 2
    mp_steps: int = 3
    type_embedding: int = 8
    per_mode_types: bool = True
    box_box_edges: bool = False
    activation: str = "relu"
    wall_sampling: str = "contour"
    dt: float = 1.0 / 60.0
    box_position_feature: bool = True

    def __post_init__(self) -> None:
        checks = {
            "num_modes": (self.num_modes, 1), "history": (self.history, 2),
            "num_box_particles": (self.num_box_particles, 1), "latent": (self.latent, 1),
            "mlp_hidden": (self.mlp_hidden, 1), "mlp_layers": (self.mlp_layers, 0),
            "mp_steps": (self.mp_steps, 0), "type_embedding": (self.type_embedding, 1),
        }
        for name, (value, low) in checks.items():
            if int(value) != value or value < low:
                raise ValueError(f"GNSConfig.{name} must be an integer >= {low}, got {value}")
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"GNSConfig.activation must be one of {sorted(ACTIVATIONS)}, "
                             f"got {self.activation!r}")
        if self.wall_sampling not in ("contour", "fps"):
            raise ValueError(f"GNSConfig.wall_sampling must be 'contour' or 'fps', got "
                             f"{self.wall_sampling!r}")
        if not self.dt > 0:
            raise ValueError(f"GNSConfig.dt must be > 0 s, got {self.dt}")
        if not isinstance(self.box_position_feature, bool):
            raise ValueError("GNSConfig.box_position_feature must be true or false, got "
                             f"{self.box_position_feature!r}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> GNSConfig:
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown GNSConfig keys {sorted(unknown)}; allowed {sorted(known)}")
        return cls(**data)


ACTIVATIONS = {"relu": nn.ReLU, "silu": nn.SiLU, "tanh": nn.Tanh}


def mlp(inp: int, out: int, hidden: int, layers: int, layer_norm: bool,
        activation: str = "relu") -> nn.Sequential:
    """MLP with `layers` hidden layers (activation); optional LayerNorm on the output."""
    mods: list[nn.Module] = []
    width = inp
    for _ in range(layers):
        mods += [nn.Linear(width, hidden), ACTIVATIONS[activation]()]
        width = hidden
    mods.append(nn.Linear(width, out))
    if layer_norm:
        mods.append(nn.LayerNorm(out))
    return nn.Sequential(*mods)


class EdgeMLP(nn.Module):
    """MLP on [e_ij, v_i, v_j] with the first layer split into node and edge parts.

    W [e; v_i; v_j] = W_e e + (W_r v)_i + (W_s v)_j: the node terms are computed once per
    node and gathered, which is exact and cheaper than concatenating per edge.
    """

    def __init__(self, latent: int, hidden: int, layers: int, activation: str = "relu") -> None:
        super().__init__()
        width = hidden if layers > 0 else latent
        self.lin_e = nn.Linear(latent, width)
        self.lin_r = nn.Linear(latent, width, bias=False)
        self.lin_s = nn.Linear(latent, width, bias=False)
        rest: list[nn.Module] = []
        for i in range(layers):
            rest += [ACTIVATIONS[activation](),
                     nn.Linear(hidden, hidden if i < layers - 1 else latent)]
        rest.append(nn.LayerNorm(latent))
        self.rest = nn.Sequential(*rest)

    def forward(self, e: torch.Tensor, v: torch.Tensor, recv: torch.Tensor,
                send: torch.Tensor) -> torch.Tensor:
        """e: [B, E, L]; v: [B, N, L]; recv, send: [E] node indices. Returns [B, E, L]."""
        h = self.lin_e(e) + self.lin_r(v)[:, recv] + self.lin_s(v)[:, send]
        return self.rest(h)


class InteractionBlock(nn.Module):
    """One message-passing step (residual edge and node updates, sum aggregation)."""

    def __init__(self, latent: int, hidden: int, layers: int, activation: str = "relu") -> None:
        super().__init__()
        self.edge_mlp = EdgeMLP(latent, hidden, layers, activation)
        self.node_mlp = mlp(2 * latent, latent, hidden, layers, True, activation)

    def forward(self, v: torch.Tensor, e: torch.Tensor, recv: torch.Tensor, send: torch.Tensor,
                incidence: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """v: [B, N, L]; e: [B, E, L]; incidence: [N, E] (1 where node is the receiver)."""
        e = e + self.edge_mlp(e, v, recv, send)
        agg = torch.einsum("ne,bel->bnl", incidence.to(e.dtype), e)
        v = v + self.node_mlp(torch.cat([v, agg], dim=-1))
        return v, e


def graph_edges(num_modes: int, num_box: int, box_box: bool) -> tuple[torch.Tensor, ...]:
    """(receivers [E], senders [E], incidence [N, E]) of the graph; nodes 0..m-1 are the
    reduced particles, m..m+n_b-1 the box particles; no self edges."""
    N = num_modes + num_box
    pairs = [(i, j) for i in range(N) for j in range(N)
             if i != j and (box_box or i < num_modes or j < num_modes)]
    recv = torch.tensor([p[0] for p in pairs], dtype=torch.long)
    send = torch.tensor([p[1] for p in pairs], dtype=torch.long)
    incidence = torch.zeros(N, len(pairs))
    incidence[recv, torch.arange(len(pairs))] = 1.0
    return recv, send, incidence


def _buffer(x: np.ndarray) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x, dtype=np.float64), dtype=torch.float32)


class GNS(nn.Module):
    """Encode-process-decode GNN of the reduced dynamics with its normalisation buffers."""

    def __init__(self, config: GNSConfig, stats: NormStats) -> None:
        super().__init__()
        if stats.num_modes != config.num_modes:
            raise ValueError(
                f"stats have {stats.num_modes} modes, config num_modes={config.num_modes}"
            )
        self.config = config
        c = config
        for name in ("pos_mean", "pos_std", "vel_mean", "vel_std", "acc_mean", "acc_std",
                     "bp_mean", "bp_std", "glob_mean", "glob_std"):
            self.register_buffer(name, _buffer(getattr(stats, name)))
        num_types = (c.num_modes + 1) if c.per_mode_types else 2
        types = torch.zeros(c.num_modes + c.num_box_particles, dtype=torch.long)
        types[: c.num_modes] = torch.arange(1, c.num_modes + 1) if c.per_mode_types else 1
        self.register_buffer("node_types", types, persistent=False)
        # multiplies the normalised globals [bx, by, vx, vy, ax, ay, u]: 0 on the box
        # position unless GNSConfig.box_position_feature (not saved: it follows the config)
        glob_mask = torch.ones(7, dtype=self.glob_std.dtype)
        if not c.box_position_feature:
            glob_mask[:2] = 0.0
        self.register_buffer("glob_mask", glob_mask, persistent=False)
        recv, send, incidence = graph_edges(c.num_modes, c.num_box_particles, c.box_box_edges)
        self.register_buffer("receivers", recv, persistent=False)
        self.register_buffer("senders", send, persistent=False)
        self.register_buffer("incidence", incidence, persistent=False)
        self.type_embedding = nn.Embedding(num_types, c.type_embedding)
        node_in = 2 + 2 * c.history + 7 + c.type_embedding
        act = c.activation
        self.node_encoder = mlp(node_in, c.latent, c.mlp_hidden, c.mlp_layers, True, act)
        self.edge_encoder = mlp(3, c.latent, c.mlp_hidden, c.mlp_layers, True, act)
        self.processor = nn.ModuleList(
            InteractionBlock(c.latent, c.mlp_hidden, c.mlp_layers, act)
            for _ in range(c.mp_steps)
        )
        self.decoder = mlp(c.latent, 2, c.mlp_hidden, c.mlp_layers, False, act)

    def stats(self) -> NormStats:
        """The normalisation statistics held in the buffers (float64 numpy)."""
        return NormStats(**{
            k: getattr(self, k).detach().cpu().double().numpy()
            for k in ("pos_mean", "pos_std", "vel_mean", "vel_std", "acc_mean", "acc_std",
                      "bp_mean", "bp_std", "glob_mean", "glob_std")
        })

    def check_inputs(self, z_hist: torch.Tensor, box_hist: torch.Tensor, u: torch.Tensor,
                     box_particles: torch.Tensor) -> None:
        c = self.config
        B = z_hist.shape[0]
        if tuple(z_hist.shape[1:]) != (c.history + 1, c.num_modes, 2):
            raise ValueError(f"z_hist must be [B, C+1={c.history + 1}, m={c.num_modes}, 2], "
                             f"got {tuple(z_hist.shape)}")
        if tuple(box_hist.shape) != (B, c.history + 1, 2):
            raise ValueError(f"box_hist must be [B={B}, C+1={c.history + 1}, 2], "
                             f"got {tuple(box_hist.shape)}")
        if tuple(u.shape) != (B,):
            raise ValueError(f"u must be [B={B}], got {tuple(u.shape)}")
        if box_particles.shape[-2:] != (c.num_box_particles, 2) or box_particles.ndim not in (
                2, 3):
            raise ValueError(f"box_particles must be [n_b={c.num_box_particles}, 2] or "
                             f"[B, n_b, 2], got {tuple(box_particles.shape)}")

    def normalised_acceleration(
        self, z_hist: torch.Tensor, box_hist: torch.Tensor, u: torch.Tensor,
        box_particles: torch.Tensor,
    ) -> torch.Tensor:
        """Network output: the normalised acceleration label of every reduced particle.

        Args:
            z_hist: [B, C+1, m, 2] reduced coordinates, oldest first (m).
            box_hist: [B, C+1, 2] box positions (world, m).
            u: [B] commanded box x acceleration of the predicted step (m/s^2).
            box_particles: [n_b, 2] or [B, n_b, 2] rigid box particles (box frame, m).

        Returns:
            [B, m, 2] (z_{k+1} - 2 z_k + z_{k-1} - acc_mean) / acc_std.
        """
        c = self.config
        B = z_hist.shape[0]
        m, nb, C = c.num_modes, c.num_box_particles, c.history
        vel = (z_hist[:, 1:] - z_hist[:, :-1] - self.vel_mean) / self.vel_std  # [B, C, m, 2]
        vel = vel.permute(0, 2, 1, 3).reshape(B, m, 2 * C)
        pos = (z_hist[:, -1] - self.pos_mean) / self.pos_std  # [B, m, 2]
        if box_particles.ndim == 2:
            box_particles = box_particles.expand(B, nb, 2)
        bpos = (box_particles - self.bp_mean) / self.bp_std  # [B, nb, 2]
        b = box_hist
        glob = torch.cat([
            b[:, -1], (b[:, -1] - b[:, -2]) / c.dt,
            (b[:, -1] - 2.0 * b[:, -2] + b[:, -3]) / c.dt**2, u[:, None],
        ], dim=-1)
        glob = (glob - self.glob_mean) / self.glob_std * self.glob_mask  # [B, 7]
        P = torch.cat([pos, bpos], dim=1)  # [B, N, 2]
        N = m + nb
        vel_all = torch.cat([vel, vel.new_zeros(B, nb, 2 * C)], dim=1)
        emb = self.type_embedding(self.node_types).to(z_hist.dtype).expand(B, N, -1)
        node_feat = torch.cat([P, vel_all, glob[:, None, :].expand(B, N, 7), emb], dim=-1)
        disp = P[:, self.receivers] - P[:, self.senders]  # [B, E, 2], receiver - sender
        dist = torch.sqrt((disp**2).sum(-1, keepdim=True) + 1e-12)
        edge_feat = torch.cat([disp, dist], dim=-1)
        v = self.node_encoder(node_feat)
        e = self.edge_encoder(edge_feat)
        for block in self.processor:
            v, e = block(v, e, self.receivers, self.senders, self.incidence)
        return self.decoder(v[:, :m])

    def forward(
        self, z_hist: torch.Tensor, box_hist: torch.Tensor, u: torch.Tensor,
        box_particles: torch.Tensor,
    ) -> torch.Tensor:
        """Next reduced coordinates z_{k+1} [B, m, 2] (semi-implicit Euler, dt absorbed)."""
        a = self.normalised_acceleration(z_hist, box_hist, u, box_particles)
        a = a * self.acc_std + self.acc_mean
        return 2.0 * z_hist[:, -1] - z_hist[:, -2] + a
