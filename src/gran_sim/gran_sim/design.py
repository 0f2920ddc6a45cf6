"""Episode designs of the dataset: the paper's 324-episode grid and smaller presets.

The paper varies box width, motion frequency and motion amplitude (324 examples, material
fixed, f <= 3 Hz). The default grid is 4 widths x 9 frequencies x 9 amplitudes:
- widths 0.30, 0.35, 0.40, 0.45 m (all hold the fixed 0.20 m block, so every episode has
  the same particle count);
- frequencies 0.6 .. 3.0 Hz in 9 equal steps (below ~0.5 Hz the sand only rides along);
- amplitudes: fractions 1/9 .. 9/9 of A_max(f) = min(max_excursion / 2, accel_cap / w^2),
  alternating in sign, so the box stays within +-max_excursion of its start and the peak
  acceleration stays <= accel_cap (12 m/s^2 = 1.2 g, above the friction limit
  g tan(35 deg) = 6.9 m/s^2 so the strongest shakes make the surface fail).
Seeds are the episode index, so a design is reproducible.

Beyond the paper, the "planner" design holds the planner-like command families of
`command_families` (piecewise constant, bang-bang, stops, dither) over the same widths, and
"augmented" is default + planner: data where the iLQR planner drives the model.
"target_motions" draws random motions of the shaping targets' own families
(`box_motions`: pushes and jabs with their stops, stop-and-go, reversals, single
oscillations, each ending at rest), and "augmented_targets" is augmented + target_motions.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from .box_motions import MOTION_FAMILIES, random_motion
from .command_families import FAMILIES, family_accels
from .motions import MAX_FREQUENCY, peak_acceleration, sinusoid_accels


@dataclass(frozen=True)
class EpisodeSpec:
    """One scripted episode: box width [m], frequency [Hz], amplitude [m], seed.

    family: "sinusoid" (the paper's; frequency and amplitude define it), one of
    command_families.FAMILIES or one of box_motions.MOTION_FAMILIES (then the seed draws the
    motion; frequency = amplitude = 0).
    """

    episode_id: str
    width: float
    frequency: float
    amplitude: float
    seed: int
    family: str = "sinusoid"

    def __post_init__(self) -> None:
        if (self.family != "sinusoid" and self.family not in FAMILIES
                and self.family not in MOTION_FAMILIES):
            raise ValueError(f"EpisodeSpec.family = {self.family!r} is not allowed: choose "
                             f"'sinusoid' or one of {FAMILIES + MOTION_FAMILIES}")

    def accels(self, num_steps: int = 95, settle_frames: int = 6,
               frame_dt: float = 1.0 / 60.0) -> np.ndarray:
        """Per-frame box accelerations [num_steps] [m/s^2]."""
        if self.family in MOTION_FAMILIES:
            start = settle_frames - 1
            _, _, a = random_motion(self.family, self.seed, num_steps - start, frame_dt)
            return np.concatenate([np.zeros(start), a])
        if self.family != "sinusoid":
            return family_accels(self.family, self.seed, num_steps, settle_frames, frame_dt,
                                 end_at_rest=self.seed % 2 == 0)
        return sinusoid_accels(self.frequency, self.amplitude, num_steps, settle_frames,
                               frame_dt)

    def to_dict(self) -> dict:
        """JSON-able dict of the fields."""
        return asdict(self)


def amplitude_limit(frequency: float, max_excursion: float, accel_cap: float) -> float:
    """Largest |A| [m] keeping the excursion 2|A| <= max_excursion and |A| w^2 <= cap."""
    w = 2.0 * math.pi * frequency
    return min(0.5 * max_excursion, accel_cap / (w * w))


def grid_design(widths: list[float], frequencies: list[float], n_amplitudes: int,
                max_excursion: float = 0.2, accel_cap: float = 12.0,
                seed_offset: int = 0) -> list[EpisodeSpec]:
    """Full factorial design widths x frequencies x amplitudes (see module docstring)."""
    if n_amplitudes < 1:
        raise ValueError(f"n_amplitudes = {n_amplitudes} must be >= 1")
    for f in frequencies:
        if not (0.0 < f <= MAX_FREQUENCY):
            raise ValueError(f"frequency {f} Hz is not allowed: must be in (0, "
                             f"{MAX_FREQUENCY}]")
    if max_excursion <= 0.0 or accel_cap <= 0.0:
        raise ValueError(f"max_excursion = {max_excursion} m and accel_cap = {accel_cap} "
                         "m/s^2 must be > 0")
    specs = []
    idx = 0
    for w in widths:
        for f in frequencies:
            a_max = amplitude_limit(f, max_excursion, accel_cap)
            for j in range(n_amplitudes):
                amp = a_max * (j + 1) / n_amplitudes * (1.0 if j % 2 == 0 else -1.0)
                eid = (f"ep{idx:04d}_w{round(w * 1000):03d}_f{round(f * 100):03d}"
                       f"_a{j:d}")
                specs.append(EpisodeSpec(eid, float(w), float(f), float(amp),
                                         seed_offset + idx))
                assert peak_acceleration(f, amp) <= accel_cap * (1 + 1e-9)
                idx += 1
    return specs


DEFAULT_WIDTHS = [0.30, 0.35, 0.40, 0.45]


def default_design() -> list[EpisodeSpec]:
    """The paper-size design: 4 widths x 9 frequencies (0.6..3 Hz) x 9 amplitudes = 324."""
    return grid_design(DEFAULT_WIDTHS, list(np.linspace(0.6, 3.0, 9)), 9)


def medium_design() -> list[EpisodeSpec]:
    """48 episodes for the reference model: 4 widths x 4 frequencies x 3 amplitudes."""
    return grid_design(DEFAULT_WIDTHS, [1.2, 1.8, 2.4, 3.0], 3)


def small_design() -> list[EpisodeSpec]:
    """8 episodes for tests and demos: 2 widths x 2 frequencies x 2 amplitudes."""
    return grid_design([0.35, 0.45], [1.5, 3.0], 2)


def planner_design(per_family: int = 6, seed_offset: int = 10_000,
                   prefix: str = "pl") -> list[EpisodeSpec]:
    """Planner-like episodes: widths x FAMILIES x per_family seeds (96 by default); even
    seeds end at rest. Seeds start at seed_offset, apart from the paper grid's; episode ids
    start with `prefix`."""
    specs = []
    idx = 0
    for w in DEFAULT_WIDTHS:
        for fam in FAMILIES:
            for j in range(per_family):
                seed = seed_offset + idx
                eid = f"{prefix}{idx:04d}_w{round(w * 1000):03d}_{fam}{j:d}"
                specs.append(EpisodeSpec(eid, float(w), 0.0, 0.0, seed, fam))
                idx += 1
    return specs


def augmented_design() -> list[EpisodeSpec]:
    """The paper's 324 sinusoids plus the 96 planner-like episodes (420)."""
    return default_design() + planner_design()


def planner_more_design() -> list[EpisodeSpec]:
    """192 further planner-like episodes (12 seeds per width and family, seeds from 20000,
    ids "pm..."), disjoint from planner_design's."""
    return planner_design(per_family=12, seed_offset=20_000, prefix="pm")


def augmented_plus_design() -> list[EpisodeSpec]:
    """augmented (420) plus planner_more (192): 612 episodes, 288 of them planner-like."""
    return augmented_design() + planner_more_design()


def target_motions_design(per_family: int = 9, seed_offset: int = 30_000,
                          prefix: str = "tm") -> list[EpisodeSpec]:
    """Random motions of the shaping targets' families (box_motions.MOTION_FAMILIES):
    widths x families x per_family seeds (144 by default), seeds from seed_offset (apart
    from every other design's and from the target suite's 101-413), ids "tm..."."""
    specs = []
    idx = 0
    for w in DEFAULT_WIDTHS:
        for fam in MOTION_FAMILIES:
            for j in range(per_family):
                eid = f"{prefix}{idx:04d}_w{round(w * 1000):03d}_{fam}{j:d}"
                specs.append(EpisodeSpec(eid, float(w), 0.0, 0.0, seed_offset + idx, fam))
                idx += 1
    return specs


def augmented_targets_design() -> list[EpisodeSpec]:
    """augmented (420) plus target_motions (144): 564 episodes."""
    return augmented_design() + target_motions_design()


def small_targets_design() -> list[EpisodeSpec]:
    """small (8) plus one target-motion episode per family (4, widths 0.35 / 0.45, seeds from
    30000 as target_motions'), 12 episodes: the fine-tuning data of tests and demos."""
    specs = small_design()
    for k, fam in enumerate(MOTION_FAMILIES):
        w = (0.35, 0.45)[k % 2]
        specs.append(EpisodeSpec(f"ts{k:04d}_w{round(w * 1000):03d}_{fam}0", w, 0.0, 0.0,
                                 30_000 + k, fam))
    return specs


DESIGNS = {"default": default_design, "medium": medium_design, "small": small_design,
           "planner": planner_design, "augmented": augmented_design,
           "planner_more": planner_more_design, "augmented_plus": augmented_plus_design,
           "target_motions": target_motions_design,
           "augmented_targets": augmented_targets_design,
           "small_targets": small_targets_design}


def get_design(name: str) -> list[EpisodeSpec]:
    """Design by name: "default" (324), "medium" (48), "small" (8), "planner" (96),
    "augmented" (420), "planner_more" (192), "augmented_plus" (612), "target_motions"
    (144), "augmented_targets" (564) or "small_targets" (12)."""
    if name not in DESIGNS:
        raise ValueError(f"design {name!r} is unknown: choose one of {sorted(DESIGNS)}")
    return DESIGNS[name]()
