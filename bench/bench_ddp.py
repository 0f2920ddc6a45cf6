"""Benchmark of the gran_ddp optimiser core on the stacked granular state.

Measures, on the CPU by default:

1. a full plan over a 90-step horizon from zero controls (iLQR to convergence or the cap);
2. one MPC re-plan one step later (shrinking horizon), warm-started with the shifted plan
   and its shifted Jacobians (``jacobians0``), ``--mpc-iterations`` iterations without the
   certifying backward pass (``exact_final_gains=False``): a real-time iteration;
3. one feedback tick of :class:`gran_ddp.execution.PlanExecutor` (mean over many calls).

Targets: plan <= 5 s, MPC re-plan <= 0.5 s, feedback tick < 1 ms.
The learned model is a stand-in of realistic size (GNN-like, 8 modes, C = 5, n = 108) unless
``--model DIR`` names a gran_model model directory (loaded with
``gran_model.model_io.load_model``, imported only then).

Usage::

    PYTHONPATH=src/gran_common:src/gran_model:src/gran_ddp python bench/bench_ddp.py \
        [--model DIR] [--standin gnn|mlp] [--threads 2] [--json out.json]
"""

from __future__ import annotations

import os

# Single-threaded BLAS unless the caller says otherwise (must precede the numpy import): the
# 109 x 109 products of the backward pass ran 17x faster (0.28 s vs 4.9 s for 4 passes) on
# one thread than on two busy ones.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from gran_ddp.costs import CostWeights, build_cost  # noqa: E402
from gran_ddp.execution import PlanExecutor  # noqa: E402
from gran_ddp.granular_system import GranularSystem  # noqa: E402
from gran_ddp.ilqr import ILQROptions, shift_jacobians, shift_plan, solve  # noqa: E402
from gran_ddp.standin_models import GNNStandIn, MLPStandIn  # noqa: E402


def _model(args: argparse.Namespace):
    if args.model:
        from gran_model.model_io import load_model  # lazy: only with a real model dir

        return load_model(args.model, device=args.device)
    if args.standin == "gnn":
        return GNNStandIn(num_modes=8, history=5, latent=args.latent, hidden=args.latent,
                          mp_steps=args.mp_steps, dtype=torch.float32, **PLAUSIBLE
                          ).to(args.device)
    return MLPStandIn(num_modes=8, history=5, hidden=256, layers=3, dtype=torch.float32,
                      **PLAUSIBLE).to(args.device)


