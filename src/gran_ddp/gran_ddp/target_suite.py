"""The evaluation suite of reachable targets and the separate tuning set (issue 12, item 1).

Every target is the final frame of a simulator episode driven by a held-out box motion that
ends at rest (so it is exactly reachable), from the design's box widths. Motions are written
as box velocity profiles ``v_0 = 0, v_1, ..., v_N = 0`` at the frame boundaries; the command
of step k is ``a_k = (v_{k+1} - v_k) / T``, held over the frame as the simulator does, so the
box ends exactly at rest (``T sum_k a_k = v_N = 0``). The profiles are
gran_sim.box_motions' (shared with the dataset design ``target_motions``, random draws of
the same families). Families (parameters in :class:`MotionSpec`, frames of T = 1/60 s):

- ``push``: ramp to ``V = a1 n1 T`` toward ``direction`` over n1 frames, stop over n2
  frames; a hard stop (few frames, |a| near u_max) throws the sand against the wall and
  leaves a *steep* slope, a soft stop a *mild* one;
- ``stop_and_go``: a push and stop, ``pause`` frames at rest, the same push and stop again;
- ``reversal``: ramp to V over n1 frames, reverse to -V over n2 frames, stop over n3 frames;
- ``oscillation``: ``v(t) = pi f d sin(2 pi f t)`` for ``periods`` full periods of frequency
  f [Hz]: the box swings by d [m] (peak to peak) toward ``direction`` and returns.

After the motion the box rests for at least ``min_rest`` frames before the final frame (the
sand settles). :func:`check_motion` refuses a motion that does not end at rest, leaves the
workspace (the planner's [0.2, 0.8] m from a start at 0.5 m), exceeds |a| <= a_max or rests
too briefly, naming the violation.

``EVAL_SUITE`` (14 targets, every family and both directions, widths 0.30-0.45 m) and
``TUNING_SET`` (13 targets, other parameters, widths and seeds; the first 5 until 23 Dec
2026, the two whose stop exceeds u_max since 24 Dec) are disjoint: weights and
defaults are tuned on the tuning set only. ``TUNING_REPLICATES`` (26) are the 13
tuning motions again, each in two other widths and seeds (split "tuning", folder
``tuning_replicates``): with them a sweep sees how far A-D moves with the scene alone.
``TUNING_OSCILLATIONS`` (5 oscillation tuning motions, with replicates 1 and 2 the 15
``TUNING_OSCILLATION_SCENES``, split "oscillations" of :func:`suite_specs`) weight the tuning
motions' families as the suite's (7 oscillations of 18 motions, the suite 5 of 16).
The presets example1/example2 (:func:`gran_ddp.targets.preset_motion`) are written beside
the suite.

Files (:func:`write_suite`): ``<out>/<split>/<name>.npz`` (gran_ddp.targets format, loadable
with ``allow_pickle=False``; meta JSON with the motion, config, seed, split and simulator
version) and ``<out>/suite.json`` (the manifest).
"""
from __future__ import annotations

import hashlib
import json
import math
import subprocess
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from gran_ddp.targets import PRESETS, Target, TargetError, episode_accels, preset_motion

__all__ = [
    "EVAL_SUITE",
    "FAMILIES",
    "SUITE_SPLITS",
    "TUNING_OSCILLATIONS",
    "TUNING_OSCILLATION_SCENES",
    "TUNING_REPLICATES",
    "TUNING_REPLICATES_MORE",
    "TUNING_SET",
    "MotionSpec",
    "check_motion",
    "simulate_targets",
    "simulator_version",
    "suite_specs",
    "write_suite",
]

FAMILIES = ("push", "stop_and_go", "reversal", "oscillation", "preset")
SPLITS = ("eval", "tuning")
# what suite_specs (and make_targets --split) take
SUITE_SPLITS = ("eval", "tuning", "all", "replicates", "replicates_more", "oscillations")
WORKSPACE = (0.2, 0.8)  # [m] box x range (gran_ddp.costs.CostWeights defaults)
BOX_START = 0.5  # [m]
A_MAX = 8.0  # [m/s^2] planner bound |u| <= u_max (presets may exceed it, see below)


