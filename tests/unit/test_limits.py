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


def test_streak_counts_consecutive_violations(limiter: AxisLimiter) -> None:
    for n in range(1, 4):
        limiter.apply(10**6)
        assert limiter.streak == n
    limiter.reset(0)
    assert limiter.streak == 0
