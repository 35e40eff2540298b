"""The random motor-space excitation of tools/acquire: limits, dome, speed, determinism."""

from __future__ import annotations

import numpy as np

from controllers.base import ControlContext
from controllers.kinematics import counts_to_joints, fk
from controllers.trajectory import peak_speed_factor
from daemon.config import load_config
from safety.workspace import Dome
from tools.lib.excitation import Excitation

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
