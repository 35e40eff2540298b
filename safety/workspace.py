"""Task-space limits: maximum bending per segment and the training dome.

Bending applies to every command (it is mechanical: past it the tendons or the joints are
overloaded); it is checked on the six kinematic motor targets of a cycle and clipped by
scaling each segment's bending back to the limit, the rest of the command unchanged. The
dome (the paper's training volume, φ60 × 45 mm, base on the X-Z plane of the task frame,
apex along +Y) is where task-space commands may send the tip: it rejects targets.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from controllers.kinematics import KINEMATIC_AXES, RobotGeometry, counts_matrix

__all__ = ["KINEMATIC_AXES", "BendingLimit", "Dome"]


@dataclass(frozen=True)
class Dome:
    radius_mm: float = 30.0       # paper: φ60 mm circular base
    height_mm: float = 45.0       # paper: 45 mm high
    base_y_mm: float = 0.0        # ASSUMED: the base on the task X-Z plane through home

    def radius_at(self, y: float) -> float:
        """The dome's radius at height ``y`` above its base (0 outside 0..H)."""
        return self.radius_mm * math.sqrt(max(0.0, 1 - (y / self.height_mm) ** 2))

    def contains(self, p: Sequence[float], tol_mm: float = 1e-9) -> bool:
        """Inside the half-ellipsoid x²+z² ≤ R²(1 − (y/H)²), 0 ≤ y ≤ H (y from the base)."""
        x, y, z = p[0], p[1] - self.base_y_mm, p[2]
        if not -tol_mm <= y <= self.height_mm + tol_mm:
            return False
        return math.hypot(x, z) <= self.radius_at(y) + tol_mm

    def clamp(self, p: Sequence[float]) -> np.ndarray:
        """``p`` moved into the dome along the axial, then the radial direction: identity
        inside, continuous across the boundary (teleoperation's wall)."""
        y = min(max(p[1] - self.base_y_mm, 0.0), self.height_mm)
        r, r_max = math.hypot(p[0], p[2]), self.radius_at(y)
        k = 1.0 if r <= r_max else r_max / r
        return np.array([p[0] * k, y + self.base_y_mm, p[2] * k])

    def why_outside(self, p: Sequence[float]) -> str | None:
        if self.contains(p):
            return None
        return (f"tip target ({p[0]:.1f}, {p[1]:.1f}, {p[2]:.1f}) mm is outside the training dome "
                f"φ{2 * self.radius_mm:.0f} × {self.height_mm:.0f} mm")


#: Floating-point slack on top of the counts' own (see ``BendingLimit.rounding_rad``).
FLOAT_RAD = 1e-9


class BendingLimit:
    """|θ| of each segment ≤ max, on motor counts (the map counts → bending is linear)."""

    def __init__(self, geom: RobotGeometry, counts_per_unit: Sequence[float],
                 max_bend_deg: float = 90.0) -> None:
        self._to_counts = counts_matrix(geom, counts_per_unit)
        self._to_joints = np.linalg.inv(self._to_counts)
        self.max_rad = math.radians(max_bend_deg)
        #: A bending this close past the limit is on it: the most that rounding every axis
        #: to whole counts can add (half a count each). Commands are whole counts, so a
        #: target scaled back onto the limit lands up to this far past it; counted as a
        #: violation it latched FAULT when a controller held a segment on the limit for 3
        #: cycles (task B, "segment 2 bending 90.0° exceeds 90°": 1.2e-6 rad past after
        #: rounding). Per segment (its two rows of the counts → joints map).
        half_counts = 0.5 * math.sqrt(len(counts_per_unit))
        self.rounding_rad = tuple(
            float(np.linalg.norm(self._to_joints[rows], 2)) * half_counts + FLOAT_RAD
            for rows in (slice(0, 2), slice(2, 4)))
        self._on_limit = tuple(self.max_rad + r for r in self.rounding_rad)

    def bends(self, counts6: Sequence[float]) -> tuple[float, float]:
        """Total bending (rad) of segment 1 and 2 at these counts."""
        q = self._to_joints @ np.asarray(counts6, dtype=float)
        return math.hypot(q[0], q[1]), math.hypot(q[2], q[3])

    def clip(self, counts6: Sequence[float], present: Sequence[float] | None = None
             ) -> tuple[list[float], str | None]:
        """The counts with each segment's bending scaled back to the limit, and which one.

        With ``present`` (the counts the robot is at), a segment already bent past the limit
        (enabled there, e.g. after a zero or an overshoot) may hold and come back, never bend
        further: else it could never be moved again. Scaled back to exactly where it is, so
        that a controller pressing on, clipped against its last output each step, stays put
        (an allowance above ``present`` would let it creep past the limit step by step)."""
        q = self._to_joints @ np.asarray(counts6, dtype=float)
        wanted = (math.hypot(q[0], q[1]), math.hypot(q[2], q[3]))
        on_limit = self._on_limit
        if wanted[0] <= on_limit[0] and wanted[1] <= on_limit[1]:   # the common case
            return list(counts6), None
        there = self.bends(present) if present is not None else (0.0, 0.0)
        violation = None
        for seg, (i, j) in enumerate(((0, 1), (2, 3)), start=1):
            bend, held = wanted[seg - 1], there[seg - 1]
            # on the limit within rounding, or no further than where it is already held
            if bend > max(on_limit[seg - 1], held + FLOAT_RAD):
                limit = max(self.max_rad, held)
                q[i] *= limit / bend
                q[j] *= limit / bend
                violation = (f"segment {seg} bending {math.degrees(bend):.1f}° exceeds "
                             f"{math.degrees(self.max_rad):.0f}°")
        if violation is None:
            return list(counts6), None
        return list(self._to_counts @ q), violation
