"""Planner weight sweeps on the TUNING targets (issue 12: defaults are tuned there only).

``ros2 run gran_ddp tune --model M --targets runs/reproduce/targets/tuning --modes mpc
--grid control=0.1,0.03,0.01 --out results/tuning`` runs every (setting, target, mode) as
one in-process closed loop (gran_ddp.inprocess_loop: the simulator, the projection and the
planner core of the node graph, without ROS) in a pool of worker processes, and writes
OUT/tuning.json (every run, and per setting and mode the median / worst A-D, the largest
final box speed and the share of targets where the mode is no worse than open loop) and
OUT/tuning.md, with every setting compared with the first one target by target (sign test
and bootstrap interval of the median difference, gran_ddp.tuning_stats) and, where the
targets include replicates of a motion, the spread of A-D across its scenes. Evaluation
targets are refused (``split`` "eval" in their meta): a sweep that
looked at them would tune on the test set.

The runs are tasks of a :mod:`gran_common.engine` engine (``--engine local`` process pool,
whose dead workers' tasks run again, or ``--engine ray``, on a private instance or a
cluster); each worker process loads the model once. Every finished run is written at once
to ``OUT/runs/<key>.json`` (atomic replace), so an interrupted sweep loses only the runs in
flight: the same command again runs only the missing ones. ``OUT/runs/sweep.json`` records
the model's content hash, and a resumed sweep with another model is refused (runs of two
models never mix in one summary). A resume assumes the same planner code.
"""
from __future__ import annotations

import hashlib
import itertools
import json
from collections.abc import Sequence
from dataclasses import fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from gran_common.engine import LocalEngine, TaskEngine
from gran_common.files import write_json_atomic
from gran_ddp.costs import CostWeights
from gran_ddp.targets import TargetError, expand_target_items, load_target

__all__ = ["markdown", "model_hash", "parse_grid", "report", "run_key", "run_sweep",
           "setting_config", "summarise", "write_report"]

MODES = ("open_loop", "feedback", "mpc")
# CostWeights fields, and the PlannerConfig field of the MPC mode's control weight
WEIGHT_NAMES = tuple(f.name for f in fields(CostWeights) if f.type in ("float", float)) + (
    "mpc_control_weight", "control_final", "feedback_gain", "max_feedback", "plan_starts",
    "mpc_plan_starts", "mpc_al_penalty", "mpc_guarded_rollouts", "mpc_open_loop_shift",
    "feedback_penalty", "rti_pipeline", "rti_iterations", "rti_resolve_every")
# PlannerConfig fields, not weights (max_feedback 0: no bound)
PLANNER_NAMES = ("mpc_control_weight", "control_final", "feedback_gain", "max_feedback",
                 "plan_starts", "mpc_plan_starts", "mpc_al_penalty", "mpc_guarded_rollouts",
                 "mpc_open_loop_shift", "feedback_penalty")
PLANNER_FLAGS = ("mpc_guarded_rollouts", "mpc_open_loop_shift")  # swept as 0 / 1
# ClosedLoopController options (values checked and converted by _controller_value)
CONTROLLER_NAMES = ("rti_pipeline", "rti_iterations", "rti_resolve_every")


def _controller_value(name: str, v: float) -> bool | int:
    """The ClosedLoopController value of sweep value ``v`` of option ``name``
    (``rti_pipeline``: a flag, 0 or 1; ``rti_iterations``: an integer >= 1); ValueError
    naming a bad one."""
    if name == "rti_pipeline":
        if v not in (0.0, 1.0):
            raise ValueError(f"rti_pipeline is a flag, its values must be 0 or 1, got {v}")
        return bool(v)
    low = 0 if name == "rti_resolve_every" else 1
    if v != int(v) or v < low:
        raise ValueError(f"{name} must be integers >= {low}, got {v}")
    return int(v)


