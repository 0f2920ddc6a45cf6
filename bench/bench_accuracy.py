"""Control accuracy before/after the real-time changes, closed loop on gran_sim in-process.

For each target and mode, one episode: the simulator (default scene, seed 0) runs in this
process, the ClosedLoopController commands every step from the projected measured state.
"before" = the reference model path (no fast path, exact iLQR) with the former MPC scheme
(a warm-started re-plan every 10 steps); "after" = the fast path with MPC by real-time
iteration every step (the defaults). Reported: Chamfer and EMD distance [m] of the final
cloud to the target (gran_eval.metrics), the final box speed [m/s], and the wall time.

Usage::

    PYTHONPATH=src/gran_common:src/gran_model:src/gran_ddp:src/gran_sim:src/gran_eval \\
        python bench/bench_accuracy.py --model models/reference [--targets example1 example2]
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np


class _NoFast:
    """The model without its fast path (GranularSystem then uses predict_reduced)."""

    def __init__(self, model: object) -> None:
        self._m = model

    def __getattr__(self, name: str):  # noqa: ANN204
        if name == "fast_path":
            raise AttributeError(name)
        return getattr(self._m, name)


def episode(model, target_name: str, mode: str, scheme: str, interval: int, steps: int,
            max_iterations: int) -> dict:
    from gran_ddp.controller import ClosedLoopController
    from gran_ddp.planner import PlannerConfig, plan
    from gran_ddp.targets import load_target
    from gran_eval.metrics import chamfer, emd
    from gran_model.stacked_state import box_coordinate
    from gran_sim.config import SimConfig
    from gran_sim.solver import Simulator

    target = load_target(target_name)
    cfg = PlannerConfig(horizon=steps, max_iterations=max_iterations)
    sim = Simulator(SimConfig(), arch="cpu")
    C, dt = model.history, model.dt

    def observe(frame):
        return model.pca.project(frame.positions), box_coordinate(frame.box_pos,
                                                                  frame.box_vel, dt)

    sim.reset(0)
    ctrl = ClosedLoopController(model, cfg, mode=mode, replan_interval=interval,
                                mpc_scheme=scheme)
    for j in range(C + 1):
        ctrl.add_state(j, *observe(sim.step(0.0)))
    t0 = time.perf_counter()
    res, _, _ = plan(model, target, cfg, x0=ctrl.stacked(C))
    plan_s = time.perf_counter() - t0
    ctrl.install(res, start_step=C, target=target)
    t0 = time.perf_counter()
    frame = None
    for step in range(C, C + res.horizon):
        cmd = ctrl.command(step)
        frame = sim.step(float(cmd.u[0]))
        ctrl.add_state(step + 1, *observe(frame))
    loop_s = time.perf_counter() - t0
    final = np.asarray(frame.positions)
    return {"target": target_name, "mode": mode, "scheme": scheme, "interval": interval,
            "chamfer_m": chamfer(final, target.positions),
            "emd_m": emd(final, target.positions),
            "final_box_speed": float(np.linalg.norm(frame.box_vel)),
            "plan_s": plan_s, "loop_s": loop_s,
            "mean_tick_ms": 1e3 * float(np.mean([r.seconds for r in ctrl.replans]))
            if ctrl.replans else 0.0}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", required=True)
    p.add_argument("--targets", nargs="+", default=["example1", "example2"])
    p.add_argument("--horizon", type=int, default=90)
    p.add_argument("--max-iterations", type=int, default=20)
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)
    from gran_common.threads import apply_thread_policy

    apply_thread_policy()
    from gran_model.model_io import load_model

    model = load_model(a.model)
    variants = [("before", _NoFast(model), "feedback", "replan", 10),
                ("before", _NoFast(model), "mpc", "replan", 10),
                ("after", model, "feedback", "rti", 1),
                ("after", model, "mpc", "rti", 1)]
    rows = []
    for tgt in a.targets:
        for label, m, mode, scheme, interval in variants:
            r = episode(m, tgt, mode, scheme, interval, a.horizon, a.max_iterations)
            r["variant"] = label
            rows.append(r)
            print(f"{tgt:9s} {label:6s} {mode:8s} ({scheme}/{interval:2d}): chamfer "
                  f"{1e3 * r['chamfer_m']:6.2f} mm, EMD {1e3 * r['emd_m']:6.2f} mm, final box "
                  f"speed {r['final_box_speed']:.3f} m/s, plan {r['plan_s']:.1f} s, loop "
                  f"{r['loop_s']:.1f} s, mean re-plan {r['mean_tick_ms']:.0f} ms", flush=True)
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(rows, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
