"""Benchmark of the planner: the baseline implementation and the fast one side by side.

One run measures, on the same machine and in the same process (CPU; no GPU is assumed):

1. a full iLQR plan, 90 steps, ``--max-iterations`` (10) line searches, from zero controls:
   ``baseline`` = the reference model path (``GranularSystem(fast=False)``: predict_reduced,
   per-step line-search rollouts, a Jacobian evaluation every iteration) against ``new`` =
   the fused model path (gran_model.gnn_fast: one call per rollout, vectorised trial costs)
   with lazy re-linearisation (``--relinearise-every``, Broyden updates in between);
2. one MPC step: ``baseline`` = a warm-started 1-iteration re-plan with shifted Jacobians
   (``solve(..., jacobians0=...)``, the former MPC re-plan) against ``new`` = one real-time
   iteration (gran_ddp.rti) tick; the mean over ``--mpc-steps`` consecutive steps;
3. the same new plan while a CPU-bound co-process that this script starts itself runs
   (``--coprocess N`` busy processes), and the slowdown against the run without it;
4. with ``--closed-loop`` (and gran_sim importable): a closed-loop episode, the simulator
   in this process driven by ClosedLoopController in MPC mode (one RTI tick per step): the
   episode's wall time against the time of its own simulator steps (target ratio <= 2; the
   replay of the same commands on the simulator alone is printed beside).

Targets (issue 10): plan <= 1 s, MPC step <= 50 ms, slowdown under load <= 3x, closed-loop
episode <= 2x the simulator's. ``--json`` writes every number; ``--markdown`` appends table
rows for the README (bench/bench_table.py splices them).

Usage::

    PYTHONPATH=src/gran_common:src/gran_model:src/gran_ddp:src/gran_sim python \\
        bench/bench_ddp.py --model models/reference [--closed-loop] [--json out.json]
"""

from __future__ import annotations

import os

# Thread policy before numpy is imported (gran_common.threads; --threads overrides torch).
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, os.environ.get("GRAN_THREADS", "1"))
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from dataclasses import replace  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from gran_common.threads import apply_thread_policy  # noqa: E402
from gran_ddp.costs import CostWeights, build_cost  # noqa: E402
from gran_ddp.execution import PlanExecutor  # noqa: E402
from gran_ddp.granular_system import GranularSystem  # noqa: E402
from gran_ddp.ilqr import ILQROptions, shift_jacobians, shift_plan, solve  # noqa: E402
from gran_ddp.rti import RealTimeIteration  # noqa: E402
from gran_ddp.standin_models import GNNStandIn, MLPStandIn  # noqa: E402

# Stand-in dynamics: small learned-looking accelerations, settling, and the pseudo-force of
# the box acceleration on the sand (the untrained network alone drifts metres per second).
PLAUSIBLE = {"accel_scale": 0.5, "damping": 3.0, "inertia": 0.3}
BUSY = "import time\nt = time.time()\nwhile time.time() - t < {s}:\n    sum(range(1000))\n"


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


def _problem(system: GranularSystem, N: int, u_max: float):
    L = system.layout
    rng = np.random.default_rng(0)
    z = np.repeat(0.02 * rng.standard_normal((1, L.num_modes, 2)), L.num_frames, axis=0)
    box = np.tile([0.5, 0.0], (L.num_frames, 1))
    x0 = L.stack(z, box)  # at rest
    t = np.arange(N) * system.dt
    U_probe = (8.0 * np.sin(2 * np.pi * 2.0 * t) * np.exp(-t))[:, None]  # [m/s^2]
    X_goal = system.rollout(x0, U_probe)[-1]  # a reachable target shape
    weights = CostWeights(particle_terminal=1e4, control=1e-4, control_change=1e-4,
                          box_velocity_terminal=1.0, workspace_weight=1e3)
    cost, w_change = build_cost(L, weights, X_goal, system.dt, x0=x0)
    return x0, cost, w_change, weights, X_goal


def _options(args, w_change: float, **kw) -> ILQROptions:
    kw.setdefault("max_iterations", args.max_iterations)
    return ILQROptions(u_lower=-args.u_max, u_upper=args.u_max, control_change_weight=w_change,
                       rel_cost_tol=1e-6, line_search_batch=args.line_search_batch, **kw)


def _plan(system, cost, x0, N, opts) -> tuple[float, object]:
    t0 = time.perf_counter()
    res = solve(system, cost, x0, np.zeros((N, 1)), opts)
    return time.perf_counter() - t0, res


