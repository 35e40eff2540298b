"""Random motor-space trajectories for data acquisition (the paper's Monte-Carlo sampling).

Waypoints drawn either in a box of bending (per segment, any direction), rotation and
translation, or, a fraction ``task_fraction`` of them, as tip poses (a point in the dome,
or near one of ``focus_points``; the tool axis tilted ``min_tilt_deg``..``tilt_deg`` from +Y
in any direction, a little roll) solved by the nominal inverse kinematics, so the poses the
tasks and the operator use are covered densely, not only by chance; kept only when the
nominal model puts the tip — at the waypoint and along the straight motor-space segment to
it — inside the training dome (shrunk by a margin, since the real tip differs from the
model). Durations are random too, but never so short that an axis
would need more than ``speed_fraction`` of its velocity limit on the min-jerk segment.
Deterministic for a seed.

The space covers what the evaluation and the operator ask of a learned controller: the
straight home pose (translation from 0 mm, bending near 0: the bend magnitude is drawn with
density falling off less steeply towards 0 than uniform-in-the-disc, which leaves almost no
straight samples), bends up to 85° (the paper's task B tilts the tool 30° at 8 mm, which
takes ~86° of distal bend on the nominal model, near the 90° bending limit), and rests at a
waypoint (holds, as in task B) as well as motion.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from controllers.base import ControlContext
from controllers.kinematics import (FloatArray, counts_to_joints, fk, ik, joints_to_counts,
                                    so3_exp)
from controllers.trajectory import peak_speed_factor
from safety.workspace import Dome


@dataclass(frozen=True)
class ExcitationSpace:
    max_bend_deg: float = 85.0           # per segment (the bending limit faults at 90°)
    bend_exponent: float = 0.75          # bend = max · U^e: 0.5 uniform in the disc, 1 in magnitude
    rotation_deg: float = 60.0           # +- about the instrument axis
    translation_mm: tuple[float, float] = (0.0, 28.0)
    segment_s: tuple[float, float] = (1.0, 3.0)
    rest_probability: float = 0.2        # after a waypoint, hold it for ...
    rest_s: tuple[float, float] = (0.5, 2.0)   # ... this long
    task_fraction: float = 0.5           # waypoints drawn as tip poses (the rest in joints)
    tilt_deg: float = 35.0               # tool axis from +Y, for those (task B tilts 30°)
    min_tilt_deg: float = 0.0            # ... and at least this (uniform on the band)
    focus_points: tuple[tuple[float, float, float], ...] = ()   # tip points (mm) those are
    focus_radius_mm: float = 1.5         # drawn within this of, instead of anywhere in the dome
    roll_deg: float = 20.0               # +- about the tool axis, for those
    dome_margin_mm: float = 2.0
    speed_fraction: float = 0.6
    max_tries: int = 1000

    def __post_init__(self) -> None:
        """Refuse a space no waypoint can come from, before any motion."""
        if not 0.0 < self.max_bend_deg < 90.0:
            raise ValueError("max_bend_deg must be in (0, 90): the bending limit (90° by "
                             "default) faults past it")
        if not 0.0 <= self.min_tilt_deg <= self.tilt_deg < 90.0:
            raise ValueError("need 0 <= min_tilt_deg <= tilt_deg < 90")
        if not 0.0 <= self.task_fraction <= 1.0:
            raise ValueError("task_fraction must be in [0, 1]")
        if self.focus_points and not self.task_fraction > 0.0:
            raise ValueError("focus_points need task_fraction > 0 (only pose waypoints use them)")
        if not self.focus_radius_mm > 0.0:
            raise ValueError("focus_radius_mm must be > 0")
        if any(len(p) != 3 or not all(math.isfinite(v) for v in p) for p in self.focus_points):
            raise ValueError("each focus point is three finite coordinates (mm)")


class Excitation:
    def __init__(self, ctx: ControlContext, dome: Dome, seed: int,
                 space: ExcitationSpace | None = None) -> None:
        self.ctx, self.space = ctx, space or ExcitationSpace()
        # The margin keeps the model's tip off the sides and the top; the base stays (the
        # straight home pose, where every session starts, lies on it).
        self.inner = Dome(dome.radius_mm - self.space.dome_margin_mm,
                          dome.height_mm - self.space.dome_margin_mm, dome.base_y_mm)
        self.rng = np.random.default_rng(seed)

    def _random_joints(self) -> FloatArray | None:
        if self.rng.uniform() < self.space.task_fraction:
            return self._random_pose_joints()
        sp, rng = self.space, self.rng
        q = np.zeros(6)
        for i in (0, 2):
            bend = math.radians(sp.max_bend_deg) * rng.uniform() ** sp.bend_exponent
            direction = rng.uniform(0.0, 2.0 * math.pi)
            q[i], q[i + 1] = bend * math.cos(direction), bend * math.sin(direction)
        q[4] = math.radians(rng.uniform(-sp.rotation_deg, sp.rotation_deg))
        q[5] = rng.uniform(*sp.translation_mm)
        return q

    def _random_pose_joints(self) -> FloatArray | None:
        """Joints of a random tip pose, or None where the nominal model cannot reach it."""
        sp, rng = self.space, self.rng
        p = self._random_tip_point()
        if p is None:
            return None
        direction = rng.uniform(0.0, 2.0 * math.pi)
        lo, hi = math.radians(sp.min_tilt_deg), math.radians(sp.tilt_deg)
        tilt = math.sqrt(lo * lo + (hi * hi - lo * lo) * rng.uniform())   # ~uniform on the band
        roll = math.radians(rng.uniform(-sp.roll_deg, sp.roll_deg))
        R = (so3_exp(tilt * np.array([math.cos(direction), 0.0, math.sin(direction)]))
             @ so3_exp((0.0, roll, 0.0)))
        q, info = ik(p, R, np.zeros(6), self.ctx.geometry, limits=self.ctx.joint_limits)
        bend_ok = all(math.hypot(q[i], q[i + 1]) <= math.radians(sp.max_bend_deg) for i in (0, 2))
        return q if info.converged and bend_ok else None

    def _random_tip_point(self) -> FloatArray | None:
        """Uniform in the inner dome, or in the ball around a random focus point (None when
        that draw fell outside the dome: the caller draws again)."""
        sp, rng, inner = self.space, self.rng, self.inner
        if sp.focus_points:
            centre = np.asarray(sp.focus_points[int(rng.integers(len(sp.focus_points)))])
            while True:
                offset = rng.uniform(-1.0, 1.0, 3)
                if offset @ offset <= 1.0:
                    break
            p = centre + sp.focus_radius_mm * offset
            return p if inner.contains(p) else None
        while True:
            p = rng.uniform((-inner.radius_mm, inner.base_y_mm, -inner.radius_mm),
                            (inner.radius_mm, inner.base_y_mm + inner.height_mm, inner.radius_mm))
            if inner.contains(p):
                return p

    def _tip_inside(self, counts: FloatArray) -> bool:
        ctx = self.ctx
        p, _ = fk(counts_to_joints(counts, ctx.geometry, ctx.counts_per_unit), ctx.geometry)
        return self.inner.contains(p)

    def next_waypoint(self, start: FloatArray) -> tuple[FloatArray, float]:
        """(counts, seconds to reach them from ``start``)."""
        ctx, sp = self.ctx, self.space
        for _ in range(sp.max_tries):
            q = self._random_joints()
            if q is None:
                continue
            counts = joints_to_counts(q, ctx.geometry, ctx.counts_per_unit)
            if np.any(counts < ctx.min_counts) or np.any(counts > ctx.max_counts):
                continue
            if not all(self._tip_inside(start + s * (counts - start)) for s in (0.25, 0.5, 0.75, 1.0)):
                continue
            need = float(np.max(peak_speed_factor * np.abs(counts - start)
                                / (sp.speed_fraction * ctx.max_counts_per_s)))
            return counts, max(need, float(self.rng.uniform(*sp.segment_s)))
        raise RuntimeError("no waypoint inside the dome found: the excitation space is too large")

    def chunk(self, start: FloatArray, seconds: float) -> tuple[FloatArray, FloatArray]:
        """Waypoints (n, 6) and their times from now (n,), covering at least ``seconds``."""
        points, times, t, here = [], [], 0.0, np.asarray(start, dtype=float)
        while t < seconds:
            here, dt = self.next_waypoint(here)
            t += dt
            points.append(here)
            times.append(t)
            if self.rng.uniform() < self.space.rest_probability:
                t += float(self.rng.uniform(*self.space.rest_s))
                points.append(here)
                times.append(t)
        return np.array(points), np.array(times)
