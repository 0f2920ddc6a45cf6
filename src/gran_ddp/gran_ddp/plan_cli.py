"""`ros2 run gran_ddp plan --model M --target T --out PLAN`: plan offline, write and plot.

Writes PLAN/plan.npz, PLAN/plan.json, PLAN/cost.png and PLAN/box_x.png (paper Fig. 4 a, b),
and prints the terminal reconstructed RMSE against the reconstructed target (B vs C).
"""
from __future__ import annotations

import argparse
import json
import sys
import time


def main(argv: list[str] | None = None) -> int:
    from gran_common.threads import apply_thread_policy
    apply_thread_policy()  # torch/BLAS/Taichi threads: $GRAN_THREADS, default 1
    parser = argparse.ArgumentParser(prog="plan", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", required=True, help="model directory")
    parser.add_argument("--target", required=True, help="preset name or target .npz")
    parser.add_argument("--out", required=True, help="plan directory to write")
    parser.add_argument("--horizon", type=int, default=90)
    parser.add_argument("--max-iterations", type=int, default=20)
    parser.add_argument("--u-max", type=float, default=8.0, help="|u| bound [m/s^2]")
    parser.add_argument("--terminal-weight", type=float, default=None,
                        help="Q on the newest-frame reduced coordinates [1/m^2]")
    parser.add_argument("--control-weight", type=float, default=None, help="R [s^4/m^2]")
    parser.add_argument("--control-change-weight", type=float, default=None,
                        help="penalty on (u_k - u_{k-1})^2 [s^4/m^2]")
    parser.add_argument("--plan-starts", type=int, default=0,
                        help="library starts besides the zero command (gran_ddp.plan_starts)")
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    args = parser.parse_args(argv)

    import numpy as np

    from gran_ddp.plan_io import plot_plan, save_plan
    from gran_ddp.planner import PlannerConfig, plan, with_overrides
    from gran_ddp.targets import TargetError, load_target
    from gran_model.model_io import ModelLoadError, load_model

    try:
        model = load_model(args.model, device=args.device)
        target = load_target(args.target)
        target.check(model.pca.num_particles)
    except (ModelLoadError, TargetError) as err:
        print(f"plan: {err}", file=sys.stderr)
        return 2
    try:
        cfg = PlannerConfig(horizon=args.horizon, max_iterations=args.max_iterations,
                            u_max=args.u_max, plan_starts=args.plan_starts)
    except ValueError as err:
        print(f"plan: {err}", file=sys.stderr)
        return 2
    over = {k: v for k, v in (("particle_terminal", args.terminal_weight),
                              ("control", args.control_weight),
                              ("control_change", args.control_change_weight)) if v is not None}
    cfg = with_overrides(cfg, **over) if over else cfg

    def progress(it: int, cost: float, mu: float, alpha: float) -> None:
        print(f"  iteration {it:3d}  cost {cost:.6g}  mu {mu:.2g}  alpha {alpha:.3g}",
              flush=True)

    t0 = time.perf_counter()
    result, system, X_goal = plan(model, target, cfg, callback=progress)
    wall = time.perf_counter() - t0
    L = system.layout
    z_final = L.unstack(result.X[-1])[0][-1]
    z_goal = L.unstack(X_goal)[0][-1]
    rec_c = model.pca.reconstruct(z_final)
    rec_b = model.pca.reconstruct(z_goal)
    rmse_bc = float(np.sqrt(np.mean(np.sum((rec_b - rec_c) ** 2, axis=-1))))
    box_x = L.box_position(result.X)[:, 0]  # exact read-outs (gran_model.stacked_state)
    final_speed = float(abs(L.box_velocity(result.X[-1], system.dt)[0]))
    info = {"target": target.name, "model_id": model.model_id, "wall_time_s": wall,
            "rmse_reconstructed_B_vs_C": rmse_bc, "final_box_speed": final_speed,
            "box_x_range": [float(box_x.min()), float(box_x.max())],
            "command": "plan " + " ".join(argv or sys.argv[1:])}
    save_plan(args.out, result, L, model.history, X_goal, info)
    plot_plan(args.out, result, L, system.dt, title=target.name)
    print(json.dumps({"out": args.out, "iterations": result.iterations,
                      "initial_cost": float(result.cost_history[0]),
                      "final_cost": result.cost, "termination": result.termination,
                      "start": result.start,
                      "wall_time_s": round(wall, 3), "rmse_B_vs_C": rmse_bc,
                      "final_box_speed": final_speed, "box_x_range": info["box_x_range"]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