class _ModelWork:
    """Counts the model work of the calls made on ``system`` while active (a context
    manager wrapping its instance methods): ``steps`` = transitions evaluated (rollouts,
    line-search trajectories x their steps, single steps), ``jacobian_steps`` = steps whose
    Jacobians were evaluated. Nested calls (a rollout stepping with ``f``) count once."""

    def __init__(self, system: GranularSystem) -> None:
        self.system, self.steps, self.jacobian_steps, self._depth = system, 0, 0, 0

    def _wrap(self, name: str, count) -> None:  # noqa: ANN001 - count(*args) -> (steps, jac)
        fn = getattr(self.system, name)

        def wrapped(*args, **kw):  # noqa: ANN002, ANN003, ANN202
            if self._depth == 0:
                steps, jac = count(*args)
                self.steps += steps
                self.jacobian_steps += jac
            self._depth += 1
            try:
                return fn(*args, **kw)
            finally:
                self._depth -= 1

        setattr(self.system, name, wrapped)

    def __enter__(self) -> _ModelWork:
        self._wrap("rollout_policy", lambda Xb, Ub, k, K, alphas, *a: (
            len(np.atleast_1d(alphas)) * np.asarray(Ub).shape[0], 0))
        self._wrap("rollout", lambda x0, U, *a: (np.asarray(U).shape[0], 0))
        self._wrap("f_batch", lambda X, U, *a: (np.asarray(X).shape[0], 0))
        self._wrap("f", lambda x, u, *a: (1, 0))
        self._wrap("jacobians", lambda X, U, *a: (0, np.asarray(X).shape[0]))
        return self

    def __exit__(self, *exc: object) -> None:
        for name in ("rollout_policy", "rollout", "f_batch", "f", "jacobians"):
            self.system.__dict__.pop(name, None)


def _mpc_baseline(system, cost, plan, x0, args, w_change, steps: int, rng) -> list[float]:
    """Former MPC re-plan: warm start + shifted Jacobians + 1 iteration, each step."""
    times, res = [], plan
    x = plan.X[1]
    for s in range(1, steps + 1):
        N = plan.horizon - s
        xm = x + 1e-4 * rng.standard_normal(x.shape)
        opts = ILQROptions(max_iterations=1, u_lower=-args.u_max, u_upper=args.u_max,
                           control_change_weight=w_change, u_prev=res.U[0], rel_cost_tol=1e-6,
                           exact_final_gains=False, line_search_batch=args.line_search_batch)
        t0 = time.perf_counter()
        A1, B1 = shift_jacobians(res.A, res.B, 1)
        res = solve(system, cost, xm, shift_plan(res.U, 1)[:N], opts,
                    jacobians0=(A1[:N], B1[:N]))
        times.append(time.perf_counter() - t0)
        x = res.X[1]
    return times


def _mpc_rti(system, cost, w_change, plan, args, steps: int, rng, parts: dict) -> list[float]:
    rti = RealTimeIteration(system, lambda x0, N, s: (cost, w_change),
                            ILQROptions(u_lower=-args.u_max, u_upper=args.u_max))
    rti.reset(plan, 0)
    times, x, u_prev = [], plan.X[1], plan.U[0]
    for s in range(1, steps + 1):
        xm = x + 1e-4 * rng.standard_normal(x.shape)
        t0 = time.perf_counter()
        res = rti.tick(s, xm, u_prev)
        times.append(time.perf_counter() - t0)
        for key, v in rti.last_timings.items():
            parts[key] = parts.get(key, 0.0) + v / steps
        x, u_prev = res.X[1], res.U[0]
    return times


def _coprocess_plan(system, cost, x0, N, opts, count: int, seconds: float) -> float:
    procs = [subprocess.Popen([sys.executable, "-c", BUSY.format(s=seconds)])
             for _ in range(count)]
    try:
        time.sleep(0.5)  # let them reach full speed
        dt, _ = _plan(system, cost, x0, N, opts)
    finally:
        for p in procs:
            p.kill()
            p.wait()
    return dt


