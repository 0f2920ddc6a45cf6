"""`ros2 run gran_eval evaluate BAG [BAG ...] [--target T] [--model M] [--out DIR]`.

Evaluates closed-loop bags (no ROS runtime needed; see gran_eval.evaluation): writes
DIR/metrics.json, DIR/report.md and the figures cost.png, box_x.png, shapes.png, errors.png.
With several bags (e.g. open-loop, feedback, MPC runs toward one target) each run goes to
DIR/<label>/ and DIR/comparison.md holds one table of all runs (an argument ending in .json is
an earlier run's metrics.json and only joins the table). Exit status 0 on success,
2 on bad input (the message says what is wrong).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from gran_common.bagio import BagError
from gran_eval.evaluation import (
    EvaluationError,
    compare_runs,
    evaluate_bag,
    load_basis,
    load_target,
    write_report,
)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="ros2 run gran_eval evaluate",
                                description="Metrics, report and figures of closed-loop bags.")
    p.add_argument("bags", nargs="+", metavar="BAG",
                   help="closed-loop bag directories (a metrics.json of an earlier evaluation "
                        "is taken as it is, for the comparison table)")
    p.add_argument("--target", default=None, metavar="T",
                   help="target shape: .npz (positions [n,2], optional mean, W), .json or .npy")
    p.add_argument("--model", default=None, metavar="M",
                   help="PCA basis: model directory (metadata.json), or .json / .npz with "
                        "mean and W (default: the target's own mean and W, if any)")
    p.add_argument("--out", default="eval_report", metavar="DIR", help="output directory")
    p.add_argument("--labels", nargs="+", default=None,
                   help="names of the runs (default: the bag directory names)")
    p.add_argument("--terminal-frame", type=int, default=None, metavar="K",
                   help="frame compared with the target (default: first plan's last frame)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    return p


def strip_ros_args(argv: list[str]) -> list[str]:
    """Drop `--ros-args ... [--]` blocks (as launch or ros2 run may add), without rclpy."""
    out, i = [], 0
    while i < len(argv):
        if argv[i] == "--ros-args":
            i += 1
            while i < len(argv) and argv[i] != "--":
                i += 1
        else:
            out.append(argv[i])
        i += 1
    return out


def main(argv: list[str] | None = None) -> int:
    from gran_common.threads import apply_thread_policy
    apply_thread_policy()  # torch/BLAS/Taichi threads: $GRAN_THREADS, default 1
    raw = strip_ros_args(list(sys.argv[1:] if argv is None else argv))
    parser = build_parser()
    args = parser.parse_args(raw)
    labels = args.labels or [Path(b).parent.name if Path(b).suffix == ".json" else Path(b).name
                             for b in args.bags]
    if len(labels) != len(args.bags) or len(set(labels)) != len(labels):
        parser.error(f"--labels needs {len(args.bags)} distinct names, got {labels}")
    try:
        target = load_target(args.target) if args.target else None
        basis = load_basis(args.model) if args.model else None
        out = Path(args.out)
        results = {}
        for bag, label in zip(args.bags, labels):
            if Path(bag).suffix == ".json":  # an earlier run's metrics.json: compare only
                try:
                    results[label] = json.loads(Path(bag).read_text())
                except (OSError, json.JSONDecodeError) as exc:
                    raise EvaluationError(f"{bag}: cannot be read as metrics JSON ({exc})") \
                        from exc
                continue
            res = evaluate_bag(bag, target, basis, args.terminal_frame)
            dest = out if len(args.bags) == 1 else out / label
            write_report(res, dest, title=f"Closed-loop run {label}",
                         figures=not args.no_figures)
            results[label] = res.metrics
            summary = {k: res.metrics[k].get("rmse") for k in ("A_D", "B_C")
                       if k in res.metrics}
            print(f"evaluate: {label}: {json.dumps(summary)} -> {dest}", flush=True)
        if len(results) > 1:
            (out / "comparison.md").write_text("# Comparison of runs\n\n"
                                               + compare_runs(results))
            print(f"evaluate: comparison -> {out / 'comparison.md'}")
    except (EvaluationError, BagError, FileNotFoundError, ValueError) as exc:
        print(f"evaluate: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
