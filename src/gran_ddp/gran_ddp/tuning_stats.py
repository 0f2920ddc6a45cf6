"""Is a setting better than another on the tuning targets, or is the difference noise?

Pure numpy/stdlib, no ROS and no torch. A sweep (gran_ddp.tuning) runs every setting on the
same targets, so settings are compared *paired*, target by target:

- :func:`sign_test_p`: exact two-sided sign test (ties dropped) of "better on as many targets
  as worse", the distribution-free test of a paired median difference of zero;
- :func:`bootstrap_median_ci`: percentile bootstrap interval of the median paired difference
  (targets resampled with replacement; fixed seed, so a report is reproducible);
- :func:`paired_comparison`: per mode, every setting against a baseline setting: targets,
  better / worse / tied, median difference [mm], its 95 % interval, p, and ``clear_gain``
  (p < ``alpha`` and the whole interval below zero) -- the rule a default has to pass before
  it changes (README, gran_ddp: "Re-tuned on the exact-SVD simulator");
- :func:`replicate_spread`: for targets that are replicates of one motion (names
  ``<motion>_r<k>``, gran_ddp.target_suite.TUNING_REPLICATES) the spread of A-D across the
  replicates of each motion at one setting and mode: how far the scene alone (block jitter,
  box width) moves a closed loop's result;
- :func:`scene_consistency`: whether "mode X is no worse than open loop" on a motion holds in
  all of its scenes or flips between them, against the count expected if every scene were an
  independent draw with the overall rate q, and :func:`share_chance`, the chance of
  "no worse on >= 90 % of n targets" for such draws;
- :func:`sign_test_power`: the chance that the sign test finds a gain on n scenes when a
  setting is better on each with probability q (how many tuning scenes a comparison needs);
- :func:`run_differences`: the same (setting, target, mode) in two sweeps, e.g. the same loops
  on two host kinds or with two models: per mode the median and largest |A-D difference|,
  and B against A with the statistics of :func:`paired_comparison`.

A run is a dict with at least ``setting`` (dict), ``target`` (name), ``mode`` and ``A_D_mm``
(runs with ``error`` are skipped), as in tuning.json.
"""
from __future__ import annotations

import json
import math
import re
from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = ["bootstrap_median_ci", "motion_of", "no_worse", "paired_comparison",
           "replicate_spread", "run_differences", "scene_consistency", "setting_key",
           "share_chance", "sign_test_p", "sign_test_power"]

TIE_MM = 1e-6  # |difference| at or below this [mm] is a tie (identical runs differ by 0)
_REPLICATE = re.compile(r"^(?P<motion>.+)_r(?P<k>\d+)$")


def setting_key(setting: dict) -> str:
    """The identity of a sweep setting: its JSON with sorted keys."""
    return json.dumps(setting, sort_keys=True)



def no_worse(ad_mm: float, open_loop_mm: float) -> bool:
    """A-D no worse than open loop's, up to rounding of the stored values (1e-9 mm)."""
    return ad_mm <= open_loop_mm + 1e-9


def sign_test_p(better: int, worse: int) -> float:
    """Exact two-sided sign-test p-value of ``better`` against ``worse`` paired outcomes
    (ties already dropped): P(min(B, n - B) <= min(better, worse)) for B ~ Binomial(n, 1/2),
    n = better + worse; 1.0 when n = 0. E.g. 9 of 13 gives 0.267, 10 of 10 gives 0.00195."""
    if better < 0 or worse < 0:
        raise ValueError(f"counts must be >= 0, got better = {better}, worse = {worse}")
    n = better + worse
    if n == 0:
        return 1.0
    k = min(better, worse)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2.0 ** n
    return min(1.0, 2.0 * tail)


