"""Training of the learned reduced dynamics (paper section GNN Training).

Pipeline: split the episodes (held-out validation episodes) -> fit PCA on the training
episodes only -> project -> windows -> normalisation statistics -> train the GNN on the
normalised acceleration label with random-walk noise on the input history -> every
`eval_every` epochs evaluate the validation one-step loss and the validation ROLLOUT error
(all controlled frames, subspace RMSE) -> keep the best model by rollout error, early
stopping after `patience` evaluations without improvement.

Training noise (as GNS): a random walk on the positions of the input history, with
per-step std noise_scale * vel_std / sqrt(C) per mode and axis (so the last frame's noise
has std noise_scale * vel_std); the label is corrected for the velocity noise only:
a_target = z_{k+1} - 2 (z_k + n_k) + (z_{k-1} + n_{k-1}) + n_k.
Unrolled loss (rollout_steps K > 1, beyond the paper): the model is fed its own predictions
for K steps from the noisy history (boxes and commands given) and the loss is the mean over
the K steps of the position error to z + n_k in units of acc_std, back-propagated through
the whole unroll; step 0 is the one-step loss above. It trains what the planner uses, the
model's rollouts, on sequences whose first frames are `rollout_stride` frames apart.

Output directory: model.pt + metadata.json (model_io), checkpoint.pt (resume),
train_log.csv, loss.png, rollout.png, pca_variance.png, linear_baseline.npz.

Data-parallel training (torch DistributedDataParallel): started under `torchrun` (WORLD_SIZE
> 1 in the environment) every process prepares the same data and draws the same permutation
and noise from the same seeded generator, so each global batch (`batch_size` windows) is the
one a single process would use; rank r takes rows r, r + W, ... of it, the loss is scaled so
that DDP's gradient average is the gradient of the global-batch mean, and the parameters stay
identical on every rank. The loss curve equals the single-process one up to float rounding
of the reduction order (tests/test_ddp_training.py states the tolerance). Backend gloo on
the CPU, nccl on CUDA (each process on cuda:LOCAL_RANK). Only rank 0 writes files (model,
metadata, checkpoint, log, plots); the others wait for it at the end and load its model.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from gran_model.baselines import LinearDynamics
from gran_model.data import (
    ReducedEpisode,
    Sequences,
    Windows,
    as_episode,
    episode_frame_dt,
    make_sequences,
    make_windows,
    reduce_episode,
    split_episodes,
)
from gran_model.evaluation import rollout_batch
from gran_model.features import compute_stats
from gran_model.gnn import GNS, GNSConfig
from gran_model.model_io import save_model
from gran_model.pca import PCABasis, fit_pca, plot_cumulative_variance
from gran_model.transition import LearnedModel

CHECKPOINT_FILE = "checkpoint.pt"
LOG_FILE = "train_log.csv"
# train_loss: the epoch's mean training objective (noise-injected; with the rollout terms
# when rollout_steps > 1); in row 0, before any step, the noise-free one-step loss on the
# training set instead, so it is not comparable with the later rows (a fine-tuning log reads
# 0.14 there and ~1.0 after its first epoch while its val_loss stays 0.136). The validation
# columns are the same quantity in every row.
LOG_FIELDS = ("epoch", "step", "lr", "train_loss", "val_loss", "val_rollout_rmse",
              "best_val_rollout_rmse", "elapsed_s")


@dataclass
class TrainConfig:
    """Training configuration (sizes are counts; lr per step; times in epochs)."""

    num_modes: int = 8
    variance: float | None = None  # if set, PCA keeps modes up to this variance fraction
    history: int = 5
    num_box_particles: int = 8
    latent: int = 64
    mlp_hidden: int = 64
    mlp_layers: int = 2
    mp_steps: int = 3
    type_embedding: int = 8
    per_mode_types: bool = True
    wall_sampling: str = "contour"  # box nodes from the walls: "contour" or "fps"
    box_position_feature: bool = True  # GNSConfig.box_position_feature
    epochs: int = 100
    batch_size: int = 64
    lr: float = 1e-3
    lr_final: float = 1e-5  # exponential decay from lr to lr_final over `epochs`
    weight_decay: float = 0.0
    grad_clip: float = 1.0  # max gradient norm (0: off)
    noise_scale: float = 0.1
    rollout_steps: int = 1  # K: steps unrolled in the training loss (1: one-step GNS loss)
    rollout_stride: int = 1  # frames between the first frames of the K-step sequences
    val_fraction: float = 0.1
    split_seed: int = 0
    seed: int = 0
    eval_every: int = 1
    patience: int = 15  # evaluations without improvement of the rollout error
    max_val_episodes: int = 32  # rollouts per evaluation (cost control)
    ridge: float = 1e-6  # linear baseline
    threads: int = 0  # torch threads (0: leave torch's default)
    device: str = "cpu"

    def __post_init__(self) -> None:
        if self.epochs < 1:
            raise ValueError(f"epochs must be >= 1, got {self.epochs}")
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {self.batch_size}")
        if not (self.lr > 0 and self.lr_final > 0):
            raise ValueError(f"lr and lr_final must be > 0, got {self.lr}, {self.lr_final}")
        if self.noise_scale < 0:
            raise ValueError(f"noise_scale must be >= 0, got {self.noise_scale}")
        if self.rollout_steps < 1 or self.rollout_stride < 1:
            raise ValueError(f"rollout_steps ({self.rollout_steps}) and rollout_stride "
                             f"({self.rollout_stride}) must be >= 1")
        if self.eval_every < 1 or self.patience < 1:
            raise ValueError("eval_every and patience must be >= 1")
        if self.device != "cpu" and not self.device.startswith("cuda"):
            raise ValueError(f"device must be 'cpu' or 'cuda[:i]', got {self.device!r}")

    def gns_config(self, num_modes: int, dt: float) -> GNSConfig:
        return GNSConfig(num_modes=num_modes, history=self.history,
                         num_box_particles=self.num_box_particles, latent=self.latent,
                         mlp_hidden=self.mlp_hidden, mlp_layers=self.mlp_layers,
                         mp_steps=self.mp_steps, type_embedding=self.type_embedding,
                         per_mode_types=self.per_mode_types,
                         wall_sampling=self.wall_sampling, dt=dt,
                         box_position_feature=self.box_position_feature)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown TrainConfig keys {sorted(unknown)}")
        return cls(**data)


@dataclass
class TrainResult:
    """Outcome of train()."""

    model: LearnedModel
    model_id: str
    best_epoch: int
    best_val_rollout_rmse: float
    epochs_run: int
    stopped_early: bool
    log: list[dict[str, float]] = field(default_factory=list)
    linear_baseline: LinearDynamics | None = None
    train_ids: list[str] = field(default_factory=list)
    val_ids: list[str] = field(default_factory=list)


class _SeqTensors:
    """K-step training sequences (data.Sequences) as tensors on the training device, with the
    fields of _Tensors the epoch loop indexes: z_hist [S, C+1, m, 2], box_hist [S, C+1+K, 2],
    u [S, K], z_next [S, K, m, 2] (labels of the K steps), bp, ep."""

    def __init__(self, q: Sequences, history: int, box_particles: np.ndarray,
                 device: str) -> None:
        def t(x: np.ndarray) -> torch.Tensor:
            return torch.as_tensor(x, dtype=torch.float32, device=device)
        C = int(history)
        self.z_hist, self.z_next = t(q.z[:, :C + 1]), t(q.z[:, C + 1:])
        self.box_hist, self.u = t(q.box), t(q.u)
        self.bp = t(box_particles)
        self.ep = torch.as_tensor(q.episode, dtype=torch.long, device=device)

    def __len__(self) -> int:
        return int(self.u.shape[0])


class _Tensors:
    """Training windows as tensors on the training device."""

    def __init__(self, w: Windows, box_particles: np.ndarray, device: str) -> None:
        def t(x: np.ndarray) -> torch.Tensor:
            return torch.as_tensor(x, dtype=torch.float32, device=device)

        self.z_hist, self.box_hist, self.u, self.z_next = (
            t(w.z_hist), t(w.box_hist), t(w.u), t(w.z_next))
        self.bp = t(box_particles)  # [E, n_b, 2]
        self.ep = torch.as_tensor(w.episode, dtype=torch.long, device=device)

    def __len__(self) -> int:
        return int(self.u.shape[0])


def _loss(gns: GNS, z_hist: torch.Tensor, box_hist: torch.Tensor, u: torch.Tensor,
          z_next: torch.Tensor, bp: torch.Tensor, noise_scale: float,
          generator: torch.Generator | None) -> torch.Tensor:
    """MSE of the normalised acceleration label (optionally with random-walk noise)."""
    z_noisy, target = _noisy_inputs(gns, z_hist, z_next, noise_scale, generator)
    pred = gns.normalised_acceleration(z_noisy, box_hist, u, bp)
    return torch.mean((pred - target) ** 2)


class _Forward(torch.nn.Module):
    """GNS.normalised_acceleration as forward(), the call DistributedDataParallel wraps."""

    def __init__(self, gns: GNS) -> None:
        super().__init__()
        self.gns = gns

    def forward(self, z_hist: torch.Tensor, box_hist: torch.Tensor, u: torch.Tensor,
                bp: torch.Tensor) -> torch.Tensor:
        return self.gns.normalised_acceleration(z_hist, box_hist, u, bp)


class _Unroll(torch.nn.Module):
    """K steps of the model fed its own predictions, as forward() (one call, so that
    DistributedDataParallel sees one forward per backward)."""

    def __init__(self, gns: GNS) -> None:
        super().__init__()
        self.gns = gns

    def forward(self, z_hist: torch.Tensor, box_seq: torch.Tensor, u_seq: torch.Tensor,
                bp: torch.Tensor) -> torch.Tensor:
        """z_hist [B, C+1, m, 2], box_seq [B, C+1+K, 2], u_seq [B, K], bp [B, n_b, 2] ->
        predicted z of the K steps [B, K, m, 2]."""
        C1 = z_hist.shape[1]
        out = []
        for j in range(u_seq.shape[1]):
            z_next = self.gns(z_hist, box_seq[:, j:j + C1], u_seq[:, j], bp)
            out.append(z_next)
            z_hist = torch.cat([z_hist[:, 1:], z_next[:, None]], dim=1)
        return torch.stack(out, dim=1)


def _unrolled_train_loss(forward: torch.nn.Module, gns: GNS, z_hist: torch.Tensor,
                         box_seq: torch.Tensor, u_seq: torch.Tensor, z_seq: torch.Tensor,
                         bp: torch.Tensor, noise_scale: float, generator: torch.Generator,
                         dist_info: DistInfo) -> tuple[torch.Tensor, torch.Tensor]:
    """The K-step loss: mean over the K steps of ((z_hat_j - z_j - n) / acc_std)^2, the
    model unrolled from the (noisy) history on its own predictions and given boxes and
    commands; n is the noise of the last history frame (0 without noise), so step 0 is the
    one-step loss of _loss (the same label correction) and later steps add the rollout error
    in units of the acceleration label. Shapes: z_hist [B, C+1, m, 2], box_seq
    [B, C+1+K, 2], u_seq [B, K], z_seq [B, K, m, 2]; returns (loss, this rank's share of
    the global-batch mean) as _train_loss."""
    if noise_scale > 0:
        noise = _history_noise(gns, z_hist, noise_scale, generator)
        z_in, target = z_hist + noise, z_seq + noise[:, -1:]
    else:
        z_in, target = z_hist, z_seq
    if dist_info.world == 1:
        pred = forward(z_in, box_seq, u_seq, bp)
        loss = torch.mean(((pred - target) / gns.acc_std) ** 2)
        return loss, loss.detach()
    rows = slice(dist_info.rank, None, dist_info.world)
    pred = forward(z_in[rows], box_seq[rows], u_seq[rows], bp[rows])
    sq = torch.sum(((pred - target[rows]) / gns.acc_std) ** 2)
    share = sq / (target[0].numel() * target.shape[0])
    return share * dist_info.world, share.detach()


@dataclass(frozen=True)
class DistInfo:
    """Process group of a torchrun start: rank, world size, backend, this rank's device."""

    rank: int = 0
    world: int = 1
    backend: str = ""
    device: str = "cpu"
    owns_group: bool = False

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def init_distributed(device: str) -> DistInfo:
    """DistInfo from the torchrun environment (WORLD_SIZE, RANK, LOCAL_RANK); initialises the
    default process group (gloo for "cpu", nccl for "cuda") unless it exists already.
    Without WORLD_SIZE > 1: a single process on `device`."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo(device=device)
    import torch.distributed as dist

    cuda = device.startswith("cuda")
    local = int(os.environ.get("LOCAL_RANK", "0"))
    dev = f"cuda:{local}" if cuda else "cpu"
    if cuda:
        torch.cuda.set_device(local)
    owns = not dist.is_initialized()
    if owns:
        dist.init_process_group(backend="nccl" if cuda else "gloo")
    return DistInfo(rank=dist.get_rank(), world=dist.get_world_size(),
                    backend=dist.get_backend(), device=dev, owns_group=owns)


def _train_loss(forward: torch.nn.Module, gns: GNS, z_hist: torch.Tensor,
                box_hist: torch.Tensor, u: torch.Tensor, z_next: torch.Tensor,
                bp: torch.Tensor, noise_scale: float, generator: torch.Generator,
                dist_info: DistInfo) -> tuple[torch.Tensor, torch.Tensor]:
    """(loss to backpropagate, this rank's share of the global-batch mean) for one global
    batch of B windows (shapes as _loss). One process: the plain mean (== _loss). W ranks:
    the noise is drawn for all B rows (same generator stream on every rank), rank r keeps
    rows r::W and backpropagates W * sum / (B * elements per row), which DDP's average over
    the ranks turns into the gradient of the global mean."""
    if dist_info.world == 1:
        loss = _loss(gns, z_hist, box_hist, u, z_next, bp, noise_scale, generator)
        return loss, loss.detach()
    z_in, target = _noisy_inputs(gns, z_hist, z_next, noise_scale, generator)
    rows = slice(dist_info.rank, None, dist_info.world)
    pred = forward(z_in[rows], box_hist[rows], u[rows], bp[rows])
    sq = torch.sum((pred - target[rows]) ** 2)
    per_row = target[0].numel()
    share = sq / (per_row * target.shape[0])
    return share * dist_info.world, share.detach()


def _history_noise(gns: GNS, z_hist: torch.Tensor, noise_scale: float,
                   generator: torch.Generator | None) -> torch.Tensor:
    """Random walk on the history [B, C+1, m, 2]: zero at the oldest frame, per-step std
    noise_scale * vel_std / sqrt(C) (module docstring)."""
    C = z_hist.shape[1] - 1
    std = noise_scale * gns.vel_std / math.sqrt(C)  # [m, 2]
    steps = torch.randn(z_hist[:, 1:].shape, generator=generator, device=z_hist.device) * std
    return torch.cat([torch.zeros_like(z_hist[:, :1]), torch.cumsum(steps, dim=1)], 1)


def _noisy_inputs(gns: GNS, z_hist: torch.Tensor, z_next: torch.Tensor, noise_scale: float,
                  generator: torch.Generator | None) -> tuple[torch.Tensor, torch.Tensor]:
    """(input history with random-walk noise [B, C+1, m, 2], normalised label [B, m, 2])."""
    if noise_scale > 0:
        noise = _history_noise(gns, z_hist, noise_scale, generator)
        z_noisy = z_hist + noise
        target = z_next + noise[:, -1] - 2.0 * z_noisy[:, -1] + z_noisy[:, -2]
    else:
        z_noisy = z_hist
        target = z_next - 2.0 * z_hist[:, -1] + z_hist[:, -2]
    return z_noisy, (target - gns.acc_mean) / gns.acc_std


def _val_loss(gns: GNS, data: _Tensors, batch: int) -> float:
    total, count = 0.0, 0
    with torch.no_grad():
        for s in range(0, len(data), batch):
            sl = slice(s, s + batch)
            loss = _loss(gns, data.z_hist[sl], data.box_hist[sl], data.u[sl], data.z_next[sl],
                         data.bp[data.ep[sl]], 0.0, None)
            n = data.u[sl].shape[0]
            total += float(loss) * n
            count += n
    return total / max(count, 1)


def _agree(flag: bool, dist_info: DistInfo) -> bool:
    """Rank 0's decision, the same on every rank (one process: flag itself)."""
    if dist_info.world == 1:
        return flag
    import torch.distributed as dist

    t = torch.tensor([1.0 if flag else 0.0],
                     device=dist_info.device if dist_info.backend == "nccl" else "cpu")
    dist.broadcast(t, src=0)
    return bool(t.item())


def rollout_rmse(model: LearnedModel, episodes: Sequence[ReducedEpisode]) -> float:
    """Mean over episodes and controlled frames of the subspace rollout RMSE (m)."""
    C = model.history
    preds = rollout_batch(model, episodes, C)
    errs = [np.sqrt(np.mean(np.sum((p[C + 1:] - ep.z[C + 1:]) ** 2, -1), -1)).mean()
            for p, ep in zip(preds, episodes)]
    return float(np.mean(errs))


def _default_box_index(reduced: Sequence[ReducedEpisode]) -> int:
    """Training episode whose box (wall x extent) is the median one."""
    widths = np.array([np.ptp(r.box_particles[:, 0]) for r in reduced])
    return int(np.argsort(widths)[len(widths) // 2])


def _write_log(path: Path, rows: list[dict[str, float]]) -> None:
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=LOG_FIELDS)
        w.writeheader()
        for r in rows:
            w.writerow({k: r.get(k, "") for k in LOG_FIELDS})


def plot_training(rows: list[dict[str, float]], out_dir: Path) -> None:
    """loss.png (train / val one-step loss) and rollout.png (val rollout RMSE) vs epoch."""
    if not rows:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = [r["epoch"] for r in rows]
    fig, ax = plt.subplots(figsize=(5, 3.5))
    ax.plot(ep, [r["train_loss"] for r in rows], label="train (with noise)")
    ax.plot(ep, [r["val_loss"] for r in rows], label="validation one-step")
    ax.set_yscale("log")
    ax.set_xlabel("epoch")
    ax.set_ylabel("MSE of normalised acceleration")
    ax.legend()
    ax.grid(True, lw=0.3)
    fig.tight_layout()
    fig.savefig(out_dir / "loss.png", dpi=110)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(5, 3.5))
    ax.plot(ep, [1e3 * r["val_rollout_rmse"] for r in rows], marker=".")
    ax.set_yscale("log")
    ax.set_xlabel("epoch")
    ax.set_ylabel("validation rollout RMSE, subspace (1e-3 m)")
    ax.grid(True, lw=0.3)
    fig.tight_layout()
    fig.savefig(out_dir / "rollout.png", dpi=110)
    plt.close(fig)


def pca_quality(pca: PCABasis, train_eps: Sequence[Any], val_eps: Sequence[Any]
                ) -> dict[str, float]:
    """Retained variance and mean per-frame reconstruction RMSE (m) on train and held-out
    episodes."""
    def mean_rmse(eps: Sequence[Any]) -> float:
        return float(np.mean([pca.reconstruction_rmse(e.positions).mean() for e in eps]))

    return {"num_modes": pca.num_modes, "retained_variance": pca.retained_variance(),
            "train_reconstruction_rmse": mean_rmse(train_eps),
            "val_reconstruction_rmse": mean_rmse(val_eps)}


def prepare(episodes: Sequence[Any], cfg: TrainConfig, pca: PCABasis | None = None
            ) -> dict[str, Any]:
    """Split, fit PCA on the training episodes (or use the given ``pca``, e.g. the basis of
    a model being fine-tuned), reduce, window. Deterministic."""
    eps = [as_episode(e, name=f"episode {i}") for i, e in enumerate(episodes)]
    if len(eps) < 1:
        raise ValueError("training needs at least one episode")
    ids = [e.episode_id or f"ep{i:05d}" for i, e in enumerate(eps)]
    for e, i in zip(eps, ids):
        e.info["episode_id"] = i
    if len(set(ids)) != len(ids):
        raise ValueError("episode ids must be unique")
    small = [i for e, i in zip(eps, ids) if e.walls.shape[0] < cfg.num_box_particles]
    if small:
        raise ValueError(f"episodes {small[:3]} have fewer wall particles than "
                         f"num_box_particles={cfg.num_box_particles}")
    train_idx, val_idx = split_episodes(ids, cfg.val_fraction, cfg.split_seed)
    if not val_idx:  # a single episode: validate on it (stated in the metadata)
        val_idx = list(train_idx)
    dt = episode_frame_dt(eps)
    if pca is None:
        pca = fit_pca([eps[i].positions for i in train_idx],
                      num_modes=None if cfg.variance else cfg.num_modes, variance=cfg.variance)
    elif pca.num_particles != eps[0].positions.shape[1]:
        raise ValueError(f"the given PCA basis has {pca.num_particles} particles, the "
                         f"episodes {eps[0].positions.shape[1]}")
    red = [reduce_episode(e, pca, cfg.num_box_particles, wall_sampling=cfg.wall_sampling)
           for e in eps]
    train_red = [red[i] for i in train_idx]
    val_red = [red[i] for i in val_idx]
    return {"episodes": eps, "ids": ids, "train_idx": train_idx, "val_idx": val_idx,
            "dt": dt, "pca": pca, "train_red": train_red, "val_red": val_red,
            "train_w": make_windows(train_red, cfg.history),
            "val_w": make_windows(val_red, cfg.history)}


def train(
    episodes: Sequence[Any],
    cfg: TrainConfig,
    out_dir: str | Path,
    resume: bool = False,
    dataset_info: dict[str, Any] | None = None,
    command_line: str = "",
    progress: bool = True,
    max_epochs: int | None = None,
    init_model: LearnedModel | None = None,
) -> TrainResult:
    """Train a LearnedModel and write the model directory.

    Args:
        episodes: EpisodeData-like objects (all with the same particle count).
        cfg: training configuration.
        out_dir: model directory (created).
        resume: continue from out_dir/checkpoint.pt if it exists.
        dataset_info: provenance stored in the metadata (manifest hash, directory, ...).
        command_line: the command that started the training (stored in the metadata).
        progress: show a tqdm progress bar.
        max_epochs: stop after this many epochs in this call (for tests of resume).
        init_model: fine-tune this model: its PCA basis is kept (not refitted), its weights
            and normalisation statistics are the starting point; its GNN configuration must
            be the one ``cfg`` gives (else ValueError naming the fields).

    Under torchrun (WORLD_SIZE > 1) the processes train one model data-parallel (module
    docstring); cfg.batch_size is the global batch.

    Returns:
        TrainResult with the best model (lowest validation rollout error) loaded.
    """
    if cfg.device.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"device {cfg.device!r} selected but CUDA is not available")
    dist_info = init_distributed(cfg.device)
    try:
        return _train(episodes, cfg, Path(out_dir), resume, dataset_info, command_line,
                      progress and dist_info.is_main, max_epochs, dist_info, init_model)
    finally:
        if dist_info.owns_group:
            import torch.distributed as dist

            dist.destroy_process_group()


