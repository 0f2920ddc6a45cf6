"""`ros2 run gran_ddp tune`: planner weight sweeps on the tuning targets, in process.

  ros2 run gran_ddp tune --model models/reference --targets runs/reproduce/targets \\
      --grid control=0.1,0.03,0.01 --modes open_loop feedback mpc --out results/tuning

Every (setting, target, mode) is one closed loop of simulator, projection and planner core
(gran_ddp.inprocess_loop, no ROS), a task of the engine (--engine local: a pool of --workers
processes; --engine ray: a private Ray instance of --workers CPUs, or the cluster at
--address). OUT/tuning.json and OUT/tuning.md hold every run and the median / worst A-D per
setting and mode (gran_ddp.tuning). Each finished run is kept in OUT/runs/ as it ends, so the
same command after an interruption runs only the missing ones. Only targets whose recorded
split is "tuning" are accepted. Exit status 0 done, 1 the engine failed (a task whose worker
died too often, Ray not reachable), 2 bad input.
"""
from __future__ import annotations

import argparse
import sys


def build_parser() -> argparse.ArgumentParser:
    from gran_common.engine import add_engine_arguments
    from gran_ddp.tuning import MODES, WEIGHT_NAMES

    p = argparse.ArgumentParser(prog="tune", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", required=True, help="model directory")
    p.add_argument("--targets", required=True, nargs="+",
                   help="tuning target .npz files or directories (a suite root: its tuning/)")
    p.add_argument("--grid", nargs="*", default=[],
                   help=f"NAME=V1,V2,... overrides of CostWeights or of the PlannerConfig "
                        "fields mpc_control_weight, control_final, feedback_gain and "
                        "max_feedback (0: no bound), or the controller options "
                        "rti_pipeline (0/1) and rti_iterations (1, 2, ...) "
                        f"({', '.join(WEIGHT_NAMES)});"
                        " the sweep is their product (none: the defaults only)")
    p.add_argument("--modes", nargs="+", default=list(MODES), choices=MODES)
    p.add_argument("--out", required=True, help="directory for tuning.json and tuning.md")
    add_engine_arguments(p, workers_help="runs at the same time: local worker processes or "
                         "the CPUs of a private Ray instance (default 2)")
    p.set_defaults(workers=2)
    p.add_argument("--threads", type=int, default=1, help="torch / Taichi threads per worker")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from gran_common.engine import EngineError, engine_from_args
    from gran_common.threads import apply_thread_policy
    from gran_ddp.targets import TargetError
    from gran_ddp.tuning import parse_grid, run_sweep

    apply_thread_policy(args.threads)
    try:
        grid = parse_grid(args.grid)
        if args.workers < 1:
            raise ValueError(f"--workers {args.workers} must be >= 1")
        engine = engine_from_args(args)
        try:
            data = run_sweep(args.model, args.targets, grid, args.modes, args.out,
                             workers=args.workers, threads=args.threads, engine=engine)
        finally:
            engine.close()
    except (ValueError, TargetError) as err:
        print(f"tune: {err}", file=sys.stderr)
        return 2
    except EngineError as err:
        print(f"tune: {err}", file=sys.stderr)
        return 1
    print(f"tune: {len(data['runs'])} runs -> {args.out}/tuning.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
