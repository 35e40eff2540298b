"""Tracker feedback: the model's error from fresh valid samples only, clamped, out of the target."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from controllers.base import ControlContext, ControlInput, HoldReference
from controllers.feedback import TrackerFeedback
from controllers.kinematics import ik, joints_to_counts, so3_exp
from daemon.config import load_config

CTX = ControlContext.from_config(load_config("config/sim.toml"))


class Recording:
    """Inner controller that remembers the desired pose it was asked for."""

    name, kind, period_s = "ff", "jacobian", 0.02

    def __init__(self) -> None:
        self.asked: list[np.ndarray] = []

    def reset(self, inp) -> None:
        pass

    def step(self, inp):
        self.asked.append(inp.reference.pose(inp.t + self.period_s)[0])
        return inp.commanded_counts

    def describe(self) -> dict:
        return {"name": self.name}


FAST = {"max_rate_mm_s": 1e6, "max_rate_deg_s": 1e6}     # no rate limit: the filter alone
REF = HoldReference(np.array([0.0, 10.0, 0.0]), np.eye(3))
# Measured counts at which the nominal model puts the tip exactly on REF.
AT_REF = joints_to_counts(ik(REF.position, REF.rotation, np.zeros(6), CTX.geometry)[0],
                          CTX.geometry, CTX.counts_per_unit)


def _inp(t: float, seen=None, age: float = 0.01) -> ControlInput:
    return ControlInput(t=t, reference=REF, measured_counts=AT_REF, history=np.zeros((1, 6)),
                        history_period_s=0.02,
                        tracker_position=None if seen is None else np.asarray(seen, float),
                        tracker_rotation=None if seen is None else np.eye(3),
                        tracker_age_s=None if seen is None else age)


def test_a_fresh_sample_moves_the_target_against_the_model_error() -> None:
    inner = Recording()
    fb = TrackerFeedback(inner, CTX, kind="jacobian_cl", name="cl", gain=0.5, **FAST)
    fb.step(_inp(1.0, seen=[1.0, 10.0, 0.0]))             # the tip is 1 mm further +X than the model
    assert inner.asked[-1] == pytest.approx([-0.5, 10.0, 0.0], abs=1e-6)
    fb.step(_inp(1.0, seen=[1.0, 10.0, 0.0]))             # the same sample again: no update
    assert inner.asked[-1] == pytest.approx([-0.5, 10.0, 0.0], abs=1e-6) and fb.skipped == 1
    for k in range(30):                                    # a constant error: the offset settles on it
        fb.step(_inp(2.0 + k * 0.05, seen=[1.0, 10.0, 0.0]))
    assert inner.asked[-1] == pytest.approx([-1.0, 10.0, 0.0], abs=1e-6)


def test_invalid_or_stale_samples_hold_the_offset() -> None:
    inner = Recording()
    fb = TrackerFeedback(inner, CTX, kind="jacobian_cl", name="cl", gain=0.5, max_age_s=0.1,
                         **FAST)
    fb.step(_inp(1.0, seen=[1.0, 10.0, 0.0]))
    fb.step(_inp(1.1))                                    # tracker invalid
    fb.step(_inp(1.2, seen=[5.0, 10.0, 0.0], age=0.5))    # stale
    assert inner.asked[-1] == pytest.approx([-0.5, 10.0, 0.0], abs=1e-6) and fb.updates == 1


def test_the_offset_is_clamped() -> None:
    inner = Recording()
    fb = TrackerFeedback(inner, CTX, kind="jacobian_cl", name="cl", gain=0.9, max_offset_mm=2.0,
                         **FAST)
    for k in range(20):
        fb.step(_inp(1.0 + k * 0.05, seen=[10.0, 10.0, 0.0]))
    assert np.linalg.norm(inner.asked[-1] - REF.position) == pytest.approx(2.0, abs=1e-6)


def test_gain_outside_zero_one_is_refused() -> None:
    with pytest.raises(ValueError, match="gain"):
        TrackerFeedback(Recording(), CTX, kind="hybrid", name="h", gain=1.0)


def test_the_offset_moves_no_faster_than_its_rate_limit() -> None:
    inner = Recording()
    fb = TrackerFeedback(inner, CTX, kind="hybrid", name="h", gain=0.9, max_rate_mm_s=2.0)
    for k in range(10):                                   # 40 Hz samples, a 3 mm error
        fb.step(_inp(1.0 + k * 0.025, seen=[3.0, 10.0, 0.0]))
    moved = np.abs(np.diff([a[0] for a in inner.asked]))
    assert np.all(moved <= 2.0 * 0.025 + 1e-9) and inner.asked[-1][0] < -0.4


def test_a_learned_feedforward_on_target_is_left_alone_and_a_tracking_error_integrated() -> None:
    """The hybrid's feed-forward commands counts away from the nominal model's on purpose:
    its feedback must integrate the tracking error, not the nominal model's error."""
    corrected = AT_REF + np.array([3000.0, 0, 0, 0, 0, 2000.0])   # the model's own correction

    def inp(t: float, seen) -> ControlInput:
        return ControlInput(t=t, reference=REF, measured_counts=corrected,
                            history=np.zeros((1, 6)), history_period_s=0.02,
                            tracker_position=np.asarray(seen, float),
                            tracker_rotation=np.eye(3), tracker_age_s=0.01)
    on_target = Recording()
    fb = TrackerFeedback(on_target, CTX, kind="hybrid", name="h", gain=0.5, error="tracking",
                         **FAST)
    for k in range(10):
        fb.step(inp(1.0 + 0.1 * k, REF.position))             # the tip is where it is wanted
    assert on_target.asked[-1] == pytest.approx(REF.position, abs=1e-9)
    model_error = TrackerFeedback(Recording(), CTX, kind="jacobian_cl", name="cl", gain=0.5,
                                  **FAST)
    model_error.step(inp(1.0, REF.position))                  # the Jacobian's estimate would move
    assert np.linalg.norm(model_error.dp) > 0.05
    behind = Recording()
    fb = TrackerFeedback(behind, CTX, kind="hybrid", name="h", gain=0.5, error="tracking",
                         max_offset_mm=2.0, **FAST)
    for k in range(3):                                        # 0.4 mm short in X, constant
        fb.step(inp(1.0 + 0.1 * k, REF.position + [-0.4, 0, 0]))
    assert behind.asked[-1][0] == pytest.approx(3 * 0.5 * 0.4, abs=1e-9)   # integrates
    for k in range(20):
        fb.step(inp(2.0 + 0.1 * k, REF.position + [-0.4, 0, 0]))
    assert behind.asked[-1][0] == pytest.approx(2.0, abs=1e-9)             # up to the clamp
    with pytest.raises(ValueError, match="error"):
        TrackerFeedback(Recording(), CTX, kind="hybrid", name="h", error="both")


