"""The Jacobian controller on the nominal constant-curvature model (the paper's baseline).

Open loop, as in the paper: each step solves the inverse kinematics of the desired pose by
damped least squares, warm-started at the joints of the present command, so a small step
converges in one or two Jacobian iterations and the result is the nominal model's exact
answer rather than a single linearised step. It never looks at the tracker; the closed-loop
variant wraps it in :class:`controllers.feedback.TrackerFeedback`.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from controllers.base import ControlContext, ControlInput, ControllerError, StepTimer, feasible_step
from controllers.kinematics import FloatArray, counts_to_joints, ik, joints_to_counts


class JacobianController:
    """Damped-least-squares IK per step on the nominal model."""

    kind = "jacobian"

    def __init__(self, ctx: ControlContext, *, name: str = "jacobian", period_s: float = 0.02,
                 max_iter: int = 30) -> None:
        if not 0.001 <= period_s <= 10.0:
            raise ValueError(f"period_s must be in [0.001, 10], got {period_s}")
        self.ctx, self.name, self.period_s, self.max_iter = ctx, name, period_s, max_iter
        self.timer = StepTimer()
        self.last_residual_mm: float | None = None
        self._unconverged = 0

    def reset(self, inp: ControlInput) -> None:
        """Stateless apart from the warm start, which always comes from the present command."""
        self.last_residual_mm = None

    def step(self, inp: ControlInput) -> FloatArray:
        p_d, R_d = inp.reference.pose(inp.t + self.period_s)
        if not (np.all(np.isfinite(p_d)) and np.all(np.isfinite(R_d))):
            raise ControllerError("non-finite desired pose")
        ctx = self.ctx
        q0 = counts_to_joints(inp.commanded_counts, ctx.geometry, ctx.counts_per_unit)
        try:
            q, info = ik(p_d, R_d, q0, ctx.geometry, limits=ctx.joint_limits,
                         rot_scale_mm=ctx.rot_scale_mm, max_iter=self.max_iter,
                         tol_pos_mm=1e-4, tol_rot_rad=1e-5)
        except ValueError as exc:
            raise ControllerError(f"inverse kinematics failed: {exc}") from None
        self.last_residual_mm = info.pos_err_mm
        if not info.converged:
            self._unconverged += 1         # unreachable: IK stops at the closest pose it found
        counts = joints_to_counts(q, ctx.geometry, ctx.counts_per_unit)
        return feasible_step(ctx, inp.commanded_counts, counts, self.period_s)

    def describe(self) -> dict[str, Any]:
        return {"name": self.name, "kind": self.kind, "period_s": self.period_s,
                "model": "nominal constant curvature", "unconverged_steps": self._unconverged,
                "last_residual_mm": self.last_residual_mm, "timing": self.timer.summary()}