def bootstrap_median_ci(diffs: Sequence[float], level: float = 0.95, resamples: int = 4000,
                        seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap interval [mm] of the median of paired differences ``diffs``
    (resampled with replacement ``resamples`` times with numpy's PCG64 of ``seed``)."""
    d = np.asarray(diffs, dtype=np.float64).reshape(-1)
    if d.size == 0:
        raise ValueError("no paired differences to bootstrap")
    if not (0.0 < level < 1.0) or resamples < 1:
        raise ValueError(f"level = {level} must lie in (0, 1) and resamples = {resamples} "
                         "must be >= 1")
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, d.size, size=(resamples, d.size))
    med = np.median(d[idx], axis=1)
    lo, hi = np.quantile(med, [(1.0 - level) / 2.0, (1.0 + level) / 2.0])
    return float(lo), float(hi)


def _paired_stats(diffs: np.ndarray, alpha: float = 0.05, level: float = 0.95,
                  resamples: int = 4000) -> dict[str, Any]:
    """Paired differences [mm] (negative: better) -> better / worse / ties (|d| <= TIE_MM),
    median, its bootstrap interval, sign-test p and ``clear_gain`` (p < alpha, hi < 0)."""
    better, worse = int(np.sum(diffs < -TIE_MM)), int(np.sum(diffs > TIE_MM))
    p = sign_test_p(better, worse)
    lo, hi = bootstrap_median_ci(diffs, level, resamples)
    return {"better": better, "worse": worse, "ties": int(diffs.size) - better - worse,
            "median_diff_mm": float(np.median(diffs)), "ci_mm": [lo, hi], "ci_level": level,
            "sign_test_p": p, "clear_gain": bool(p < alpha and hi < 0.0)}


def _by_target(runs: list[dict[str, Any]], setting: str, mode: str) -> dict[str, float]:
    return {r["target"]: float(r["A_D_mm"]) for r in runs
            if "error" not in r and r["mode"] == mode and setting_key(r["setting"]) == setting}


def paired_comparison(runs: list[dict[str, Any]], baseline: dict | None = None,
                      alpha: float = 0.05, level: float = 0.95,
                      resamples: int = 4000) -> list[dict[str, Any]]:
    """Every (setting, mode) against ``baseline`` (default: the setting of the first run) on
    the targets both ran without error; differences are setting - baseline A-D [mm], so a
    negative median is a gain. Returns one dict per compared (setting, mode) with
    ``targets``, ``better``, ``worse``, ``ties``, ``median_diff_mm``, ``ci_mm`` [lo, hi],
    ``sign_test_p`` and ``clear_gain`` (p < alpha and hi < 0)."""
    if not runs:
        return []
    base = setting_key(runs[0]["setting"] if baseline is None else baseline)
    settings = list(dict.fromkeys(setting_key(r["setting"]) for r in runs))
    if base not in settings:
        raise ValueError(f"baseline setting {base} is not among the runs' settings "
                         f"{settings}")
    modes = list(dict.fromkeys(r["mode"] for r in runs))
    out = []
    for mode in modes:
        ref = _by_target(runs, base, mode)
        for s in settings:
            if s == base:
                continue
            other = _by_target(runs, s, mode)
            common = sorted(set(ref) & set(other))
            if not common:
                continue
            d = np.array([other[t] - ref[t] for t in common])
            out.append({"setting": json.loads(s), "baseline": json.loads(base), "mode": mode,
                        "targets": len(common), **_paired_stats(d, alpha, level, resamples)})
    return out


def motion_of(target: str) -> str:
    """The motion a target name replicates: ``tune_osc_r2`` -> ``tune_osc``; a name without
    the ``_r<k>`` suffix is its own motion."""
    m = _REPLICATE.match(target)
    return m.group("motion") if m else target


def replicate_spread(runs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per (setting, mode): over the motions run in >= 2 scenes (the motion itself and its
    replicates), the median and largest range (max - min) of A-D [mm] across a motion's
    scenes, and the median standard deviation (ddof 1). Empty when no motion has
    replicates among the runs."""
    groups: dict[tuple[str, str], dict[str, list[float]]] = {}
    for r in runs:
        if "error" in r:
            continue
        g = groups.setdefault((setting_key(r["setting"]), r["mode"]), {})
        g.setdefault(motion_of(r["target"]), []).append(float(r["A_D_mm"]))
    out = []
    for (s, mode), motions in groups.items():
        reps = {m: np.array(v) for m, v in motions.items() if len(v) >= 2}
        if not reps:
            continue
        ranges = np.array([v.max() - v.min() for v in reps.values()])
        stds = np.array([v.std(ddof=1) for v in reps.values()])
        worst = max(reps, key=lambda m: reps[m].max() - reps[m].min())
        out.append({"setting": json.loads(s), "mode": mode, "motions": len(reps),
                    "scenes_per_motion": int(np.median([v.size for v in reps.values()])),
                    "median_range_mm": float(np.median(ranges)),
                    "max_range_mm": float(ranges.max()), "max_range_motion": worst,
                    "median_std_mm": float(np.median(stds))})
    return out


def share_chance(q: float, n: int, share: float = 0.9) -> float:
    """P(at least ceil(share n) successes of n independent trials of probability q)."""
    if not (0.0 <= q <= 1.0) or n < 1 or not (0.0 < share <= 1.0):
        raise ValueError(f"q = {q} must lie in [0, 1], n = {n} >= 1, share = {share} in "
                         "(0, 1]")
    k0 = math.ceil(share * n - 1e-12)
    return float(sum(math.comb(n, k) * q ** k * (1.0 - q) ** (n - k) for k in range(k0, n + 1)))


def sign_test_power(q: float, n: int, alpha: float = 0.05) -> float:
    """P(the exact two-sided sign test of n paired scenes gives p < alpha with more better
    than worse) when each scene is better independently with probability q (no ties)."""
    if not (0.0 <= q <= 1.0) or n < 1 or not (0.0 < alpha < 1.0):
        raise ValueError(f"q = {q} must lie in [0, 1], n = {n} >= 1, alpha = {alpha} in "
                         "(0, 1)")
    return float(sum(math.comb(n, k) * q ** k * (1.0 - q) ** (n - k)
                     for k in range(n + 1) if 2 * k > n and sign_test_p(k, n - k) < alpha))


def scene_consistency(runs: list[dict[str, Any]], mode: str, against: str = "open_loop",
                      suite_size: int = 16,
                      against_setting: dict | None = None) -> list[dict[str, Any]]:
    """Per setting: over the motions with >= 2 scenes where both ``mode`` and ``against``
    ran, how many keep the sign of "``mode`` no worse than ``against``" in every scene
    (``consistent``), the overall rate ``q`` of "no worse" over all those scenes, the number
    expected consistent if each scene were an independent draw of rate q (sum over motions
    of q^k + (1 - q)^k, k its scenes), and ``share_chance(q, suite_size)``: the chance that
    such draws give "no worse on >= 90 %" of a suite of ``suite_size`` targets.
    ``against_setting``: compare every setting's ``mode`` runs with the ``against`` runs of
    this one setting (e.g. the defaults' open loop beside an MPC-only sweep) instead of the
    same setting's."""
    groups: dict[str, dict[str, dict[str, dict[str, float]]]] = {}
    ref: dict[str, float] = {}
    if against_setting is not None:
        ref = {r["target"]: float(r["A_D_mm"]) for r in runs
               if "error" not in r and r["mode"] == against
               and setting_key(r["setting"]) == setting_key(against_setting)}
    for r in runs:
        if "error" in r or r["mode"] not in (mode, against):
            continue
        if against_setting is not None and r["mode"] == against:
            continue  # taken from ref, once per setting below
        g = groups.setdefault(setting_key(r["setting"]), {})
        scene = g.setdefault(motion_of(r["target"]), {}).setdefault(r["target"], {})
        scene[r["mode"]] = float(r["A_D_mm"])
        if r["target"] in ref:
            scene[against] = ref[r["target"]]
    out = []
    for s, motions in groups.items():
        signs = {}
        for m, scenes in motions.items():
            pairs = [v for v in scenes.values() if mode in v and against in v]
            if len(pairs) >= 2:
                signs[m] = [no_worse(v[mode], v[against]) for v in pairs]
        if not signs:
            continue
        flat = [x for v in signs.values() for x in v]
        q = sum(flat) / len(flat)
        expected = sum(q ** len(v) + (1.0 - q) ** len(v) for v in signs.values())
        out.append({"setting": json.loads(s), "mode": mode, "against": against,
                    "motions": len(signs), "scenes": len(flat), "no_worse_rate": q,
                    "consistent": sum(all(v) or not any(v) for v in signs.values()),
                    "expected_if_independent": expected,
                    "suite_size": suite_size,
                    "chance_90pct_of_suite": share_chance(q, suite_size)})
    return out


def run_differences(runs_a: list[dict[str, Any]], runs_b: list[dict[str, Any]],
                    setting: dict | None = None, alpha: float = 0.05) -> list[dict[str, Any]]:
    """Per mode, the runs that sweeps A and B share (same setting, target and mode; only
    ``setting`` if given), e.g. the same loops on two host kinds or with two models: how far
    their A-D lie apart (median and largest |B - A| [mm], the target of the largest, how many
    are bit-identical) and B against A as :func:`paired_comparison` reports it (better /
    worse / tied, median of B - A [mm], its 95 % interval, sign-test p, ``clear_gain``),
    and under ``by_motion`` the same over motions (:func:`motion_of`): B - A averaged over
    each motion's scenes, one difference per motion, since the scenes of one motion are
    not independent draws of the motions a suite holds. Failed runs are skipped."""
    def index(runs):
        return {(setting_key(r["setting"]), r["target"], r["mode"]): r["A_D_mm"] for r in runs
                if "error" not in r and (setting is None or r["setting"] == setting)}
    a, b = index(runs_a), index(runs_b)
    out = []
    for mode in sorted({k[2] for k in a.keys() & b.keys()}):
        keys = sorted(k for k in a.keys() & b.keys() if k[2] == mode)
        diff = np.array([b[k] - a[k] for k in keys])
        d = np.abs(diff)
        i = int(np.argmax(d))
        out.append({"mode": mode, "runs": len(keys), "identical": int(np.sum(d == 0.0)),
                    "median_abs_diff_mm": float(np.median(d)),
                    "max_abs_diff_mm": float(d[i]), "max_target": keys[i][1],
                    "median_a_mm": float(np.median([a[k] for k in keys])),
                    "median_b_mm": float(np.median([b[k] for k in keys])),
                    **_paired_stats(diff, alpha),
                    "by_motion": _motion_stats(keys, diff, alpha)})
    return out


def _motion_stats(keys: list[tuple], diff: np.ndarray, alpha: float) -> dict[str, Any]:
    """:func:`_paired_stats` of the per-motion means of ``diff`` [mm] (keys[i][1] = target)."""
    groups: dict[str, list[float]] = {}
    for k, d in zip(keys, diff):
        groups.setdefault(motion_of(k[1]), []).append(float(d))
    means = np.array([np.mean(v) for v in groups.values()])
    return {"motions": len(groups), **_paired_stats(means, alpha)}