def parse_grid(items: Sequence[str]) -> list[dict[str, float]]:
    """``["control=0.1,0.01", "control_change=0,1"]`` -> the product of the values, as a
    list of overrides of :class:`gran_ddp.costs.CostWeights` (and of PlannerConfig's
    ``mpc_control_weight``; a swept ``control`` applies to every mode), raising ValueError
    naming a bad name or value."""
    axes: dict[str, list[float]] = {}
    for item in items:
        name, sep, values = item.partition("=")
        if not sep or name not in WEIGHT_NAMES:
            raise ValueError(f"grid item {item!r} must be NAME=V1,V2,... with NAME one of "
                             f"{list(WEIGHT_NAMES)}")
        try:
            vals = [float(v) for v in values.split(",") if v.strip()]
        except ValueError:
            raise ValueError(f"grid item {item!r}: values must be numbers") from None
        if not vals or not all(np.isfinite(v) and v >= 0 for v in vals):
            raise ValueError(f"grid item {item!r}: values must be finite and >= 0")
        try:
            for v in vals if name in CONTROLLER_NAMES else []:
                _controller_value(name, v)  # refuses a bad value
        except ValueError as err:
            raise ValueError(f"grid item {item!r}: {err}") from None
        axes[name] = vals
    names = list(axes)
    return [dict(zip(names, combo, strict=True)) for combo in
            itertools.product(*(axes[n] for n in names))] or [{}]


def setting_config(setting: dict[str, float]) -> Any:
    """The PlannerConfig of a sweep setting: the defaults with the setting's weights; a swept
    ``control`` applies to every mode (the MPC mode's own default R is then not used)."""
    from gran_ddp.planner import PlannerConfig, with_overrides

    cfg = PlannerConfig()
    if "control" in setting:
        cfg = replace(cfg, mpc_control_weight=None)
    planner = {k: setting[k] for k in PLANNER_NAMES if k in setting}
    if "max_feedback" in planner:
        planner["max_feedback"] = planner["max_feedback"] or None  # 0: no bound
    if "plan_starts" in setting:
        cfg = replace(cfg, mpc_plan_starts=None)  # a swept plan_starts applies to every mode
    for name in ("plan_starts", "mpc_plan_starts"):
        if name in planner:
            if planner[name] != int(planner[name]):
                raise ValueError(f"{name} = {planner[name]} must be an integer")
            planner[name] = int(planner[name])
    for name in PLANNER_FLAGS:
        if name in planner:
            if planner[name] not in (0.0, 1.0):
                raise ValueError(f"{name} is a flag, its values must be 0 or 1, got "
                                 f"{planner[name]}")
            planner[name] = bool(planner[name])
    cfg = replace(cfg, **planner)
    return with_overrides(cfg, **{k: v for k, v in setting.items()
                                  if k not in PLANNER_NAMES + CONTROLLER_NAMES})


def controller_options(setting: dict[str, float]) -> dict[str, Any]:
    """The ClosedLoopController options of a sweep setting (``rti_pipeline``: 0 or 1;
    ``rti_iterations``: an integer >= 1)."""
    return {name: _controller_value(name, setting[name])
            for name in CONTROLLER_NAMES if name in setting}


_MODELS: dict[str, Any] = {}  # model directory -> loaded model, per worker process


def _model(model_dir: str, threads: int) -> Any:
    """The model of `model_dir`, loaded once per process (with the sweep's thread policy)."""
    if model_dir not in _MODELS:
        from gran_common.threads import apply_thread_policy
        from gran_model.model_io import load_model

        apply_thread_policy(threads)
        _MODELS[model_dir] = load_model(model_dir)
    return _MODELS[model_dir]


def _run_one(task: tuple[str, dict[str, float], str, str, int]) -> dict[str, Any]:
    """One (setting, target, mode) closed loop; a failed run is returned as its error."""
    from gran_ddp.inprocess_loop import run_closed_loop

    model_dir, setting, target_file, mode, threads = task
    try:
        cfg = setting_config(setting)
        res = run_closed_loop(_model(model_dir, threads), target_file, cfg, mode,
                              threads=threads, controller=controller_options(setting))
    except Exception as err:  # noqa: BLE001 - a failed run is a result of the sweep
        return {"setting": setting, "target": Path(target_file).stem, "mode": mode,
                "error": f"{type(err).__name__}: {err}"}
    return {"setting": setting, **res.summary()}