# Stand-in dynamics: small learned-looking accelerations, settling, and the pseudo-force of
# the box acceleration on the sand (the untrained network alone drifts metres per second).
PLAUSIBLE = {"accel_scale": 0.5, "damping": 3.0, "inertia": 0.3}


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--model", default=None, help="gran_model model directory (optional)")
    p.add_argument("--standin", choices=("gnn", "mlp"), default="gnn")
    p.add_argument("--latent", type=int, default=64,
                   help="stand-in GNN latent and MLP width (gran_model GNSConfig default 64)")
    p.add_argument("--mp-steps", type=int, default=3,
                   help="stand-in GNN message passing (gran_model GNSConfig default 3)")
    p.add_argument("--horizon", type=int, default=90)
    p.add_argument("--max-iterations", type=int, default=50)
    p.add_argument("--mpc-iterations", type=int, default=1)
    p.add_argument("--line-search-batch", type=int, default=4,
                   help="step sizes rolled out together in one batched rollout")
    p.add_argument("--jacobian-method", choices=("auto", "vmap", "loop"), default="loop")
    p.add_argument("--u-max", type=float, default=20.0, help="[m/s^2] control bound")
    p.add_argument("--threads", type=int, default=1,
                   help="torch threads (1 is fastest for these small ops on a busy 2-core CPU)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--json", default=None, help="write the numbers to this file")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)

    model = _model(args)
    sys = GranularSystem(model, device=args.device, jacobian_method=args.jacobian_method)
    L = sys.layout
    N = args.horizon
    rng = np.random.default_rng(0)
    z = np.repeat(0.02 * rng.standard_normal((1, L.num_modes, 2)), L.num_frames, axis=0)
    box = np.tile([0.5, 0.0], (L.num_frames, 1))
    x0 = L.stack(z, box)  # at rest
    t = np.arange(N) * sys.dt
    U_probe = (8.0 * np.sin(2 * np.pi * 2.0 * t) * np.exp(-t))[:, None]  # [m/s^2]
    X_goal = sys.rollout(x0, U_probe)[-1]  # a reachable target shape
    weights = CostWeights(particle_terminal=1e4, control=1e-4, control_change=1e-4,
                          box_velocity_terminal=1.0, workspace_weight=1e3)
    cost, w_change = build_cost(L, weights, X_goal, sys.dt, x0=x0)
    base = ILQROptions(max_iterations=args.max_iterations, u_lower=-args.u_max,
                       u_upper=args.u_max, control_change_weight=w_change, rel_cost_tol=1e-6,
                       line_search_batch=args.line_search_batch)

    out: dict = {"device": args.device, "threads": args.threads, "n": L.n, "horizon": N,
                 "model": args.model or f"standin-{args.standin}"}
    # warm-up (torch first-call overheads)
    sys.jacobians(np.repeat(x0[None], 4, 0), np.zeros((4, 1)))

    t0 = time.perf_counter()
    plan = solve(sys, cost, x0, np.zeros((N, 1)), base)
    out["plan_s"] = time.perf_counter() - t0
    out["plan_iterations"] = plan.iterations
    out["plan_termination"] = plan.termination
    out["plan_cost"] = [float(plan.cost_history[0]), float(plan.cost)]
    out["plan_timings"] = {k: round(v, 4) for k, v in plan.timings.items()}
    out["plan_alphas"] = plan.alpha_history.tolist()
    out["plan_regularisers"] = plan.regulariser_history.tolist()

    # MPC: one step later, measured state slightly off the nominal, shrinking horizon.
    x1 = plan.X[1] + 1e-4 * rng.standard_normal(L.n)
    U_warm = shift_plan(plan.U, 1)[: N - 1]
    mpc_opts = ILQROptions(max_iterations=args.mpc_iterations, u_lower=-args.u_max,
                           u_upper=args.u_max, control_change_weight=w_change,
                           u_prev=plan.U[0], rel_cost_tol=1e-6, exact_final_gains=False,
                           line_search_batch=args.line_search_batch)
    t0 = time.perf_counter()
    A1, B1 = shift_jacobians(plan.A, plan.B, 1)
    replan = solve(sys, cost, x1, U_warm, mpc_opts, jacobians0=(A1[: N - 1], B1[: N - 1]))
    out["mpc_replan_s"] = time.perf_counter() - t0
    out["mpc_iterations"] = replan.iterations
    out["mpc_termination"] = replan.termination
    out["mpc_cost"] = [float(replan.cost_history[0]), float(replan.cost)]
    out["mpc_timings"] = {k: round(v, 4) for k, v in replan.timings.items()}

    ex = PlanExecutor("feedback", u_lower=-args.u_max, u_upper=args.u_max, layout=L, dt=sys.dt)
    ex.set_plan(plan, start_step=L.history)
    reps = 2000
    Xm = plan.X + 1e-4 * rng.standard_normal(plan.X.shape)
    t0 = time.perf_counter()
    for r in range(reps):
        i = r % N
        ex.command(L.history + i, Xm[i])
    out["feedback_tick_ms"] = 1e3 * (time.perf_counter() - t0) / reps

    # Per-call costs of the pieces (for the reader of the numbers).
    t0 = time.perf_counter()
    sys.jacobians(plan.X[:-1], plan.U)
    out["jacobians_horizon_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(20):
        sys.f(x0, np.zeros(1))
    out["model_step_ms"] = 1e3 * (time.perf_counter() - t0) / 20
    Xb = np.repeat(x0[None], args.line_search_batch, 0)
    Ub = np.zeros((args.line_search_batch, 1))
    t0 = time.perf_counter()
    for _ in range(20):
        sys.f_batch(Xb, Ub)
    out["model_step_batch_ms"] = 1e3 * (time.perf_counter() - t0) / 20

    targets = {"plan_s": 5.0, "mpc_replan_s": 0.5, "feedback_tick_ms": 1.0}
    for key, limit in targets.items():
        status = "ok" if out[key] <= limit else "OVER"
        print(f"{key:18s} {out[key]:9.4f}  (target <= {limit}) {status}")
    print(f"plan: {plan.iterations} iterations, termination {plan.termination}, "
          f"cost {plan.cost_history[0]:.4g} -> {plan.cost:.4g}, timings {out['plan_timings']}")
    print(f"plan alphas {out['plan_alphas']}")
    print(f"plan regularisers {out['plan_regularisers']}")
    print(f"mpc:  {replan.iterations} iterations, termination {replan.termination}, "
          f"cost {replan.cost_history[0]:.4g} -> {replan.cost:.4g}, "
          f"timings {out['mpc_timings']}")
    print(f"jacobians over the horizon {out['jacobians_horizon_s']:.3f} s, "
          f"one model step {out['model_step_ms']:.2f} ms "
          f"({out['model_step_batch_ms']:.2f} ms for {args.line_search_batch} states)")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=2)
    return out


if __name__ == "__main__":
    main()
