"""Planner-like command families and the planner/augmented designs."""

from __future__ import annotations

import numpy as np
import pytest

from gran_sim.command_families import FAMILIES, brake_to_rest, family_accels, workspace_governor
from gran_sim.design import EpisodeSpec, get_design, planner_design
from gran_sim.motions import box_trajectory

T = 1.0 / 60.0


@pytest.mark.parametrize("family", FAMILIES)
def test_families_respect_bounds_and_settling(family):
    """For 100 seeds: |u| <= u_max, zero settling commands, |x - x0| <= excursion (+1 mm
    for the discrete braking), deterministic for a seed, distinct across seeds."""
    seen = set()
    for seed in range(100):
        a = family_accels(family, seed, 95, 6, T, u_max=8.0, max_excursion=0.2)
        assert a.shape == (95,)
        assert np.abs(a).max() <= 8.0 + 1e-12
        assert np.all(a[:5] == 0.0)
        pos, _ = box_trajectory(a, T)
        exc = np.abs(pos[:, 0] - pos[0, 0]).max()
        assert exc <= 0.2 + 1e-3, f"{family} seed {seed}: excursion {exc:.4f} m > 0.2 m"
        assert np.array_equal(a, family_accels(family, seed, 95, 6, T))
        seen.add(a.tobytes())
    assert len(seen) == 100


@pytest.mark.parametrize("family", FAMILIES)
def test_end_at_rest(family):
    for seed in range(30):
        a = family_accels(family, seed, 95, 6, T, end_at_rest=True)
        _, vel = box_trajectory(a, T)
        assert abs(vel[-1, 0]) < 1e-9, f"{family} seed {seed}: final speed {vel[-1, 0]:.3g}"


def test_stop_family_really_stops_between_pushes():
    """'stop' holds the box at rest (v = 0 exactly) for >= 5 frames after a push."""
    a = family_accels("stop", 3, 95, 6, T)
    _, vel = box_trajectory(a, T)
    at_rest = np.abs(vel[6:, 0]) < 1e-12
    runs = np.diff(np.flatnonzero(np.diff(np.r_[0, at_rest.astype(int), 0])))[::2]
    assert runs.size and runs.max() >= 5


def test_governor_brakes_a_runaway_command():
    a = workspace_governor(np.full(95, 8.0), T, 8.0, 0.2)
    pos, vel = box_trajectory(a, T)
    assert np.abs(pos[:, 0] - 0.5).max() <= 0.2 + 1e-3
    assert np.abs(a).max() <= 8.0
    assert (a < 0).any()  # it had to brake


def test_brake_to_rest_exact():
    a = brake_to_rest(np.r_[np.zeros(5), np.full(20, 5.0), np.zeros(30)], 25, T, 8.0)
    _, vel = box_trajectory(a, T)
    assert abs(vel[-1, 0]) < 1e-12 and np.abs(a).max() <= 8.0


def test_bad_inputs_name_the_value():
    with pytest.raises(ValueError, match="'zigzag'"):
        family_accels("zigzag", 0)
    with pytest.raises(ValueError, match="u_max"):
        family_accels("piecewise", 0, u_max=float("nan"))
    with pytest.raises(ValueError, match="family"):
        EpisodeSpec("x", 0.3, 0.0, 0.0, 0, "zigzag")


def test_planner_and_augmented_designs():
    specs = planner_design()
    assert len(specs) == 96 and len({s.episode_id for s in specs}) == 96
    assert {s.family for s in specs} == set(FAMILIES)
    aug = get_design("augmented")
    assert len(aug) == 420 and len({s.episode_id for s in aug}) == 420
    assert len({s.seed for s in aug}) == 420  # no seed shared with the paper grid
    # sinusoid specs keep their old meaning (the paper design is unchanged)
    d = get_design("default")
    assert all(s.family == "sinusoid" for s in d)
    assert EpisodeSpec(**d[0].to_dict()) == d[0]


def test_augmented_plus_extends_augmented_with_new_seeds():
    aug, more, plus = (get_design(n) for n in ("augmented", "planner_more", "augmented_plus"))
    assert len(more) == 192 and len(plus) == 612 and plus[:420] == aug
    assert {s.family for s in more} == set(FAMILIES)
    assert len({s.seed for s in plus}) == 612 and len({s.episode_id for s in plus}) == 612
    assert all(s.episode_id.startswith("pm") for s in more)
    # the 96 episodes of planner_design keep their ids and seeds (data/augmented is reused)
    assert [(s.episode_id, s.seed) for s in planner_design()] == [
        (s.episode_id, s.seed) for s in aug[324:]]
