"""`ros2 run gran_ddp onpolicy`: on-policy aggregation rounds on the tuning targets.

  ros2 run gran_ddp onpolicy --model models/reference --data data/augmented \\
      --targets targets/suite/tuning --rounds 3 --out runs/onpolicy [--engine ray] \\
      [--fine-tune-epochs 10 | --retrain] [--modes open_loop feedback]

Per round: plan on every tuning target with the current model (planner core, no ROS),
execute each plan in the simulator (open loop and with the plan's feedback gains; each
execution a task of the --engine), add the executions to OUT/data (a manifest listing the
base episodes and the on-policy ones; the base is not rewritten), fine-tune the model into
OUT/models/rKK; OUT/rounds.json and OUT/rounds.md report per round the model's rollout error
on the planner's own executed trajectories and A-D on the tuning targets (mm). Evaluation
targets are refused (a target's recorded split must be "tuning"). Run it again with the same
arguments to resume a killed run (gran_ddp.onpolicy). Exit status 0 done, 2 bad input.
"""
from __future__ import annotations

import argparse
import json
import shlex
import sys


def build_parser() -> argparse.ArgumentParser:
    from gran_common.engine import add_engine_arguments
    from gran_ddp.onpolicy import MODES, OnPolicyConfig

    d = OnPolicyConfig()
    p = argparse.ArgumentParser(prog="onpolicy", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", required=True, help="initial model directory")
    p.add_argument("--data", required=True, help="base dataset directory (manifest.json)")
    p.add_argument("--targets", required=True, nargs="+",
                   help="tuning target .npz files or directories (a suite root: its tuning/)")
    p.add_argument("--rounds", type=int, default=d.rounds,
                   help="fine-tuning rounds R (R + 1 plan/execute rows)")
    p.add_argument("--out", required=True, help="run directory (created / resumed)")
    p.add_argument("--modes", nargs="+", default=list(d.modes), choices=MODES,
                   help="executions of each plan")
    p.add_argument("--fine-tune-epochs", type=int, default=d.fine_tune_epochs,
                   help="epochs per round (of the retraining with --retrain)")
    p.add_argument("--retrain", action="store_true",
                   help="train from scratch each round (the initial model's configuration)")
    p.add_argument("--lr", type=float, default=None,
                   help="fine-tuning learning rate (default: the model's lr / 10)")
    p.add_argument("--max-iterations", type=int, default=d.max_iterations,
                   help="planner iteration cap")
    p.add_argument("--u-max", type=float, default=d.u_max, help="|u| bound [m/s^2]")
    p.add_argument("--seed", type=int, default=d.seed, help="training seed of round 0")
    p.add_argument("--threads", type=int, default=d.threads, help="torch / Taichi threads")
    add_engine_arguments(p, "execution worker processes / Ray CPUs")
    return p


def main(argv: list[str] | None = None) -> int:
    from gran_common.threads import apply_thread_policy
    apply_thread_policy()  # torch/BLAS/Taichi threads: $GRAN_THREADS, default 1
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)

    from gran_common.engine import EngineError, engine_from_args
    from gran_ddp.onpolicy import OnPolicyConfig, OnPolicyError, run_onpolicy
    from gran_ddp.targets import TargetError
    from gran_model.model_io import ModelLoadError

    try:
        ocfg = OnPolicyConfig(rounds=args.rounds, modes=tuple(args.modes),
                              fine_tune_epochs=args.fine_tune_epochs, retrain=args.retrain,
                              lr=args.lr, max_iterations=args.max_iterations,
                              u_max=args.u_max, seed=args.seed, threads=args.threads)
        engine = engine_from_args(args)
    except (OnPolicyError, ValueError, EngineError) as err:
        print(f"onpolicy: {err}", file=sys.stderr)
        return 2
    try:
        rows = run_onpolicy(args.model, args.data, args.targets, args.out, ocfg,
                            engine=engine, command=shlex.join(["onpolicy", *argv]),
                            log=lambda m: print(m, file=sys.stderr, flush=True))
    except (OnPolicyError, TargetError, ModelLoadError, FileNotFoundError) as err:
        print(f"onpolicy: {err}", file=sys.stderr)
        return 2
    finally:
        engine.close()
    print(json.dumps({"out": args.out, "rounds": [
        {"round": r["round"], "model_id": r["model_id"], **{
            m: {"A_D_median_mm": round(s["A_D_median_mm"], 3),
                "rollout_full_mean_mm": round(s["rollout_full_mean_mm"], 3)}
            for m, s in r["summary"].items()}} for r in rows]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