def _closed_loop(model, args) -> dict:
    """Closed-loop MPC episodes in this process against the simulator's own steps: the
    baseline RTI (each tick from the measured state, after it arrived) and the pipelined RTI
    (each tick prepared from the model's prediction on a worker thread while the simulator
    steps; gran_ddp.controller)."""
    try:
        from gran_sim.config import SimConfig
        from gran_sim.solver import Simulator
    except ImportError as exc:
        return {"closed_loop_error": str(exc)}
    from concurrent.futures import ThreadPoolExecutor

    from gran_ddp.controller import ClosedLoopController
    from gran_ddp.planner import PlannerConfig, plan
    from gran_ddp.targets import load_target
    from gran_model.stacked_state import box_coordinate

    target = load_target(args.target)
    cfg = PlannerConfig(horizon=args.horizon, max_iterations=args.max_iterations,
                        u_max=args.u_max)
    sim = Simulator(SimConfig(), arch="cpu")
    C = model.history
    dt = model.dt

    def observe(frame):
        z = model.pca.project(frame.positions)
        return z, box_coordinate(frame.box_pos, frame.box_vel, dt)

    sim.reset(0)
    frames = [sim.step(0.0) for _ in range(C + 1)]
    first = ClosedLoopController(model, cfg, mode="mpc")
    for j, fr in enumerate(frames):
        first.add_state(j, *observe(fr))
    res, _, _ = plan(model, target, cfg, x0=first.stacked(C))

    def episode(cfg=cfg, **options) -> dict:  # noqa: ANN001
        ctrl = ClosedLoopController(model, cfg, mode="mpc", **options)
        sim.reset(0)
        for j in range(C + 1):
            ctrl.add_state(j, *observe(sim.step(0.0)))
        ctrl.install(res, start_step=C, target=target)
        applied, waits = [], []
        in_sim = 0.0
        t0 = time.perf_counter()
        for step in range(C, C + res.horizon):
            tw = time.perf_counter()
            cmd = ctrl.command(step)
            waits.append(time.perf_counter() - tw)
            applied.append(float(cmd.u[0]))
            ts = time.perf_counter()
            frame = sim.step(float(cmd.u[0]))
            in_sim += time.perf_counter() - ts
            ctrl.add_state(step + 1, *observe(frame))
        loop_s = time.perf_counter() - t0
        ticks = [r.seconds for r in ctrl.replans]
        return {"s": loop_s, "sim_s": in_sim, "ratio": loop_s / in_sim,
                "tick_ms": 1e3 * statistics.mean(ticks) if ticks else 0.0,
                "command_ms": 1e3 * statistics.mean(waits), "applied": applied}

    base = episode(rti_pipeline=False)
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="rti_prepare") as pool:
        new = episode(rti_pipeline=True, prepare_pool=pool)
        # the same pipelined loop without the ticks' open-loop shift candidate (its cost)
        plain = episode(replace(cfg, mpc_open_loop_shift=False), rti_pipeline=True,
                        prepare_pool=pool)
    sim.reset(0)
    for _ in range(C + 1):
        sim.step(0.0)
    t0 = time.perf_counter()
    for u in new["applied"]:
        sim.step(u)
    sim_s = time.perf_counter() - t0
    # ratios within the same time window (the load of a shared machine drifts): each loop
    # against its own simulator steps; the replay of the same commands is printed beside
    return {"closed_loop_s": new["s"], "closed_loop_sim_s": new["sim_s"],
            "closed_loop_replay_sim_s": sim_s, "closed_loop_ratio": new["ratio"],
            "closed_loop_steps": len(new["applied"]),
            "closed_loop_tick_ms": new["tick_ms"],
            "closed_loop_command_ms": new["command_ms"],
            "closed_loop_s_baseline": base["s"], "closed_loop_sim_s_baseline": base["sim_s"],
            "closed_loop_ratio_baseline": base["ratio"],
            "closed_loop_tick_ms_baseline": base["tick_ms"],
            "closed_loop_command_ms_baseline": base["command_ms"],
            "closed_loop_max_command_change": float(np.max(np.abs(
                np.subtract(new["applied"], base["applied"])))),
            "closed_loop_target": args.target,
            "closed_loop_s_no_shift": plain["s"], "closed_loop_sim_s_no_shift": plain["sim_s"],
            "closed_loop_ratio_no_shift": plain["ratio"],
            "closed_loop_tick_ms_no_shift": plain["tick_ms"]}


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--model", default=None, help="gran_model model directory (optional)")
    p.add_argument("--standin", choices=("gnn", "mlp"), default="gnn")
    p.add_argument("--latent", type=int, default=64)
    p.add_argument("--mp-steps", type=int, default=3)
    p.add_argument("--horizon", type=int, default=90)
    p.add_argument("--max-iterations", type=int, default=10)
    p.add_argument("--relinearise-every", type=int, default=3,
                   help="new plan: Jacobians every r-th accepted step (Broyden in between)")
    p.add_argument("--mpc-steps", type=int, default=10, help="consecutive MPC steps timed")
    p.add_argument("--line-search-batch", type=int, default=4)
    p.add_argument("--u-max", type=float, default=8.0, help="[m/s^2] control bound")
    p.add_argument("--coprocess", type=int, default=1,
                   help="CPU-bound co-processes for the loaded plan (0: skip)")
    p.add_argument("--closed-loop", action="store_true",
                   help="closed-loop MPC episode on gran_sim in this process")
    p.add_argument("--target", default="example1", help="target of the closed-loop episode")
    p.add_argument("--threads", type=int, default=None, help="torch/BLAS threads")
    p.add_argument("--device", default="cpu")
    p.add_argument("--json", default=None, help="write the numbers to this file")
    args = p.parse_args(argv)
    policy = apply_thread_policy(args.threads)

    model = _model(args)
    base = GranularSystem(model, device=args.device, jacobian_method="loop", fast=False)
    fast = GranularSystem(model, device=args.device)
    if fast.fast is None:
        print("the model has no fast path: 'new' = baseline system", file=sys.stderr)
    N = args.horizon
    x0, cost, w_change, _, _ = _problem(base, N, args.u_max)
    out: dict = {"device": args.device, "threads": policy.threads, "n": base.state_dim,
                 "horizon": N, "max_iterations": args.max_iterations,
                 "relinearise_every": args.relinearise_every,
                 "model": args.model or f"standin-{args.standin}",
                 "load_average": os.getloadavg()[0], "gpu": torch.cuda.is_available()}
    # warm-up (TorchScript profiling runs, allocator)
    for s in (base, fast):
        s.jacobians(np.repeat(x0[None], 4, 0), np.zeros((4, 1)))
        solve(s, cost, x0, np.zeros((N, 1)), _options(args, w_change, max_iterations=2))

    opts_new = _options(args, w_change, relinearise_every=args.relinearise_every)
    variants = {"baseline": (base, _options(args, w_change)),
                "fast_exact": (fast, _options(args, w_change)),
                "new": (fast, opts_new)}
    plans = {}
    for name, (system, opts) in variants.items():
        with _ModelWork(system) as work:
            dt, res = _plan(system, cost, x0, N, opts)
        plans[name] = res
        # model work of the plan (bench_table turns it into the plan's arithmetic floor)
        out[f"plan_model_steps_{name}"] = work.steps
        out[f"plan_jacobian_steps_{name}"] = work.jacobian_steps
        out[f"plan_s_{name}"] = dt
        out[f"plan_cost_{name}"] = float(res.cost)
        out[f"plan_jacobian_evaluations_{name}"] = res.jacobian_evaluations
        out[f"plan_timings_{name}"] = {k: round(v, 4) for k, v in res.timings.items()}
    out["plan_cost_initial"] = float(plans["baseline"].cost_history[0])
    out["plan_speedup"] = out["plan_s_baseline"] / out["plan_s_new"]

    rng = np.random.default_rng(1)
    steps = min(args.mpc_steps, N - 2)
    tb = _mpc_baseline(base, cost, plans["baseline"], x0, args, w_change, steps, rng)
    parts: dict[str, float] = {}
    tn = _mpc_rti(fast, cost, w_change, plans["new"], args, steps, rng, parts)
    out["mpc_tick_timings_new"] = {k: round(v, 4) for k, v in parts.items()}
    out["mpc_step_s_baseline"] = statistics.mean(tb)
    out["mpc_step_s_new"] = statistics.mean(tn)
    out["mpc_step_max_s_new"] = max(tn)
    out["mpc_speedup"] = out["mpc_step_s_baseline"] / out["mpc_step_s_new"]

    ex = PlanExecutor("feedback", u_lower=-args.u_max, u_upper=args.u_max, layout=base.layout,
                      dt=base.dt)
    ex.set_plan(plans["new"], start_step=base.layout.history)
    Xm = plans["new"].X + 1e-4 * rng.standard_normal(plans["new"].X.shape)
    t0 = time.perf_counter()
    for r in range(2000):
        ex.command(base.layout.history + r % N, Xm[r % N])
    out["feedback_tick_ms"] = 1e3 * (time.perf_counter() - t0) / 2000

    if args.coprocess > 0:
        idle, _ = _plan(fast, cost, x0, N, opts_new)
        loaded = _coprocess_plan(fast, cost, x0, N, opts_new, args.coprocess,
                                 seconds=max(30.0, 10 * idle))
        out.update({"coprocess": args.coprocess, "plan_s_new_without_coprocess": idle,
                    "plan_s_new_with_coprocess": loaded, "coprocess_slowdown": loaded / idle})
    if args.closed_loop:
        out.update(_closed_loop(model, args))
    out["load_average_end"] = os.getloadavg()[0]

    print(f"planner benchmark, model {out['model']}, n = {out['n']}, N = {N}, "
          f"threads {policy.threads}, load average {out['load_average']:.2f} -> "
          f"{out['load_average_end']:.2f}, GPU: "
          f"{'available' if out['gpu'] else 'none available (CPU only)'}")
    print(f"{'':34s} {'baseline':>10s} {'new':>10s} {'ratio':>7s}  target")
    print(f"{'plan, 10 iterations [s]':34s} {out['plan_s_baseline']:10.3f} "
          f"{out['plan_s_new']:10.3f} {out['plan_speedup']:7.1f}x  <= 1 s "
          f"({'met' if out['plan_s_new'] <= 1.0 else 'NOT met'})")
    print(f"{'  final cost':34s} {out['plan_cost_baseline']:10.4g} "
          f"{out['plan_cost_new']:10.4g}  (from {out['plan_cost_initial']:.4g})")
    print(f"{'  Jacobian evaluations':34s} {out['plan_jacobian_evaluations_baseline']:10d} "
          f"{out['plan_jacobian_evaluations_new']:10d}")
    print(f"{'  fast path, exact iLQR [s]':34s} {'':10s} {out['plan_s_fast_exact']:10.3f} "
          f"(cost {out['plan_cost_fast_exact']:.4g})")
    print(f"{'MPC step (mean of ' + str(steps) + ') [ms]':34s} "
          f"{1e3 * out['mpc_step_s_baseline']:10.1f} {1e3 * out['mpc_step_s_new']:10.1f} "
          f"{out['mpc_speedup']:7.1f}x  <= 50 ms "
          f"({'met' if out['mpc_step_s_new'] <= 0.05 else 'NOT met'})")
    print(f"{'feedback tick [ms]':34s} {'':10s} {out['feedback_tick_ms']:10.3f}")
    if "coprocess_slowdown" in out:
        print(f"{'plan with ' + str(args.coprocess) + ' busy co-processes [s]':34s} "
              f"{out['plan_s_new_without_coprocess']:10.3f} "
              f"{out['plan_s_new_with_coprocess']:10.3f} {out['coprocess_slowdown']:7.2f}x  "
              f"<= 3x ({'met' if out['coprocess_slowdown'] <= 3 else 'NOT met'})")
    if "closed_loop_ratio" in out:
        print(f"{'closed-loop MPC episode / its sim':34s} "
              f"{out['closed_loop_ratio_baseline']:9.2f}x {out['closed_loop_ratio']:9.2f}x "
              f"{'':7s}  <= 2x ({'met' if out['closed_loop_ratio'] <= 2 else 'NOT met'}; "
              f"episode {out['closed_loop_s_baseline']:.2f} / {out['closed_loop_s']:.2f} s, "
              f"its simulator steps {out['closed_loop_sim_s_baseline']:.2f} / "
              f"{out['closed_loop_sim_s']:.2f} s; replayed alone "
              f"{out['closed_loop_replay_sim_s']:.3f} s)")
        print(f"{'  state -> command [ms]':34s} {out['closed_loop_command_ms_baseline']:10.1f} "
              f"{out['closed_loop_command_ms']:10.1f}  (RTI compute per step "
              f"{out['closed_loop_tick_ms_baseline']:.1f} / {out['closed_loop_tick_ms']:.1f} "
              f"ms; baseline = unpipelined RTI, new = pipelined)")
        print(f"{'  pipelined, no open-loop shift':34s} {'':10s} "
              f"{out['closed_loop_ratio_no_shift']:9.2f}x  (episode "
              f"{out['closed_loop_s_no_shift']:.2f} s, its simulator steps "
              f"{out['closed_loop_sim_s_no_shift']:.2f} s, RTI compute per step "
              f"{out['closed_loop_tick_ms_no_shift']:.1f} ms; the ticks' extra rollout "
              f"costs {out['closed_loop_tick_ms'] - out['closed_loop_tick_ms_no_shift']:.1f} ms)")
    for name in variants:
        print(f"timings {name}: {out[f'plan_timings_{name}']}")
    print(f"RTI tick (mean) [s]: {out['mpc_tick_timings_new']}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=2)
    return out


if __name__ == "__main__":
    main()
