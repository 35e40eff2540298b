"""controllers.drive_lag: the drives' lag behind their commands, estimated online from the
commanded and measured counts as the controller runner sees them (50 Hz)."""

from __future__ import annotations

import numpy as np
import pytest

from controllers.drive_lag import DriveLagEstimator

LIMITS = np.array([225280.0] * 4 + [11264.0, 225280.0])      # config/sim.toml, counts/s
TICK = 0.02                                                 # the runner's 50 Hz
PHASES = np.arange(6) * 0.7


def commanded(t: float) -> np.ndarray:
    """Each axis at ~30 % of its velocity limit, 0.25 Hz, its own phase."""
    return 0.2 * LIMITS * np.sin(2 * np.pi * 0.25 * t + PHASES)


def feed(est: DriveLagEstimator, seconds: float, measured, t0: float = 0.0) -> float:
    t = t0
    for t in np.arange(t0, t0 + seconds, TICK):
        est.update(float(t), commanded(float(t)), measured(float(t)))
    return float(t)


def first_order(tau: float):
    """Measured positions of drives that follow with a first-order lag ``tau`` (integrated
    in 0.1 ms steps between the samples)."""
    state = {"x": commanded(0.0), "t": 0.0}

    def measured(t: float) -> np.ndarray:
        for s in np.linspace(state["t"], t, 201)[1:]:
            state["x"] = state["x"] + (commanded(s) - state["x"]) * (1 - np.exp(-1e-4 / tau))
        state["t"] = t
        return state["x"]
    return measured


@pytest.mark.parametrize("tau", [0.01, 0.025, 0.05, 0.1])
def test_a_first_order_lag_is_estimated(tau: float) -> None:
    est = DriveLagEstimator(LIMITS)
    feed(est, 20.0, first_order(tau))
    assert est.lag_s == pytest.approx(tau, rel=0.1)


def test_a_pure_delay_is_estimated() -> None:
    est = DriveLagEstimator(LIMITS)
    feed(est, 20.0, lambda t: commanded(t - 0.04))
    assert est.lag_s == pytest.approx(0.04, rel=0.05)


def test_nothing_is_known_before_the_robot_moves_and_an_offset_at_rest_is_no_lag() -> None:
    est = DriveLagEstimator(LIMITS)
    for k in range(500):
        est.update(k * TICK, np.full(6, 1000.0), np.full(6, 400.0))
    assert est.lag_s is None and est.samples == 0


def test_the_estimate_is_kept_while_the_robot_is_still() -> None:
    est = DriveLagEstimator(LIMITS)
    end = feed(est, 20.0, lambda t: commanded(t - 0.03))
    moved = est.lag_s
    rest = commanded(end)
    for k in range(1, 1000):                 # 20 s still, 3 counts of following error left
        est.update(end + k * TICK, rest, rest - 3.0)
    assert est.lag_s == pytest.approx(moved, rel=0.05)


def test_a_jump_of_the_command_and_a_gap_in_the_samples_are_left_out() -> None:
    est = DriveLagEstimator(LIMITS)
    end = feed(est, 20.0, lambda t: commanded(t - 0.03))
    before, samples = est.lag_s, est.samples
    jumped = commanded(end) + 0.5 * LIMITS                 # 25 limits' worth in one tick
    est.update(end + TICK, jumped, commanded(end))
    assert est.lag_s == before
    est.update(end + 1.0, commanded(end), commanded(end) - 0.3 * LIMITS)   # 1 s later
    assert est.lag_s == before
    est.update(end + 1.0 + TICK, np.full(6, np.nan), commanded(end))       # a bad command
    est.update(end + 1.0 + 2 * TICK, commanded(end), commanded(end))
    est.update(end + 1.0 + 3 * TICK, commanded(end + TICK), np.full(6, np.nan))  # bad reading
    assert est.lag_s == before and est.samples == samples


def test_a_motion_needs_a_few_samples_before_it_sets_the_estimate() -> None:
    est = DriveLagEstimator(LIMITS)
    for k in range(10):                       # 0.2 s of fast motion
        est.update(k * TICK, commanded(k * TICK), commanded(k * TICK - 0.03))
    assert est.lag_s is None
    feed(est, 1.0, lambda t: commanded(t - 0.03), t0=10 * TICK)
    assert est.lag_s == pytest.approx(0.03, rel=0.1)


def test_forget_previous_starts_a_new_stretch() -> None:
    est = DriveLagEstimator(LIMITS)
    end = feed(est, 20.0, lambda t: commanded(t - 0.03))
    before = est.lag_s
    est.forget_previous()                     # e.g. the robot was stopped and moved by hand
    est.update(end + TICK, commanded(end) + 0.2 * LIMITS * TICK, commanded(end))
    assert est.lag_s == before


def test_the_estimate_stays_between_zero_and_its_maximum() -> None:
    ahead = DriveLagEstimator(LIMITS)
    feed(ahead, 10.0, lambda t: commanded(t + 0.05))
    assert ahead.lag_s == 0.0
    slow = DriveLagEstimator(LIMITS, max_lag_s=0.1)
    feed(slow, 10.0, lambda t: commanded(t - 0.3))
    assert slow.lag_s == 0.1


@pytest.mark.parametrize("kwargs", [{"window_s": 0.0}, {"max_lag_s": -1.0}, {"max_gap_s": 0.0}])
def test_bad_parameters(kwargs: dict[str, float]) -> None:
    with pytest.raises(ValueError):
        DriveLagEstimator(LIMITS, **kwargs)
    with pytest.raises(ValueError, match="positive"):
        DriveLagEstimator(np.array([1.0, 0.0]))
