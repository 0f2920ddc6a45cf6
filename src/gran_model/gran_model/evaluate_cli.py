"""`ros2 run gran_model evaluate --model M --data DIR [--out OUT]`: evaluate a learned model.

One-step and full-rollout errors (all controlled frames) in subspace and full space, per
episode and aggregated, for the learned model and the baselines (constant velocity; linear
ridge model of the reduced dynamics). Writes OUT/evaluation.json, evaluation.md, rollout.png.

Episodes (--split, matched by episode id against the model's metadata): "heldout" (default,
every episode not used for fitting: the validation split plus episodes the model never
saw), "val" (the validation split used for early stopping), "unseen" (in neither split),
"train", or "all"; --match keeps ids matching a glob, --unseen-by drops the training
episodes of other models (to compare models on episodes none of them saw).
"""

from __future__ import annotations

import argparse
import fnmatch
import sys
from collections.abc import Sequence
from pathlib import Path


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="evaluate", description=__doc__.splitlines()[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--model", required=True, help="model directory")
    p.add_argument("--data", required=True, help="dataset directory (with manifest.json)")
    p.add_argument("--out", default=None, help="output directory (default MODEL/evaluation)")
    p.add_argument("--split", choices=("heldout", "val", "unseen", "train", "all"),
                   default="heldout", help="which episodes to evaluate (see above)")
    p.add_argument("--limit", type=int, default=None, help="evaluate at most N episodes")
    p.add_argument("--match", action="append", default=[], metavar="GLOB",
                   help="keep only episodes whose id matches one of these globs "
                        "(e.g. 'pl*' for the planner design, 'onpolicy-*')")
    p.add_argument("--unseen-by", action="append", default=[], metavar="MODEL",
                   help="also drop the training episodes of this model directory (compare "
                        "models on episodes none of them was trained on)")
    p.add_argument("--no-baselines", action="store_true", help="evaluate only the model")
    p.add_argument("--ridge", type=float, default=1e-6,
                   help="lambda of the linear baseline if it must be refitted")
    p.add_argument("--device", default="cpu", help="cpu or cuda[:i]")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit status (0 ok, 2 bad input)."""
    from gran_common.threads import apply_thread_policy
    apply_thread_policy()  # torch/BLAS/Taichi threads: $GRAN_THREADS, default 1
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    from gran_model.baselines import ConstantVelocity, LinearDynamics
    from gran_model.data import load_dataset, make_windows, reduce_episode
    from gran_model.evaluation import evaluate, write_report
    from gran_model.model_io import ModelLoadError, load_model

    try:
        model = load_model(args.model, device=args.device)
        episodes, info = load_dataset(args.data)
    except (ModelLoadError, ValueError, FileNotFoundError, ImportError) as exc:
        print(f"evaluate: error: {exc}", file=sys.stderr)
        return 2
    meta = model.metadata
    training = meta.get("training", {})
    same = meta.get("dataset", {}).get("manifest_sha256") == info["manifest_sha256"]
    by_id = {e.episode_id: e for e in episodes}
    train_ids = set(training.get("train_episodes", []))
    val_ids = set(training.get("val_episodes", [])) - train_ids
    keep = {"heldout": lambda i: i not in train_ids, "val": lambda i: i in val_ids,
            "unseen": lambda i: i not in train_ids and i not in val_ids,
            "train": lambda i: i in train_ids, "all": lambda i: True}[args.split]
    selection = [e for e in episodes if keep(e.episode_id)]
    note = f"split '{args.split}'"
    if args.match:
        selection = [e for e in selection
                     if any(fnmatch.fnmatchcase(e.episode_id, g) for g in args.match)]
        note += f", ids matching {' or '.join(args.match)}"
    for other in args.unseen_by:
        try:
            other_model = load_model(other)
        except ModelLoadError as exc:
            print(f"evaluate: error: --unseen-by {other}: {exc}", file=sys.stderr)
            return 2
        trained = set(other_model.metadata.get("training", {}).get("train_episodes", []))
        selection = [e for e in selection if e.episode_id not in trained]
        note += f", unseen by {Path(other).name} ({other_model.model_id})"
    note = (f"{note}: {len(selection)} of {len(episodes)} episodes"
            + ("" if same else " (manifest differs from the one trained on)"))
    if args.limit is not None:
        selection = selection[: args.limit]
    if not selection:
        print(f"evaluate: error: no episodes in split {args.split!r}", file=sys.stderr)
        return 2
    C, nb = model.history, model.config.num_box_particles
    try:
        ws = model.config.wall_sampling
        reduced = [reduce_episode(e, model.pca, nb, wall_sampling=ws) for e in selection]
    except ValueError as exc:
        print(f"evaluate: error: {exc}", file=sys.stderr)
        return 2
    predictors: dict[str, object] = {"gnn": model}
    linear_note = "not evaluated"
    if not args.no_baselines:
        predictors["constant_velocity"] = ConstantVelocity()
        lin_path = Path(args.model) / "linear_baseline.npz"
        if lin_path.is_file():
            predictors["linear"] = LinearDynamics.load(lin_path)
            linear_note = "fitted at training time on the training split"
        else:
            train_eps = [by_id[i] for i in training.get("train_episodes", []) if i in by_id]
            if train_eps:
                tw = make_windows([reduce_episode(e, model.pca, nb, wall_sampling=ws)
                                   for e in train_eps], C)
                predictors["linear"] = LinearDynamics.fit(tw, args.ridge)
                linear_note = f"refitted on {len(train_eps)} training episodes"
    results = evaluate(predictors, reduced, model.pca, C)
    out = Path(args.out) if args.out else Path(args.model) / "evaluation"
    paths = write_report(results, reduced, model.pca, out, extra={
        "model_id": model.model_id, "model_dir": str(Path(args.model).resolve()),
        "data_dir": info["directory"], "manifest_sha256": info["manifest_sha256"],
        "selection": note, "linear_baseline": linear_note,
    })
    agg = results["models"]["gnn"]["rollout"]["aggregate"]
    print(f"evaluated {len(reduced)} episodes ({note}); gnn rollout RMSE subspace "
          f"{1e3 * agg['subspace_rmse_mean']['mean']:.4f} e-3 m, full "
          f"{1e3 * agg['full_rmse_mean']['mean']:.4f} e-3 m; report {paths['markdown']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
