"""The robot's setpoint stream and the profile that tracks it within the axis limits."""

from __future__ import annotations

import numpy as np
import pytest

from daemon.robot import SetpointStream, Trapezoid


def test_stream_interpolates_from_where_it_is_towards_each_push(monkeypatch) -> None:
    now = [100.0]
    monkeypatch.setattr("daemon.robot.time.monotonic", lambda: now[0])
    s = SetpointStream([0.0, 0.0], deadline_s=0.5)
    s.push([10.0, -10.0], 1.0)
    now[0] = 100.5
    assert s.value(0, now[0]) == pytest.approx(5.0) and s.velocity(1, now[0]) == pytest.approx(-10.0)
    s.push([5.0, 0.0], 1.0)                     # a new push starts from the present value
    assert s.value(0, now[0]) == pytest.approx(5.0)
    now[0] = 102.0
    assert s.value(1, now[0]) == 0.0 and s.velocity(1, now[0]) == 0.0 and s.pushes == 2


def test_tracking_a_kinked_noisy_reference_never_exceeds_the_acceleration() -> None:
    dt, amax, vmax = 0.004, 100.0, 10.0
    profile = Trapezoid(0.0, vmax, amax)
    rng = np.random.default_rng(1)
    ref, worst_acc, lags = 0.0, 0.0, []
    for k in range(3000):
        if k % 5 == 0:                                      # a controller's 20 ms steps
            v = 3.0 * np.sin(k * dt) + rng.normal(0.0, 0.5)
        ref += v * dt
        v_before = profile.velocity
        x = profile.track(ref, v, dt)
        worst_acc = max(worst_acc, abs(profile.velocity - v_before) / dt)
        lags.append(abs(x - ref))
        assert abs(profile.velocity) <= vmax + 1e-9
    assert worst_acc <= amax * (1 + 1e-9)
    assert np.mean(lags[100:]) < 0.01                       # follows, it does not trail


def test_a_reference_that_stops_is_arrived_at_and_held_exactly() -> None:
    """The end of a stream: the reference stops at full speed; the profile overshoots by
    v²/2a, comes back within the acceleration, then rests on it (no dither)."""
    dt, amax, vmax = 0.004, 2252800.0, 225280.0
    profile = Trapezoid(0.0, vmax, amax)
    goal, v = 141469.0, 0.5 * vmax
    worst_acc, rest = 0.0, []
    for k in range(600):
        ref, rv = (v * k * dt, v) if v * k * dt < goal else (goal, 0.0)
        v_before = profile.velocity
        x = profile.track(ref, rv, dt)
        worst_acc = max(worst_acc, abs(profile.velocity - v_before) / dt)
        rest.append((x, profile.velocity))
    assert worst_acc <= amax * (1 + 1e-9)
    assert max(x for x, _ in rest) - goal == pytest.approx(v * v / (2 * amax), rel=0.2)
    assert all(x == goal and vel == 0.0 for x, vel in rest[-100:])
