"""How far the first MPC plan gets toward each tuning target, on the model alone: from the
zero command with the default iteration cap and with 3x that, and from library starts
(gran_ddp.plan_starts). Prints per target the task cost and B-C, the distance of the plan's
predicted final shape (reconstructed from the subspace) to the target, in mm.

  python bench/plan_starts.py --model models/reference --targets runs/reproduce/targets/tuning \
      --json bench/results/plan_starts.json

Only tuning targets are accepted (by their recorded split), as for `tune`.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np


def b_minus_c_mm(model, system, target, X_final: np.ndarray) -> float:
    """RMSE [mm] between the target cloud and the reconstruction of the final state."""
    from gran_eval.metrics import rmse

    z, _ = system.layout.unstack(X_final)
    pred = np.asarray(model.pca.reconstruct(np.asarray(z[-1])))
    return rmse(pred, target.positions) * 1e3


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", required=True)
    p.add_argument("--targets", required=True, help="directory of tuning target .npz files")
    p.add_argument("--starts", type=int, default=3, help="library starts besides zero")
    p.add_argument("--json", default=None, help="write the rows here")
    args = p.parse_args(argv)

    from gran_common.threads import apply_thread_policy
    apply_thread_policy(1)
    from gran_ddp.planner import PlannerConfig, config_for_mode, plan
    from gran_ddp.targets import load_target
    from gran_model.model_io import load_model

    model = load_model(args.model)
    base = replace(config_for_mode(PlannerConfig(), "mpc"), plan_starts=0)
    variants = {"zero": base,
                "zero, 3x iterations": replace(base, max_iterations=3 * base.max_iterations),
                f"{args.starts} library starts": replace(base, plan_starts=args.starts)}
    rows = []
    for path in sorted(Path(args.targets).glob("*.npz")):
        target = load_target(path)
        if target.meta.get("split") != "tuning":
            print(f"plan_starts: {path} is not a tuning target", file=sys.stderr)
            return 2
        for name, cfg in variants.items():
            t0 = time.perf_counter()
            res, system, _ = plan(model, target, cfg)
            row = {"target": target.name, "variant": name, "cost": res.cost,
                   "iterations": res.iterations, "termination": res.termination,
                   "start": res.start, "B_C_mm": b_minus_c_mm(model, system, target, res.X[-1]),
                   "seconds": time.perf_counter() - t0}
            rows.append(row)
            print(f"{row['target']:20s} {name:22s} cost {row['cost']:9.3f}  B-C "
                  f"{row['B_C_mm']:6.2f} mm  start {row['start']:12s} {row['iterations']:3d} it "
                  f"({row['termination']})  {row['seconds']:.0f} s", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps({"model": args.model, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
