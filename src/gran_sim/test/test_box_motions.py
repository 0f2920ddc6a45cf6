"""Motions of the shaping targets (gran_sim.box_motions) and the target_motions design."""

from __future__ import annotations

import numpy as np
import pytest

from gran_sim.box_motions import (
    MOTION_FAMILIES,
    motion_accels,
    random_motion,
    velocity_profile,
)
from gran_sim.design import get_design, target_motions_design
from gran_sim.motions import box_trajectory

T = 1.0 / 60.0


def test_push_profile_known_values():
    """A push of a1 = 3 m/s^2 over n1 = 4 frames reaches V = a1 n1 T = 0.2 m/s, stops over 2
    frames: commands +3 x 4, -6 x 2, and the box travels V (n1 + n2) T / 2 = 0.01 m."""
    v = velocity_profile("push", 1, {"a1": 3.0, "n1": 4, "n2": 2}, T)
    np.testing.assert_allclose(v, [0, 0.05, 0.1, 0.15, 0.2, 0.1, 0.0], atol=1e-15)
    a = motion_accels("push", -1, {"a1": 3.0, "n1": 4, "n2": 2}, 10, T)
    np.testing.assert_allclose(a, [-3, -3, -3, -3, 6, 6, 0, 0, 0, 0], atol=1e-12)
    pos, vel = box_trajectory(a, T, start=(0.0, 0.0))
    assert abs(vel[-1, 0]) < 1e-15
    np.testing.assert_allclose(pos[-1, 0], -0.2 * 6 * T / 2, rtol=1e-12)


def test_oscillation_swings_by_d_and_returns():
    """v = pi f d sin(2 pi f t): the box swings by d peak to peak and returns to its start
    after whole periods. The velocity is linear over each frame (constant command), so the
    swing is the trapezoid rule of the sine: short by at most (2 pi f T)^2 / 12 of d."""
    f, d = 1.5, 0.1
    a = motion_accels("oscillation", 1, {"f": f, "d": d, "periods": 2}, 90, T)
    pos, vel = box_trajectory(a, T, start=(0.0, 0.0))
    x = pos[:, 0]
    assert abs(vel[-1, 0]) < 1e-12
    trapezoid = (2 * np.pi * f * T) ** 2 / 12
    assert 0.0 <= d - (x.max() - x.min()) <= 1.05 * trapezoid * d
    assert abs(x[-1]) < 1e-12


def test_reversal_and_stop_and_go_end_at_rest():
    for fam, p in (("reversal", {"a1": 2.0, "n1": 10, "n2": 14, "n3": 6}),
                   ("stop_and_go", {"a1": 3.0, "n1": 6, "n2": 4, "pause": 5})):
        v = velocity_profile(fam, -1, p, T)
        assert v[0] == 0.0 and abs(v[-1]) < 1e-15
        assert np.sum(np.diff(v)) == pytest.approx(0.0, abs=1e-15)


@pytest.mark.parametrize("family", MOTION_FAMILIES)
def test_random_motions_keep_their_bounds(family):
    """200 seeds each: the motion ends at rest with >= 10 frames of rest, |a| <= 9.5 m/s^2,
    the box within +-0.3 m of its start (the workspace around 0.5 m), deterministic for a
    seed, both directions drawn."""
    directions, seen = set(), set()
    for seed in range(200):
        d, params, a = random_motion(family, seed, 90, T)
        assert a.shape == (90,)
        pos, vel = box_trajectory(a, T, start=(0.0, 0.0))
        assert abs(vel[-1, 0]) < 1e-12, f"seed {seed}: final speed {vel[-1, 0]}"
        assert np.all(a[-10:] == 0.0), f"seed {seed}: fewer than 10 rest frames"
        assert np.abs(a).max() <= 9.5 and np.abs(pos[:, 0]).max() <= 0.3
        d2, params2, a2 = random_motion(family, seed, 90, T)
        assert (d2, params2) == (d, params) and np.array_equal(a, a2)
        directions.add(d)
        seen.add(a.tobytes())
    assert directions == {-1, 1} and len(seen) == 200


def test_bad_motions_are_refused_naming_the_value():
    with pytest.raises(ValueError, match="zigzag"):
        velocity_profile("zigzag", 1, {}, T)
    with pytest.raises(ValueError, match="direction"):
        velocity_profile("push", 0, {"a1": 1.0, "n1": 3, "n2": 3}, T)
    with pytest.raises(ValueError, match="missing"):
        velocity_profile("push", 1, {"a1": 1.0, "n1": 3}, T)
    with pytest.raises(ValueError, match="n1 = 2.5"):
        velocity_profile("push", 1, {"a1": 1.0, "n1": 2.5, "n2": 3}, T)
    with pytest.raises(ValueError, match="a1 = -1.0"):
        velocity_profile("push", 1, {"a1": -1.0, "n1": 2, "n2": 3}, T)
    with pytest.raises(ValueError, match="needs 61 steps"):
        motion_accels("push", 1, {"a1": 1.0, "n1": 30, "n2": 31}, 60, T)
    with pytest.raises(ValueError, match="no push motion"):
        random_motion("push", 0, 90, T, a_max=0.1)


def test_target_motions_design():
    """144 episodes (4 widths x 4 families x 9), seeds and ids apart from every other
    design, each a motion that starts after the settling frames and ends at rest; the
    augmented_targets design is augmented + these."""
    tm = target_motions_design()
    assert len(tm) == 144 and {s.family for s in tm} == set(MOTION_FAMILIES)
    assert all(s.episode_id.startswith("tm") for s in tm)
    others = get_design("augmented_plus")
    assert not {s.seed for s in tm} & {s.seed for s in others}
    assert len({s.seed for s in tm}) == 144
    for s in tm[::7]:
        a = s.accels(95, 6, T)
        assert np.all(a[:5] == 0.0) and a[5:].any()
        _, vel = box_trajectory(a, T)
        assert abs(vel[-1, 0]) < 1e-12
    aug, both = get_design("augmented"), get_design("augmented_targets")
    assert both == aug + tm and len({s.episode_id for s in both}) == 564


def test_small_targets_design_extends_small_with_each_family():
    """The tests' fine-tuning data (make reproduce's tiny run): small's 8 episodes first, in
    order (so a --limit run of small is a prefix of it and its episodes can be linked), then
    one target-motion episode per family, with ids no other design uses."""
    small, st = get_design("small"), get_design("small_targets")
    assert st[:8] == small and len(st) == 12
    extra = st[8:]
    assert [s.family for s in extra] == list(MOTION_FAMILIES)
    assert all(s.episode_id.startswith("ts") for s in extra)
    ids_elsewhere = {s.episode_id for s in get_design("augmented_targets")}
    assert not {s.episode_id for s in extra} & ids_elsewhere
    for s in extra:
        _, vel = box_trajectory(s.accels(95, 6, T), T)
        assert abs(vel[-1, 0]) < 1e-12
