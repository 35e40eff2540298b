"""Teleop mapping: clutch/indexing, scale, relative orientation, step clamps, the boundary."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controllers.kinematics import matrix_to_quaternion, so3_exp, so3_log
from controllers.teleop import DEVICE_TO_TASK, TeleopMapping, TeleopSettings
from safety.workspace import Dome

Q0 = np.array([1.0, 0.0, 0.0, 0.0])
START = np.array([0.0, 10.0, 0.0])


def _mapping(**kw) -> TeleopMapping:
    return TeleopMapping(TeleopSettings(**kw), Dome(30.0, 45.0), START, np.eye(3), gripper=0.0)


def _run(m: TeleopMapping, p, q=Q0, steps=2000, t0=0.0, dt=0.01, **flags):
    cmd = None
    for k in range(steps):
        cmd = m.step(t0 + k * dt, np.asarray(p, float), q, flags.get("gripper", 0.0),
                     flags.get("present", True), flags.get("clutch", False))
    return cmd


def test_the_tip_follows_the_master_scaled_through_the_device_frame() -> None:
    m = _mapping(scale=0.3)
    _run(m, [0.0, 0.0, 0.0], steps=1)                       # engage: anchors here
    cmd = _run(m, [-20.0, 0.0, 10.0], t0=0.01)             # push away 20 mm, up 10 mm
    assert cmd.engaged
    np.testing.assert_allclose(cmd.position, START + 0.3 * (DEVICE_TO_TASK @ [-20, 0, 10]),
                               atol=1e-9)
    assert cmd.position[1] == pytest.approx(16.0) and cmd.position[2] == pytest.approx(3.0)


def test_clutch_freezes_the_tip_and_reanchors_on_release() -> None:
    m = _mapping(scale=0.5)
    _run(m, [0.0, 0.0, 0.0], steps=1)
    held = _run(m, [0.0, 0.0, 8.0], t0=0.01).position         # tip up 4 mm
    frozen = _run(m, [0.0, 0.0, -30.0], t0=30.0, clutch=True)  # hand re-centred while clutched
    assert not frozen.engaged and np.allclose(frozen.position, held)
    _run(m, [0.0, 0.0, -30.0], steps=1, t0=60.0)               # release: new anchor
    after = _run(m, [0.0, 0.0, -26.0], t0=60.01)
    np.testing.assert_allclose(after.position, held + [0, 0, 2.0], atol=1e-9)


def test_leaving_the_master_disengages_like_a_clutch() -> None:
    m = _mapping()
    _run(m, [0.0, 0.0, 0.0], steps=1)
    assert not _run(m, [0.0, 0.0, 50.0], steps=5, present=False).engaged
    assert np.allclose(m.position, START)


def test_the_scale_changes_only_while_not_engaged() -> None:
    m = _mapping(scale=0.3)
    _run(m, [0.0, 0.0, 0.0], steps=1)
    with pytest.raises(ValueError, match="clutched"):
        m.set_scale(0.5)
    _run(m, [0.0, 0.0, 0.0], steps=1, clutch=True)
    m.set_scale(0.5)
    with pytest.raises(ValueError, match="one of"):
        m.set_scale(0.4)
    assert m.scale == 0.5


def test_orientation_is_relative_and_unscaled() -> None:
    m = _mapping()
    R_hand0 = so3_exp([0.3, 0.0, 0.0])                       # the hand starts tilted
    _run(m, [0, 0, 0], q=matrix_to_quaternion(R_hand0), steps=1)
    turn = so3_exp([0.0, 0.0, math.radians(20)])             # then turns 20 deg about device z
    cmd = _run(m, [0, 0, 0], q=matrix_to_quaternion(turn @ R_hand0), t0=0.01)
    expected = DEVICE_TO_TASK @ turn @ DEVICE_TO_TASK.T       # the same turn, in task axes
    assert np.linalg.norm(so3_log(cmd.rotation @ expected.T)) < 1e-6


def test_a_jump_of_the_hand_is_followed_at_the_step_limit() -> None:
    m = _mapping(scale=0.5, max_step_mm=0.1)
    _run(m, [0, 0, 0], steps=1)
    cmd = _run(m, [0, 0, 20.0], steps=1, t0=0.01)             # 10 mm wanted at once
    assert cmd.position[2] == pytest.approx(0.1)
    cmd = _run(m, [0, 0, 20.0], steps=99, t0=0.02)
    assert cmd.position[2] == pytest.approx(10.0)


def test_the_dome_bounds_the_tip_and_pushes_the_hand_back() -> None:
    m = _mapping(scale=0.5, max_force_n=3.0, wall_stiffness_n_per_mm=0.4)
    _run(m, [0, 0, 0], steps=1)
    cmd = _run(m, [0, -70.0, 0], t0=0.01)                      # task x = -35 mm: beyond φ60
    assert Dome(30.0, 45.0).contains(cmd.position, tol_mm=1e-6) and cmd.at_boundary
    beyond = -70.0 * 0.5 - cmd.position[0]                    # task mm past the wall (< 0)
    assert cmd.force[1] > 0                                   # pushes the hand back (+device y)
    assert cmd.force[1] == pytest.approx(min(3.0, 0.4 * abs(beyond) / 0.5), rel=1e-6)
    far = _run(m, [0, -200.0, 0], t0=100.0, steps=10)
    assert np.linalg.norm(far.force) == pytest.approx(3.0)    # clamped


def test_the_forceps_catch_up_at_their_rate_after_a_clutch() -> None:
    m = _mapping(forceps_rate=2.0)
    _run(m, [0, 0, 0], steps=1)
    cmd = _run(m, [0, 0, 0], steps=10, t0=0.01, gripper=1.0)   # 0.1 s → at most 0.2
    assert cmd.gripper == pytest.approx(0.2, abs=0.021)
    assert _run(m, [0, 0, 0], steps=100, t0=1.0, gripper=1.0).gripper == pytest.approx(1.0)


def test_invalid_samples_hold_with_zero_force() -> None:
    m = _mapping()
    _run(m, [0, 0, 0], steps=1)
    _run(m, [0, 0, 10.0], t0=0.01)
    cmd = m.hold()
    assert not cmd.engaged and not np.any(cmd.force)


def test_the_dome_clamp_is_identity_inside() -> None:
    dome = Dome(30.0, 45.0)
    p = np.array([5.0, 10.0, -3.0])
    assert np.allclose(dome.clamp(p), p)
    assert dome.clamp(np.array([0.0, -5.0, 0.0]))[1] == 0.0


@pytest.mark.parametrize("kw", [{"scale": 0.4}, {"max_step_mm": 0}, {"max_force_n": -1},
                                {"device_to_task": np.diag([1.0, 1.0, -1.0])}])
def test_bad_settings_are_refused(kw) -> None:
    with pytest.raises(ValueError):
        TeleopSettings(**kw)
