"""Forward backends of GranularSystem side by side: torch fast path vs the NumPy path.

One process, the same model and inputs, the two backends interleaved (so that the load of a
shared machine drifts over both alike):

1. model steps: one step at batch 1 and 4 (``FastGNS.step``, TorchScript, vs
   ``NumpyGNS.step``), 90-step open-loop rollouts at batch 1 and 64, and the line-search
   rollout of 4 step sizes over the horizon (``rollout_policy``, what an RTI tick's forward
   phase calls); best of ``--rounds`` interleaved rounds;
2. real-time iteration: a plan of ``--target`` (PlannerConfig(horizon, max_iterations)),
   then ``--ticks`` RTI ticks per backend (``RealTimeIteration`` on
   ``GranularSystem(model, rollout_backend=...)``, the MPC cost of the controller), each from
   its own predicted next state plus the same small noise, the two backends alternating tick
   by tick; the mean and the fastest tick breakdown (``rti.last_timings``: derivatives,
   backward, forward, jacobians, total).

Usage::

    PYTHONPATH=src/gran_common:src/gran_model:src/gran_ddp python bench/bench_rti_backends.py \\
        --model models/reference [--json out.json]
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, os.environ.get("GRAN_THREADS", "1"))
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

BACKENDS = ("torch", "numpy")


def _side_by_side(fns: dict[str, object], number: int, rounds: int) -> dict[str, float]:
    """Per-call time [s] of each function: ``rounds`` rounds, each timing ``number`` calls of
    every function in turn (order alternating), best round per function."""
    best = {k: float("inf") for k in fns}
    names = list(fns)
    for r in range(rounds):
        for k in (names if r % 2 == 0 else names[::-1]):
            t0 = time.perf_counter()
            for _ in range(number):
                fns[k]()
            best[k] = min(best[k], (time.perf_counter() - t0) / number)
    return best


def model_steps(model, rounds: int) -> dict[str, float]:  # noqa: ANN001
    """Step and rollout times [ms] of both backends on the same inputs, interleaved."""
    fast, nump = model.fast_path(), model.numpy_path()
    C, m, n = model.history, model.num_modes, model.state_dim
    rng = np.random.default_rng(0)
    z = np.repeat(1e-2 * rng.standard_normal((1, m, 2)), C + 1, axis=0)
    X0 = model.transition.stacked_state(z, np.tile([0.5, 0.0], (C + 1, 1)))
    X0 = X0.double().numpy().reshape(1, n)
    T = 90
    U = 4.0 * np.sin(2 * np.pi * 1.5 * np.arange(T) / 60.0)
    tt = {}  # torch inputs in the model dtype
    out: dict[str, float] = {}
    for B in (1, 4):
        X, u = np.repeat(X0, B, 0), np.full(B, 0.3)
        tt[B] = (torch.as_tensor(X, dtype=model.dtype), torch.as_tensor(u, dtype=model.dtype))
        with torch.no_grad():
            r = _side_by_side({"torch": lambda B=B: fast.scripted.step(*tt[B]),
                               "numpy": lambda X=X, u=u: nump.step(X, u)}, 50, rounds)
        out.update({f"step_b{B}_ms_{k}": 1e3 * v for k, v in r.items()})
    for B in (1, 64):
        XB, UB = np.repeat(X0, B, 0), np.repeat(U[None], B, 0)
        XBt, UBt = torch.as_tensor(XB, dtype=model.dtype), torch.as_tensor(UB, dtype=model.dtype)
        r = _side_by_side({"torch": lambda XBt=XBt, UBt=UBt: fast.rollout(XBt, UBt),
                           "numpy": lambda XB=XB, UB=UB: nump.rollout(XB, UB)}, 1,
                          max(3, rounds // 2))
        out.update({f"rollout90_b{B}_ms_{k}": 1e3 * v for k, v in r.items()})
    Xb = nump.rollout(X0, U[None])[0]
    k = np.full((T, 1), 0.1)
    K = 1e-3 * rng.standard_normal((T, 1, n))
    a = np.array([1.0, 0.5, 0.25, 0.0])
    r = _side_by_side({name: (lambda f=f: f.rollout_policy(Xb, U[:, None], k, K, a, -8.0, 8.0))
                       for name, f in (("torch", fast), ("numpy", nump))}, 1, rounds)
    out.update({f"policy90_b4_ms_{k}": 1e3 * v for k, v in r.items()})
    return out


def rti_ticks(model, args) -> dict[str, dict[str, float]]:  # noqa: ANN001
    """Mean RTI tick breakdown [ms] per backend after one plan of the target."""
    from gran_ddp.granular_system import GranularSystem
    from gran_ddp.ilqr import ILQROptions
    from gran_ddp.planner import PlannerConfig, mpc_cost_factory, plan
    from gran_ddp.rti import RealTimeIteration
    from gran_ddp.targets import load_target

    target = load_target(args.target)
    cfg = PlannerConfig(horizon=args.horizon, max_iterations=args.max_iterations)
    t0 = time.perf_counter()
    res, _, _ = plan(model, target, cfg)
    plan_s = time.perf_counter() - t0
    rtis = {b: RealTimeIteration(GranularSystem(model, rollout_backend=b),
                                 mpc_cost_factory(model, target, cfg, res),
                                 ILQROptions(u_lower=-cfg.u_max, u_upper=cfg.u_max))
            for b in BACKENDS}
    rng = np.random.default_rng(1)
    ticks_ms: dict[str, dict[str, list[float]]] = {b: {} for b in BACKENDS}
    for phase in ("warm-up", "timed"):
        ticks = 2 if phase == "warm-up" else args.ticks
        state = {b: (res.X[1], res.U[0]) for b in BACKENDS}
        for b in BACKENDS:
            rtis[b].reset(res, 0)
        for s in range(1, ticks + 1):
            noise = 1e-4 * rng.standard_normal(res.X.shape[1])
            order = BACKENDS if s % 2 else BACKENDS[::-1]
            for b in order:
                x, u_prev = state[b]
                r = rtis[b].tick(s, x + noise, u_prev)
                state[b] = (r.X[1], r.U[0])
                if phase == "timed":
                    for key, v in rtis[b].last_timings.items():
                        ticks_ms[b].setdefault(key, []).append(1e3 * v)
    parts: dict = {b: {k: float(np.mean(v)) for k, v in ticks_ms[b].items()} for b in BACKENDS}
    for b in BACKENDS:
        parts[f"{b}_min"] = {k: float(np.min(v)) for k, v in ticks_ms[b].items()}
        parts[f"{b}_ticks"] = ticks_ms[b]
    parts["plan"] = {"seconds": plan_s, "cost": float(res.cost), "horizon": res.horizon}
    return parts


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--model", default="models/reference")
    p.add_argument("--target", default="example1")
    p.add_argument("--horizon", type=int, default=90)
    p.add_argument("--max-iterations", type=int, default=10)
    p.add_argument("--ticks", type=int, default=10)
    p.add_argument("--rounds", type=int, default=10, help="interleaved timing rounds")
    p.add_argument("--threads", type=int, default=None, help="torch/BLAS threads")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    from gran_common.threads import apply_thread_policy
    from gran_model.model_io import load_model

    policy = apply_thread_policy(args.threads)
    model = load_model(args.model)
    out: dict = {"model": args.model, "config": model.config.to_dict(),
                 "threads": policy.threads, "load_average": os.getloadavg()[0]}
    out["steps"] = model_steps(model, args.rounds)
    out["rti"] = rti_ticks(model, args)
    out["load_average_end"] = os.getloadavg()[0]
    c = model.config
    print(f"forward backends, model {args.model} (latent {c.latent}, hidden {c.mlp_hidden}, "
          f"mp_steps {c.mp_steps}), threads {policy.threads}, load average "
          f"{out['load_average']:.2f} -> {out['load_average_end']:.2f}, CPU")
    st = out["steps"]
    print(f"{'':34s} {'torch':>9s} {'numpy':>9s} {'ratio':>7s}")
    for key, name in (("step_b1_ms", "one step, batch 1 [ms]"),
                      ("step_b4_ms", "one step, batch 4 [ms]"),
                      ("rollout90_b1_ms", "rollout 90 steps, batch 1 [ms]"),
                      ("rollout90_b64_ms", "rollout 90 steps, batch 64 [ms]"),
                      ("policy90_b4_ms", "line-search rollout 90 x 4 [ms]")):
        t, n = st[f"{key}_torch"], st[f"{key}_numpy"]
        print(f"{name:34s} {t:9.3f} {n:9.3f} {t / n:6.2f}x")
    pl = out["rti"]["plan"]
    print(f"RTI ticks after a plan of {args.target} ({pl['seconds']:.2f} s, horizon "
          f"{pl['horizon']}), {args.ticks} ticks [ms]:   mean: torch / numpy / ratio;   "
          f"min: torch / numpy / ratio")
    rt = out["rti"]
    for key in rt["torch"]:
        t, n = rt["torch"][key], rt["numpy"][key]
        tm, nm = rt["torch_min"][key], rt["numpy_min"][key]
        print(f"  {key:32s} {t:9.2f} {n:9.2f} {t / n:6.2f}x   {tm:9.2f} {nm:9.2f} "
              f"{tm / nm:6.2f}x")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=1)
    return out


if __name__ == "__main__":
    main()
