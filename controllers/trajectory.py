"""Desired tip trajectories (References): a timed move between poses, point lists, built-ins.

All are functions of monotonic time that clamp outside their span (the first pose before
the start, the last after the end), which is what a controller's look-back and look-ahead
need. Positions in mm (task frame), orientations as rotation matrices; the rotation between
two poses is interpolated along the geodesic (rotation vector of R_a^T R_b), never by Euler
angles. Time scaling is minimum-jerk, so every move starts and ends at rest.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from controllers.kinematics import FloatArray, so3_exp, so3_log

__all__ = ["min_jerk", "PoseMove", "Waypoints", "CountsPath", "builtin", "BUILTINS",
           "peak_speed_factor"]


def min_jerk(s: float) -> float:
    """10s³ − 15s⁴ + 6s⁵ on [0, 1], clamped: zero velocity and acceleration at both ends."""
    s = min(1.0, max(0.0, s))
    return s * s * s * (10.0 + s * (-15.0 + 6.0 * s))


#: max of d/ds min_jerk(s): a move of length D over T peaks at this factor times D/T.
peak_speed_factor = 1.875


def checked_path(times: Sequence[float], values: Sequence[Sequence[float]], width: int,
                 what: str) -> tuple[FloatArray, FloatArray]:
    """Times (n,) and values (n, width) of a point list, or ValueError naming ``what``."""
    ts = np.asarray(times, dtype=float)
    vs = np.asarray(values, dtype=float)
    if ts.ndim != 1 or len(ts) < 1 or vs.shape != (len(ts), width):
        raise ValueError(f"{what}: times (n,) and values (n, {width}) with n >= 1")
    if not (np.all(np.isfinite(ts)) and np.all(np.isfinite(vs))):
        raise ValueError(f"{what}: non-finite time or value")
    if ts[0] < 0.0 or np.any(np.diff(ts) <= 0.0):
        raise ValueError(f"{what}: times must start >= 0 and increase strictly")
    return ts, vs


def segment(times: FloatArray, tau: float, linear: bool = False) -> tuple[int, int, float]:
    """Where ``tau`` falls in a point list: points (i, j) and the eased fraction between them;
    clamped to the first/last point outside the list (then i == j, fraction 0)."""
    if tau <= times[0]:
        return 0, 0, 0.0
    if tau >= times[-1]:
        last = len(times) - 1
        return last, last, 0.0
    i = int(np.searchsorted(times, tau, side="right")) - 1
    frac = (tau - times[i]) / (times[i + 1] - times[i])
    return i, i + 1, frac if linear else min_jerk(frac)


@dataclass(frozen=True)
class PoseMove:
    """From (p0, R0) to (p1, R1), starting at ``t0`` and lasting ``duration`` seconds."""

    p0: FloatArray
    R0: FloatArray
    p1: FloatArray
    R1: FloatArray
    t0: float
    duration: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.duration) and self.duration > 0.0):
            raise ValueError(f"duration must be > 0, got {self.duration!r}")
        object.__setattr__(self, "_w", so3_log(np.asarray(self.R0).T @ np.asarray(self.R1)))

    @property
    def end_time(self) -> float:
        return self.t0 + self.duration

    def pose(self, t: float) -> tuple[FloatArray, FloatArray]:
        s = min_jerk((t - self.t0) / self.duration)
        p = self.p0 + s * (self.p1 - self.p0)
        return p, self.R0 @ so3_exp(s * self._w)  # type: ignore[attr-defined]


class Waypoints:
    """A point list: poses reached at given times (relative to ``t0``), min-jerk between them.

    Every waypoint is passed at rest; for a smooth path give many closely spaced points (the
    built-ins below do). Orientation is held at ``rotation`` throughout unless a per-point
    rotation list is given.
    """

    def __init__(self, t0: float, times: Sequence[float], positions: Sequence[Sequence[float]],
                 rotations: Sequence[FloatArray] | None = None,
                 interpolation: str = "min_jerk") -> None:
        ts, ps = checked_path(times, positions, 3, "waypoints")
        Rs = [np.eye(3)] * len(ts) if rotations is None else [np.asarray(R, float) for R in rotations]
        if len(Rs) != len(ts):
            raise ValueError("waypoints: one rotation per point")
        if interpolation not in ("min_jerk", "linear"):
            raise ValueError("waypoints: interpolation is 'min_jerk' or 'linear'")
        self.t0, self.times, self.positions, self.rotations = t0, ts, ps, Rs
        self._linear = interpolation == "linear"

    @property
    def end_time(self) -> float:
        return self.t0 + float(self.times[-1])

    def pose(self, t: float) -> tuple[FloatArray, FloatArray]:
        i, j, s = segment(self.times, t - self.t0, self._linear)
        p = self.positions[i] + s * (self.positions[j] - self.positions[i])
        Ra, Rb = self.rotations[i], self.rotations[j]
        return p, Ra @ so3_exp(s * so3_log(Ra.T @ Rb))


class CountsPath:
    """A motor-space reference (tools/acquire, homing): counts through waypoints, each
    reached at rest (minimum-jerk between them); no controller involved."""

    def __init__(self, t0: float, times: Sequence[float], counts: Sequence[Sequence[float]]
                 ) -> None:
        self.t0 = t0
        self._times, self._counts = checked_path(times, counts, 6, "counts path")
        self.end_time = t0 + float(self._times[-1])

    def counts(self, t: float) -> FloatArray:
        i, j, s = segment(self._times, t - self.t0)
        return self._counts[i] + s * (self._counts[j] - self._counts[i])


def _circle(n: int, radius: float, period_s: float, y: float) -> tuple[FloatArray, FloatArray]:
    a = np.linspace(0.0, 2.0 * math.pi, n)
    pts = np.stack([radius * np.sin(a), np.full(n, y), radius * (1.0 - np.cos(a))], axis=1)
    return np.linspace(0.0, period_s, n), pts


def _square(side: float, period_s: float, y: float) -> tuple[FloatArray, FloatArray]:
    h = side / 2.0
    corners = np.array([[0, y, 0], [h, y, 0], [h, y, side], [-h, y, side], [-h, y, 0], [0, y, 0]],
                       dtype=float)
    lengths = np.linalg.norm(np.diff(corners, axis=0), axis=1)
    times = np.concatenate([[0.0], np.cumsum(lengths)]) / lengths.sum() * period_s
    return times, corners


#: Built-in trajectories for ``track``: name -> (description, default size, default period).
BUILTINS = {
    "circle": ("a circle in the X-Z plane starting and ending at the present tip", 5.0, 10.0),
    "square": ("a square in the X-Z plane starting at the present tip (corners at rest)", 10.0, 16.0),
}


def builtin(name: str, start_p: FloatArray, start_R: FloatArray, t0: float, *,
            size_mm: float | None = None, period_s: float | None = None) -> Waypoints:
    """A built-in trajectory anchored at the present tip pose, orientation held."""
    if name not in BUILTINS:
        raise ValueError(f"unknown trajectory {name!r}; built-ins: {sorted(BUILTINS)}")
    _, size0, period0 = BUILTINS[name]
    size = size0 if size_mm is None else float(size_mm)
    period = period0 if period_s is None else float(period_s)
    if not (size > 0.0 and period > 0.0 and math.isfinite(size) and math.isfinite(period)):
        raise ValueError("size_mm and period_s must be > 0")
    if name == "circle":
        times, pts = _circle(max(16, int(period * 10)), size, period, 0.0)
        interp = "linear"                    # dense points: linear keeps the speed constant
    else:
        times, pts = _square(size, period, 0.0)
        interp = "min_jerk"
    pts = pts + np.asarray(start_p, dtype=float)
    return Waypoints(t0, times, pts, [np.asarray(start_R, dtype=float)] * len(times), interp)
