"""`ros2 run gran_eval results`: the results of a suite, generated, not copied (issue 12,
item 7).

Inputs: a suite directory (OUT/suite_results.json of `ros2 run gran_eval suite`, each
successful case with report/metrics.json and, after `ros2 run gran_eval settle --suite OUT`,
its "settled" document), the per-target baselines of `ros2 run gran_eval target_baselines`,
optionally the model's evaluation JSON (`ros2 run gran_model evaluate`), the stage wall
times of `make reproduce` (a JSON {stage: seconds}) and the model on the targets' own motions
(`ros2 run gran_ddp own_motion`: how far the model's prediction of the motion that made a
target ends from it, the model error a plan inherits).

Outputs (``--out DIR``): results.json (``FORMAT``; every number the tables show, in mm where
the key ends in _mm), RESULTS.md (the tables and the must-show criteria of issue 12 as
PASS/FAIL lines) and figures (ad_per_target.png: A-D per target and mode with the do-nothing
and A-B baselines; settled.png: A-D at the final frame vs settled, best mode).

Per target: do nothing, A-B (PCA floor), own motion (re-simulated; and through the model
when given), A-D of each mode (final frame), settled
A-D, final box speed, max |x - centre|, max |u| of the best mode, and A-D / do nothing. The
best mode is the one with the lowest median A-D over the evaluation targets. Targets of the
tuning split are tabled but kept out of the criteria.

The README's results block (between ``README_BEGIN`` and ``README_END``) is
:func:`readme_block` of results.json; :func:`splice_readme` writes it (scripts/
readme_results.py), tests/test_readme_results.py checks that they agree.

  ros2 run gran_eval results --suite runs/reproduce/suite --baselines \\
      runs/reproduce/baselines.json --model-eval runs/reproduce/model/evaluation \\
      --timings results/timings.json --out results
"""
from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

FORMAT = "gran_eval.results/1"
MODES = ("open_loop", "feedback", "mpc")
MODE_TITLES = {"open_loop": "open loop", "feedback": "feedback", "mpc": "MPC"}
README_BEGIN = "<!-- results:begin -->"
README_END = "<!-- results:end -->"
U_MAX = 8.0  # [m/s^2] gran_ddp.planner.PlannerConfig.u_max
TERMINAL_SPEED = 0.02  # [m/s] gran_ddp.planner.PlannerConfig.terminal_speed
WORKSPACE = (0.2, 0.8)  # [m]
# issue 12 "Must show" thresholds
MEDIAN_AD_MM, WORST_AD_MM = 3.0, 6.0
RATIO_EVERY, RATIO_MEDIAN = 0.25, 0.15
NO_WORSE_SHARE = 0.90
MODEL_GAIN = 2.0
OWN_MOTION_MM = 0.1
U_SLACK = 1e-9  # [m/s^2] rounding allowance on |u| <= u_max


class ResultsError(ValueError):
    """Inputs that cannot be turned into results (the message says why)."""


