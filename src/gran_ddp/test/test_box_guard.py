"""gran_ddp.box_guard: known answers and a randomised closed-loop check of the guarantee."""
from __future__ import annotations

import math

import numpy as np
import pytest

from gran_ddp.box_guard import BoxGuard, braking_extent

T = 1.0 / 60.0
GUARD = BoxGuard(T=T, u_max=8.0, x_min=0.2, x_max=0.8, terminal_speed=0.02)


def _step(b: float, v: float, a: float) -> tuple[float, float]:
    """The simulator's exact box integration over one frame (gran_model.stacked_state)."""
    return b + T * v + 0.5 * T * T * a, v + T * a


def test_braking_extent_known_answer():
    # 0.4 m/s braked at 8 m/s^2 stops after exactly 3 frames, v^2 / (2 u) = 10 mm later
    lo, hi = braking_extent(0.5, 0.4, 8.0, T)
    assert lo == 0.5 and hi == pytest.approx(0.51, abs=1e-12)
    # -0.3 m/s: two full frames (-> -1/30 m/s), then a = -v / T = 2 m/s^2 in the last one,
    # so the stop is longer than the continuous v^2 / (2 u) = 5.625 mm
    lo, hi = braking_extent(0.5, -0.3, 8.0, T)
    dist = ((0.3 + 1 / 6) + (1 / 6 + 1 / 30) + 1 / 30) * T / 2
    assert hi == 0.5 and lo == pytest.approx(0.5 - dist, abs=1e-12) and dist > 0.005625
    assert braking_extent(0.3, 0.0, 8.0, T) == (0.3, 0.3)


def test_admissible_commands_pass_unchanged_and_bounds_are_tight():
    r = GUARD.apply(1.5, 0.5, 0.1, 40)  # far from every limit
    assert not r.changed and r.a == 1.5 and r.active == ""
    assert GUARD.apply(30.0, 0.5, 0.0, 40).a == 8.0  # |a| <= u_max always
    # last command: the only admissible a bring |v'| within 0.02 - margin
    r = GUARD.apply(0.0, 0.5, 0.1, 1)
    assert r.changed and r.active == "terminal_speed"
    assert abs(0.1 + T * r.a) == pytest.approx(0.018, abs=1e-9)
    assert GUARD.apply(0.0, 0.5, 0.3, 1).a == -8.0  # cannot reach it: as close as allowed
    # heading to the right wall: the admissible upper end stops exactly at x_max - margin
    b, v = 0.785, 0.35
    lo, hi = GUARD.workspace_interval(b, v)
    assert -8.0 < hi < 8.0
    b1, v1 = _step(b, v, hi)
    assert braking_extent(b1, v1, 8.0, T)[1] == pytest.approx(0.799, abs=1e-9)
    assert GUARD.apply(5.0, b, v, 40).a == pytest.approx(hi)


def test_not_viable_brakes_inward():
    r = GUARD.apply(3.0, 0.81, 0.5, 30)  # outside and moving out: full braking
    assert r.a == -8.0 and r.active == "workspace"
    assert GUARD.apply(-3.0, 0.15, -0.2, 30).a == 8.0


def test_a_box_on_the_margin_keeps_the_terminal_speed():
    """The suite's osc_1p5hz_large MPC run: the guard landed the box on x_min + margin, the
    plant's rounding left it 2.3e-14 m below, at rest, one command left. Inside the workspace
    it must be guarded without the margin (a small command, |v_N| <= 0.02 m/s), not pushed
    inward at u_max (that ended the run at 0.133 m/s)."""
    r = GUARD.apply(-3.316, 0.20099999999997725, 1.9e-10, 1)
    b1, v1 = _step(0.20099999999997725, 1.9e-10, r.a)
    assert abs(v1) <= 0.02 and b1 >= 0.2 + 5e-7, (r, b1, v1)
    assert abs(r.a) < 1.2, r
    # just outside the margin with commands left: stays inside and can still stop
    r = GUARD.apply(-8.0, 0.2009, -0.01, 5)
    b1, v1 = _step(0.2009, -0.01, r.a)
    assert braking_extent(b1, v1, 8.0, T)[0] >= 0.2 + 5e-7 and abs(r.a) < 8.0, r


@pytest.mark.parametrize("seed", range(4))
def test_random_plans_end_at_rest_inside_the_workspace(seed):
    """Random nominal commands from random viable starts: with the guard, every frame stays
    in [0.2, 0.8] and the final speed is <= 0.02 m/s; without it most runs violate (so the
    check can fail)."""
    rng = np.random.default_rng(seed)
    violations_unguarded = 0
    for _ in range(50):
        n = int(rng.integers(1, 60))
        b, v = rng.uniform(0.3, 0.7), rng.uniform(-0.3, 0.3)
        nominal = rng.uniform(-8, 8, n) * (rng.random(n) < 0.7)
        bg, vg, bu, vu = b, v, b, v
        ok_unguarded = True
        for k, a in enumerate(nominal):
            r = GUARD.apply(a, bg, vg, n - k)
            assert abs(r.a) <= 8.0
            for t in np.linspace(0, T, 9)[1:]:  # inside the frame too
                assert 0.2 <= bg + vg * t + 0.5 * r.a * t * t <= 0.8
            bg, vg = _step(bg, vg, r.a)
            bu, vu = _step(bu, vu, a)
            ok_unguarded &= 0.2 <= bu <= 0.8
        # viable start (|v| small enough to stop in the horizon): the final speed holds
        if abs(v) <= 0.018 + (n - 1) * T * 8.0 + T * 8.0:
            assert abs(vg) <= 0.02 + 1e-12, (n, b, v, vg)
        violations_unguarded += (not ok_unguarded) or abs(vu) > 0.02
    assert violations_unguarded > 25


