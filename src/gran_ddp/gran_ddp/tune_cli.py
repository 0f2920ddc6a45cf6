"""`ros2 run gran_ddp tune`: planner weight sweeps on the tuning targets, in process.

  ros2 run gran_ddp tune --model models/reference --targets runs/reproduce/targets \\
      --grid control=0.1,0.03,0.01 --modes open_loop feedback mpc --out results/tuning

Every (setting, target, mode) is one closed loop of simulator, projection and planner core
(gran_ddp.inprocess_loop, no ROS) in a pool of --workers processes; OUT/tuning.json and
OUT/tuning.md hold every run and the median / worst A-D per setting and mode
(gran_ddp.tuning). Only targets whose recorded split is "tuning" are accepted. Exit status 0
done, 2 bad input.
"""
from __future__ import annotations

import argparse
import sys


def build_parser() -> argparse.ArgumentParser:
    from gran_ddp.tuning import MODES, WEIGHT_NAMES

    p = argparse.ArgumentParser(prog="tune", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", required=True, help="model directory")
    p.add_argument("--targets", required=True, nargs="+",
                   help="tuning target .npz files or directories (a suite root: its tuning/)")
    p.add_argument("--grid", nargs="*", default=[],
                   help=f"NAME=V1,V2,... overrides of CostWeights or of the PlannerConfig "
                        "fields mpc_control_weight, control_final, feedback_gain and "
                        "max_feedback (0: no bound), or the controller flag rti_pipeline (0/1) "
                        f"({', '.join(WEIGHT_NAMES)});"
                        " the sweep is their product (none: the defaults only)")
    p.add_argument("--modes", nargs="+", default=list(MODES), choices=MODES)
    p.add_argument("--out", required=True, help="directory for tuning.json and tuning.md")
    p.add_argument("--workers", type=int, default=2, help="worker processes")
    p.add_argument("--threads", type=int, default=1, help="torch / Taichi threads per worker")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from gran_common.threads import apply_thread_policy
    from gran_ddp.targets import TargetError
    from gran_ddp.tuning import parse_grid, run_sweep

    apply_thread_policy(args.threads)
    try:
        grid = parse_grid(args.grid)
        data = run_sweep(args.model, args.targets, grid, args.modes, args.out,
                         workers=args.workers, threads=args.threads)
    except (ValueError, TargetError) as err:
        print(f"tune: {err}", file=sys.stderr)
        return 2
    print(f"tune: {len(data['runs'])} runs -> {args.out}/tuning.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