@dataclass(frozen=True)
class MotionSpec:
    """One target's motion. ``params`` by family (a [m/s^2], n [frames], f [Hz], d [m]):
    push (a1, n1, n2), stop_and_go (a1, n1, n2, pause), reversal (a1, n1, n2, n3),
    oscillation (f, d, periods), preset (none: ``name`` is example1 / example2)."""

    name: str
    family: str
    direction: int  # +1: first toward +x, -1: toward -x
    params: dict = field(default_factory=dict)
    width: float = 0.40  # [m] inner box width
    seed: int = 0  # simulator seed (block jitter)
    split: str = "eval"
    description: str = ""
    a_max: float = A_MAX  # [m/s^2] largest |a| the motion may use (above u_max: a stop the
    # planner cannot copy, as example1's)
    replicate_of: str = ""  # a replicate (see :func:`replicate`): the motion's own name

    def __post_init__(self) -> None:
        if self.family not in FAMILIES:
            raise TargetError(f"motion {self.name!r}: family {self.family!r} is not one of "
                              f"{FAMILIES}")
        if self.direction not in (1, -1):
            raise TargetError(f"motion {self.name!r}: direction must be +1 or -1, got "
                              f"{self.direction}")
        if not (math.isfinite(self.a_max) and self.a_max > 0):
            raise TargetError(f"motion {self.name!r}: a_max must be finite and > 0 m/s^2, got "
                              f"{self.a_max}")
        if self.split not in SPLITS:
            raise TargetError(f"motion {self.name!r}: split {self.split!r} is not one of "
                              f"{SPLITS}")

    def velocity_profile(self, dt: float) -> np.ndarray:
        """Box x velocity [m/s] at the frame boundaries of the motion, v[0] = v[-1] = 0
        (gran_sim.box_motions.velocity_profile, the one owner of the families' profiles)."""
        from gran_sim.box_motions import velocity_profile

        if self.family == "preset":
            raise TargetError(f"motion {self.name!r}: family 'preset' has no profile")
        try:
            return velocity_profile(self.family, self.direction, self.params, dt)
        except ValueError as exc:
            raise TargetError(f"motion {self.name!r}: {exc}") from exc

    def accels(self, steps: int, dt: float) -> np.ndarray:
        """Commands [steps] [m/s^2] of the controlled steps (the motion, then rest)."""
        from gran_sim.box_motions import motion_accels

        if self.family == "preset":
            return preset_motion(self.name, steps, dt)
        try:
            return motion_accels(self.family, self.direction, self.params, steps, dt)
        except ValueError as exc:
            raise TargetError(f"motion {self.name!r}: {exc}") from exc


