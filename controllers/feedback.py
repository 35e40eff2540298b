"""Closing the loop on the tracker: the model's error, measured, taken out of the target.

The paper's future work. Wrapping a feed-forward controller (the Jacobian IK, or a learned
model for the hybrid), this estimates at every fresh, valid tracker sample how far the real
tip is from where the nominal model puts it at the measured motor positions,
``offset = model pose - tracked pose`` (position and rotation vector, low-pass filtered), and
asks the inner controller for the desired pose plus that offset. If the error were constant
one sample would remove it; model error, hysteresis and drift change slowly with the pose,
so they are removed at the tracker rate. Comparing against the model at the *measured*
counts, rather than against the desired pose, keeps the command latency out of the loop
(the estimate does not wind up while the robot is still on its way).

That estimate is right for a feed-forward that *is* the nominal model (the Jacobian). A
learned feed-forward already commands counts away from the nominal model's to correct its
error, so "model at the measured counts minus tracked" counts that correction a second
time (measured: the GRU hybrid 2.24 mm / 6.8° on the rectangle against the GRU's 1.3 mm /
1.7°). For it, ``error="tracking"``: the offset integrates what is left, the desired pose at
the sample's time minus the tracked pose (the runner's stream reaches each target at its
time, so that pose is what was being commanded then). Safety of the loop:

* a missing, invalid or stale tracker sample never updates the offset (it holds, it is
  never extrapolated), and nothing is ever computed from a last good pose;
* the offset is clamped (``max_offset_mm``, ``max_offset_deg``): a wrong tracker can pull the
  target only that far, and the daemon's redundancy check catches the disagreement;
* the filter gain is a fraction per sample (< 1), and the offset moves at most
  ``max_rate_mm_s`` / ``max_rate_deg_s``: a correction never asks the feed-forward for a step
  its velocity limits cannot follow (4 mm/s and 8°/s: task B's holds, where each pose's
  model error is new, are followed in a fraction of their second; measured with
  ``tools/bench plant --hybrid``, docs/controllers.md);
* while the feed-forward reports its last command held at a limit (``saturated``, e.g. a
  learned model scaled back to the bending limit), the orientation offset may shrink but
  not grow: the tilt the limit withholds is not wound up, to be unwound slowly once the
  pose is reachable. The position offset goes on integrating (clamped and rate-limited as
  ever): the other joints still move the tip, and holding it too left task B's outward
  tilts, where the distal bend sits at its limit, ~1 mm off (docs/controllers.md);
* ``error="tracking"`` integrates only while the reference is slow enough
  (``max_ref_speed_mm_s``, ``max_ref_rate_deg_s`` over the ``REF_RATE_SPAN_S`` before the
  sample): while it moves fast the tracking error is mostly the loop's lag (tracker, drives,
  controller period), which changes direction with the motion, and integrating it
  overshoots. Where the limit lies was measured on task B's 15° orientation steps (peak
  28°/s): before the learned controllers read ahead by the drives' lag, integrating through
  them made the hybrid worse (1.68 mm / 4.72° against the GRU's 1.24 / 3.93; a 5°/s gate gave
  1.20 / 3.48); reading ahead, the same gate left it at 1.19 / 3.04 and a 30°/s one, which
  integrates through the steps, gave 0.75 / 2.40 (gru_ens3_hybrid, two daemon runs each).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any, Callable

import numpy as np

from controllers.base import ControlContext, Controller, ControlInput, ControllerError, Reference
from controllers.kinematics import FloatArray, counts_to_joints, fk, pose_error, so3_exp, so3_log

REF_RATE_SPAN_S = 0.1            # the reference's speed is measured over this span


@dataclass(frozen=True)
class OffsetReference:
    """The inner reference shifted by a task-space offset (position mm, rotation vector rad)."""

    inner: Reference
    dp: FloatArray
    dw: FloatArray

    @property
    def end_time(self) -> float:
        return self.inner.end_time

    def pose(self, t: float) -> tuple[FloatArray, FloatArray]:
        p, R = self.inner.pose(t)
        return p + self.dp, so3_exp(self.dw) @ R


class TrackerFeedback:
    """``inner`` with an integrating tracker correction of its target."""

    def __init__(self, inner: Controller, ctx: ControlContext, *, kind: str, name: str,
                 gain: float = 0.3,
                 max_offset_mm: float = 5.0, max_offset_deg: float = 10.0,
                 max_age_s: float = 0.1, max_rate_mm_s: float = 4.0,
                 max_rate_deg_s: float = 8.0, error: str = "model",
                 max_ref_speed_mm_s: float = 8.0, max_ref_rate_deg_s: float = 30.0,
                 saturated: Callable[[], bool] | None = None) -> None:
        if not 0.0 < gain < 1.0:
            raise ValueError(f"gain must be in (0, 1), got {gain}")
        if error not in ("model", "tracking"):
            raise ValueError(f"error must be 'model' or 'tracking', got {error!r}")
        self.error = error
        self._saturated = saturated
        self.inner, self.ctx, self.kind, self.name = inner, ctx, kind, name
        self.period_s = inner.period_s
        self.gain, self.max_age_s = gain, max_age_s
        self.max_offset_mm, self.max_offset_rad = max_offset_mm, math.radians(max_offset_deg)
        self.max_rate_mm_s, self.max_rate_rad_s = max_rate_mm_s, math.radians(max_rate_deg_s)
        self.max_ref_speed_mm_s = max_ref_speed_mm_s
        self.max_ref_rate_rad_s = math.radians(max_ref_rate_deg_s)
        self.dp, self.dw = np.zeros(3), np.zeros(3)
        self._last_sample_t: float | None = None
        self.updates = 0
        self.skipped = 0
        self.held_saturated = 0          # updates that would have grown a saturated offset
        self.held_moving = 0             # samples not integrated: the reference moved fast

    def reset(self, inp: ControlInput) -> None:
        """The offset is kept: it is the model's error near the present pose, which a new
        motion (starting at the tracked tip) still has; dropping it would make the first
        command jump by the offset. Construct a new instance to start from zero."""
        self._last_sample_t = None
        self.inner.reset(self._shifted(inp))

    def step(self, inp: ControlInput) -> FloatArray:
        self._update(inp)
        return self.inner.step(self._shifted(inp))

    def _shifted(self, inp: ControlInput) -> ControlInput:
        return replace(inp, reference=OffsetReference(inp.reference, self.dp.copy(), self.dw.copy()))

    def _update(self, inp: ControlInput) -> None:
        """One filter step per fresh tracker sample; anything else holds the offset."""
        if inp.tracker_position is None or inp.tracker_rotation is None or inp.tracker_age_s is None:
            self.skipped += 1
            return
        sample_t = inp.t - inp.tracker_age_s
        if inp.tracker_age_s > self.max_age_s or sample_t == self._last_sample_t:
            self.skipped += 1
            return
        since = self.period_s if self._last_sample_t is None else sample_t - self._last_sample_t
        self._last_sample_t = sample_t
        if self.error == "model":             # the offset is a low-pass of the model error
            ctx = self.ctx
            p_model, R_model = fk(counts_to_joints(inp.measured_counts, ctx.geometry,
                                                   ctx.counts_per_unit), ctx.geometry)
            e = pose_error(p_model, R_model, inp.tracker_position, inp.tracker_rotation)
            step_p, step_w = e[:3] - self.dp, e[3:] - self.dw
        else:                                 # it integrates the remaining tracking error
            if self._reference_fast(inp.reference, sample_t):
                self.held_moving += 1
                return
            p_ref, R_ref = inp.reference.pose(sample_t)
            e = pose_error(p_ref, R_ref, inp.tracker_position, inp.tracker_rotation)
            step_p, step_w = e[:3], e[3:]
        if not np.all(np.isfinite(e)):
            raise ControllerError("non-finite tracker error")
        g = self.gain
        dt = max(since, 0.0)
        dp = _clamp(self.dp + _clamp(g * step_p, self.max_rate_mm_s * dt), self.max_offset_mm)
        dw = _clamp(self.dw + _clamp(g * step_w, self.max_rate_rad_s * dt), self.max_offset_rad)
        if self._saturated is not None and self._saturated() \
                and np.linalg.norm(dw) > np.linalg.norm(self.dw):     # anti-windup
            self.held_saturated += 1
            dw = self.dw
        self.dp, self.dw = dp, dw
        self.updates += 1

    def _reference_fast(self, reference: Reference, t: float) -> bool:
        p0, R0 = reference.pose(t - REF_RATE_SPAN_S)
        p1, R1 = reference.pose(t)
        speed = float(np.linalg.norm(p1 - p0)) / REF_RATE_SPAN_S
        rate = float(np.linalg.norm(so3_log(R0.T @ R1))) / REF_RATE_SPAN_S
        return speed > self.max_ref_speed_mm_s or rate > self.max_ref_rate_rad_s

    def describe(self) -> dict[str, Any]:
        return {**self.inner.describe(), "name": self.name, "kind": self.kind,
                "feedforward": self.inner.name, "gain": self.gain, "error": self.error,
                "offset_mm": [round(float(v), 4) for v in self.dp],
                "offset_deg": [round(math.degrees(float(v)), 4) for v in self.dw],
                "tracker_updates": self.updates, "tracker_skipped": self.skipped,
                "tracker_held_saturated": self.held_saturated,
                "tracker_held_moving": self.held_moving}


def _clamp(v: FloatArray, limit: float) -> FloatArray:
    n = float(np.linalg.norm(v))
    return v * (limit / n) if n > limit else v
