"""The random motor-space excitation of tools/acquire: limits, dome, speed, determinism."""

from __future__ import annotations

import numpy as np
import pytest

from controllers.base import ControlContext
from controllers.kinematics import counts_to_joints, fk
from controllers.trajectory import peak_speed_factor
from daemon.config import load_config
from safety.workspace import Dome
from tools.lib.excitation import Excitation, ExcitationSpace

CTX = ControlContext.from_config(load_config("config/sim.toml"))


def test_waypoints_stay_in_the_limits_and_the_dome_and_are_slow_enough() -> None:
    exc = Excitation(CTX, Dome(), seed=3)
    points, times = exc.chunk(np.zeros(6), 60.0)
    assert times[-1] >= 60.0 and np.all(np.diff(times) > 0)
    assert np.all(points >= CTX.min_counts) and np.all(points <= CTX.max_counts)
    prev, t_prev = np.zeros(6), 0.0
    for u, t in zip(points, times):
        p, _ = fk(counts_to_joints(u, CTX.geometry, CTX.counts_per_unit), CTX.geometry)
        assert exc.inner.contains(p)
        speed = peak_speed_factor * np.abs(u - prev) / (t - t_prev)
        assert np.all(speed <= exc.space.speed_fraction * CTX.max_counts_per_s * (1 + 1e-9))
        prev, t_prev = u, t


def test_the_same_seed_gives_the_same_waypoints() -> None:
    a = Excitation(CTX, Dome(), seed=5).chunk(np.zeros(6), 20.0)
    b = Excitation(CTX, Dome(), seed=5).chunk(np.zeros(6), 20.0)
    c = Excitation(CTX, Dome(), seed=6).chunk(np.zeros(6), 20.0)
    assert np.array_equal(a[0], b[0]) and not np.array_equal(a[0][:1], c[0][:1])


def _tool_tilts_deg(points: np.ndarray) -> np.ndarray:
    """Angle of each waypoint's nominal tool axis (R[:, 1]) from +Y."""
    axes = np.array([fk(counts_to_joints(u, CTX.geometry, CTX.counts_per_unit),
                        CTX.geometry)[1][:, 1] for u in points])
    return np.degrees(np.arccos(np.clip(axes[:, 1], -1.0, 1.0)))


def test_pose_waypoints_keep_the_tool_within_the_tilt_and_joint_ones_go_beyond() -> None:
    poses = Excitation(CTX, Dome(), seed=4, space=ExcitationSpace(task_fraction=1.0))
    joints = Excitation(CTX, Dome(), seed=4, space=ExcitationSpace(task_fraction=0.0))
    tilt = poses.space.tilt_deg
    assert np.all(_tool_tilts_deg(poses.chunk(np.zeros(6), 60.0)[0]) <= tilt + 1e-6)
    assert np.any(_tool_tilts_deg(joints.chunk(np.zeros(6), 120.0)[0]) > tilt + 10.0)


def test_some_waypoints_are_rests_and_some_lie_near_the_straight_home_pose() -> None:
    exc = Excitation(CTX, Dome(), seed=2)
    points, times = exc.chunk(np.zeros(6), 600.0)
    repeats = np.all(points[1:] == points[:-1], axis=1)
    assert repeats.any() and np.all(np.diff(times)[repeats] >= exc.space.rest_s[0])
    heights = [fk(counts_to_joints(u, CTX.geometry, CTX.counts_per_unit), CTX.geometry)[0][1]
               for u in points]
    assert min(heights) < exc.space.dome_margin_mm       # the dome's base band is covered


def test_focused_pose_waypoints_lie_near_the_focus_points_within_the_tilt_band() -> None:
    points = ((-6.0, 8.0, 0.0), (6.0, 8.0, 0.0))
    space = ExcitationSpace(task_fraction=1.0, focus_points=points, focus_radius_mm=1.5,
                            min_tilt_deg=20.0, tilt_deg=35.0, max_bend_deg=88.0)
    waypoints = Excitation(CTX, Dome(), seed=7, space=space).chunk(np.zeros(6), 120.0)[0]
    moved = waypoints[~np.all(waypoints == 0.0, axis=1)]
    tips = np.array([fk(counts_to_joints(u, CTX.geometry, CTX.counts_per_unit), CTX.geometry)[0]
                     for u in moved])
    nearest = np.min(np.linalg.norm(tips[:, None, :] - np.array(points)[None], axis=2), axis=1)
    assert len(moved) > 20 and np.all(nearest <= 1.5 + 0.05)     # the IK's tolerance
    tilts = _tool_tilts_deg(moved)
    assert np.all((tilts >= 20.0 - 0.5) & (tilts <= 35.0 + 0.5))
    assert np.any(nearest > 1.0) and np.ptp(tilts) > 10.0         # spread, not one pose


@pytest.mark.parametrize("bad, says", [
    ({"max_bend_deg": 90.0}, "max_bend_deg"),
    ({"min_tilt_deg": 36.0}, "min_tilt_deg"),
    ({"task_fraction": 1.5}, "task_fraction"),
    ({"task_fraction": 0.0, "focus_points": ((0.0, 8.0, 0.0),)}, "focus_points need"),
    ({"focus_radius_mm": 0.0}, "focus_radius_mm"),
    ({"focus_points": ((0.0, float("nan"), 0.0),)}, "three finite"),
])
def test_a_space_no_waypoint_can_come_from_is_refused(bad: dict, says: str) -> None:
    with pytest.raises(ValueError, match=says):
        ExcitationSpace(**bad)
