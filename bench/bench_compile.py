"""Is torch.compile a faster path for one GNN step? Eager, TorchScript and inductor, side by side.

The fused model kernel of gran_model.gnn_fast (the path the planner uses) timed at batch
1 and 4 on the same inputs (the initial state of ``--target``), in one process, under the
thread policy (1 thread unless $GRAN_THREADS):
- ``eager``: the kernel's Python module;
- ``torchscript``: FastGNS's default;
- ``inductor``: ``torch.compile(kernel.step, dynamic=False, fullgraph=True)``, one compile
  per batch size (its compile time is printed), checked against TorchScript (relative
  difference printed).
Issue 10 names torch.compile as a candidate for the <= 0.2 ms batch-1 step; this measures
whether it is one.

Usage::

    PYTHONPATH=src/gran_common:src/gran_model:src/gran_ddp python bench/bench_compile.py \\
        --model models/reference [--json out.json]
"""
from __future__ import annotations

import argparse
import json
import os
import time

from gran_common.threads import apply_thread_policy


def _per_call_ms(fn, X, u, reps: int) -> float:
    for _ in range(50):
        fn(X, u)
    t0 = time.perf_counter()
    for _ in range(reps):
        fn(X, u)
    return 1e3 * (time.perf_counter() - t0) / reps


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--model", required=True, help="gran_model model directory")
    p.add_argument("--target", default="example1", help="its initial state is the input")
    p.add_argument("--reps", type=int, default=2000, help="timed calls per variant")
    p.add_argument("--json", default=None, help="write the numbers to this file")
    args = p.parse_args(argv)
    policy = apply_thread_policy()
    import torch

    from gran_ddp.granular_system import GranularSystem
    from gran_ddp.planner import initial_state
    from gran_ddp.targets import load_target
    from gran_model.model_io import load_model

    model = load_model(args.model)
    fast = GranularSystem(model).fast
    if fast is None:
        raise SystemExit(f"{args.model}: the model has no fast path (gran_model.gnn_fast)")
    kernel, scripted = fast.kernel, fast.scripted
    n = int(kernel.n)
    out = {"model": args.model, "threads": policy.threads, "torch": torch.__version__,
           "load_average": os.getloadavg()[0]}
    x0 = initial_state(model, load_target(args.target))  # a state the planner meets
    with torch.no_grad():
        for B in (1, 4):
            X = torch.as_tensor(x0, dtype=kernel.next_map.dtype).reshape(1, n).repeat(B, 1)
            u = torch.linspace(-1.0, 1.0, B, dtype=X.dtype)
            out[f"eager_ms_b{B}"] = _per_call_ms(kernel.step, X, u, args.reps)
            if scripted is not None:
                out[f"torchscript_ms_b{B}"] = _per_call_ms(scripted.step, X, u, args.reps)
            t0 = time.perf_counter()
            compiled = torch.compile(kernel.step, dynamic=False, fullgraph=True)
            ref = (scripted or kernel).step(X, u)
            got = compiled(X, u)
            out[f"inductor_compile_s_b{B}"] = time.perf_counter() - t0
            out[f"inductor_ms_b{B}"] = _per_call_ms(compiled, X, u, args.reps)
            out[f"inductor_rel_diff_b{B}"] = float((got - ref).abs().max()
                                                   / ref.abs().max().clamp_min(1e-30))
    out["load_average_end"] = os.getloadavg()[0]
    print(f"one GNN step of {args.model}, torch {out['torch']}, {policy.threads} thread(s), "
          f"load {out['load_average']:.2f} -> {out['load_average_end']:.2f}")
    for B in (1, 4):
        print(f"batch {B}: eager {out[f'eager_ms_b{B}']:.3f} ms, TorchScript "
              f"{out.get(f'torchscript_ms_b{B}', float('nan')):.3f} ms, inductor "
              f"{out[f'inductor_ms_b{B}']:.3f} ms (compile "
              f"{out[f'inductor_compile_s_b{B}']:.1f} s, relative difference "
              f"{out[f'inductor_rel_diff_b{B}']:.1e})")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=1)
    return out


if __name__ == "__main__":
    main()
