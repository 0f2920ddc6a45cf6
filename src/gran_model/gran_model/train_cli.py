"""`ros2 run gran_model train --data DIR --out MODEL_DIR [...]`: train the learned model.

Reads DIR/manifest.json and the episodes (bags via gran_common.bagio, or .npz), fits PCA on
the training split, trains the GNN with early stopping on the validation rollout error and
writes MODEL_DIR (model.pt, metadata.json, checkpoint.pt, train_log.csv, plots).

Data-parallel on N processes (DDP; gloo on the CPU, nccl with --device cuda), same global
--batch-size and so the same loss curve as one process (docs/SCALE_OUT.md):
  torchrun --nproc-per-node 2 --master-addr 127.0.0.1 --master-port 29511 \
      -m gran_model.train_cli --data DIR --out MODEL_DIR --threads 1
Only rank 0 writes MODEL_DIR. torchrun's rendezvous store listens on every interface: on
one host run it inside `unshare --net` (docs/SCALE_OUT.md) to keep it on loopback.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from collections.abc import Sequence

from gran_model.training import TrainConfig


def build_parser() -> argparse.ArgumentParser:
    d = TrainConfig()
    p = argparse.ArgumentParser(prog="train", description=__doc__.splitlines()[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--data", required=True, help="dataset directory (with manifest.json)")
    p.add_argument("--out", required=True, help="model directory to write")
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt")
    p.add_argument("--limit", type=int, default=None, help="use only the first N episodes")
    p.add_argument("--init", default=None, metavar="MODEL_DIR",
                   help="fine-tune this model: keep its PCA basis, start from its weights and "
                        "statistics (its GNN configuration must match the network arguments)")
    g = p.add_argument_group("subspace")
    g.add_argument("--modes", type=int, default=d.num_modes, help="PCA modes")
    g.add_argument("--variance", type=float, default=None,
                   help="keep modes up to this variance fraction (overrides --modes)")
    g = p.add_argument_group("network")
    g.add_argument("--history", type=int, default=d.history, help="C, velocities of history")
    g.add_argument("--box-particles", type=int, default=d.num_box_particles,
                   help="rigid box nodes (subsample of the wall particles)")
    g.add_argument("--latent", type=int, default=d.latent)
    g.add_argument("--hidden", type=int, default=d.mlp_hidden, help="MLP hidden width")
    g.add_argument("--mlp-layers", type=int, default=d.mlp_layers, help="MLP hidden layers")
    g.add_argument("--mp-steps", type=int, default=d.mp_steps, help="message-passing steps M")
    g.add_argument("--type-embedding", type=int, default=d.type_embedding)
    g.add_argument("--wall-sampling", choices=("contour", "fps"), default=d.wall_sampling,
                   help="how the box nodes are picked from the wall particles")
    g.add_argument("--shared-type", action="store_true",
                   help="one particle type for all reduced particles (default: one per mode)")
    g.add_argument("--no-box-position", action="store_true",
                   help="leave the box's world position out of the global features "
                        "(GNSConfig.box_position_feature)")
    g = p.add_argument_group("optimisation")
    g.add_argument("--epochs", type=int, default=d.epochs)
    g.add_argument("--batch-size", type=int, default=d.batch_size)
    g.add_argument("--lr", type=float, default=d.lr)
    g.add_argument("--lr-final", type=float, default=d.lr_final)
    g.add_argument("--weight-decay", type=float, default=d.weight_decay)
    g.add_argument("--grad-clip", type=float, default=d.grad_clip)
    g.add_argument("--noise", type=float, default=d.noise_scale,
                   help="random-walk noise, fraction of the per-mode velocity std")
    g.add_argument("--rollout-steps", type=int, default=d.rollout_steps,
                   help="K: steps unrolled in the training loss (1: one-step loss)")
    g.add_argument("--rollout-stride", type=int, default=d.rollout_stride,
                   help="frames between the first frames of the K-step training sequences")
    g.add_argument("--val-fraction", type=float, default=d.val_fraction)
    g.add_argument("--split-seed", type=int, default=d.split_seed)
    g.add_argument("--seed", type=int, default=d.seed)
    g.add_argument("--eval-every", type=int, default=d.eval_every, help="epochs")
    g.add_argument("--patience", type=int, default=d.patience, help="evaluations")
    g.add_argument("--max-val-episodes", type=int, default=d.max_val_episodes)
    g.add_argument("--ridge", type=float, default=d.ridge, help="linear baseline lambda")
    g.add_argument("--threads", type=int, default=d.threads, help="torch threads (0: default)")
    g.add_argument("--device", default=d.device, help="cpu or cuda[:i]")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def config_from_args(a: argparse.Namespace) -> TrainConfig:
    return TrainConfig(
        num_modes=a.modes, variance=a.variance, history=a.history,
        num_box_particles=a.box_particles, latent=a.latent, mlp_hidden=a.hidden,
        mlp_layers=a.mlp_layers, mp_steps=a.mp_steps, type_embedding=a.type_embedding,
        per_mode_types=not a.shared_type, wall_sampling=a.wall_sampling,
        box_position_feature=not a.no_box_position, epochs=a.epochs,
        batch_size=a.batch_size, lr=a.lr,
        lr_final=a.lr_final, weight_decay=a.weight_decay, grad_clip=a.grad_clip,
        noise_scale=a.noise, rollout_steps=a.rollout_steps, rollout_stride=a.rollout_stride,
        val_fraction=a.val_fraction, split_seed=a.split_seed,
        seed=a.seed, eval_every=a.eval_every, patience=a.patience,
        max_val_episodes=a.max_val_episodes, ridge=a.ridge, threads=a.threads,
        device=a.device,
    )


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit status (0 ok, 2 bad input)."""
    from gran_common.threads import apply_thread_policy
    apply_thread_policy()  # torch/BLAS/Taichi threads: $GRAN_THREADS, default 1
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    import os

    from gran_model.data import load_dataset
    from gran_model.training import train

    try:
        cfg = config_from_args(args)
        init_model = None
        if args.init is not None:
            from gran_model.model_io import ModelLoadError, load_model
            try:
                init_model = load_model(args.init, device=cfg.device)
            except ModelLoadError as exc:
                raise ValueError(f"--init {args.init}: {exc}") from exc
        episodes, info = load_dataset(args.data, limit=args.limit)
        rank = int(os.environ.get("RANK", "0"))
        if rank == 0:
            print(f"train: {len(episodes)} episodes from {args.data}", file=sys.stderr)
        result = train(episodes, cfg, args.out, resume=args.resume, dataset_info=info,
                       command_line=shlex.join(["train", *argv]),
                       progress=not args.no_progress, init_model=init_model)
    except (ValueError, FileNotFoundError, ImportError) as exc:
        print(f"train: error: {exc}", file=sys.stderr)
        return 2
    if rank != 0:
        return 0
    print(f"model {result.model_id} written to {args.out}: best epoch {result.best_epoch}, "
          f"validation rollout RMSE {1e3 * result.best_val_rollout_rmse:.4f} e-3 m "
          f"(subspace){', stopped early' if result.stopped_early else ''}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