def _train(episodes: Sequence[Any], cfg: TrainConfig, out: Path, resume: bool,
           dataset_info: dict[str, Any] | None, command_line: str, progress: bool,
           max_epochs: int | None, dist_info: DistInfo,
           init_model: LearnedModel | None = None) -> TrainResult:
    """train() in one process of `dist_info` (see train)."""
    from tqdm.auto import tqdm

    main = dist_info.is_main
    dev = dist_info.device if dist_info.world > 1 else cfg.device
    if main:
        out.mkdir(parents=True, exist_ok=True)
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    prep = prepare(episodes, cfg, pca=None if init_model is None else init_model.pca)
    pca: PCABasis = prep["pca"]
    train_red, val_red = prep["train_red"], prep["val_red"]
    if cfg.max_val_episodes > 0:
        val_roll = val_red[: cfg.max_val_episodes]
    else:
        val_roll = val_red
    train_w, val_w = prep["train_w"], prep["val_w"]
    stats = compute_stats(train_w, [r.box_particles for r in train_red], prep["dt"])
    gcfg = cfg.gns_config(pca.num_modes, prep["dt"])
    gns = GNS(gcfg, stats)
    model = LearnedModel(gns, pca, train_red[_default_box_index(train_red)].box_particles)
    if init_model is not None:  # fine-tune: start from its weights and statistics
        want, have = dataclasses.asdict(gcfg), dataclasses.asdict(init_model.config)
        # the box position feature may be switched off: the weights stay valid (the network
        # then sees the feature at its training mean)
        diff = sorted(k for k in want if want[k] != have.get(k)
                      and k != "box_position_feature")
        if diff:
            raise ValueError(f"cannot fine-tune model {init_model.model_id}: its GNN config "
                             f"differs from the training config in {diff}")
        model.load_state_dict(init_model.state_dict())
    model.to(dev)
    train_bp = np.stack([r.box_particles for r in train_red])
    train_t = _Tensors(train_w, train_bp, dev)
    val_t = _Tensors(val_w, np.stack([r.box_particles for r in val_red]), dev)
    unrolled = cfg.rollout_steps > 1
    # the batches of the optimisation: one-step windows, or K-step sequences (unrolled loss)
    batches: _Tensors | _SeqTensors = train_t
    if unrolled:
        batches = _SeqTensors(make_sequences(train_red, cfg.history, cfg.rollout_steps,
                                             cfg.rollout_stride), cfg.history, train_bp, dev)
    forward: torch.nn.Module = _Unroll(gns) if unrolled else _Forward(gns)
    if dist_info.world > 1:
        from torch.nn.parallel import DistributedDataParallel

        forward = DistributedDataParallel(forward, device_ids=[torch.device(dev).index]
                                          if dev.startswith("cuda") else None)
    opt = torch.optim.Adam(gns.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    gamma = (cfg.lr_final / cfg.lr) ** (1.0 / max(cfg.epochs, 1))
    sched = torch.optim.lr_scheduler.ExponentialLR(opt, gamma=gamma)
    gen = torch.Generator(device=dev)
    gen.manual_seed(cfg.seed)
    train_ids = [prep["ids"][i] for i in prep["train_idx"]]
    val_ids = [prep["ids"][i] for i in prep["val_idx"]]
    data_key = {"train_ids": train_ids, "val_ids": val_ids,
                "num_train_windows": len(train_w), "pca_mean_sum": float(pca.mean.sum())}
    if unrolled:
        data_key["num_train_sequences"] = len(batches)

    start_epoch, step, best, best_epoch, bad = 0, 0, math.inf, -1, 0
    rows: list[dict[str, float]] = []
    elapsed0 = 0.0
    ckpt_path = out / CHECKPOINT_FILE
    if resume and ckpt_path.is_file():
        try:  # weights_only: a crafted checkpoint cannot run code while unpickling
            ckpt = torch.load(ckpt_path, map_location=dev, weights_only=True)
        except Exception as err:  # noqa: BLE001 - torch raises UnpicklingError/RuntimeError
            raise ValueError(f"{ckpt_path}: not a checkpoint this trainer wrote (only "
                             f"tensors, numbers, strings, lists and dicts are loaded): "
                             f"{type(err).__name__}: {str(err).splitlines()[0]}") from err
        if ckpt.get("data_key") != data_key:
            raise ValueError(f"{ckpt_path}: checkpoint was made on other data or another "
                             f"split; remove it or train into a new directory")
        if ckpt.get("config") != cfg.to_dict():
            default = TrainConfig().to_dict()  # a key added since the checkpoint: its default
            changed = {k for k, v in cfg.to_dict().items()
                       if ckpt["config"].get(k, default[k]) != v}
            if changed - {"epochs", "patience", "threads", "max_val_episodes", "eval_every"}:
                raise ValueError(f"{ckpt_path}: config differs from the checkpoint in "
                                 f"{sorted(changed)}")
        model.load_state_dict(ckpt["model"])
        opt.load_state_dict(ckpt["optimizer"])
        sched.load_state_dict(ckpt["scheduler"])
        sched.gamma = gamma  # a changed --epochs changes the decay from here on
        gen.set_state(ckpt["generator"].cpu() if hasattr(ckpt["generator"], "cpu")
                      else ckpt["generator"])
        start_epoch, step = ckpt["epoch"], ckpt["step"]
        best, best_epoch, bad = ckpt["best"], ckpt["best_epoch"], ckpt["bad"]
        rows = ckpt["rows"]
        elapsed0 = rows[-1]["elapsed_s"] if rows else 0.0
        torch.set_rng_state(ckpt["torch_rng"])

    meta_extra = {
        "training": {"config": cfg.to_dict(), "train_episodes": train_ids,
                     "val_episodes": val_ids,
                     "val_is_train": prep["val_idx"] == prep["train_idx"],
                     "num_train_windows": len(train_w), "num_val_windows": len(val_w),
                     "num_train_sequences": len(batches) if unrolled else None,
                     "init_model": None if init_model is None else init_model.model_id},
        "dataset": dict(dataset_info or {}),
        "command_line": command_line,
        "pca_quality": pca_quality(pca, [prep["episodes"][i] for i in prep["train_idx"]],
                                   [prep["episodes"][i] for i in prep["val_idx"]]),
    }
    if dist_info.world > 1:
        meta_extra["training"]["distributed"] = {"world_size": dist_info.world,
                                                 "backend": dist_info.backend}
    linear = LinearDynamics.fit(train_w, cfg.ridge)
    if main:
        linear.save(out / "linear_baseline.npz")
        plot_cumulative_variance(pca, out / "pca_variance.png")

    t0 = time.perf_counter()
    n = len(batches)
    end_epoch = cfg.epochs if max_epochs is None else min(cfg.epochs, start_epoch + max_epochs)
    stopped_early = False
    state = {"best": best, "best_epoch": best_epoch, "bad": bad, "step": step}
    timing = {"seconds": 0.0, "samples": 0}  # optimisation steps only (no evaluation)

    def evaluate_and_log(done: int, train_loss: float, lr: float) -> None:
        """Validate after `done` epochs, keep the best model, log, checkpoint."""
        gns.eval()
        val_loss = _val_loss(gns, val_t, 4 * cfg.batch_size)
        roll = rollout_rmse(model, val_roll)
        if not math.isfinite(roll):
            roll = math.inf
        if roll < state["best"]:
            state.update(best=roll, best_epoch=done, bad=0)
            meta_extra["training"].update({"best_epoch": done, "best_val_rollout_rmse": roll,
                                           "best_val_loss": val_loss, "step": state["step"]})
            if main:
                save_model(model, out, meta_extra)
        elif done > 0:
            state["bad"] += 1
        rows.append({"epoch": done, "step": state["step"], "lr": lr, "train_loss": train_loss,
                     "val_loss": val_loss, "val_rollout_rmse": roll,
                     "best_val_rollout_rmse": state["best"],
                     "elapsed_s": elapsed0 + time.perf_counter() - t0})
        if not main:
            return
        _write_log(out / LOG_FILE, rows)
        torch.save({"model": model.state_dict(), "optimizer": opt.state_dict(),
                    "scheduler": sched.state_dict(), "generator": gen.get_state(),
                    "torch_rng": torch.get_rng_state(), "epoch": done, "step": state["step"],
                    "best": state["best"], "best_epoch": state["best_epoch"],
                    "bad": state["bad"], "rows": rows, "config": cfg.to_dict(),
                    "data_key": data_key}, ckpt_path)
        bar.set_postfix(loss=f"{train_loss:.3g}", val=f"{val_loss:.3g}", rollout=f"{roll:.3g}")

    bar = tqdm(range(start_epoch, end_epoch), disable=not progress, desc="train",
               unit="epoch", initial=start_epoch, total=cfg.epochs)
    if start_epoch == 0 and not rows:  # the untrained model: epoch 0 of the log
        with torch.no_grad():
            evaluate_and_log(0, _val_loss(gns, train_t, 4 * cfg.batch_size), cfg.lr)
    epoch = start_epoch
    for epoch in bar:
        gns.train()
        perm = torch.randperm(n, generator=gen, device=dev)
        losses = []
        t_opt = time.perf_counter()
        for s in range(0, n, cfg.batch_size):
            idx = perm[s: s + cfg.batch_size]
            step_loss = _unrolled_train_loss if unrolled else _train_loss
            loss, share = step_loss(forward, gns, batches.z_hist[idx], batches.box_hist[idx],
                                    batches.u[idx], batches.z_next[idx],
                                    batches.bp[batches.ep[idx]], cfg.noise_scale, gen,
                                    dist_info)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(gns.parameters(), cfg.grad_clip)
            opt.step()
            if dist_info.world > 1:  # the global-batch mean, for the log
                import torch.distributed as dist

                dist.all_reduce(share)
            losses.append(float(share))
            state["step"] += 1
            timing["samples"] += len(range(dist_info.rank, len(idx), dist_info.world))
        timing["seconds"] += time.perf_counter() - t_opt
        lr = opt.param_groups[0]["lr"]
        sched.step()
        if (epoch + 1) % cfg.eval_every and epoch + 1 != end_epoch:
            continue
        evaluate_and_log(epoch + 1, float(np.mean(losses)), lr)
        if _agree(state["bad"] >= cfg.patience, dist_info):
            stopped_early = True
            break
    bar.close()
    best, best_epoch = state["best"], state["best_epoch"]
    if main:
        plot_training(rows, out)
        if best_epoch < 0:  # never evaluated (e.g. resumed at the end): save the current one
            save_model(model, out, meta_extra)
    if dist_info.world > 1:
        import torch.distributed as dist

        dist.barrier()  # rank 0 has written the model directory
    from gran_model.model_io import load_model

    best_model = load_model(out, device=dev)
    samples_per_s = timing["samples"] / timing["seconds"] if timing["seconds"] > 0 else None
    if main:
        (out / "train_summary.json").write_text(json.dumps({
            "model_id": best_model.model_id, "best_epoch": best_epoch,
            "best_val_rollout_rmse": best, "epochs_run": epoch + 1 - start_epoch,
            "stopped_early": stopped_early, "train_episodes": len(train_ids),
            "val_episodes": len(val_ids), "pca_quality": meta_extra["pca_quality"],
            "processes": dist_info.world, "train_samples_per_s_per_process": samples_per_s},
            indent=1))
    epochs_done = int(rows[-1]["epoch"]) if rows else start_epoch
    return TrainResult(best_model, best_model.model_id, best_epoch, best, epochs_done,
                       stopped_early, rows, linear, train_ids, val_ids)