def run_key(setting: dict[str, float], target_file: str | Path, mode: str) -> str:
    """File stem of a run in OUT/runs: a hash of its setting, target file name and mode."""
    text = json.dumps([setting, Path(target_file).name, mode], sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:20]


def model_hash(model_dir: str | Path) -> str:
    """SHA-256 of the model's weights file (model.pt), the identity a resume checks."""
    h = hashlib.sha256()
    with open(Path(model_dir) / "model.pt", "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def summarise(runs: list[dict[str, Any]],
              open_loop_setting: dict | None = None) -> list[dict[str, Any]]:
    """Per (setting, mode): runs ok, median / worst A-D [mm], max final box speed [m/s],
    and the share of targets with A-D no worse than open loop of the same setting (or, given
    ``open_loop_setting``, of the open-loop runs of that setting for every setting)."""
    from gran_ddp.tuning_stats import no_worse, setting_key

    key = lambda r: setting_key(r["setting"])  # noqa: E731
    ol_ref = None if open_loop_setting is None else setting_key(open_loop_setting)
    ol = {(key(r), r["target"]): r["A_D_mm"] for r in runs
          if r["mode"] == "open_loop" and "error" not in r}
    out = []
    for (k, mode), group in itertools.groupby(
            sorted(runs, key=lambda r: (key(r), r["mode"])), key=lambda r: (key(r), r["mode"])):
        group = list(group)
        ok = [r for r in group if "error" not in r]
        ad = np.array([r["A_D_mm"] for r in ok])
        ref = k if ol_ref is None else ol_ref
        vs = [no_worse(r["A_D_mm"], ol[(ref, r["target"])]) for r in ok
              if (ref, r["target"]) in ol]
        out.append({"setting": json.loads(k), "mode": mode, "runs_ok": len(ok),
                    "runs": len(group),
                    "median_A_D_mm": float(np.median(ad)) if len(ad) else None,
                    "worst_A_D_mm": float(ad.max()) if len(ad) else None,
                    "max_final_speed": max((r["final_box_speed"] for r in ok), default=None),
                    "no_worse_than_open_loop": f"{sum(vs)}/{len(vs)}" if vs else None})
    return out


