"""Tick-by-tick trace of an MPC closed loop: where the plan loses the target (diagnosis).

Runs one in-process MPC closed loop (gran_ddp.inprocess_loop, the node graph's pieces) and
records, for every real-time iteration tick of gran_ddp.rti:
- the model's predicted terminal error of the tick's plan against the target (RMSE, full
  space after the PCA reconstruction, mm): what the planner believes it will reach;
- the tick's cost (augmented Lagrangian with the hard constraints) and the chosen step size
  alpha (0 = the shifted previous plan under its own feedback);
- the augmented-Lagrangian penalty mu of the tick, and the largest violation of the task's
  hard constraints along the plan: |v_N| above the terminal speed (m/s) and the box beyond
  the workspace at any step (m);
- box speeds [m/s]: at the tick's start (``v_start``) and in the shifted nominal there
  (``v_nominal_start``), the shifted nominal's final one (``v_N_nominal``), the final one of
  the rollout of step size 0 under the tick's feedback (``v_N_alpha0``) and of the same
  commands open loop after the first (``v_N_open_loop``, an extra rollout for the trace
  only), and the rollout candidate the tick kept.

Usage (the closed loop itself prints A-D at the end):
  PYTHONPATH=... python bench/mpc_trace.py --model models/reference --target example1 \\
      [--json bench/results/mpc_trace_example1.json] [--set mpc_open_loop_shift=1 ...]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def main(argv: list[str] | None = None) -> dict:
    """Run the trace (``argv``: the command line, default sys.argv); returns what --json
    writes."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", required=True)
    ap.add_argument("--target", required=True, help="preset name or target .npz")
    ap.add_argument("--json", default=None, help="write the trace here")
    ap.add_argument("--set", nargs="*", default=[], metavar="NAME=VALUE",
                    help="PlannerConfig overrides as a tune setting (gran_ddp.tuning), e.g. "
                    "mpc_open_loop_shift=1")
    args = ap.parse_args(argv)

    from gran_common.threads import apply_thread_policy
    apply_thread_policy(1)
    import gran_ddp.rti as rti
    from gran_ddp.al_ilqr import AugmentedCost
    from gran_ddp.inprocess_loop import run_closed_loop
    from gran_ddp.targets import load_target
    from gran_ddp.tuning import controller_options, parse_grid, setting_config
    from gran_eval.metrics import rmse
    from gran_model.model_io import load_model

    model = load_model(args.model)
    target = load_target(args.target)
    layout = model.transition.layout

    def predicted_mm(X: np.ndarray) -> float:
        q = model.pca.reconstruct(layout.unstack(X[-1])[0][-1])  # newest frame [P, 2]
        return 1e3 * rmse(q, target.positions)

    ticks: list[dict] = []
    original_tick = rti.RealTimeIteration.tick
    original_rollouts = rti._policy_rollouts
    i_new, i_prev = layout.box_x_index(-1), layout.box_x_index(-2)
    dt = float(model.dt)
    speeds: dict = {}

    def box_speed(X: np.ndarray) -> float:
        return float((X[..., i_new] - X[..., i_prev]) / dt)

    def traced_rollouts(dyn, X, U, k, K, alphas, lower, upper, clip=None):  # noqa: ANN001, ANN202
        out = original_rollouts(dyn, X, U, k, K, alphas, lower, upper, clip)
        if out is not None and K.ndim == 3 and np.any(K) and 0.0 in alphas:
            speeds["v_N_alpha0"] = box_speed(out[0][list(alphas).index(0.0), -1])
            ol = original_rollouts(dyn, X, U, k, np.zeros_like(K), (0.0,), lower, upper,
                                   clip)
            speeds["v_N_open_loop"] = box_speed(ol[0][0, -1])
        return out

    def traced_tick(self, step, x, u_prev=0.0, extra=None):  # noqa: ANN001, ANN202
        captured: dict = {}
        factory = self.cost_factory

        def capture(x0, horizon, shift):  # noqa: ANN001, ANN202
            cost, w = factory(x0, horizon, shift)
            captured["cost"] = cost
            return cost, w
        self.cost_factory = capture
        speeds.clear()
        s = int(step) - self.start_step
        nominal = self.X[s:].copy() if 0 <= s < len(self.X) else None
        try:
            res = original_tick(self, step, x, u_prev, extra)
        finally:
            self.cost_factory = factory
        if res is None:
            return res
        X = np.asarray(res.X)[:, :model.state_dim]
        row = {"step": int(step), "horizon": int(len(res.U)),
               "predicted_terminal_mm": predicted_mm(X), "cost": float(res.cost),
               "alpha": float(res.alpha_history[-1]), "u0": float(res.U[0, 0]),
               "v_start": box_speed(np.asarray(x)),
               "v_nominal_start": box_speed(nominal[0]) if nominal is not None else np.nan,
               "v_N_nominal": box_speed(nominal[-1]) if nominal is not None else np.nan,
               "v_N_alpha0": speeds.get("v_N_alpha0", np.nan),
               "v_N_open_loop": speeds.get("v_N_open_loop", np.nan),
               "candidate": self.last_candidate}
        cost = captured.get("cost")
        if isinstance(cost, AugmentedCost):
            row["penalty_mu"] = cost.mu
            for con in cost.constraints.terminal:
                row[f"terminal_{con.name or 'c'}_max"] = float(con.value(X[-1:]).max())
            for con in cost.constraints.stage:
                row[f"stage_{con.name or 'c'}_max"] = float(con.value(X[1:]).max())
        ticks.append(row)
        return res

    settings = parse_grid(args.set) if args.set else [{}]
    if len(settings) != 1:
        raise SystemExit(f"--set takes one value per name, got {len(settings)} settings")
    setting = settings[0]
    cfg = setting_config(setting)
    rti.RealTimeIteration.tick = traced_tick
    rti._policy_rollouts = traced_rollouts
    try:
        result = run_closed_loop(model, target, cfg, mode="mpc",
                                 controller=controller_options(setting))
    finally:
        rti.RealTimeIteration.tick = original_tick
        rti._policy_rollouts = original_rollouts
    summary = result.summary()
    keys = [k for k in ticks[0] if k not in ("step", "horizon")] if ticks else []
    print(" step  N  " + "  ".join(f"{k:>16s}" for k in keys))
    for row in ticks:
        print(f"{row['step']:5d} {row['horizon']:3d}  " + "  ".join(
            f"{row[k]:>16s}" if isinstance(row[k], str) else f"{row[k]:16.4g}"
            for k in keys))
    print(json.dumps(summary))
    out = {"closed_loop": summary, "model": args.model, "target": args.target,
           "setting": setting, "ticks": ticks}
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1) + "\n")
    return out


if __name__ == "__main__":
    main()
