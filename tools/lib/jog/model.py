"""The logic of ``tools/jog``, free of I/O: it is fed ``status`` and ``calibration.get``
results and answers what a key press may do.

- the selected axis and the step size (clamped to ``MIN_STEP..MAX_STEP`` counts);
- jog windows: until an axis is zeroed (``calibration.get`` says so) a jog may only take its
  goal within ``±jog_range`` counts of the position it had when the session started (its
  anchor); once zeroed only the daemon's soft limits apply (the daemon checks them);
- jogs larger than ``confirm_above`` counts need a confirmation;
- the calibration band: the tip's pose error to a target pose (default the straight home
  pose), position error norm in mm and rotation angle in degrees, in band when both are
  within ``BAND_MM`` and ``BAND_DEG`` (the paper's band);
- identify ("buzz"): alternating ± steps that end where they started;
- auto-reset: every axis back to zero counts.

Goals: a jog is relative to the axis's goal (where the last command sends it), which
``status`` does not show (``target_counts`` is the interpolated set point). The model keeps
each axis's goal from the jog replies (``to_counts``) plus the jogs still in flight. After
anything else moved the axes (enable, auto-reset, zero, an error) the goals are invalidated
(``invalidate_goals`` opens a new epoch) and re-learnt from ``status``: once two statuses
requested in the new epoch show the same ``target_counts``, the axis is at rest there.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from controllers.kinematics import KINEMATIC_AXES, quaternion_to_matrix, so3_log

HOME_POSE: dict[str, list[float]] = {"position": [0.0, 0.0, 0.0],
                                     "quaternion": [1.0, 0.0, 0.0, 0.0]}
BAND_MM = 0.5               # the paper's calibration band
BAND_DEG = 0.3
MIN_STEP = 1
MAX_STEP = 100_000          # 4.4 mm of tendon travel on the sliders (22 528 counts/mm)
DEFAULT_STEP = 500
DEFAULT_JOG_RANGE = 20_000
DEFAULT_CONFIRM_ABOVE = 5_000
IDENTIFY_COUNTS = 200
IDENTIFY_CYCLES = 3
#: Auto-reset speed, axis units per second: well below the sim's and the cart's limits.
RESET_SPEED = {"mm": 2.0, "deg": 20.0}
RESET_MIN_S = 2.0


# ----------------------------------------------------------------------- band
@dataclass(frozen=True)
class PoseError:
    position_mm: float
    rotation_deg: float

    def in_band(self, band_mm: float = BAND_MM, band_deg: float = BAND_DEG) -> bool:
        return self.position_mm <= band_mm and self.rotation_deg <= band_deg


def rotation_angle_deg(q: Sequence[float], target: Sequence[float]) -> float:
    """Angle of the rotation from ``target`` to ``q`` (both [w, x, y, z]), in [0, 180]."""
    R = quaternion_to_matrix(q) @ quaternion_to_matrix(target).T
    return math.degrees(float(np.linalg.norm(so3_log(R))))


def pose_error(pose: Mapping[str, Any], target: Mapping[str, Any] = HOME_POSE) -> PoseError:
    """Position error norm (mm) and rotation angle (deg) of ``pose`` to ``target``."""
    p, t = pose["position"], target["position"]
    if len(p) != 3 or len(t) != 3:
        raise ValueError("a position has 3 components")
    d = math.sqrt(sum((float(a) - float(b)) ** 2 for a, b in zip(p, t)))
    return PoseError(d, rotation_angle_deg(pose.get("quaternion") or [1, 0, 0, 0],
                                           target.get("quaternion") or [1, 0, 0, 0]))


# ----------------------------------------------------------------------- plans
@dataclass(frozen=True)
class JogPlan:
    """What a jog key would do: ``allowed`` or not (``reason``), and whether it needs a yes."""
    axis: str
    counts: int
    goal_from: int | None
    goal_to: int | None
    allowed: bool
    reason: str | None = None
    needs_confirm: bool = False


@dataclass(frozen=True)
class IdentifyPlan:
    axis: str
    steps: tuple[int, ...]
    allowed: bool
    reason: str | None = None


@dataclass(frozen=True)
class AutoResetPlan:
    """``move_counts`` to ``kinematic`` (absolute counts) over ``duration_s``, then ``jogs``
    (relative counts) for the other axes."""
    kinematic: dict[str, int]
    jogs: dict[str, int]
    duration_s: float
    allowed: bool
    reason: str | None = None


@dataclass(frozen=True)
class ZeroPlan:
    axes: tuple[str, ...]
    question: str
    allowed: bool
    reason: str | None = None


@dataclass
class AxisState:
    name: str
    node_id: int | None = None
    position: int | None = None
    target: int | None = None
    counts_per_unit: float | None = None
    unit: str | None = None
    cia402_state: str | None = None
    anchor: int | None = None          # position at the session's start
    zeroed: bool | None = None         # None: unknown (no calibration.get yet / none)
    goal: int | None = None            # where the last command sends it; None: re-learning
    pending: int = 0                   # counts of jogs sent but not answered yet
    _seen_target: int | None = field(default=None, repr=False)

    @property
    def expected_goal(self) -> int | None:
        return None if self.goal is None else self.goal + self.pending


class JogModel:
    def __init__(self, step: int = DEFAULT_STEP, jog_range: int = DEFAULT_JOG_RANGE,
                 confirm_above: int = DEFAULT_CONFIRM_ABOVE,
                 target_pose: Mapping[str, Any] = HOME_POSE,
                 band_mm: float = BAND_MM, band_deg: float = BAND_DEG) -> None:
        if jog_range < 0:
            raise ValueError("jog_range must be >= 0")
        if confirm_above < 0:
            raise ValueError("confirm_above must be >= 0")
        self.step = self.clamp_step(step)
        self.jog_range = int(jog_range)
        self.confirm_above = int(confirm_above)
        pose_error(HOME_POSE, target_pose)             # validates the target
        self.target_pose = {"position": list(target_pose["position"]),
                            "quaternion": list(target_pose.get("quaternion") or [1, 0, 0, 0])}
        self.band_mm, self.band_deg = band_mm, band_deg
        self.axes: list[AxisState] = []
        self.selected = 0
        self.state: str | None = None
        self.epoch = 0
        self.calibration: dict[str, Any] | None = None
        self.calibration_available: bool | None = None    # None: not asked yet
        self.tracker: dict[str, Any] | None = None
        self.true_pose: dict[str, Any] | None = None
        self.status_count = 0

    # ----------------------------------------------------------- inputs
    def axis(self, name: str) -> AxisState:
        for a in self.axes:
            if a.name == name:
                return a
        raise KeyError(name)

    @property
    def names(self) -> list[str]:
        return [a.name for a in self.axes]

    def update_status(self, status: Mapping[str, Any], epoch: int | None = None) -> None:
        """A ``status`` result, requested in ``epoch`` (None: the present one)."""
        epoch = self.epoch if epoch is None else epoch
        self.status_count += 1
        self.state = status.get("state")
        known = {a.name: a for a in self.axes}
        axes = []
        for entry in status.get("axes") or []:
            a = known.get(entry["name"]) or AxisState(entry["name"])
            a.node_id = entry.get("node_id")
            a.position = _int_or_none(entry.get("position_counts"))
            a.target = _int_or_none(entry.get("target_counts"))
            a.counts_per_unit = entry.get("counts_per_unit")
            a.unit = entry.get("unit")
            a.cia402_state = entry.get("cia402_state")
            if a.anchor is None:
                a.anchor = a.position
            axes.append(a)
        self.axes = axes
        self.selected = min(self.selected, max(0, len(axes) - 1))
        if self.state != "ENABLED":
            for a in axes:               # enable holds the measured position: learn it anew
                a.goal, a.pending = None, 0
        if epoch == self.epoch:
            for a in axes:
                if a.goal is None and a.pending == 0:
                    if a.target is not None and a.target == a._seen_target \
                            and self.state == "ENABLED":
                        a.goal = a.target
                    a._seen_target = a.target
        tracker = status.get("tracker")
        self.tracker = tracker if isinstance(tracker, dict) else None
        sim = status.get("sim")
        self.true_pose = sim.get("true_tip_pose") if isinstance(sim, dict) else None
        if self.calibration is not None:
            self._apply_calibration()

    def update_calibration(self, calibration: Mapping[str, Any] | None) -> None:
        """A ``calibration.get`` (or ``calibration.zero``) result; None when the daemon has
        no calibration methods (then no axis counts as zeroed and the windows stay)."""
        if calibration is None:
            self.calibration, self.calibration_available = None, False
            for a in self.axes:
                a.zeroed = False
            return
        self.calibration = {"path": calibration.get("path"), "time": calibration.get("time"),
                            "axes": dict(calibration.get("axes") or {})}
        self.calibration_available = True
        self._apply_calibration()

    def _apply_calibration(self) -> None:
        assert self.calibration is not None
        entries = self.calibration["axes"]
        for a in self.axes:
            entry = entries.get(a.name) or {}
            a.zeroed = bool(entry.get("zeroed", False))

    def invalidate_goals(self) -> int:
        """Something other than a jog moved the axes: re-learn the goals; the new epoch."""
        self.epoch += 1
        for a in self.axes:
            a.goal, a.pending, a._seen_target = None, 0, None
        return self.epoch

    # ----------------------------------------------------------- selection, step
    @property
    def selected_axis(self) -> AxisState | None:
        return self.axes[self.selected] if self.axes else None

    def select(self, index: int) -> bool:
        if 0 <= index < len(self.axes):
            self.selected = index
            return True
        return False

    def move_selection(self, delta: int) -> None:
        if self.axes:
            self.selected = (self.selected + delta) % len(self.axes)

    @staticmethod
    def clamp_step(step: int) -> int:
        return max(MIN_STEP, min(MAX_STEP, int(step)))

    def set_step(self, step: int) -> int:
        self.step = self.clamp_step(step)
        return self.step

    def halve_step(self) -> int:
        return self.set_step(self.step // 2)

    def double_step(self) -> int:
        return self.set_step(self.step * 2)

    # ----------------------------------------------------------- jogs
    def window(self, name: str) -> tuple[int, int] | None:
        """The tool's own range for the goal of ``name``; None once zeroed (the daemon's
        soft limits apply) or before the anchor is known."""
        a = self.axis(name)
        if a.zeroed or a.anchor is None:
            return None
        return a.anchor - self.jog_range, a.anchor + self.jog_range

    def _refusal(self, a: AxisState, goal: int) -> str | None:
        win = self.window(a.name)
        if a.anchor is None and not a.zeroed:
            return f"{a.name}: no position seen yet"
        if win is not None and not win[0] <= goal <= win[1]:
            return (f"{a.name} to {goal} counts leaves the jog window [{win[0]}, {win[1]}] "
                    f"(±{self.jog_range} around the start until it is zeroed)")
        return None

    def plan_jog(self, direction: int, axis: str | None = None, counts: int | None = None
                 ) -> JogPlan:
        """A jog of ``axis`` (default: the selected one) by ``direction`` × the step (or by
        ``counts``)."""
        a = self.axis(axis) if axis is not None else self.selected_axis
        if a is None:
            return JogPlan("", 0, None, None, False, "no axes yet")
        n = int(counts) if counts is not None else int(math.copysign(self.step, direction))
        if n == 0:
            return JogPlan(a.name, 0, a.expected_goal, a.expected_goal, False, "zero counts")
        if self.state != "ENABLED":
            return JogPlan(a.name, n, a.expected_goal, None, False,
                           f"jog needs ENABLED, state is {self.state} (e: enable)")
        start = a.expected_goal
        if start is None:
            return JogPlan(a.name, n, None, None, False, f"{a.name} is settling; try again")
        goal = start + n
        reason = self._refusal(a, goal)
        return JogPlan(a.name, n, start, goal, reason is None, reason,
                       needs_confirm=abs(n) > self.confirm_above)

    def begin_jog(self, axis: str, counts: int) -> None:
        self.axis(axis).pending += int(counts)

    def finish_jog(self, axis: str, counts: int, to_counts: int | None) -> None:
        """The reply to a jog of ``counts``: ``to_counts`` from the result, None on an error
        (nothing moved)."""
        try:
            a = self.axis(axis)
        except KeyError:
            return
        a.pending -= int(counts)
        if to_counts is not None and a.goal is not None:
            a.goal = int(to_counts)

    def plan_identify(self, axis: str | None = None, amplitude: int = IDENTIFY_COUNTS,
                      cycles: int = IDENTIFY_CYCLES) -> IdentifyPlan:
        """``cycles`` × (+amplitude, -amplitude), or -/+ when + would leave the window."""
        a = self.axis(axis) if axis is not None else self.selected_axis
        if a is None:
            return IdentifyPlan("", (), False, "no axes yet")
        first = self.plan_jog(+1, a.name, amplitude)
        if not first.allowed and first.goal_from is not None:
            flipped = self.plan_jog(-1, a.name, -amplitude)
            if flipped.allowed:
                return IdentifyPlan(a.name, (-amplitude, amplitude) * cycles, True)
        if not first.allowed:
            return IdentifyPlan(a.name, (), False, first.reason)
        return IdentifyPlan(a.name, (amplitude, -amplitude) * cycles, True)

    # ----------------------------------------------------------- auto-reset, zero
    def plan_auto_reset(self) -> AutoResetPlan:
        """Every axis to zero counts: the kinematic ones in one ``move_counts``, the rest by
        ``jog``. Refused for an axis whose zero is outside its jog window (not zeroed yet)."""
        if self.state != "ENABLED":
            return AutoResetPlan({}, {}, 0.0, False,
                                 f"auto-reset needs ENABLED, state is {self.state} (e: enable)")
        kinematic: dict[str, int] = {}
        jogs: dict[str, int] = {}
        duration = RESET_MIN_S
        for a in self.axes:
            goal = a.expected_goal
            if goal is None:
                return AutoResetPlan({}, {}, 0.0, False, f"{a.name} is settling; try again")
            reason = self._refusal(a, 0)
            if reason is not None:
                return AutoResetPlan({}, {}, 0.0, False, reason)
            if a.name in KINEMATIC_AXES:
                kinematic[a.name] = 0
                if a.counts_per_unit:
                    speed = RESET_SPEED.get(a.unit or "mm", RESET_SPEED["mm"])
                    duration = max(duration, abs(goal) / a.counts_per_unit / speed)
            elif goal != 0:
                jogs[a.name] = -goal
        return AutoResetPlan(kinematic, jogs, math.ceil(duration * 10.0) / 10.0, True)

    def plan_zero(self, all_axes: bool = False) -> ZeroPlan:
        if self.calibration_available is False:
            return ZeroPlan((), "", False, "this daemon has no calibration.zero")
        if all_axes:
            names = tuple(self.names)
        else:
            a = self.selected_axis
            names = (a.name,) if a is not None else ()
        if not names:
            return ZeroPlan((), "", False, "no axes yet")
        if self.state not in ("ENABLED", "DISABLED"):
            return ZeroPlan(names, "", False, f"zero needs DISABLED or ENABLED, state is "
                            f"{self.state} (r: reset)")
        what = "ALL axes" if all_axes else names[0]
        band = self.band()
        if band["tracker"] is None:
            note = "no valid tracker pose!"
        elif band["in_band"]:
            note = "tip IN BAND"
        else:
            e = band["tracker"]
            note = f"tip OUT OF BAND ({e.position_mm:.2f} mm, {e.rotation_deg:.2f} deg)!"
        positions = ", ".join(f"{self.axis(n).name} {self.axis(n).position}" for n in names)
        question = (f"Zero {what} here? {note} Positions {positions} become 0 "
                    f"(disables, writes the calibration, re-enables)")
        return ZeroPlan(names, question, True)

    # ----------------------------------------------------------- band
    def band(self) -> dict[str, Any]:
        """Errors of the tracker's tip (and the sim's truth) to the target pose."""
        tracker_err = truth_err = None
        if self.tracker and self.tracker.get("valid") and self.tracker.get("pose"):
            tracker_err = pose_error(self.tracker["pose"], self.target_pose)
        if self.true_pose:
            truth_err = pose_error(self.true_pose, self.target_pose)
        inside = None if tracker_err is None else tracker_err.in_band(self.band_mm,
                                                                      self.band_deg)
        truth_inside = None if truth_err is None else truth_err.in_band(self.band_mm,
                                                                        self.band_deg)
        return {"tracker": tracker_err, "truth": truth_err, "in_band": inside,
                "truth_in_band": truth_inside}


def _int_or_none(value: Any) -> int | None:
    return None if value is None else int(round(float(value)))
