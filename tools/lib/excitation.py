"""Random motor-space trajectories for data acquisition (the paper's Monte-Carlo sampling).

Waypoints drawn uniformly in a box of bending (per segment, any direction), rotation and
translation, kept only when the nominal model puts the tip — at the waypoint and along the
straight motor-space segment to it — inside the training dome (shrunk by a margin, since the
real tip differs from the model). Durations are random too, but never so short that an axis
would need more than ``speed_fraction`` of its velocity limit on the min-jerk segment.
Deterministic for a seed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from controllers.base import ControlContext
from controllers.kinematics import FloatArray, counts_to_joints, fk, joints_to_counts
from controllers.trajectory import peak_speed_factor
from safety.workspace import Dome


@dataclass(frozen=True)
class ExcitationSpace:
    max_bend_deg: float = 60.0           # per segment
    rotation_deg: float = 60.0           # +- about the instrument axis
    translation_mm: tuple[float, float] = (4.0, 28.0)
    segment_s: tuple[float, float] = (1.0, 3.0)
    dome_margin_mm: float = 2.0
    speed_fraction: float = 0.6
    max_tries: int = 1000


class Excitation:
    def __init__(self, ctx: ControlContext, dome: Dome, seed: int,
                 space: ExcitationSpace | None = None) -> None:
        self.ctx, self.space = ctx, space or ExcitationSpace()
        self.inner = Dome(dome.radius_mm - self.space.dome_margin_mm,
                          dome.height_mm - 2 * self.space.dome_margin_mm,
                          dome.base_y_mm + self.space.dome_margin_mm)
        self.rng = np.random.default_rng(seed)

    def _random_joints(self) -> FloatArray:
        sp, rng = self.space, self.rng
        q = np.zeros(6)
        for i in (0, 2):
            bend = math.radians(sp.max_bend_deg) * math.sqrt(rng.uniform())   # uniform in the disc
            direction = rng.uniform(0.0, 2.0 * math.pi)
            q[i], q[i + 1] = bend * math.cos(direction), bend * math.sin(direction)
        q[4] = math.radians(rng.uniform(-sp.rotation_deg, sp.rotation_deg))
        q[5] = rng.uniform(*sp.translation_mm)
        return q

    def _tip_inside(self, counts: FloatArray) -> bool:
        ctx = self.ctx
        p, _ = fk(counts_to_joints(counts, ctx.geometry, ctx.counts_per_unit), ctx.geometry)
        return self.inner.contains(p)

    def next_waypoint(self, start: FloatArray) -> tuple[FloatArray, float]:
        """(counts, seconds to reach them from ``start``)."""
        ctx, sp = self.ctx, self.space
        for _ in range(sp.max_tries):
            counts = joints_to_counts(self._random_joints(), ctx.geometry, ctx.counts_per_unit)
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
        return np.array(points), np.array(times)