def _box(accels: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact box x position and velocity [steps+1] (the simulator's kinematics)."""
    from gran_sim.motions import box_trajectory

    pos, vel = box_trajectory(accels, dt, start=(BOX_START, 0.0))
    return pos[:, 0], vel[:, 0]


def check_motion(spec: MotionSpec, accels: np.ndarray, dt: float, min_rest: int = 20,
                 a_max: float | None = None) -> dict:
    """Check that a motion ends at rest inside the workspace and within |a| <= ``a_max``
    (default the spec's own); returns its summary (final speed [m/s], box range [m], peak
    |a| [m/s^2], rest frames) or raises TargetError."""
    a_max = spec.a_max if a_max is None else a_max
    a = np.asarray(accels, dtype=np.float64)
    b, v = _box(a, dt)
    moving = np.flatnonzero(a != 0.0)
    rest = a.size - (moving[-1] + 1 if moving.size else 0)
    info = {"final_speed": float(abs(v[-1])), "box_min": float(b.min()),
            "box_max": float(b.max()), "peak_accel": float(np.max(np.abs(a), initial=0.0)),
            "rest_frames": int(rest)}
    problems = []
    if info["final_speed"] > 1e-9:
        problems.append(f"ends at {info['final_speed']:.3g} m/s (allowed 0)")
    if b.min() < WORKSPACE[0] or b.max() > WORKSPACE[1]:
        problems.append(f"box reaches [{b.min():.3f}, {b.max():.3f}] m (allowed "
                        f"[{WORKSPACE[0]}, {WORKSPACE[1]}])")
    if spec.family != "preset" and info["peak_accel"] > a_max + 1e-9:
        problems.append(f"|a| reaches {info['peak_accel']:.3g} m/s^2 (allowed {a_max})")
    if rest < min_rest:
        problems.append(f"rests {rest} frames before the end (need >= {min_rest})")
    if problems:
        raise TargetError(f"motion {spec.name!r}: " + "; ".join(problems))
    return info


def _push(name, d, a1, n1, n2, w, seed, split, what):
    return MotionSpec(name, "push", d, {"a1": a1, "n1": n1, "n2": n2}, w, seed, split, what)


EVAL_SUITE: tuple[MotionSpec, ...] = (
    _push("push_pos_hard", 1, 1.5, 24, 5, 0.30, 101, "eval",
          "push to +x at 1.5 m/s^2, hard stop (steep slope)"),
    _push("push_neg_hard", -1, 1.5, 24, 5, 0.35, 102, "eval",
          "push to -x at 1.5 m/s^2, hard stop (steep slope)"),
    _push("push_pos_soft", 1, 1.0, 30, 18, 0.40, 103, "eval",
          "push to +x at 1.0 m/s^2, soft stop (mild slope)"),
    _push("push_neg_soft", -1, 1.0, 30, 18, 0.45, 104, "eval",
          "push to -x at 1.0 m/s^2, soft stop (mild slope)"),
    _push("jab_pos", 1, 6.0, 6, 5, 0.40, 105, "eval", "short hard jab to +x, hard stop"),
    _push("jab_neg", -1, 6.0, 6, 5, 0.30, 106, "eval", "short hard jab to -x, hard stop"),
    MotionSpec("stop_go_pos", "stop_and_go", 1, {"a1": 3.0, "n1": 8, "n2": 5, "pause": 10},
               0.35, 107, "eval", "two pushes to +x with hard stops and a pause"),
    MotionSpec("reversal_pos", "reversal", 1, {"a1": 2.0, "n1": 15, "n2": 20, "n3": 10},
               0.40, 108, "eval", "push to +x, reverse to -x, stop"),
    MotionSpec("reversal_neg", "reversal", -1, {"a1": 3.0, "n1": 10, "n2": 12, "n3": 6},
               0.45, 109, "eval", "push to -x, reverse hard to +x, stop"),
    MotionSpec("osc_1hz_large", "oscillation", 1, {"f": 1.0, "d": 0.10, "periods": 1},
               0.30, 110, "eval", "one 1 Hz swing of 0.10 m toward +x"),
    MotionSpec("osc_2hz_mid", "oscillation", -1, {"f": 2.0, "d": 0.05, "periods": 2},
               0.35, 111, "eval", "two 2 Hz swings of 0.05 m toward -x"),
    MotionSpec("osc_3hz_small", "oscillation", 1, {"f": 3.0, "d": 0.03, "periods": 3},
               0.40, 112, "eval", "three 3 Hz swings of 0.03 m toward +x"),
    MotionSpec("osc_1p5hz_large", "oscillation", -1, {"f": 1.5, "d": 0.12, "periods": 1},
               0.45, 113, "eval", "one 1.5 Hz swing of 0.12 m toward -x"),
    MotionSpec("osc_2p5hz_tiny", "oscillation", 1, {"f": 2.5, "d": 0.02, "periods": 2},
               0.30, 114, "eval", "two 2.5 Hz swings of 0.02 m toward +x (low amplitude)"),
)

TUNING_SET: tuple[MotionSpec, ...] = (
    _push("tune_push_pos", 1, 1.3, 26, 7, 0.35, 201, "tuning",
          "push to +x at 1.3 m/s^2, firm stop"),
    _push("tune_push_neg_soft", -1, 0.8, 32, 14, 0.40, 202, "tuning",
          "push to -x at 0.8 m/s^2, soft stop"),
    MotionSpec("tune_reversal", "reversal", 1, {"a1": 2.5, "n1": 12, "n2": 16, "n3": 8},
               0.30, 203, "tuning", "push to +x, reverse to -x, stop"),
    MotionSpec("tune_osc", "oscillation", -1, {"f": 1.25, "d": 0.08, "periods": 1},
               0.45, 204, "tuning", "one 1.25 Hz swing of 0.08 m toward -x"),
    MotionSpec("tune_stop_go", "stop_and_go", -1, {"a1": 2.5, "n1": 10, "n2": 6, "pause": 8},
               0.40, 205, "tuning", "two pushes to -x with stops and a pause"),
    # added 23 Dec 2026: the five above have no jab, no +x stop-and-go, no -x reversal, no fast
    # oscillation and no hard stop, and no closed loop of the defaults on them reached a
    # workspace bound (box x 0.247-0.721 m), where feedback lost to open loop on the
    # evaluation suite (results/RESULTS.md)
    _push("tune_jab_pos", 1, 5.0, 7, 5, 0.45, 206, "tuning", "short hard jab to +x, hard stop"),
    _push("tune_jab_neg", -1, 6.5, 5, 6, 0.35, 207, "tuning", "short hard jab to -x, firm stop"),
    MotionSpec("tune_stop_go_pos", "stop_and_go", 1, {"a1": 3.5, "n1": 7, "n2": 4, "pause": 12},
               0.30, 208, "tuning", "two pushes to +x with hard stops and a pause"),
    MotionSpec("tune_reversal_neg", "reversal", -1, {"a1": 2.2, "n1": 13, "n2": 18, "n3": 9},
               0.35, 209, "tuning", "push to -x, reverse to +x, stop"),
    MotionSpec("tune_osc_fast", "oscillation", 1, {"f": 2.75, "d": 0.025, "periods": 2},
               0.40, 210, "tuning", "two 2.75 Hz swings of 0.025 m toward +x"),
    _push("tune_push_neg_hard", -1, 1.7, 22, 5, 0.30, 211, "tuning",
          "push to -x at 1.7 m/s^2, hard stop (steep slope)"),
    # added 24 Dec 2026: a slow push whose stop is harder than u_max = 8 m/s^2 (example1's
    # kind, where MPC lost most on the evaluation suite: bench/mpc_trace.py); none of the
    # eleven above has one
    MotionSpec("tune_overstop_pos", "push", 1, {"a1": 1.3, "n1": 28, "n2": 4}, 0.35, 212,
               "tuning", "slow push to +x, stop at -9.1 m/s^2 (above u_max)", a_max=9.5),
    MotionSpec("tune_overstop_neg", "push", -1, {"a1": 1.1, "n1": 34, "n2": 4}, 0.45, 213,
               "tuning", "slow push to -x, stop at +9.35 m/s^2 (above u_max)", a_max=9.5),
)

DESIGN_WIDTHS = (0.30, 0.35, 0.40, 0.45)  # [m] gran_sim.design's box widths
REPLICATES = 2  # replicates of every tuning motion


def replicate(spec: MotionSpec, r: int) -> MotionSpec:
    """Replicate ``r`` (1, 2, ...) of a tuning motion: the same motion in another design
    width (``r + 1`` steps further along DESIGN_WIDTHS, cyclically: r = 1 the width two
    steps away, r = 2 the next one) with seed ``spec.seed + 100 r``, named
    ``<name>_r<r>``. The replicates measure how much a closed loop's A-D moves with the
    scene alone (block jitter, width) at a fixed motion, i.e. the noise any comparison of
    settings on the tuning set has to clear."""
    if spec.split != "tuning" or r < 1:
        raise TargetError(f"replicate {r} of {spec.name!r}: only tuning motions are "
                          "replicated, r >= 1")
    k = DESIGN_WIDTHS.index(spec.width) if spec.width in DESIGN_WIDTHS else 0
    width = DESIGN_WIDTHS[(k + 2 - (r - 1)) % len(DESIGN_WIDTHS)]
    return replace(spec, name=f"{spec.name}_r{r}", width=width, seed=spec.seed + 100 * r,
                   replicate_of=spec.name,
                   description=f"{spec.description} (replicate {r}: width {width:.2f} m, "
                               f"seed {spec.seed + 100 * r})")


# the tuning motions again in other widths and seeds (make_targets --suite --split
# replicates, written to <out>/tuning_replicates/; not part of "all")
TUNING_REPLICATES: tuple[MotionSpec, ...] = tuple(
    replicate(s, r) for r in range(1, REPLICATES + 1) for s in TUNING_SET)
# replicates 3 and 4 (make_targets --suite --split replicates_more, 26 more scenes: r = 3 is
# the motion's own width with seed + 300, r = 4 the fourth width with seed + 400), added 25
# Dec 2026 when a model candidate's tuning comparison needed more scenes than 39
TUNING_REPLICATES_MORE: tuple[MotionSpec, ...] = tuple(
    replicate(s, r) for r in range(REPLICATES + 1, 2 * REPLICATES + 1) for s in TUNING_SET)

# oscillations for the tuning set (added 25 Dec 2026, make_targets --suite --split
# oscillations, written to <out>/tuning and <out>/tuning_replicates of their own root; not
# part of "all"): the evaluation suite's 16 targets hold 5 oscillations, the 13 tuning motions
# 2, and on the suite the default model lost most on oscillations while the tuning set saw it
# gain (README, "Learned model"). With these 5 motions (each with replicates 1 and 2) the
# tuning motions are 7 oscillations of 18, weighted as the suite's (5 of 16). Frequencies,
# amplitudes, directions, widths and seeds differ from the suite's; a peak |a| = 2 pi^2 f^2 d.
TUNING_OSCILLATIONS: tuple[MotionSpec, ...] = (
    MotionSpec("tune_osc_1p75_large", "oscillation", 1, {"f": 1.75, "d": 0.10, "periods": 1},
               0.35, 214, "tuning", "one 1.75 Hz swing of 0.10 m toward +x"),
    MotionSpec("tune_osc_2p25_mid", "oscillation", 1, {"f": 2.25, "d": 0.045, "periods": 2},
               0.30, 215, "tuning", "two 2.25 Hz swings of 0.045 m toward +x"),
    MotionSpec("tune_osc_3p5_small", "oscillation", -1, {"f": 3.5, "d": 0.02, "periods": 3},
               0.45, 216, "tuning", "three 3.5 Hz swings of 0.02 m toward -x"),
    MotionSpec("tune_osc_1p1_large", "oscillation", -1, {"f": 1.1, "d": 0.13, "periods": 1},
               0.40, 217, "tuning", "one 1.1 Hz swing of 0.13 m toward -x"),
    MotionSpec("tune_osc_2_tiny", "oscillation", -1, {"f": 2.0, "d": 0.015, "periods": 2},
               0.35, 218, "tuning", "two 2 Hz swings of 0.015 m toward -x (low amplitude)"),
)
TUNING_OSCILLATION_SCENES: tuple[MotionSpec, ...] = (
    *TUNING_OSCILLATIONS,
    *(replicate(s, r) for r in range(1, REPLICATES + 1) for s in TUNING_OSCILLATIONS))

PRESET_SPECS: tuple[MotionSpec, ...] = (
    MotionSpec("example1", "preset", 1, {}, 0.40, 0, "eval",
               "steep slope: slow push to +x, hard stop (-9 m/s^2, above u_max = 8)"),
    MotionSpec("example2", "preset", 1, {}, 0.40, 0, "eval",
               "mild slope: slow push to +x, soft stop"),
)
assert tuple(s.name for s in PRESET_SPECS) == PRESETS


def suite_specs(split: str = "all", only: Sequence[str] | None = None) -> list[MotionSpec]:
    """Specs of ``split`` ("eval": the suite and the presets, "tuning", "all" = both,
    "replicates": TUNING_REPLICATES, "replicates_more": TUNING_REPLICATES_MORE,
    "oscillations": TUNING_OSCILLATION_SCENES), optionally only those named in ``only``."""
    if split not in SUITE_SPLITS:
        raise TargetError(f"split must be one of {list(SUITE_SPLITS)}, got {split!r}")
    specs = []
    if split in ("eval", "all"):
        specs += [*EVAL_SUITE, *PRESET_SPECS]
    if split in ("tuning", "all"):
        specs += list(TUNING_SET)
    if split == "replicates":
        specs += list(TUNING_REPLICATES)
    if split == "replicates_more":
        specs += list(TUNING_REPLICATES_MORE)
    if split == "oscillations":
        specs += list(TUNING_OSCILLATION_SCENES)
    if only:
        known = {s.name for s in specs}
        missing = sorted(set(only) - known)
        if missing:
            raise TargetError(f"unknown target(s) {missing} in split {split!r}; known: "
                              f"{sorted(known)}")
        specs = [s for s in specs if s.name in set(only)]
    return specs


def simulator_version() -> dict:
    """Provenance of the simulator: ``gran_sim.version.simulator_version()`` (the hash of
    the code that decides simulation results), the host's arithmetic signature
    (``gran_sim.version.host_signature()``: Taichi compiles its kernels for the host CPU, so
    the bits of a simulation are those of a CPU family), the sha256 of the package's source
    files, and the git commit of src/gran_sim (with a dirty flag) when in a git checkout."""
    import gran_sim
    from gran_sim.version import host_signature
    from gran_sim.version import simulator_version as sim_version

    out: dict = {"sim_version": sim_version(), "host": host_signature()}
    pkg = Path(gran_sim.__file__).resolve().parent
    h = hashlib.sha256()
    for f in sorted(pkg.glob("*.py")):
        h.update(f.name.encode())
        h.update(f.read_bytes())
    out["source_sha256"] = h.hexdigest()
    try:
        commit = subprocess.run(["git", "-C", str(pkg), "log", "-1", "--format=%H", "--",
                                 "."], capture_output=True, text=True, timeout=10)
        dirty = subprocess.run(["git", "-C", str(pkg), "status", "--porcelain", "--", "."],
                               capture_output=True, text=True, timeout=10)
        if commit.returncode == 0 and commit.stdout.strip():
            out["git_commit"] = commit.stdout.strip()
            out["git_dirty"] = bool(dirty.stdout.strip())
    except (OSError, subprocess.SubprocessError):
        pass
    return out


def simulate_targets(cfg: object, specs: Sequence[MotionSpec], batch_size: int = 8,
                     min_rest: int = 20,
                     progress: Callable[[int, int], None] | None = None) -> list[Target]:
    """Simulate every spec's motion (batched, gran_sim imported lazily) and return its final
    frame as a Target with full provenance in ``meta``."""
    from gran_sim.episodes import run_episodes

    if not specs:
        raise TargetError("no motions to simulate")
    dt = float(cfg.solver.frame_dt)
    steps = int(cfg.controlled_steps)
    C1 = int(cfg.settle_frames)
    motions = [s.accels(steps, dt) for s in specs]
    checks = [check_motion(s, a, dt, min_rest) for s, a in zip(specs, motions)]
    full = np.stack([episode_accels(a, C1) for a in motions])
    eps = run_episodes(cfg, full, [s.seed for s in specs], widths=[s.width for s in specs],
                       batch_size=batch_size, progress=progress)
    version = simulator_version()
    config = cfg.to_dict()
    targets = []
    for s, a, chk, ep in zip(specs, motions, checks, eps):
        meta = {"description": s.description, "seed": s.seed, "split": s.split,
                "replicate_of": s.replicate_of,
                "material": cfg.material, "config": config, "simulator": version,
                "motion": {"family": s.family, "direction": s.direction,
                           "params": dict(s.params), **chk},
                "final_box": ep.box_pos[-1].tolist(), "final_box_vel": ep.box_vel[-1].tolist()}
        targets.append(Target(name=s.name, positions=ep.positions[-1],
                              initial_positions=ep.positions[:C1], initial_box=ep.box_pos[:C1],
                              initial_box_vel=ep.box_vel[:C1], reference_accels=a,
                              box_width=float(s.width), meta=meta))
    return targets


def spec_folder(spec: MotionSpec) -> str:
    """Folder of a spec's file under a suite root: its split, ``tuning_replicates`` for a
    replicate (so that ``tune --targets ROOT/tuning`` keeps meaning the tuning set)."""
    return f"{spec.split}_replicates" if spec.replicate_of else spec.split


def write_suite(out: str | Path, cfg: object, specs: Sequence[MotionSpec],
                batch_size: int = 8, command: str = "", min_rest: int = 20,
                progress: Callable[[int, int], None] | None = None) -> dict:
    """Simulate ``specs`` and write ``<out>/<split>/<name>.npz`` and ``<out>/suite.json``
    (the manifest, returned): one entry per target with its file, split, motion, width,
    seed, and the simulator version, config and command of the run."""
    out = Path(out)
    targets = simulate_targets(cfg, specs, batch_size, min_rest, progress)
    entries = []
    for spec, tgt in zip(specs, targets):
        path = out / spec_folder(spec) / f"{spec.name}.npz"
        path.parent.mkdir(parents=True, exist_ok=True)
        tgt.save(path)
        entries.append({"name": spec.name, "file": str(path.relative_to(out)),
                        "split": spec.split, "description": spec.description,
                        "width": spec.width, "seed": spec.seed,
                        "motion": tgt.meta["motion"], "final_box": tgt.meta["final_box"]})
    manifest = {"format": "gran_ddp.target_suite/1", "command": command,
                "simulator": targets[0].meta["simulator"], "config": cfg.to_dict(),
                "frame_dt": float(cfg.solver.frame_dt), "settle_frames": cfg.settle_frames,
                "controlled_steps": cfg.controlled_steps,
                "splits": {sp: [e["name"] for e in entries if e["split"] == sp]
                           for sp in SPLITS},
                "targets": entries,
                "specs": [asdict(s) for s in specs]}
    (out / "suite.json").write_text(json.dumps(manifest, indent=1, sort_keys=True))
    return manifest