def _mm(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else round(1e3 * float(x), 6)


def _label(target: str) -> str:
    return Path(target).stem if str(target).endswith(".npz") else str(target)


def _load_json(path: str | Path, what: str) -> dict[str, Any]:
    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ResultsError(f"{what} {path}: cannot be read as JSON ({err})") from err
    if not isinstance(doc, dict):
        raise ResultsError(f"{what} {path}: expected a JSON object")
    return doc


def run_row(case: Mapping[str, Any]) -> dict[str, Any]:
    """One suite case -> its numbers: success, A-D/B-C/C-D [mm] at the final frame and
    settled, final box speed [m/s], box range, max |x - centre| [m], max |u| [m/s^2]."""
    row: dict[str, Any] = {"success": bool(case.get("success")),
                           "wall_time_s": case.get("wall_time_s")}
    if case.get("failure"):
        row["failure"] = str(case["failure"])
    m = case.get("metrics") or {}
    for key in ("A_D", "B_C", "C_D"):
        row[f"{key}_mm"] = _mm((m.get(key) or {}).get("rmse"))
    s = case.get("settled")
    if s:
        row["A_D_settled_mm"] = _mm(s["A_D_settled"]["rmse"])
        box = s["box"]
        row.update(final_speed=box["final_speed"], max_abs_offset=box["max_abs_offset"],
                   min_x=box["min_x"], max_x=box["max_x"], max_abs_u=box["max_abs_u"],
                   resim_max_dev=s["resim"]["max_dev_final"],
                   resim_verified=bool(s["resim"]["verified"]),
                   brake_frames=s["brake_frames"])
        if row["A_D_mm"] is None:
            row["A_D_mm"] = _mm(s["A_D_final"]["rmse"])
    elif case.get("settle_error"):
        row["settle_error"] = str(case["settle_error"])
    return row


def _median(xs: Sequence[float]) -> float | None:
    return float(statistics.median(xs)) if xs else None


def build_results(suite: Mapping[str, Any], baselines: Mapping[str, Any],
                  model_eval: Mapping[str, Any] | None = None,
                  timings: Mapping[str, float] | None = None,
                  model_own_motion: Mapping[str, Any] | None = None,
                  u_max: float = U_MAX, terminal_speed: float = TERMINAL_SPEED,
                  workspace: tuple[float, float] = WORKSPACE) -> dict[str, Any]:
    """The results document from a suite_results.json, a target_baselines JSON, optionally
    a model evaluation.json, stage timings {stage: s} and the model on the targets' own
    motions (a gran_ddp.own_motion document; module docstring)."""
    own_model: Mapping[str, Any] = {}
    if model_own_motion is not None:
        own_model = model_own_motion.get("targets")
        if not isinstance(own_model, dict):
            raise ResultsError("own motion: no 'targets' object (not a gran_ddp.own_motion "
                               "JSON?)")
    base = baselines.get("targets")
    if not isinstance(base, dict):
        raise ResultsError("baselines: no 'targets' object (not a target_baselines JSON?)")
    cases = suite.get("cases")
    if not isinstance(cases, list) or not cases:
        raise ResultsError("suite: no 'cases' (not a suite_results.json?)")
    modes = [m for m in MODES if any(c.get("mode") == m for c in cases)]
    names: list[str] = []
    runs: dict[str, dict[str, dict[str, Any]]] = {}
    for c in cases:
        name = _label(c.get("target", ""))
        if c.get("mode") not in MODES:
            raise ResultsError(f"suite case {c.get('case')!r}: mode {c.get('mode')!r} is not "
                               f"one of {MODES}")
        if name not in names:
            names.append(name)
        runs.setdefault(name, {})[c["mode"]] = ({"success": False, "failure": "pending"}
                                                if c.get("status") == "pending" else run_row(c))
    missing = [n for n in names if n not in base]
    if missing:
        raise ResultsError(f"baselines have no entry for target(s) {missing}; they cover "
                           f"{sorted(base)}")
    targets = []
    for name in names:
        b = base[name]
        targets.append({
            "name": name, "split": b.get("split") or "eval", "family": b.get("family", ""),
            "width": b.get("width"),
            "do_nothing_mm": _mm(b["do_nothing"]["rmse"]),
            "A_B_mm": _mm((b.get("A_B") or {}).get("rmse")),
            "own_motion_mm": _mm(b["own_motion"]["rmse"]),
            "own_motion_max_dev_mm": _mm(b["own_motion"].get("max_dev")),
            "model_own_motion_mm": _mm((own_model.get(name) or {}).get("model_vs_target")),
            "modes": runs[name]})
    ev = [t for t in targets if t["split"] != "tuning"]

    def ad(t: dict, mode: str, key: str = "A_D_mm") -> float | None:
        r = t["modes"].get(mode)
        return r.get(key) if r and r.get("success") else None

    summary: dict[str, Any] = {}
    for mode in modes:
        vals = [ad(t, mode) for t in ev]
        ok = [v for v in vals if v is not None]
        settled = [v for v in (ad(t, mode, "A_D_settled_mm") for t in ev) if v is not None]
        ratios = [ad(t, mode) / t["do_nothing_mm"] for t in ev
                  if ad(t, mode) is not None and t["do_nothing_mm"]]
        cd = [v for v in (ad(t, mode, "C_D_mm") for t in ev) if v is not None]
        summary[mode] = {"targets": len(ev), "succeeded": len(ok),
                         "median_A_D_mm": _median(ok), "worst_A_D_mm": max(ok, default=None),
                         "median_settled_mm": _median(settled),
                         "worst_settled_mm": max(settled, default=None),
                         "median_ratio": _median(ratios),
                         "worst_ratio": max(ratios, default=None),
                         "median_C_D_mm": _median(cd)}
    complete = [m for m in modes if summary[m]["succeeded"] == len(ev) and ev]
    pool = complete or [m for m in modes if summary[m]["median_A_D_mm"] is not None]
    best = min(pool, key=lambda m: summary[m]["median_A_D_mm"]) if pool else None
    for t in targets:
        r = t["modes"].get(best) if best else None
        t["best"] = {"mode": best,
                     "A_D_mm": ad(t, best) if best else None,
                     "A_D_settled_mm": ad(t, best, "A_D_settled_mm") if best else None,
                     "ratio": (ad(t, best) / t["do_nothing_mm"]
                               if best and ad(t, best) is not None and t["do_nothing_mm"]
                               else None),
                     **{k: r.get(k) for k in ("final_speed", "max_abs_offset", "max_abs_u")
                        if r}}
    doc: dict[str, Any] = {
        "format": FORMAT, "model": suite.get("model"), "modes": modes, "best_mode": best,
        "suite": {k: suite.get(k) for k in ("engine", "closed_loop_args", "wall_time_s",
                                            "num_cases", "num_success")},
        "baselines": {"model": baselines.get("model"),
                      "tolerance_m": baselines.get("tolerance_m")},
        "limits": {"u_max": u_max, "terminal_speed": terminal_speed,
                   "workspace": list(workspace)},
        "targets": targets, "summary": summary,
        "model_eval": model_summary(model_eval) if model_eval else None,
        "model_own_motion": None if model_own_motion is None else {
            "model": model_own_motion.get("model"),
            "median_mm": _median([t["model_own_motion_mm"] for t in ev
                                  if t["model_own_motion_mm"] is not None])},
        "timings": dict(timings) if timings else None}
    doc["criteria"] = criteria(doc)
    return doc


def model_summary(ev: Mapping[str, Any]) -> dict[str, Any]:
    """Held-out rollout error [mm] (full space, mean frame, mean over episodes) of the GNN
    and the linear baseline from a gran_model evaluation.json, and their ratio."""
    try:
        g = ev["models"]["gnn"]["rollout"]["aggregate"]["full_rmse_mean"]["mean"]
        lin = ev["models"]["linear"]["rollout"]["aggregate"]["full_rmse_mean"]["mean"]
    except (KeyError, TypeError) as err:
        raise ResultsError(f"model evaluation: no models.gnn/linear rollout aggregate "
                           f"full_rmse_mean ({err})") from err
    return {"gnn_rollout_mm": _mm(g), "linear_rollout_mm": _mm(lin),
            "linear_over_gnn": float(lin / g) if g else None,
            "episodes": ev.get("episodes"), "selection": ev.get("selection"),
            "model_id": ev.get("model_id")}


def criteria(doc: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The must-show criteria of issue 12 as [{name, value, pass}] (no data: pass False)."""
    ev = [t for t in doc["targets"] if t["split"] != "tuning"]
    best, S, lim = doc["best_mode"], doc["summary"], doc["limits"]
    out: list[dict[str, Any]] = []

    def add(name: str, ok: bool | None, value: str) -> None:
        out.append({"name": name, "pass": bool(ok), "value": value})

    def fmt(x: float | None, unit: str = " mm", d: int = 2) -> str:
        return "no data" if x is None else f"{x:.{d}f}{unit}"

    sb = S.get(best, {}) if best else {}
    add(f"median A-D <= {MEDIAN_AD_MM:g} mm in the best mode ({best})",
        sb.get("median_A_D_mm") is not None and sb["median_A_D_mm"] <= MEDIAN_AD_MM,
        fmt(sb.get("median_A_D_mm")))
    add(f"worst A-D <= {WORST_AD_MM:g} mm in the best mode",
        sb.get("worst_A_D_mm") is not None and sb.get("succeeded") == len(ev)
        and sb["worst_A_D_mm"] <= WORST_AD_MM, fmt(sb.get("worst_A_D_mm")))
    ratios = [t["best"]["ratio"] for t in ev]
    # targets where the bound lies below the PCA floor A-B: no controller reaches it in
    # this subspace (A-D >= A-B up to the reconstruction's own error)
    floored = [t["name"] for t in ev if t.get("A_B_mm") is not None and t["do_nothing_mm"]
               and RATIO_EVERY * t["do_nothing_mm"] < t["A_B_mm"]]
    add(f"A-D <= {RATIO_EVERY:g} x do nothing on every target (best mode)",
        bool(ev) and all(r is not None and r <= RATIO_EVERY for r in ratios),
        "worst " + fmt(max((r for r in ratios if r is not None), default=None), "", 3)
        + f", {sum(r is None for r in ratios)} missing; bound below the A-B floor on "
        + (f"{len(floored)} ({', '.join(floored)})" if floored else "none"))
    add(f"median A-D / do nothing <= {RATIO_MEDIAN:g} (best mode)",
        sb.get("median_ratio") is not None and sb["median_ratio"] <= RATIO_MEDIAN,
        fmt(sb.get("median_ratio"), "", 3))
    for mode in ("feedback", "mpc"):
        if mode not in doc["modes"] or "open_loop" not in doc["modes"]:
            add(f"{MODE_TITLES[mode]} no worse than open loop on >= {NO_WORSE_SHARE:.0%} of "
                "targets", False, "not run")
            continue
        pairs = [(t["modes"].get(mode) or {}, t["modes"].get("open_loop") or {}) for t in ev]
        good = sum(1 for a, b in pairs if a.get("success") and b.get("success")
                   and a.get("A_D_mm") is not None and b.get("A_D_mm") is not None
                   and a["A_D_mm"] <= b["A_D_mm"])
        share = good / len(ev) if ev else 0.0
        add(f"{MODE_TITLES[mode]} no worse than open loop on >= {NO_WORSE_SHARE:.0%} of "
            "targets", bool(ev) and share >= NO_WORSE_SHARE, f"{good}/{len(ev)}")
    rows = [r for t in ev for r in t["modes"].values()]
    settled = [r for r in rows if "final_speed" in r]
    n_missing = len(rows) - len(settled)
    add("every run succeeded", bool(rows) and all(r.get("success") for r in rows),
        f"{sum(bool(r.get('success')) for r in rows)}/{len(rows)}")
    speed = max((r["final_speed"] for r in settled), default=None)
    add(f"final box speed <= {lim['terminal_speed']:g} m/s in every run",
        not n_missing and bool(rows) and speed <= lim["terminal_speed"],
        f"max {fmt(speed, ' m/s', 4)}, {n_missing} runs without data")
    lo, hi = lim["workspace"]
    inside = [r for r in settled if lo <= r["min_x"] and r["max_x"] <= hi]
    add(f"box inside the workspace [{lo:g}, {hi:g}] m in every run",
        not n_missing and bool(rows) and len(inside) == len(settled),
        f"{len(inside)}/{len(rows)}; box x in [{fmt(min((r['min_x'] for r in settled), default=None), ' m', 3)}, "  # noqa: E501
        f"{fmt(max((r['max_x'] for r in settled), default=None), ' m', 3)}]")
    umax = max((r["max_abs_u"] for r in settled), default=None)
    add(f"|u| <= u_max = {lim['u_max']:g} m/s^2 in every run",
        not n_missing and bool(rows) and umax <= lim["u_max"] + U_SLACK,
        f"max {fmt(umax, ' m/s^2', 3)}")
    own = [t["own_motion_max_dev_mm"] for t in doc["targets"]]
    add(f"every target's own motion re-simulated lands within {OWN_MOTION_MM:g} mm (largest "
        "particle deviation)",
        bool(own) and all(v is not None and v <= OWN_MOTION_MM for v in own),
        "max " + fmt(max((v for v in own if v is not None), default=None), " mm", 4))
    add("re-simulated terminal cloud equals the bag's in every run (settled score valid)",
        not n_missing and bool(rows) and all(r["resim_verified"] for r in settled),
        "max deviation " + fmt(max((r["resim_max_dev"] for r in settled), default=None),
                               " m", 2).replace(".00 m", " m"))
    me = doc.get("model_eval")
    if me:
        add(f"model: held-out rollout error >= {MODEL_GAIN:g}x lower than the linear "
            "baseline", me["linear_over_gnn"] is not None
            and me["linear_over_gnn"] >= MODEL_GAIN,
            f"{me['linear_over_gnn']:.2f}x ({me['gnn_rollout_mm']:.2f} vs "
            f"{me['linear_rollout_mm']:.2f} mm)")
    return out


# ------------------------------------------------------------------------------- markdown

def _c(x: Any, d: int = 2) -> str:
    return "-" if x is None else f"{x:.{d}f}"


def _cell(t: Mapping[str, Any], mode: str, key: str = "A_D_mm", d: int = 2) -> str:
    r = t["modes"].get(mode)
    if r is None:
        return "-"
    if not r.get("success"):
        return "FAIL"
    return _c(r.get(key), d)


def target_table(doc: Mapping[str, Any]) -> str:
    """Per-target table (mm unless stated): baselines, A-D per mode, best mode's settled A-D,
    ratio to do nothing, final box speed, max |x - centre|, max |u|; then median and worst."""
    modes, best = doc["modes"], doc["best_mode"]
    with_model = doc.get("model_own_motion") is not None
    head = (["target", "do nothing", "A-B floor", "own motion"]
            + (["model on own motion"] if with_model else [])
            + [MODE_TITLES[m] for m in modes]
            + [f"settled ({MODE_TITLES.get(best, '-')})", "best / do nothing",
               "final speed [m/s]", "max abs(x - c) [m]", "max abs(u) [m/s^2]"])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for t in doc["targets"]:
        b = t["best"]
        name = t["name"] + (" (tuning)" if t["split"] == "tuning" else "")
        cells = [name, _c(t["do_nothing_mm"]), _c(t["A_B_mm"]), _c(t["own_motion_mm"], 4)]
        cells += [_c(t.get("model_own_motion_mm"))] if with_model else []
        cells += [_cell(t, m) for m in modes]
        cells += [_c(b.get("A_D_settled_mm")), _c(b.get("ratio"), 3),
                  _c(b.get("final_speed"), 4), _c(b.get("max_abs_offset"), 3),
                  _c(b.get("max_abs_u"), 2)]
        lines.append("| " + " | ".join(cells) + " |")
    S = doc["summary"]
    for what, key, rkey in (("median", "median_A_D_mm", "median_ratio"),
                            ("worst", "worst_A_D_mm", "worst_ratio")):
        cells = [f"**{what}**", "", "", ""]
        if with_model:
            own = doc["model_own_motion"]
            cells.append(_c(own["median_mm"]) if what == "median" else "")
        cells += [_c(S[m][key]) for m in modes]
        sk = "median_settled_mm" if what == "median" else "worst_settled_mm"
        cells += [_c(S.get(best, {}).get(sk)), _c(S.get(best, {}).get(rkey), 3), "", "", ""]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def mode_table(doc: Mapping[str, Any]) -> str:
    """Per mode: runs succeeded, median/worst A-D and settled A-D [mm], median ratio to do
    nothing, median C-D [mm]."""
    head = ["mode", "runs ok", "median A-D", "worst A-D", "median settled", "worst settled",
            "median A-D / do nothing", "median C-D"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for m in doc["modes"]:
        s = doc["summary"][m]
        lines.append("| " + " | ".join([
            MODE_TITLES[m] + (" (best)" if m == doc["best_mode"] else ""),
            f"{s['succeeded']}/{s['targets']}", _c(s["median_A_D_mm"]), _c(s["worst_A_D_mm"]),
            _c(s["median_settled_mm"]), _c(s["worst_settled_mm"]), _c(s["median_ratio"], 3),
            _c(s["median_C_D_mm"])]) + " |")
    return "\n".join(lines)


def criteria_lines(doc: Mapping[str, Any]) -> str:
    return "\n".join(f"- **{'PASS' if c['pass'] else 'FAIL'}** {c['name']}: {c['value']}"
                     for c in doc["criteria"])


def timings_table(doc: Mapping[str, Any]) -> str:
    t = doc.get("timings") or {}
    if not t:
        return "(no stage timings given)"
    lines = ["| stage | wall time [s] |", "|---|---|"]
    lines += [f"| {k} | {float(v):.0f} |" for k, v in t.items()]
    lines.append(f"| **total** | {sum(float(v) for v in t.values()):.0f} |")
    return "\n".join(lines)


def run_table(doc: Mapping[str, Any]) -> str:
    """Every run: A-D final/settled, B-C, C-D [mm], final speed, box x range, max |u|,
    re-simulation deviation, failure."""
    head = ["target", "mode", "A-D", "settled", "B-C", "C-D", "final speed [m/s]",
            "box x [m]", "max abs(u)", "resim dev [m]", "note"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for t in doc["targets"]:
        for m in doc["modes"]:
            r = t["modes"].get(m)
            if r is None:
                continue
            box = (f"{r['min_x']:.3f}..{r['max_x']:.3f}" if "min_x" in r else "-")
            note = r.get("failure") or r.get("settle_error") or ""
            lines.append("| " + " | ".join([
                t["name"], MODE_TITLES[m], _c(r.get("A_D_mm")), _c(r.get("A_D_settled_mm")),
                _c(r.get("B_C_mm")), _c(r.get("C_D_mm")), _c(r.get("final_speed"), 4), box,
                _c(r.get("max_abs_u")),
                "-" if r.get("resim_max_dev") is None else f"{r['resim_max_dev']:.1e}",
                note.replace("|", "/")[:80]]) + " |")
    return "\n".join(lines)


def results_markdown(doc: Mapping[str, Any]) -> str:
    """RESULTS.md: all tables, the criteria and the timings."""
    me = doc.get("model_eval")
    model = (f"\nModel: held-out rollout error (full space, mean frame) GNN "
             f"{me['gnn_rollout_mm']:.2f} mm, linear {me['linear_rollout_mm']:.2f} mm "
             f"({me['linear_over_gnn']:.2f}x).\n" if me else "")
    return "\n".join([
        "# Results", "",
        "Generated by `ros2 run gran_eval results` from results.json (do not edit by hand).",
        f"Model: `{doc.get('model')}`; best mode: {doc['best_mode']}. RMSE A-D in mm, full "
        "space, at the terminal frame; settled: after braking the box to rest "
        "(|a| <= u_max) and holding it 0.5 s (gran_eval.settle).", "",
        "## Per target", "", target_table(doc), "", "## Per mode", "", mode_table(doc), "",
        "## Must show (issue 12)", "", criteria_lines(doc), model, "## Every run", "",
        run_table(doc), "", "## Wall times", "", timings_table(doc), "",
        "Figures: ad_per_target.png, settled.png.", ""])


def readme_block(doc: Mapping[str, Any] | None) -> str:
    """The README's results block (markers included) for results.json ``doc`` (None: the
    placeholder that says no results were generated yet)."""
    if doc is None:
        body = ("No results yet: `make reproduce` writes results/results.json, then "
                "`python scripts/readme_results.py` fills this block.")
    else:
        t = doc.get("timings") or {}
        wall = (" Stage wall times [s]: " + ", ".join(f"{k} {float(v):.0f}" for k, v in t.items())
                + "." if t else "")
        body = "\n".join([
            f"Generated from results/results.json (model `{Path(str(doc.get('model'))).name}`"
            f", best mode {doc['best_mode']}; RMSE in mm, details in results/RESULTS.md)."
            + wall, "", target_table(doc), "", mode_table(doc), "", criteria_lines(doc)])
    return f"{README_BEGIN}\n{body}\n{README_END}"


def splice_readme(text: str, doc: Mapping[str, Any] | None) -> str:
    """README text with the block between the markers replaced by readme_block(doc)."""
    i, j = text.find(README_BEGIN), text.find(README_END)
    if i < 0 or j < i or text.count(README_BEGIN) != 1 or text.count(README_END) != 1:
        raise ResultsError(f"README needs exactly one {README_BEGIN} followed by one "
                           f"{README_END}")
    return text[:i] + readme_block(doc) + text[j + len(README_END):]


def readme_section(text: str) -> str:
    """The README's current results block (markers included)."""
    i, j = text.find(README_BEGIN), text.find(README_END)
    if i < 0 or j < i:
        raise ResultsError(f"README has no {README_BEGIN} ... {README_END} block")
    return text[i:j + len(README_END)]


# -------------------------------------------------------------------------------- figures

def write_figures(doc: Mapping[str, Any], out: Path) -> list[Path]:
    """ad_per_target.png and settled.png (matplotlib, Agg)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    targets, modes = doc["targets"], doc["modes"]
    names = [t["name"] for t in targets]
    x = np.arange(len(names))
    w = 0.8 / max(1, len(modes))
    paths = []
    fig, ax = plt.subplots(figsize=(max(6.0, 0.7 * len(names) + 2), 4.2))
    for i, m in enumerate(modes):
        vals = [(t["modes"].get(m) or {}).get("A_D_mm") for t in targets]
        ax.bar(x - 0.4 + w * (i + 0.5), [np.nan if v is None else v for v in vals], w,
               label=MODE_TITLES[m])
    dn = [t["do_nothing_mm"] for t in targets]
    ab = [np.nan if t["A_B_mm"] is None else t["A_B_mm"] for t in targets]
    ax.scatter(x, dn, marker="_", s=400, color="k", label="do nothing", zorder=3)
    ax.scatter(x, ab, marker="_", s=400, color="tab:red", label="A-B floor", zorder=3)
    ax.set_xticks(x, names, rotation=60, ha="right", fontsize=8)
    ax.set_ylabel("RMSE A-D [mm]")
    ax.set_title("A-D per target and mode (final frame)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    paths.append(out / "ad_per_target.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(max(6.0, 0.6 * len(names) + 2), 4.0))
    fin = [t["best"].get("A_D_mm") for t in targets]
    st = [t["best"].get("A_D_settled_mm") for t in targets]
    ax.bar(x - 0.2, [np.nan if v is None else v for v in fin], 0.4, label="final frame")
    ax.bar(x + 0.2, [np.nan if v is None else v for v in st], 0.4, label="settled (0.5 s)")
    ax.set_xticks(x, names, rotation=60, ha="right", fontsize=8)
    ax.set_ylabel("RMSE A-D [mm]")
    ax.set_title(f"A-D at the final frame and settled ({doc['best_mode']})")
    ax.legend(fontsize=8)
    fig.tight_layout()
    paths.append(out / "settled.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    return paths


def write_results(doc: Mapping[str, Any], out: str | Path, figures: bool = True
                  ) -> list[Path]:
    """results.json, RESULTS.md and (figures) the PNGs into ``out``; returns the paths."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "results.json", out / "RESULTS.md"]
    paths[0].write_text(json.dumps(doc, indent=1) + "\n")
    paths[1].write_text(results_markdown(doc))
    if figures:
        paths += write_figures(doc, out)
    return paths


def main(argv: list[str] | None = None) -> int:
    """Entry point: 0 when written (whatever the criteria say), 2 on bad input."""
    p = argparse.ArgumentParser(prog="results", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--suite", required=True, help="suite directory or its suite_results.json")
    p.add_argument("--baselines", required=True, help="target_baselines JSON")
    p.add_argument("--model-eval", default=None,
                   help="gran_model evaluate output (evaluation.json or its directory)")
    p.add_argument("--timings", default=None, help="JSON {stage: wall seconds}")
    p.add_argument("--own-motion", default=None,
                   help="`ros2 run gran_ddp own_motion` JSON: the model on the targets' own "
                        "motions (a column of the per-target table)")
    p.add_argument("--out", required=True, help="results directory")
    p.add_argument("--no-figures", action="store_true")
    args = p.parse_args(argv)
    try:
        sp = Path(args.suite)
        suite = _load_json(sp / "suite_results.json" if sp.is_dir() else sp, "suite")
        baselines = _load_json(args.baselines, "baselines")
        model_eval = None
        if args.model_eval:
            mp = Path(args.model_eval)
            model_eval = _load_json(mp / "evaluation.json" if mp.is_dir() else mp,
                                    "model evaluation")
        timings = _load_json(args.timings, "timings") if args.timings else None
        own = _load_json(args.own_motion, "own motion") if args.own_motion else None
        doc = build_results(suite, baselines, model_eval, timings, own)
        paths = write_results(doc, args.out, figures=not args.no_figures)
    except (ResultsError, KeyError, TypeError) as err:
        print(f"results: {err}", file=sys.stderr)
        return 2
    print(criteria_lines(doc))
    print(json.dumps({"out": [str(q) for q in paths], "best_mode": doc["best_mode"],
                      "passed": sum(c["pass"] for c in doc["criteria"]),
                      "criteria": len(doc["criteria"])}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
