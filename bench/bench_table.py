"""README benchmark table from the JSON files of bench_model.py and bench_ddp.py.

Writes a markdown table (baseline vs new, ratio, target, met or not) and, with ``--readme``,
replaces the text between the markers ``<!-- bench-table:start -->`` and
``<!-- bench-table:end -->`` of that file (``make bench`` does both, scripts/bench.sh).

Usage::

    python bench/bench_table.py --model-json M.json --ddp-json D.json [--out table.md]
        [--readme README.md]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

START, END = "<!-- bench-table:start -->", "<!-- bench-table:end -->"


def _fmt(v: float | None, unit: str = "") -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    return f"{v:.3g}{unit}"


def _row(what: str, old: float | None, new: float | None, target: str, ok: bool | None,
         unit: str = "", ratio: float | None = None) -> str:
    if ratio is None and old and new:
        ratio = old / new
    status = "-" if ok is None else ("met" if ok else "**not met**")
    return (f"| {what} | {_fmt(old, unit)} | {_fmt(new, unit)} | "
            f"{_fmt(ratio, 'x') if ratio else '-'} | {target} | {status} |")


def _floor_s(model: dict, transitions: int, jacobian_steps: int = 0) -> float:
    """Seconds that ``transitions`` model steps and ``jacobian_steps`` step-Jacobians take at
    the measured GEMM peak (bench_model's floors: one batch-1 step, the Jacobians over its
    horizon; FLOPs scale with the batch)."""
    H = int(model.get("horizon", 90))
    return (transitions * model["step_ms_floor"] * 1e-3
            + jacobian_steps * model["jacobians_s_floor"] / H)


def _plan_floor_rows(model: dict, ddp: dict) -> list[str]:
    """The arithmetic floor of the new plan: the model work bench_ddp counted (transitions
    and step-Jacobians) at the measured GEMM peak; the backward passes and costs are not
    counted, so it is a lower bound."""
    if "jacobians_s_floor" not in model or "plan_model_steps_new" not in ddp:
        return []
    steps, jac = ddp["plan_model_steps_new"], ddp["plan_jacobian_steps_new"]
    floor = _floor_s(model, steps, jac)
    verdict = "reachable" if floor <= 1.0 else "**target below the floor**"
    return [f"| arithmetic floor of the new plan ({steps} transitions, {jac} step-Jacobians "
            f"at {model['gemm_gflops_peak']:.0f} GFLOP/s; backward passes not counted) | - | "
            f"{floor:.3g} s | - | <= 1 s | {verdict} ({1.0 / floor:.2f}x headroom) |"]


def table(model: dict, ddp: dict) -> str:
    """The markdown table (see module docstring)."""
    gpu = model.get("gpu") or ddp.get("gpu")
    load = max(model.get("load_average", float("nan")), ddp.get("load_average", float("nan")))
    busy = ("so absolute times are several times those of an idle machine" if load >= 1.5
            else "i.e. no other job: the benchmark's own process was the load")
    lines = [
        f"Written by bench/bench_table.py on {time.strftime('%d %b %Y %H:%M UTC', time.gmtime())} "
        f"from the two commands above, 2-core CPU shared with other jobs: load average "
        f"{model.get('load_average', float('nan')):.1f} (model) / "
        f"{ddp.get('load_average', float('nan')):.1f} (planner) at the start, {busy}; "
        f"GPU: {'available' if gpu else 'none available, CPU only'}. Baseline = the "
        "reference implementation in the same run (ratios are side by side).",
        "",
        "| what | baseline | new | ratio | target | status |",
        "|---|---|---|---|---|---|",
        _row("one GNN step, batch 1 [ms]", model.get("step_ms_reference"),
             model.get("step_ms_fast"), "<= 0.2 ms",
             model.get("step_ms_fast", 1e9) <= 0.2),
        _row("Jacobians over 90 steps [s]", model.get("jacobians_float32_s"),
             model.get("jacobians_s_fast"), "<= 0.05 s",
             model.get("jacobians_s_fast", 1e9) <= 0.05),
    ]
    if "jacobians_s_floor" in model:
        verdict = ("reachable" if model["jacobians_s_floor"] <= 0.05
                   else "**Jacobian target below the floor**")
        lines.append(
            f"| arithmetic floor of the new path at the measured float32 GEMM peak "
            f"({model['gemm_gflops_peak']:.0f} GFLOP/s, the run's thread policy): "
            f"step {model['step_mflop']:.1f} MFLOP, Jacobians {model['jacobians_gflop']:.1f} "
            f"GFLOP | - | {1e3 * model['step_ms_floor']:.3g} us; "
            f"{1e3 * model['jacobians_s_floor']:.3g} ms | - | targets 200 us; 50 ms | "
            f"{verdict} |")
    lines += [
        _row("90-frame rollout, batch 1 [s]", model.get("rollout_stacked_s"),
             model.get("rollout_s_fast"), "-", None),
        _row(f"rollout per episode, batch {model.get('rollout_big_batch', '?')} (new) / "
             f"64 (baseline) [s]", model.get("rollout_batched_per_episode_s"),
             model.get("rollout_big_batch_per_episode_s_fast"), "-", None),
    ]
    if "sim_batched_per_episode_s" in model:
        best = max(model.get("batched_speedup_vs_sim_fast", 0),
                   model.get("big_batch_speedup_vs_sim_fast", 0))
        lines.append(
            f"| batched rollouts vs simulator episodes (per episode, simulator "
            f"{model['sim_batched_per_episode_s']:.3g} s batched, {model['sim_episode_s']:.3g} "
            f"s single) | {model.get('batched_speedup_vs_sim_batched', 0):.0f}x | {best:.0f}x "
            f"| - | >= 1000x | {'met' if best >= 1000 else '**not met**'} |")
        if "step_ms_floor" in model:
            H = int(model.get("horizon", 90))
            floor = _floor_s(model, H)  # one episode: H steps
            most = model["sim_batched_per_episode_s"] / floor
            lines.append(
                f"| arithmetic floor of a rollout episode ({H} steps x "
                f"{model['step_mflop']:.1f} MFLOP at {model['gemm_gflops_peak']:.0f} GFLOP/s) "
                f"and the largest speedup it allows | - | {1e3 * floor:.3g} ms; {most:.0f}x "
                f"| - | >= 1000x | "
                f"{'reachable' if most >= 1000 else '**target below the floor**'} |")
    cost_ok = ddp.get("plan_cost_new", 1e99) <= ddp.get("plan_cost_baseline", 0)
    lines += [
        _row(f"plan, 90 steps, {ddp.get('max_iterations')} iterations [s]",
             ddp.get("plan_s_baseline"), ddp.get("plan_s_new"), "<= 1 s",
             ddp.get("plan_s_new", 1e9) <= 1.0),
        *_plan_floor_rows(model, ddp),
        f"| plan: final cost (from {ddp.get('plan_cost_initial', 0):.4g}); Jacobian "
        f"evaluations | {ddp.get('plan_cost_baseline', 0):.4g}; "
        f"{ddp.get('plan_jacobian_evaluations_baseline')} | {ddp.get('plan_cost_new', 0):.4g}; "
        f"{ddp.get('plan_jacobian_evaluations_new')} | - | not higher | "
        f"{'met' if cost_ok else '**higher**'} |",
        _row("MPC step [ms] (baseline: 1-iteration re-plan; new: RTI tick)",
             1e3 * ddp.get("mpc_step_s_baseline", float("nan")),
             1e3 * ddp.get("mpc_step_s_new", float("nan")), "<= 50 ms",
             ddp.get("mpc_step_s_new", 1e9) <= 0.05),
    ]
    if "coprocess_slowdown" in ddp:
        lines.append(_row(f"plan (new) without / with {ddp['coprocess']} busy co-processes [s]",
                          ddp["plan_s_new_without_coprocess"], ddp["plan_s_new_with_coprocess"],
                          "slowdown <= 3x", ddp["coprocess_slowdown"] <= 3.0,
                          ratio=ddp["coprocess_slowdown"]))
    if "closed_loop_ratio_baseline" in ddp:
        lines.append(_row("closed-loop MPC episode / its own simulator steps, an RTI tick every "
                          "step (baseline: each tick after the state arrives; new: pipelined, "
                          "prepared beside the simulator)", ddp["closed_loop_ratio_baseline"],
                          ddp["closed_loop_ratio"], "<= 2x", ddp["closed_loop_ratio"] <= 2.0,
                          unit="x", ratio=ddp["closed_loop_ratio_baseline"]
                          / ddp["closed_loop_ratio"]))
        lines.append(_row("closed-loop MPC: state -> command latency, mean over the episode "
                          "[ms]", ddp["closed_loop_command_ms_baseline"],
                          ddp["closed_loop_command_ms"], "<= 50 ms",
                          ddp["closed_loop_command_ms"] <= 50.0))
    elif "closed_loop_ratio" in ddp:
        what = ("closed-loop MPC episode: its simulator steps / the whole episode with an "
                "RTI tick every step [s]" if "closed_loop_replay_sim_s" in ddp else
                "closed-loop MPC episode: the simulator alone (replay) / with an RTI tick "
                "every step [s]")
        lines.append(_row(what,
                          ddp["closed_loop_sim_s"], ddp["closed_loop_s"], "<= 2x",
                          ddp["closed_loop_ratio"] <= 2.0, ratio=ddp["closed_loop_ratio"]))
    return "\n".join(lines) + "\n"


def splice(readme: Path, text: str) -> None:
    """Replace the text between the markers of `readme` (both must be there, in order)."""
    body = readme.read_text()
    i, j = body.find(START), body.find(END)
    if i < 0 or j < i:
        raise SystemExit(f"{readme}: markers {START} ... {END} not found in order")
    readme.write_text(body[: i + len(START)] + "\n" + text + body[j:])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model-json", required=True)
    p.add_argument("--ddp-json", required=True)
    p.add_argument("--out", default=None, help="also write the table to this file")
    p.add_argument("--readme", default=None, help="splice the table into this file")
    a = p.parse_args(argv)
    text = table(json.loads(Path(a.model_json).read_text()),
                 json.loads(Path(a.ddp_json).read_text()))
    sys.stdout.write(text)
    if a.out:
        Path(a.out).write_text(text)
    if a.readme:
        splice(Path(a.readme), text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
