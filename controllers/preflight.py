"""Checks a task-space motion before any axis moves: dome, reachability, speed.

The reference is sampled densely and solved by inverse kinematics on the nominal model,
warm-started along the path: a target outside the training dome, one the model cannot reach
within the joint limits, or a path that would need an axis faster than its velocity limit is
refused with the limit named, and nothing moves. A path that starts outside the dome (the tip
was jogged out) may come back in; once in, it must stay in. (The learned controllers were trained
inside the dome only; outside it they extrapolate.)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from controllers.base import ControlContext, Reference
from controllers.kinematics import FloatArray, KINEMATIC_AXES, counts_to_joints, ik, joints_to_counts
from safety.workspace import Dome

SAMPLE_S = 0.05
SPEED_MARGIN = 0.9             # leave the trajectory generator 10 % of every velocity limit
REACH_TOL_MM = 0.1
REACH_TOL_DEG = 0.2


class PreflightError(ValueError):
    """The motion would violate a limit; the message names it."""


@dataclass(frozen=True)
class Preflight:
    samples: int
    peak_speed_fraction: float        # highest axis speed / its limit along the path


def check_reference(ref: Reference, t_start: float, start_counts: FloatArray,
                    ctx: ControlContext, dome: Dome) -> Preflight:
    """Sample ``ref`` from ``t_start`` to its end; PreflightError on the first violation."""
    n = max(2, int(math.ceil((ref.end_time - t_start) / SAMPLE_S)) + 1)
    times = np.linspace(t_start, max(ref.end_time, t_start + SAMPLE_S), n)
    dt = float(times[1] - times[0])
    q = counts_to_joints(start_counts, ctx.geometry, ctx.counts_per_unit)
    prev: FloatArray | None = None      # speed is checked along the path, not from the start
    peak = 0.0                          # command (a feedback offset may separate the two)
    entered = False                     # a path may start outside the dome to come back in
    for t in times:
        p, R = ref.pose(float(t))
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(R))):
            raise PreflightError("the trajectory has a non-finite pose")
        outside = dome.why_outside(p)
        if outside is None:
            entered = True
        elif entered or t == times[-1]:
            raise PreflightError(f"dome limit: {outside}")
        q, info = ik(p, R, q, ctx.geometry, limits=ctx.joint_limits,
                     rot_scale_mm=ctx.rot_scale_mm, max_iter=60, tol_pos_mm=1e-3, tol_rot_rad=1e-4)
        if info.pos_err_mm > REACH_TOL_MM or math.degrees(info.rot_err_rad) > REACH_TOL_DEG:
            raise PreflightError(
                f"reach limit: pose ({p[0]:.1f}, {p[1]:.1f}, {p[2]:.1f}) mm is not reachable within "
                f"the joint limits (closest {info.pos_err_mm:.2f} mm / "
                f"{math.degrees(info.rot_err_rad):.2f}° away)")
        counts = joints_to_counts(q, ctx.geometry, ctx.counts_per_unit)
        for i, name in enumerate(KINEMATIC_AXES):
            if not ctx.min_counts[i] <= counts[i] <= ctx.max_counts[i]:
                raise PreflightError(f"soft limit: {name} would need {counts[i]:.0f} counts, "
                                     f"outside [{ctx.min_counts[i]:.0f}, {ctx.max_counts[i]:.0f}]")
        if prev is not None:
            peak = max(peak, float(np.max(np.abs(counts - prev) / dt / ctx.max_counts_per_s)))
        prev = counts
    if peak > SPEED_MARGIN:
        duration = ref.end_time - t_start
        raise PreflightError(f"velocity limit: the path needs {peak:.0%} of an axis's velocity "
                             f"limit; allow at least {duration * peak / SPEED_MARGIN:.1f} s")
    return Preflight(samples=n, peak_speed_fraction=peak)
