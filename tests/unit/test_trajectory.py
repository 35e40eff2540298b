"""References: minimum-jerk moves, point lists, built-ins (clamping, geodesic rotation)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controllers.kinematics import so3_exp, so3_log
from controllers.trajectory import PoseMove, Waypoints, builtin, min_jerk, peak_speed_factor


def test_min_jerk_starts_and_ends_at_rest_and_peaks_at_its_factor() -> None:
    assert min_jerk(0.0) == 0.0 and min_jerk(1.0) == 1.0
    assert min_jerk(-1.0) == 0.0 and min_jerk(2.0) == 1.0
    h = 1e-6
    assert (min_jerk(h) - min_jerk(0.0)) / h < 1e-9
    assert (min_jerk(0.5 + h) - min_jerk(0.5 - h)) / (2 * h) == pytest.approx(peak_speed_factor)


def test_pose_move_clamps_outside_its_span_and_follows_the_geodesic() -> None:
    R1 = so3_exp([0.0, 0.0, 0.6])
    m = PoseMove(np.zeros(3), np.eye(3), np.array([3.0, 4.0, 0.0]), R1, t0=10.0, duration=2.0)
    assert m.end_time == 12.0
    p, R = m.pose(0.0)
    assert np.allclose(p, 0) and np.allclose(R, np.eye(3))
    p, R = m.pose(100.0)
    assert np.allclose(p, [3, 4, 0]) and np.allclose(R, R1)
    _, R = m.pose(11.0)                                   # halfway in time = halfway by symmetry
    assert np.allclose(so3_log(R), [0.0, 0.0, 0.3])


def test_pose_move_rejects_a_zero_duration() -> None:
    with pytest.raises(ValueError, match="duration"):
        PoseMove(np.zeros(3), np.eye(3), np.ones(3), np.eye(3), 0.0, 0.0)


def test_waypoints_pass_every_point_at_its_time() -> None:
    w = Waypoints(5.0, [0.0, 1.0, 3.0], [[0, 0, 0], [1, 0, 0], [1, 2, 0]])
    for t, want in ((5.0, [0, 0, 0]), (6.0, [1, 0, 0]), (8.0, [1, 2, 0]), (99.0, [1, 2, 0])):
        assert np.allclose(w.pose(t)[0], want)
    assert w.end_time == 8.0


@pytest.mark.parametrize("bad", [
    dict(times=[0.0, 0.0], positions=[[0, 0, 0], [1, 0, 0]]),
    dict(times=[-1.0], positions=[[0, 0, 0]]),
    dict(times=[0.0, 1.0], positions=[[0, 0, 0]]),
    dict(times=[0.0, math.nan], positions=[[0, 0, 0], [1, 0, 0]]),
])
def test_waypoints_reject_bad_input(bad) -> None:
    with pytest.raises(ValueError):
        Waypoints(0.0, **bad)


def test_builtin_circle_starts_and_ends_at_the_present_tip() -> None:
    start = np.array([1.0, 10.0, -2.0])
    c = builtin("circle", start, np.eye(3), t0=0.0, size_mm=4.0, period_s=8.0)
    assert np.allclose(c.pose(0.0)[0], start) and np.allclose(c.pose(8.0)[0], start, atol=1e-9)
    radius = [np.linalg.norm(c.pose(t)[0] - (start + [0, 0, 4.0])) for t in np.linspace(0, 8, 33)]
    assert np.allclose(radius, 4.0, atol=0.1)
    with pytest.raises(ValueError, match="unknown trajectory"):
        builtin("spiral", start, np.eye(3), 0.0)
