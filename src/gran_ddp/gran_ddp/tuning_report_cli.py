"""`ros2 run gran_ddp tuning_report`: one tuning report from the runs of several sweeps.

  ros2 run gran_ddp tuning_report --sweeps results/tuning/exact_mpc_weight runs/tune_rep \\
      --baseline mpc_control_weight=0.03 --out results/tuning/exact_mpc_weight_39

Reads each sweep's tuning.json (a file or the directory holding it), merges the runs and
writes OUT/tuning.json and OUT/tuning.md as `tune` does (gran_ddp.tuning.report): summary per
setting and mode, every setting against ``--baseline`` target by target (sign test and
bootstrap interval, gran_ddp.tuning_stats), the spread across a motion's replicates.
Sweeps of different models are refused (their model_sha256, or without one their model
path, must agree), and so is a (setting, target, mode) whose A-D differs between two sweeps
(the loops are deterministic: the same run gives the same bits on one host kind). Sweeps of
several host kinds (tuning.json "hosts") are merged with a warning: there a paired
difference includes the host's rounding. Exit status 0 done, 2 bad input.

  ros2 run gran_ddp tuning_report --between results/tuning/base_control \
      results/tuning/exact_control --baseline control=0.03

compares two sweeps instead (nothing written): per mode, over the runs both hold (of the
``--baseline`` setting only, if given), the median and largest |A-D difference| and B
against A target by target (better / worse, median difference with its interval, sign test,
clear gain; gran_ddp.tuning_stats.run_differences): the same closed loops on two host kinds,
or with two models (A and B may each be several sweeps joined by commas, merged as above).
``--targets PATTERN ...`` keeps only the runs whose target name matches one of the shell
patterns (e.g. 'tune_osc*': a family's motions and their replicates); ``--widths W ...``
only those whose target's box width [m] is one of W (read from the target files the
sweeps list in their "targets"; to 1e-6 m), e.g. to see whether a model's gain depends on
the box.
"""
from __future__ import annotations

import argparse
import fnmatch
import json
import sys
from pathlib import Path
from typing import Any

RUN_KEYS = ("setting", "target", "mode", "A_D_mm", "final_box_speed")


def load_sweep(item: str) -> dict[str, Any]:
    """tuning.json of ``item`` (the file, or a directory holding it); ValueError naming it."""
    p = Path(item)
    f = p / "tuning.json" if p.is_dir() else p
    if not f.is_file():
        raise ValueError(f"--sweeps {item}: no tuning.json there")
    try:
        data = json.loads(f.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"--sweeps {item}: {f} is not JSON ({err})") from None
    if not isinstance(data, dict) or not isinstance(data.get("runs"), list):
        raise ValueError(f"--sweeps {item}: {f} has no 'runs' list (not a tune report)")
    for i, r in enumerate(data["runs"]):
        need = RUN_KEYS if "error" not in r else RUN_KEYS[:3]
        missing = [k for k in need if not isinstance(r, dict) or k not in r]
        if missing:
            raise ValueError(f"--sweeps {item}: run {i} lacks {missing} (a run needs "
                             f"{list(RUN_KEYS)}, or its 'error')")
    return data


def merge(sweeps: list[dict[str, Any]], names: list[str]) -> tuple[list[dict], dict]:
    """Runs of all sweeps without repeats, and the model identity they share."""
    shas = {s.get("model_sha256") for s in sweeps} - {None}
    if len(shas) > 1:
        raise ValueError(f"the sweeps ran different models (model_sha256 {sorted(shas)})")
    if any(s.get("model_sha256") is None for s in sweeps):
        paths = {s.get("model") for s in sweeps}
        if len(paths) > 1:
            raise ValueError(f"the sweeps name different models {sorted(map(str, paths))} and "
                             "not all record a model_sha256 to tell they are the same")
    seen: dict[str, tuple[dict, str, list]] = {}
    runs = []
    for sweep, name in zip(sweeps, names):
        for r in sweep["runs"]:
            key = json.dumps([r["setting"], r["target"], r["mode"]], sort_keys=True)
            if key in seen:
                first, where, hosts = seen[key]
                if "error" not in r and "error" not in first and r["A_D_mm"] != first["A_D_mm"]:
                    if hosts and sweep.get("hosts"):
                        why = ("other host kinds, which round differently"
                               if hosts != sweep["hosts"] else "not the same code or model")
                    else:
                        why = "not the same code, model or host kind"
                    raise ValueError(f"run {key} gives A-D {first['A_D_mm']} mm in {where} and "
                                     f"{r['A_D_mm']} mm in {name}: {why}; give one of them")
                continue
            seen[key] = (r, name, sweep.get("hosts", []))
            runs.append(r)
    models = {s.get("model") for s in sweeps}
    hosts = sorted({h for s in sweeps for h in s.get("hosts", [])})
    return runs, {"model": sorted(map(str, models))[0] if len(models) == 1 else
                  sorted(map(str, models)), "model_sha256": next(iter(shas), None),
                  "hosts": hosts,
                  "sweeps_without_host": [n for s, n in zip(sweeps, names)
                                          if not s.get("hosts")]}


