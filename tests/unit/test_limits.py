"""Motor-space limits: soft limits, step (velocity) and change of step (acceleration)."""

from __future__ import annotations

import pytest

from daemon.config import load_config
from safety.limits import AxisLimiter

DT = 0.004


@pytest.fixture
def limiter() -> AxisLimiter:
    axis = load_config("config/sim.toml").axis("prox_0")
    lim = AxisLimiter.for_axis(axis, DT)
    lim.reset(0)
    return lim


def test_a_trajectory_within_the_limits_passes_untouched(limiter: AxisLimiter) -> None:
    from controllers.profile import step_towards
    axis = load_config("config/sim.toml").axis("prox_0")
    c = axis.counts_per_unit
    pos, vel = 0.0, 0.0
    for _ in range(400):
        pos, vel = step_towards(pos, vel, 100000.0, axis.max_velocity * c,
                                axis.max_acceleration * c, DT)
        sent, violation = limiter.apply(pos)
        assert violation is None and sent == round(pos)
    assert limiter.violations == 0


@pytest.mark.parametrize("name", ["prox_0", "rotation", "translation", "forceps"])
def test_goals_changed_and_reversed_mid_move_never_violate_a_limit(name: str) -> None:
    """Jogs at key-repeat speed (a new goal every few cycles, often the other way, often
    right after an arrival) are within the limits the cycle applies: no clip, no FAULT."""
    import numpy as np

    from daemon.robot import Trapezoid
    axis = load_config("config/sim.toml").axis(name)
    c = axis.counts_per_unit
    rng = np.random.default_rng(1)
    mid = (axis.min_counts + axis.max_counts) // 2
    for _ in range(40):
        profile = Trapezoid(float(mid), axis.max_velocity * c, axis.max_acceleration * c)
        lim = AxisLimiter.for_axis(axis, DT)
        lim.reset(mid)
        sign = 1
        for k in range(1500):
            if k % int(rng.integers(1, 15)) == 0:
                goal = profile.goal + sign * int(rng.integers(1, 3000))
                profile.goal = min(axis.max_counts, max(axis.min_counts, goal))
                sign = -sign if rng.random() < 0.7 else sign
            _, violation = lim.apply(profile.step(DT))
            assert violation is None, (k, profile.position, profile.goal)
        for _ in range(3000):
            profile.step(DT)
        assert profile.position == profile.goal and profile.velocity == 0.0   # lands exactly


def test_a_jump_is_clipped_to_the_acceleration_then_velocity(limiter: AxisLimiter) -> None:
    sent, violation = limiter.apply(50000)
    assert violation == "velocity"
    assert 0 < sent <= limiter.max_dstep + 1          # from rest: one step of acceleration
    for _ in range(200):
        prev, prev_step = limiter.last, limiter.last_step
        sent, violation = limiter.apply(50000)
        assert abs(sent - prev) <= limiter.max_step + 1                   # velocity
        assert abs((sent - prev) - prev_step) <= limiter.max_dstep + 1    # acceleration
    assert limiter.violations > 3          # a runaway command keeps violating: FAULT


def test_soft_limits_clip_and_name_themselves(limiter: AxisLimiter) -> None:
    limiter.reset(limiter.hi - 10)
    sent, violation = limiter.apply(limiter.hi + 5)
    assert sent == limiter.hi and violation == "soft limit"


def test_an_axis_enabled_outside_its_soft_limit_may_hold_and_come_back_only(
        limiter: AxisLimiter) -> None:
    """Held beyond the limit (an overshoot, then a FAULT): enabling there must not fault
    again forever; moving further out is still clipped."""
    outside = limiter.hi + 200
    limiter.reset(outside)
    for _ in range(5):
        sent, violation = limiter.apply(outside)              # the hold at enable
        assert violation is None and sent == outside
    sent, violation = limiter.apply(outside + 10)             # further out: refused
    assert violation == "soft limit" and sent == outside
    back = [limiter.apply(outside - 5 * k)[0] for k in range(1, 6)]   # back in: allowed
    assert back == [outside - 5 * k for k in range(1, 6)]
    assert limiter.apply(limiter.last + 20)[1] == "soft limit"       # never out again


def test_streak_counts_consecutive_violations(limiter: AxisLimiter) -> None:
    for n in range(1, 4):
        limiter.apply(10**6)
        assert limiter.streak == n
    limiter.reset(0)
    assert limiter.streak == 0
