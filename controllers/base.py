"""The controller interface: what the daemon's controller runner gives a controller and wants back.

A controller maps the desired tip pose (from a :class:`Reference`) and the robot's state to six
kinematic motor targets in encoder counts (order ``KINEMATIC_AXES``). It runs at its own
period; the runner interpolates its targets to the 250 Hz cycle, and every target still
passes the safety limits in the cycle. Controllers are plain objects, no threads, no I/O,
so each can be tested and benchmarked alone.

Timing convention: a step at time ``t`` returns the counts to be reached at ``t + period_s``,
so a controller aims at ``reference.pose(t + period_s)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, Sequence

import numpy as np

from controllers.kinematics import (KINEMATIC_AXES, FloatArray, JointLimits, RobotGeometry,
                                   counts_matrix)

__all__ = ["KINEMATIC_AXES", "ControlContext", "ControlInput", "Controller", "ControllerError",
           "Reference", "HoldReference"]


class ControllerError(Exception):
    """A controller cannot produce a usable output (or cannot be built); nothing was sent."""


class Reference(Protocol):
    """A desired tip trajectory in the task frame (mm, rotation matrix)."""

    def pose(self, t: float) -> tuple[FloatArray, FloatArray]:
        """Desired (position[3], R[3x3]) at monotonic time ``t``; held after the end."""
        ...

    @property
    def end_time(self) -> float:
        """Monotonic time from which the pose no longer changes."""
        ...


@dataclass(frozen=True)
class HoldReference:
    """Stay at one pose (used to hold after a move and to probe controllers)."""

    position: FloatArray
    rotation: FloatArray
    end_time: float = 0.0

    def pose(self, t: float) -> tuple[FloatArray, FloatArray]:
        return self.position, self.rotation


@dataclass(frozen=True)
class ControlContext:
    """What every controller knows about the robot, fixed for the daemon's lifetime.

    ``min_counts``/``max_counts`` are the soft limits of the six kinematic axes;
    ``max_step_counts`` the largest change per second the axes allow (their velocity
    limits), so a controller can keep its steps feasible rather than have them clipped.
    """

    geometry: RobotGeometry
    counts_per_unit: FloatArray          # (6,) counts/mm (sliders, translation), counts/deg (rotation)
    min_counts: FloatArray               # (6,)
    max_counts: FloatArray               # (6,)
    max_counts_per_s: FloatArray         # (6,) velocity limits in counts/s
    rot_scale_mm: float = 20.0           # 1 rad of orientation error weighs like this many mm
    joint_limits: JointLimits = field(default_factory=JointLimits)   # for inverse kinematics

    def __post_init__(self) -> None:
        for name in ("counts_per_unit", "min_counts", "max_counts", "max_counts_per_s"):
            v = np.asarray(getattr(self, name), dtype=float)
            if v.shape != (6,) or not np.all(np.isfinite(v)):
                raise ValueError(f"ControlContext.{name} must be 6 finite numbers")
            object.__setattr__(self, name, v)
        if np.any(self.min_counts >= self.max_counts) or np.any(self.max_counts_per_s <= 0):
            raise ValueError("ControlContext: need min < max and positive velocity limits")
        object.__setattr__(self, "_C", counts_matrix(self.geometry, self.counts_per_unit))

    @property
    def joints_to_counts_matrix(self) -> FloatArray:
        """d(counts) = C dq (see :func:`controllers.kinematics.counts_matrix`)."""
        return self._C  # type: ignore[attr-defined,no-any-return]

    def clip(self, counts: FloatArray) -> FloatArray:
        return np.clip(counts, self.min_counts, self.max_counts)

    @classmethod
    def from_config(cls, config: Any) -> ControlContext:
        """From a :class:`daemon.config.Config` holding all six kinematic axes."""
        import dataclasses
        axes = [config.axis(n) for n in KINEMATIC_AXES]
        rot, trans = axes[4], axes[5]
        limits = JointLimits(theta_max_deg=config.safety.max_bend_deg,
                             phi_min_deg=rot.min_counts / rot.counts_per_unit,
                             phi_max_deg=rot.max_counts / rot.counts_per_unit,
                             d_min_mm=trans.min_counts / trans.counts_per_unit,
                             d_max_mm=trans.max_counts / trans.counts_per_unit)
        return cls(geometry=RobotGeometry.from_dict(dataclasses.asdict(config.kinematics)),
                   counts_per_unit=np.array([a.counts_per_unit for a in axes]),
                   min_counts=np.array([a.min_counts for a in axes], dtype=float),
                   max_counts=np.array([a.max_counts for a in axes], dtype=float),
                   max_counts_per_s=np.array([a.max_velocity * a.counts_per_unit for a in axes]),
                   joint_limits=limits)


@dataclass(frozen=True)
class ControlInput:
    """One step's inputs, assembled by the runner.

    ``history`` holds the last commanded counts sampled every ``history_period_s``, oldest
    first, its last row the command now being executed (so ``history[-1]`` is where a
    bumpless step starts). The tracker pose is None whenever the tracker sample is not valid:
    never a stale copy. ``drive_lag_s``: how far the measured counts lag the commanded ones
    (:class:`controllers.drive_lag.DriveLagEstimator`), None before the robot has moved.
    """

    t: float
    reference: Reference
    measured_counts: FloatArray                  # (6,) from the drives' TPDOs
    history: FloatArray                          # (M, 6), M >= 1
    history_period_s: float
    tracker_position: FloatArray | None = None   # (3,) task frame, mm
    tracker_rotation: FloatArray | None = None   # (3,3)
    tracker_age_s: float | None = None
    drive_lag_s: float | None = None             # measured lag behind the commands (None: not yet)

    @property
    def commanded_counts(self) -> FloatArray:
        return self.history[-1]

    def history_at(self, period_s: float, n: int) -> FloatArray:
        """The commanded counts at ``t - (n-1)·period, ..., t`` (n rows, oldest first),
        taken from the history by the nearest sample; the oldest row repeats when the
        history is shorter (a robot that was at rest)."""
        stride = max(1, int(round(period_s / self.history_period_s)))
        idx = len(self.history) - 1 - stride * np.arange(n - 1, -1, -1)
        return self.history[np.clip(idx, 0, None)]


class Controller(Protocol):
    """What the runner drives. ``kind``: jacobian, jacobian_cl, mpc, fnn, lstm, gru, hybrid."""

    name: str
    kind: str
    period_s: float

    def reset(self, inp: ControlInput) -> None:
        """Start from the measured state: the next step continues from ``inp.commanded_counts``
        without a jump (bumpless); recurrent/feedback state is rebuilt from ``inp``."""
        ...

    def step(self, inp: ControlInput) -> FloatArray:
        """Six motor targets (counts, float) for ``inp.t + period_s``. Raises ControllerError
        when it cannot produce one; the runner then falls back."""
        ...

    def describe(self) -> dict[str, Any]:
        """JSON-able facts for ``controller.list`` (name, kind, period, source, metrics...)."""
        ...


def feasible_step(ctx: ControlContext, start: FloatArray, target: FloatArray,
                  period_s: float) -> FloatArray:
    """The target moved back towards ``start`` so no axis exceeds its velocity limit over
    one period, then clipped to the soft limits (a controller's own last line of care)."""
    delta = np.asarray(target, dtype=float) - start
    room = ctx.max_counts_per_s * period_s
    ratio = float(np.max(np.abs(delta) / room))
    if ratio > 1.0:
        delta = delta / ratio
    return ctx.clip(start + delta)


@dataclass
class StepTimer:
    """Rolling timing of a controller's steps (for status and the inference deadline)."""

    samples_us: list[float] = field(default_factory=list)
    keep: int = 512

    def add(self, seconds: float) -> None:
        self.samples_us.append(seconds * 1e6)
        if len(self.samples_us) > self.keep:
            del self.samples_us[: len(self.samples_us) - self.keep]

    def summary(self) -> dict[str, float | None]:
        if not self.samples_us:
            return {"steps": 0, "p50_us": None, "p99_us": None, "max_us": None}
        a = np.asarray(self.samples_us)
        return {"steps": len(a), "p50_us": round(float(np.percentile(a, 50)), 1),
                "p99_us": round(float(np.percentile(a, 99)), 1),
                "max_us": round(float(a.max()), 1)}


def finite_counts(counts: Sequence[float] | FloatArray) -> bool:
    a = np.asarray(counts, dtype=float)
    return a.shape == (6,) and bool(np.all(np.isfinite(a)))