def host_warning(identity: dict) -> str | None:
    """A warning when the merged sweeps ran on more than one host kind, or some do not say:
    the same closed loop on another CPU kind rounds differently (gran_sim.version
    .host_signature), so runs of two hosts compare like two scenes, not bit for bit."""
    hosts, unknown = identity["hosts"], identity["sweeps_without_host"]
    if len(hosts) > 1 or (hosts and unknown):
        return (f"the sweeps ran on {len(hosts)} host kind(s) {hosts}"
                + (f" and {unknown} record none" if unknown else "")
                + ": a paired difference between runs of two hosts includes the host's "
                  "rounding, not only the setting")
    return None


def parse_setting(items: list[str] | None, flag: str = "--baseline") -> dict[str, float] | None:
    """``["mpc_control_weight=0.03"]`` -> {"mpc_control_weight": 0.03}; None for none;
    ValueError naming ``flag`` and the bad item."""
    if not items:
        return None
    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        try:
            out[name] = float(value)
        except ValueError:
            sep = ""
        if not sep or not name:
            raise ValueError(f"{flag} {item!r} must be NAME=VALUE with a number")
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="tuning_report", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--sweeps", nargs="+",
                      help="tuning.json files or directories holding one")
    what.add_argument("--between", nargs=2, metavar=("A", "B"),
                      help="two sweeps (each SWEEP[,SWEEP...]): print how far the runs they "
                           "share differ, per mode, and B against A")
    p.add_argument("--baseline", nargs="*",
                   help="NAME=VALUE of the setting the others are compared with (default: "
                        "the first run's setting)")
    p.add_argument("--open-loop-setting", nargs="*", default=None, metavar="NAME=VALUE",
                   help="compare every setting's feedback / MPC runs with the open-loop runs "
                        "of this setting (no NAME=VALUE: the defaults' setting {}), e.g. "
                        "when the MPC sweep swept only MPC; default: the same setting's")
    p.add_argument("--out", help="directory for tuning.json and tuning.md (with --sweeps)")
    p.add_argument("--targets", nargs="+", metavar="PATTERN",
                   help="with --between: only targets whose name matches one of these shell "
                        "patterns (e.g. 'tune_osc*')")
    p.add_argument("--widths", nargs="+", type=float, metavar="W",
                   help="with --between: only targets whose box width [m] is one of these "
                        "(from the target files the sweeps list)")
    args = p.parse_args(argv)
    if (args.targets or args.widths) and not args.between:
        p.error("--targets and --widths work with --between only")
    if args.between:
        return _between(args.between, args.baseline, args.targets, args.widths)
    if not args.out:
        p.error("--out is required with --sweeps")
    from gran_ddp.tuning import report, write_report

    try:
        sweeps = [load_sweep(s) for s in args.sweeps]
        runs, identity = merge(sweeps, args.sweeps)
        if not runs:
            raise ValueError("the sweeps hold no runs")
        warning = host_warning(identity)
        if warning:
            print(f"tuning_report: warning: {warning}", file=sys.stderr)
        ol = (None if args.open_loop_setting is None
              else parse_setting(args.open_loop_setting, "--open-loop-setting") or {})
        data = report(runs, parse_setting(args.baseline), ol, **identity,
                      sweeps=list(args.sweeps),
                      command="tuning_report " + " ".join(sys.argv[1:] if argv is None
                                                          else argv))
        write_report(args.out, data)
    except ValueError as err:
        print(f"tuning_report: {err}", file=sys.stderr)
        return 2
    for c in data["paired"]:
        print(f"{c['mode']:9s} {json.dumps(c['setting'])} vs {json.dumps(c['baseline'])}: "
              f"{c['better']}/{c['worse']}/{c['ties']} better/worse/tied of {c['targets']}, "
              f"median {c['median_diff_mm']:+.2f} mm [{c['ci_mm'][0]:+.2f}, "
              f"{c['ci_mm'][1]:+.2f}], p = {c['sign_test_p']:.3f}"
              f"{', clear gain' if c['clear_gain'] else ''}")
    print(f"tuning_report: {len(runs)} runs -> {args.out}/tuning.json")
    return 0