def statistics_markdown(paired: list[dict[str, Any]], spread: list[dict[str, Any]],
                        consistency: list[dict[str, Any]] | None = None) -> list[str]:
    """Markdown lines of the paired comparison, the replicate spread and the scene
    consistency (gran_ddp.tuning_stats); empty when there is none of them."""
    lines: list[str] = []
    if paired:
        lines += ["", "Paired against the baseline setting, target by target (difference = "
                  "setting - baseline A-D; negative is better; gran_ddp.tuning_stats). A "
                  "clear gain needs sign-test p < 0.05 and the whole 95 % bootstrap interval "
                  "of the median difference below 0.", "",
                  "| setting | baseline | mode | targets | better / worse / tied | "
                  "median difference [mm] | 95 % interval [mm] | sign-test p | clear gain |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for c in paired:
            lines.append(f"| {c['setting']} | {c['baseline']} | {c['mode']} | {c['targets']} "
                         f"| {c['better']} / {c['worse']} / {c['ties']} | "
                         f"{c['median_diff_mm']:+.2f} | {c['ci_mm'][0]:+.2f} .. "
                         f"{c['ci_mm'][1]:+.2f} | {c['sign_test_p']:.3f} | "
                         f"{'yes' if c['clear_gain'] else 'no'} |")
    if spread:
        lines += ["", "Spread over a motion's scenes (the motion and its replicates in other "
                  "widths and seeds, gran_ddp.target_suite.TUNING_REPLICATES): A-D range "
                  "(max - min) and standard deviation across the scenes of one motion.", "",
                  "| setting | mode | motions | scenes each | median range [mm] | "
                  "largest range [mm] (motion) | median std [mm] |",
                  "|---|---|---|---|---|---|---|"]
        for r in spread:
            lines.append(f"| {r['setting']} | {r['mode']} | {r['motions']} | "
                         f"{r['scenes_per_motion']} | {r['median_range_mm']:.2f} | "
                         f"{r['max_range_mm']:.2f} ({r['max_range_motion']}) | "
                         f"{r['median_std_mm']:.2f} |")
    if consistency:
        lines += ["", "Is \"no worse than open loop\" a property of the motion? Motions whose "
                  "scenes all agree on it, against the count expected if every scene were an "
                  "independent draw with the overall rate q; last column: the chance of "
                  "\"no worse on >= 90 %\" of a 16-target suite for such draws.", "",
                  "| setting | mode | motions (scenes) | no worse, rate q | consistent motions "
                  "| expected if independent | chance of >= 90 % of 16 |",
                  "|---|---|---|---|---|---|---|"]
        for c in consistency:
            lines.append(f"| {c['setting']} | {c['mode']} | {c['motions']} ({c['scenes']}) | "
                         f"{c['no_worse_rate']:.2f} | {c['consistent']} | "
                         f"{c['expected_if_independent']:.1f} | "
                         f"{c['chance_90pct_of_suite']:.3f} |")
    return lines


def markdown(summary: list[dict[str, Any]], runs: list[dict[str, Any]],
             paired: list[dict[str, Any]] | None = None,
             spread: list[dict[str, Any]] | None = None,
             consistency: list[dict[str, Any]] | None = None) -> str:
    """The sweep as Markdown: per setting and mode, the paired comparison and replicate
    spread when given, then every run."""
    lines = ["# Planner weight sweep on the tuning targets", "",
             "Written by `ros2 run gran_ddp tune` (gran_ddp.tuning). A-D: RMSE target vs the "
             "simulator's final frame, full space, in-process closed loop "
             "(gran_ddp.inprocess_loop).", "",
             "| setting | mode | runs ok | median A-D [mm] | worst A-D [mm] | "
             "max final speed [m/s] | no worse than open loop |", "|---|---|---|---|---|---|---|"]
    fmt = lambda v: "-" if v is None else f"{v:.2f}"  # noqa: E731
    fmt4 = lambda v: "-" if v is None else f"{v:.4f}"  # noqa: E731
    for s in summary:
        lines.append(f"| {s['setting']} | {s['mode']} | {s['runs_ok']}/{s['runs']} | "
                     f"{fmt(s['median_A_D_mm'])} | {fmt(s['worst_A_D_mm'])} | "
                     f"{fmt4(s['max_final_speed'])} | "
                     f"{s['no_worse_than_open_loop'] or '-'} |")
    lines += statistics_markdown(paired or [], spread or [], consistency)
    lines += ["", "| setting | target | mode | A-D [mm] | final speed [m/s] | box x [m] | "
              "max abs(u) | s |", "|---|---|---|---|---|---|---|---|"]
    for r in runs:
        if "error" in r:
            lines.append(f"| {r['setting']} | {r['target']} | {r['mode']} | error: "
                         f"{r['error']} | | | | |")
            continue
        lines.append(f"| {r['setting']} | {r['target']} | {r['mode']} | {r['A_D_mm']:.2f} | "
                     f"{r['final_box_speed']:.4f} | {r['box_x_min']:.3f}..{r['box_x_max']:.3f}"
                     f" | {r['peak_u']:.2f} | {r['seconds']:.0f} |")
    return "\n".join(lines) + "\n"


def run_sweep(model_dir: str | Path, targets: Sequence[str | Path], grid: list[dict[str, float]],
              modes: Sequence[str], out: str | Path, workers: int = 2,
              threads: int = 1, engine: TaskEngine | None = None) -> dict[str, Any]:
    """Run the sweep (see module docstring); returns the written tuning.json content.

    ``engine``: where the runs go (None: a LocalEngine of ``workers`` processes, closed at
    the end; a given engine is left open). ``threads``: torch / Taichi threads per run.
    """
    bad = [m for m in modes if m not in MODES]
    if bad or not modes:
        raise ValueError(f"modes {list(modes)} must be values of {list(MODES)}")
    if workers < 1 or threads < 1:
        raise ValueError(f"workers = {workers} and threads = {threads} must be >= 1")
    files = [Path(p) for p in expand_target_items(list(targets), presets=False,
                                                      suite_split="tuning")]
    if not files:
        raise TargetError(f"no target files in {list(targets)}")
    for f in files:
        split = load_target(f).meta.get("split")
        if split != "tuning":
            raise TargetError(f"target {f} has split {split!r}; tune only on 'tuning' "
                              "targets (gran_ddp.target_suite)")
    for setting in grid:  # a bad setting fails here, before any run
        setting_config(setting)
        controller_options(setting)
    tasks = [(str(model_dir), s, str(f), m, threads) for s in grid for f in files
             for m in modes]
    out = Path(out)
    runs_dir = out / "runs"
    runs_dir.mkdir(parents=True, exist_ok=True)
    from gran_sim.version import host_signature  # no Taichi import

    identity = {"model": str(model_dir), "model_sha256": model_hash(model_dir)}
    sweep_file = runs_dir / "sweep.json"
    if sweep_file.exists():
        before = json.loads(sweep_file.read_text())
        if before.get("model_sha256") != identity["model_sha256"]:
            raise ValueError(f"{out} holds runs of another model ({before.get('model')!r}, "
                             f"sha256 {str(before.get('model_sha256'))[:12]}); give a new --out "
                             f"for {str(model_dir)!r}")
    else:
        write_json_atomic(sweep_file, identity)
    done: dict[int, dict[str, Any]] = {}
    for i, (_, s, f, m, _) in enumerate(tasks):
        path = runs_dir / f"{run_key(s, f, m)}.json"
        if path.exists():
            done[i] = json.loads(path.read_text())
    todo = [i for i in range(len(tasks)) if i not in done]
    if done:
        print(f"tune: {len(done)} of {len(tasks)} runs already in {runs_dir}, running "
              f"{len(todo)}", flush=True)
    own = engine is None
    if own:
        engine = LocalEngine(workers)
    try:
        for j, r in engine.map_unordered(_run_one, [tasks[i] for i in todo]):
            i = todo[j]
            _, s, f, m, _ = tasks[i]
            if "error" not in r:  # a failed run is reported, and tried again on a resume
                write_json_atomic(runs_dir / f"{run_key(s, f, m)}.json", r)
            done[i] = r
            print(json.dumps(r), flush=True)
    finally:
        if own:
            engine.close()
    runs = [done[i] for i in range(len(tasks))]
    data = report(runs, model=str(model_dir), model_sha256=identity["model_sha256"],
                  hosts=[host_signature()], targets=[str(f) for f in files], grid=grid,
                  modes=list(modes))
    write_report(out, data)
    return data


def report(runs: list[dict[str, Any]], baseline: dict | None = None,
           open_loop_setting: dict | None = None, **fields: Any) -> dict[str, Any]:
    """tuning.json content of ``runs``: ``fields`` (model, grid, ...), the per-setting
    summary, the paired comparison against ``baseline`` (default: the first run's setting),
    the replicate spread and the scene consistency of feedback and MPC against open loop
    (gran_ddp.tuning_stats; open loop of the same setting, or of ``open_loop_setting``), and
    the runs."""
    from gran_ddp.tuning_stats import paired_comparison, replicate_spread, scene_consistency

    modes = {r["mode"] for r in runs}
    consistency = [c for m in ("feedback", "mpc") if m in modes and "open_loop" in modes
                   for c in scene_consistency(runs, m, against_setting=open_loop_setting)]
    if open_loop_setting is not None:
        fields["open_loop_setting"] = open_loop_setting
    return {**fields, "summary": summarise(runs, open_loop_setting),
            "paired": paired_comparison(runs, baseline),
            "replicate_spread": replicate_spread(runs), "scene_consistency": consistency,
            "runs": runs}


def write_report(out: str | Path, data: dict[str, Any]) -> None:
    """Write OUT/tuning.json (atomic) and OUT/tuning.md of a :func:`report`."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "tuning.json", data)
    (out / "tuning.md").write_text(markdown(data["summary"], data["runs"], data["paired"],
                                            data["replicate_spread"],
                                            data.get("scene_consistency")))
