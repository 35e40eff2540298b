"""Task-space limits: the training dome and the bending per segment."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controllers.kinematics import JointLimits, RobotGeometry, joints_to_counts
from safety.workspace import BendingLimit, Dome

CPU = [22528.0] * 4 + [125.156, 22528.0]


def test_the_papers_test_paths_lie_inside_the_dome() -> None:
    dome = Dome()
    for p in [(0, 0, 0), (20, 15, 15), (-20, 15, -15), (-6, 8, 0), (0, 8, 6), (15, 6, 0),
              (0, 44.9, 0)]:
        assert dome.contains(p), p
    for p in [(0, -1, 0), (0, 46, 0), (31, 0, 0), (23, 30, 0)]:
        assert not dome.contains(p), p
        assert "outside the training dome" in dome.why_outside(p)


def test_bending_within_the_limit_is_untouched() -> None:
    geom = RobotGeometry()
    limit = BendingLimit(geom, CPU, max_bend_deg=90.0)
    q = [math.radians(40), math.radians(-30), 0.2, 0.1, 0.3, 5.0]
    counts = list(joints_to_counts(q, geom, CPU))
    out, violation = limit.clip(counts)
    assert violation is None and out == counts


def test_excess_bending_is_scaled_back_keeping_direction_and_other_axes() -> None:
    geom = RobotGeometry()
    limit = BendingLimit(geom, CPU, max_bend_deg=90.0)
    q = [math.radians(80), math.radians(80), 0.1, 0.0, 0.5, 7.0]     # |θ1| = 113°
    out, violation = limit.clip(list(joints_to_counts(q, geom, CPU)))
    assert violation.startswith("segment 1 bending 113.")
    inv = limit._to_joints
    q_out = inv @ out
    assert math.degrees(math.hypot(q_out[0], q_out[1])) == pytest.approx(90.0)
    assert q_out[0] == pytest.approx(q_out[1])                       # same direction
    assert q_out[2:] == pytest.approx(q[2:])                         # the rest unchanged


def test_a_segment_already_past_the_limit_may_hold_and_come_back_but_not_bend_further() -> None:
    geom = RobotGeometry()
    limit = BendingLimit(geom, CPU, max_bend_deg=90.0)

    def counts(deg1: float) -> list[float]:
        return list(joints_to_counts([math.radians(deg1), 0.0, 0.3, 0.0, 0.0, 5.0], geom, CPU))

    present = counts(95.0)
    for target in (95.0, 93.0, 40.0):                           # hold, come back
        out, violation = limit.clip(counts(target), present)
        assert violation is None and out == counts(target), target
    out, violation = limit.clip(counts(97.0), present)          # further: back to where it is
    assert violation.startswith("segment 1 bending 97.0° exceeds 90°")
    assert math.degrees(limit.bends(out)[0]) == pytest.approx(95.0)
    assert limit.clip(counts(95.0))[1] is not None              # without the present: the limit


def test_a_segment_held_at_the_limit_does_not_creep_past_it_when_asked_again_and_again() -> None:
    """A controller pressing past the limit, each step clipped against the last: the output
    stays where it started (it grew by 1e-9 rad per step before, so that a start on the limit
    crept past the cycle's own rounding tolerance within a step or two)."""
    geom = RobotGeometry()
    limit = BendingLimit(geom, CPU, max_bend_deg=90.0)

    def counts(rad1: float) -> list[float]:
        return list(joints_to_counts([rad1, 0.0, 0.3, 0.0, 0.0, 5.0], geom, CPU))

    start = counts(limit.max_rad + 5e-10)         # on the limit, within its rounding
    present = start
    for _ in range(1000):
        present, _ = limit.clip(counts(math.radians(95.0)), present)
    assert limit.bends(present)[0] <= limit.bends(start)[0] + 1e-12


def test_a_target_clipped_onto_the_limit_and_rounded_to_whole_counts_is_on_it() -> None:
    """The cycle sends whole counts: scaled back onto the limit and rounded, a target lands
    up to a count's worth past it (task B, 1.2e-6 rad), which was counted as a violation
    and latched FAULT after 3 cycles. Rounding is on the limit; a real excess is not."""
    geom = RobotGeometry()
    limit = BendingLimit(geom, CPU, max_bend_deg=90.0)
    rng = np.random.default_rng(1)
    worst = 0.0
    for _ in range(500):
        angle = rng.uniform(0.0, 2 * math.pi)
        bend = math.radians(rng.uniform(90.5, 99.0))
        q = [0.3 * math.cos(angle), 0.3 * math.sin(angle), bend * math.cos(angle),
             bend * math.sin(angle), rng.uniform(-20, 20), rng.uniform(0, 10)]
        clipped, violation = limit.clip(list(joints_to_counts(q, geom, CPU)), [0.0] * 6)
        assert violation is not None
        sent = [float(round(c)) for c in clipped]
        worst = max(worst, limit.bends(sent)[1] - limit.max_rad)
        assert limit.clip(sent, [0.0] * 6) == (sent, None)
    assert worst > 1e-9                              # rounding did land past it
    assert max(limit.rounding_rad) < math.radians(0.001)


def test_a_pose_projected_onto_the_limit_is_on_it_not_past_it() -> None:
    """Inverse kinematics projects a bending past the limit radially onto it; read back from
    counts, a third of such poses came out a few ulps past, and a Jacobian controller
    steering along the limit latched FAULT on them. A real excess is still one."""
    geom, joint_limits = RobotGeometry(), JointLimits()
    limit = BendingLimit(geom, CPU, max_bend_deg=joint_limits.theta_max_deg)
    rng = np.random.default_rng(0)
    for _ in range(500):
        q = 10.0 * rng.normal(size=6)
        q[4], q[5] = 0.1, 10.0
        counts = list(joints_to_counts(joint_limits.project(q), geom, CPU))
        assert limit.clip(counts, [0.0] * 6) == (counts, None)
    past = [math.radians(90.001), 0.0, 0.0, 0.0, 0.0, 5.0]
    assert limit.clip(list(joints_to_counts(past, geom, CPU)))[1] is not None
