"""How much a warm-started solve lowers an MPC tick's cost, per resolve (diagnosis).

Runs one in-process MPC closed loop (gran_ddp.inprocess_loop) with resolves every R steps
(ClosedLoopController ``rti_resolve_every``) and, at every tick that weighs a solve, also
computes the same tick without it on a copy of the RTI state. Prints per resolve step the
tick's own best cost, the cost of what the tick kept, their relative decrease and the
candidate kept ("extra=0": the solve). The loop itself is unchanged (the copy is thrown
away), so its A-D is the tuning sweep's.

Usage:
  python bench/mpc_resolve_margin.py --model models/reference \\
      --target runs/reproduce/targets/tuning/tune_push_pos.npz [--every 10] [--json F]
"""
from __future__ import annotations

import argparse
import copy
import json
from pathlib import Path


def main(argv: list[str] | None = None) -> dict:
    """Run the diagnosis (``argv``: the command line); returns what --json writes."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", required=True)
    ap.add_argument("--target", required=True, help="target .npz (with its simulator config)")
    ap.add_argument("--every", type=int, default=10, help="rti_resolve_every R (>= 1)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    if args.every < 1:
        raise SystemExit(f"--every must be >= 1, got {args.every}")

    from gran_common.threads import apply_thread_policy
    apply_thread_policy(1)
    import gran_ddp.rti as rti
    from gran_ddp.inprocess_loop import run_closed_loop
    from gran_ddp.planner import PlannerConfig
    from gran_model.model_io import load_model

    model = load_model(args.model)
    original = rti.RealTimeIteration.tick
    rows: list[dict] = []

    def tick(self, step, x, u_prev=0.0, extra=None):  # noqa: ANN001, ANN202
        if extra is None:
            return original(self, step, x, u_prev)
        own = original(copy.deepcopy(self), step, x, u_prev)  # the tick without the solve
        res = original(self, step, x, u_prev, extra)
        rows.append({"step": int(step), "tick_cost": float(own.cost),
                     "kept_cost": float(res.cost),
                     "decrease": 1.0 - float(res.cost) / float(own.cost),
                     "kept": self.last_candidate})
        return res

    rti.RealTimeIteration.tick = tick
    try:
        result = run_closed_loop(model, args.target, PlannerConfig(), mode="mpc",
                                 controller={"rti_resolve_every": args.every})
    finally:
        rti.RealTimeIteration.tick = original
    print(" step   tick cost   kept cost  decrease  kept")
    for r in rows:
        print(f"{r['step']:5d} {r['tick_cost']:11.3f} {r['kept_cost']:11.3f} "
              f"{100 * r['decrease']:8.1f} %  {r['kept']}")
    out = {"closed_loop": result.summary(), "every": args.every, "resolves": rows}
    print(json.dumps(out["closed_loop"]))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1) + "\n")
    return out


if __name__ == "__main__":
    main()