def select_targets(runs: list[dict], patterns: list[str] | None) -> list[dict]:
    """The runs whose target matches one of the shell ``patterns`` (all runs for None)."""
    if not patterns:
        return runs
    return [r for r in runs if any(fnmatch.fnmatchcase(r["target"], q) for q in patterns)]


def target_widths(sweeps: list[dict[str, Any]]) -> dict[str, float]:
    """Box width [m] of every target the sweeps list in "targets" (target .npz paths or
    presets), by target name; ValueError naming a file that cannot be read."""
    from gran_ddp.targets import TargetError, load_target

    widths: dict[str, float] = {}
    for sweep in sweeps:
        for spec in sweep.get("targets") or []:
            try:
                t = load_target(spec)
            except TargetError as err:
                raise ValueError(f"--widths needs the sweeps' target files: {err}") from None
            widths[t.name] = t.box_width
    return widths


def select_widths(runs: list[dict], widths: list[float] | None,
                  width_of: dict[str, float]) -> list[dict]:
    """The runs whose target's box width is one of ``widths`` [m] to 1e-6 (all for None);
    ValueError naming a run's target of unknown width."""
    if not widths:
        return runs
    out = []
    for r in runs:
        if r["target"] not in width_of:
            raise ValueError(f"--widths: the width of target {r['target']!r} is unknown (its "
                             "sweep does not list its file in 'targets')")
        if any(abs(width_of[r["target"]] - w) <= 1e-6 for w in widths):
            out.append(r)
    return out


def _between(pair: list[str], baseline: list[str] | None,
             targets: list[str] | None = None, widths: list[float] | None = None) -> int:
    from gran_ddp.tuning_stats import run_differences

    try:
        sides = []
        for side in pair:
            names = [n for n in side.split(",") if n]
            sweeps = [load_sweep(n) for n in names]
            runs, identity = merge(sweeps, names)
            runs = select_targets(runs, targets)
            if widths:
                runs = select_widths(runs, widths, target_widths(sweeps))
            sides.append((runs, identity))
        (ra, ia), (rb, ib) = sides
        rows = run_differences(ra, rb, parse_setting(baseline))
        if not rows:
            raise ValueError(f"{pair[0]} and {pair[1]} share no run"
                             + (f" of setting {' '.join(baseline)}" if baseline else "")
                             + (f" of a target matching {targets}" if targets else "")
                             + (f" of a target of width {widths} m" if widths else ""))
    except ValueError as err:
        print(f"tuning_report: {err}", file=sys.stderr)
        return 2
    for tag, ident in (("A", ia), ("B", ib)):
        print(f"{tag}: model {ident['model']} ({(ident['model_sha256'] or 'no sha256')[:12]}),"
              f" hosts {ident['hosts'] or 'not recorded'}")
    for r in rows:
        print(f"{r['mode']:9s} {r['runs']} runs in both, {r['identical']} identical: |A-D(A) - "
              f"A-D(B)| median {r['median_abs_diff_mm']:.2f} mm, largest "
              f"{r['max_abs_diff_mm']:.2f} mm ({r['max_target']}); median A {r['median_a_mm']:.2f}"
              f" / B {r['median_b_mm']:.2f} mm; B better / worse / tied {r['better']}/"
              f"{r['worse']}/{r['ties']}, median B - A {r['median_diff_mm']:+.2f} mm "
              f"[{r['ci_mm'][0]:+.2f}, {r['ci_mm'][1]:+.2f}], p = {r['sign_test_p']:.3f}"
              f"{', clear gain' if r['clear_gain'] else ''}")
        m = r["by_motion"]
        print(f"{'':9s} by motion (B - A averaged over each motion's scenes, {m['motions']} "
              f"motions): B better / worse / tied {m['better']}/{m['worse']}/{m['ties']}, "
              f"median {m['median_diff_mm']:+.2f} mm [{m['ci_mm'][0]:+.2f}, "
              f"{m['ci_mm'][1]:+.2f}], p = {m['sign_test_p']:.4f}"
              f"{', clear gain' if m['clear_gain'] else ''}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