def test_wall_seeking_runs_with_rounding_keep_the_terminal_speed():
    """Commands that push toward the right wall at 2.4-8 m/s^2 until the end, from starts
    that can still stop in time, with 1e-14 m of noise on every frame's position (the plant's
    rounding): the box stays inside and ends at |v_N| <= 0.02 m/s. With a fixed fallback
    margin (the previous guard) the box was aimed at that margin, rounding left it past, and
    the last command pushed it at u_max: 43 of these 665 runs ended at 0.133 m/s (as the
    feedback_gain = 0.5 tuning run on tune_push_pos did)."""
    rng = np.random.default_rng(0)
    runs = 0
    for _ in range(700):
        n = int(rng.integers(2, 40))
        b, v = rng.uniform(0.6, 0.79), rng.uniform(0.0, 0.6)
        viable = abs(v) <= 0.018 + (n - 1) * T * 8.0 and GUARD.workspace_interval(b, v)
        for k in range(n):
            r = GUARD.apply(8.0 * rng.uniform(0.3, 1.0), b, v, n - k)
            b, v = _step(b, v, r.a)
            b += rng.normal() * 1e-14
            assert not viable or b <= 0.8, (n, k, b, v)
        if viable:
            runs += 1
            assert abs(v) <= 0.02 + 1e-12, (n, b, v)
    assert runs == 665


def test_largest_viable_margin():
    """The margin the guard keeps when margin_x is lost: a box resting 0.4 mm from the wall
    keeps 0.4 mm (to bisection precision), one past the wall has none."""
    m = GUARD.largest_viable_margin(0.8 - 4e-4, 0.0)
    assert m == pytest.approx(4e-4, abs=1e-12)
    assert GUARD.largest_viable_margin(0.5, 0.0) == GUARD.margin_x
    assert GUARD.largest_viable_margin(0.8 + 1e-9, 0.0) is None
    r = GUARD.apply(3.0, 0.8 - 4e-4, 0.0, 10)  # pushing outward: held (about) where it is
    b1, v1 = _step(0.8 - 4e-4, 0.0, r.a)
    assert braking_extent(b1, v1, 8.0, T)[1] <= 0.8 - 4e-4 + 1e-12 and r.active == "workspace"


def test_bad_limits_are_refused():
    with pytest.raises(ValueError, match="must be > 0"):
        BoxGuard(T=0.0, u_max=8.0)
    with pytest.raises(ValueError, match="wider than"):
        BoxGuard(T=T, u_max=8.0, x_min=0.5, x_max=0.5005)
    with pytest.raises(ValueError, match="must exceed"):
        BoxGuard(T=T, u_max=8.0, terminal_speed=0.001)
    with pytest.raises(ValueError, match="remaining"):
        GUARD.apply(0.0, 0.5, 0.0, 0)
    assert math.isfinite(GUARD.apply(0.0, 0.5, 0.0, 1).a)


def test_rollout_speed_clip_is_the_guards_terminal_projection():
    """RolloutSpeedClip (the MPC rollouts' batched clip) gives, for every command, speed and
    number of commands left, the command of BoxGuard.apply without a workspace, including
    boxes too fast to stop (brake at u_max) and the last command."""
    guard = BoxGuard(T=T, u_max=8.0, terminal_speed=0.02)
    clip = guard.speed_clip(newest=3, previous=1)
    N = 6
    reach = clip.reach(N)
    rng = np.random.default_rng(4)
    a = rng.uniform(-12.0, 12.0, 400)
    v = rng.uniform(-1.2, 1.2, 400)
    x = np.zeros((400, 5))
    x[:, 3] = v * T  # p_newest - p_previous = v T
    for t in range(N):
        got = clip.clip(a[:, None], x, float(reach[t]))[:, 0]
        want = [guard.apply(float(ai), 0.0, float(vi), N - t).a for ai, vi in zip(a, v)]
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)
    assert clip.reach(1)[0] == pytest.approx(0.02 - clip.margin_v)
    assert BoxGuard(T=T, u_max=8.0).speed_clip(3, 1) is None
    with pytest.raises(ValueError, match="two different state indices"):
        guard.speed_clip(2, 2)
    with pytest.raises(ValueError, match="N = 0 must be >= 1"):
        clip.reach(0)
