"""Preflight of task-space motions: dome, reach, soft limits and speed, all before moving."""

from __future__ import annotations

import numpy as np
import pytest

from controllers.base import ControlContext
from controllers.preflight import PreflightError, check_reference
from controllers.trajectory import PoseMove
from daemon.config import load_config
from safety.workspace import Dome

CTX = ControlContext.from_config(load_config("config/sim.toml"))


def _move(target, duration=3.0) -> PoseMove:
    return PoseMove(np.zeros(3), np.eye(3), np.asarray(target, float), np.eye(3), 0.0, duration)


def test_a_reachable_slow_move_passes_and_reports_its_speed() -> None:
    pre = check_reference(_move([3.0, 10.0, 2.0]), 0.0, np.zeros(6), CTX, Dome())
    assert 0.0 < pre.peak_speed_fraction < 0.9 and pre.samples > 50


def test_outside_the_dome_is_refused_naming_the_dome() -> None:
    with pytest.raises(PreflightError, match="dome limit"):
        check_reference(_move([0.0, -5.0, 0.0]), 0.0, np.zeros(6), CTX, Dome())


def test_too_fast_is_refused_with_the_time_it_needs() -> None:
    with pytest.raises(PreflightError, match=r"velocity limit.*allow at least"):
        check_reference(_move([3.0, 10.0, 2.0], duration=0.5), 0.0, np.zeros(6), CTX, Dome())


def test_an_unreachable_orientation_is_refused_as_reach() -> None:
    flipped = np.diag([1.0, -1.0, -1.0])       # tool pointing backwards
    ref = PoseMove(np.zeros(3), np.eye(3), np.array([0.0, 10.0, 0.0]), flipped, 0.0, 20.0)
    with pytest.raises(PreflightError, match="reach limit"):
        check_reference(ref, 0.0, np.zeros(6), CTX, Dome(radius_mm=300, height_mm=300))


def test_a_path_may_start_outside_the_dome_to_come_back_in() -> None:
    ref = PoseMove(np.array([0.0, -1.0, 0.0]), np.eye(3), np.array([0.0, 5.0, 0.0]), np.eye(3),
                   0.0, 3.0)
    start = np.array([0, 0, 0, 0, 0, -22528.0])            # translation -1 mm
    assert check_reference(ref, 0.0, start, CTX, Dome()).samples > 10