def test_while_the_feedforward_is_saturated_its_tilt_offset_may_shrink_but_not_grow() -> None:
    """Anti-windup: the orientation error the feed-forward cannot remove (its bend held at
    the limit) is not integrated, so nothing is left to unwind once the pose is reachable
    again; the position error goes on being integrated, since the other joints can still
    move the tip."""
    at_limit = {"now": False}
    inner = Recording()
    fb = TrackerFeedback(inner, CTX, kind="hybrid", name="h", gain=0.5, error="tracking",
                         saturated=lambda: at_limit["now"], **FAST)
    short = REF.position + [-0.4, 0, 0]                       # 0.4 mm short in X
    untilted = so3_exp([0.0, 0.0, np.radians(-4.0)])          # and 4° short about Z

    def seen(t: float, p, R) -> ControlInput:
        return dataclasses.replace(_inp(t, p), tracker_rotation=R)

    fb.step(seen(1.0, short, untilted))
    assert fb.dp[0] == pytest.approx(0.2, abs=1e-9)           # integrates while reachable
    assert np.degrees(fb.dw[2]) == pytest.approx(2.0, abs=1e-6)
    at_limit["now"] = True
    for k in range(5):
        fb.step(seen(1.1 + 0.1 * k, short, untilted))
    assert np.degrees(fb.dw[2]) == pytest.approx(2.0, abs=1e-6)   # held: would only grow
    assert fb.dp[0] == pytest.approx(6 * 0.2, abs=1e-9)       # goes on integrating
    assert fb.held_saturated == 5 and fb.describe()["tracker_held_saturated"] == 5
    fb.step(seen(2.0, REF.position, so3_exp([0.0, 0.0, np.radians(2.0)])))   # overshooting:
    assert np.degrees(fb.dw[2]) == pytest.approx(1.0, abs=1e-6)              # it may shrink
    at_limit["now"] = False
    fb.step(seen(2.1, REF.position, untilted))
    assert np.degrees(fb.dw[2]) == pytest.approx(3.0, abs=1e-6)   # free again


class Turning:
    """REF's pose turning about Y at ``rate_deg_s`` until ``stop_t``, then held there."""

    end_time = 100.0

    def __init__(self, rate_deg_s: float, stop_t: float) -> None:
        self.rate, self.stop_t = np.radians(rate_deg_s), stop_t

    def pose(self, t: float):
        return REF.position, so3_exp([0.0, self.rate * min(t, self.stop_t), 0.0])


def test_the_tracking_error_is_not_integrated_while_the_reference_moves_fast() -> None:
    """While the reference turns faster than the gate (30°/s), the tracked tip lags it, and
    that lag (which turns with the motion) must not be wound into the offset; once the
    reference is slow again, what is left is integrated. Slower turns (task B's orientation
    steps peak at 28°/s) are integrated as they go."""
    reference = Turning(32.0, stop_t=1.0)
    fb = TrackerFeedback(Recording(), CTX, kind="hybrid", name="h", gain=0.5, error="tracking",
                         max_offset_deg=90.0, **FAST)

    def at_start(t: float, ref: Turning) -> ControlInput:     # the tip stays at the start
        return ControlInput(t=t, reference=ref, measured_counts=AT_REF,
                            history=np.zeros((1, 6)), history_period_s=0.02,
                            tracker_position=REF.position.copy(), tracker_rotation=np.eye(3),
                            tracker_age_s=0.01)
    for k in range(8):
        fb.step(at_start(0.15 + 0.1 * k, reference))          # turning at 32°/s
    assert np.all(fb.dw == 0.0) and fb.held_moving == 8
    assert fb.describe()["tracker_held_moving"] == 8
    fb.step(at_start(1.3, reference))                         # held: the error is integrated
    assert fb.dw[1] == pytest.approx(0.5 * np.radians(32.0), rel=1e-6)
    slow = TrackerFeedback(Recording(), CTX, kind="hybrid", name="h", gain=0.5,
                           error="tracking", **FAST)
    slow.step(at_start(1.0, Turning(28.0, stop_t=5.0)))
    assert slow.dw[1] > 0.0 and slow.held_moving == 0         # task B's peak: integrated
