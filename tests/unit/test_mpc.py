"""controllers.mpc: the paper's Jacobian MPC on the nominal model. Closed loops feed each output
back as the next commanded counts (the nominal model is the plant), so every run is
deterministic; no clocks are involved."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np
import pytest

from controllers.base import (ControlContext, ControlInput, ControllerError, HoldReference,
                              Reference)
from controllers.kinematics import (FloatArray, counts_to_joints, fk, ik, jacobian,
                                    joints_to_counts, pose_error, so3_exp)
from controllers.mpc import MpcController
from daemon.config import default_sim_config_path, load_config

PERIOD = 0.02


@pytest.fixture(scope="module")
def ctx() -> ControlContext:
    return ControlContext.from_config(load_config(default_sim_config_path()))


@dataclass(frozen=True)
class Circle:
    """A circle across the instrument axis (task X-Z plane) from home, orientation held."""

    radius: float = 5.0
    duration: float = 2.0

    @property
    def end_time(self) -> float:
        return self.duration

    def pose(self, t: float) -> tuple[FloatArray, FloatArray]:
        a = 2.0 * math.pi * min(max(t, 0.0), self.duration) / self.duration
        return self.radius * np.array([math.cos(a) - 1.0, 0.0, math.sin(a)]), np.eye(3)


@dataclass(frozen=True)
class BreaksAt:
    """Hold a pose until ``broken_from``, then return NaN (a failing pose source)."""

    position: FloatArray
    rotation: FloatArray
    broken_from: float
    end_time: float = 0.0

    def pose(self, t: float) -> tuple[FloatArray, FloatArray]:
        if t >= self.broken_from:
            return np.full(3, np.nan), self.rotation
        return self.position, self.rotation


def make_input(t: float, reference: Reference, counts: FloatArray) -> ControlInput:
    u = np.asarray(counts, dtype=float)
    return ControlInput(t=t, reference=reference, measured_counts=u, history=u[None, :],
                        history_period_s=0.004)


def closed_loop(ctl: MpcController, reference: Reference, u0: FloatArray, steps: int
                ) -> list[FloatArray]:
    """Outputs of ``steps`` steps, each fed back as the next commanded counts."""
    u, out = np.asarray(u0, dtype=float), []
    for k in range(steps):
        u = ctl.step(make_input(k * PERIOD, reference, u))
        out.append(u)
    return out


def tip(ctx: ControlContext, counts: FloatArray) -> tuple[FloatArray, FloatArray]:
    return fk(counts_to_joints(counts, ctx.geometry, ctx.counts_per_unit), ctx.geometry)


def tip_error(ctx: ControlContext, counts: FloatArray, p_d: FloatArray, R_d: FloatArray
              ) -> tuple[float, float]:
    """(mm, deg) between the model tip at ``counts`` and the desired pose."""
    e = pose_error(p_d, R_d, *tip(ctx, counts))
    return float(np.linalg.norm(e[:3])), math.degrees(float(np.linalg.norm(e[3:])))


def counts_of(ctx: ControlContext, q: list[float]) -> FloatArray:
    return joints_to_counts(np.asarray(q, dtype=float), ctx.geometry, ctx.counts_per_unit)


def test_holding_the_current_pose_does_not_drift(ctx: ControlContext) -> None:
    u0 = counts_of(ctx, [0.3, -0.2, 0.4, 0.1, 0.5, 6.0])
    ref = HoldReference(*tip(ctx, u0))
    outs = closed_loop(MpcController(ctx), ref, u0, 50)
    assert np.max(np.abs(np.array(outs) - u0)) < 1.0            # counts (1 count = 44 nm)


def test_converges_to_the_nominal_ik_solution(ctx: ControlContext) -> None:
    q_target = np.array([0.15, -0.1, 0.2, 0.05, 0.2, 2.0])
    p_d, R_d = fk(q_target, ctx.geometry)
    q_ik, info = ik(p_d, R_d, np.zeros(6), ctx.geometry)
    assert info.converged
    outs = closed_loop(MpcController(ctx), HoldReference(p_d, R_d), np.zeros(6), 150)
    pos_mm, rot_deg = tip_error(ctx, outs[-1], p_d, R_d)
    assert pos_mm < 0.05 and rot_deg < 0.05
    q_end = counts_to_joints(outs[-1], ctx.geometry, ctx.counts_per_unit)
    np.testing.assert_allclose(q_end, q_ik, atol=1e-3)


def test_first_step_is_the_condensed_least_squares_plan(ctx: ControlContext) -> None:
    """Constraints inactive: the QP's first increment equals the closed-form
    (S'QS + P)^-1 S'Q E of continuum.md 5.1, built here independently in counts."""
    N, ell, p_du = 10, ctx.rot_scale_mm, 0.5
    q0 = np.array([0.4, -0.3, 0.2, 0.5, 0.3, 5.0])
    u0 = counts_of(ctx, q0)
    p0, R0 = fk(q0, ctx.geometry)
    ref = HoldReference(p0 + np.array([0.3, -0.2, 0.1]), so3_exp([0.01, -0.02, 0.005]) @ R0)
    ctl = MpcController(ctx, horizon=N, p_du=p_du, eps=1e-7, max_iter=20000)
    du1 = ctl.step(make_input(0.0, ref, u0)) - u0

    Cinv = np.linalg.inv(ctx.joints_to_counts_matrix)
    Ju = jacobian(q0, ctx.geometry) @ Cinv
    Q = np.diag([1.0] * 3 + [ell * ell] * 3)
    W = np.diag([ell] * 5 + [1.0]) @ Cinv
    S = np.kron(np.eye(N), Ju) @ np.kron(np.tril(np.ones((N, N))), np.eye(6))
    Qb, Pb = np.kron(np.eye(N), Q), np.kron(np.eye(N), p_du * W.T @ W)
    E = np.tile(pose_error(ref.position, ref.rotation, p0, R0), N)
    plan = np.linalg.solve(S.T @ Qb @ S + Pb, S.T @ Qb @ E)
    room = ctx.max_counts_per_s * PERIOD
    assert np.max(np.abs(plan) / np.tile(room, N)) < 0.95       # really unconstrained
    np.testing.assert_allclose(du1, plan[:6], atol=1.0)


def test_increments_never_exceed_the_velocity_limits(ctx: ControlContext) -> None:
    ref = HoldReference(np.array([15.0, -2.0, 5.0]), so3_exp([0.3, 0.0, -0.2]))
    outs = closed_loop(MpcController(ctx), ref, np.zeros(6), 100)
    steps = np.abs(np.diff(np.vstack([np.zeros(6), *outs]), axis=0))
    ratio = steps / (ctx.max_counts_per_s * PERIOD)
    assert ratio.max() <= 1.0 + 1e-9
    assert np.sum(ratio.max(axis=1) > 0.99) >= 5                # the bound was really active
    assert tip_error(ctx, outs[-1], ref.position, ref.rotation)[0] < 0.05


def test_soft_limits_hold_for_a_target_beyond_them(ctx: ControlContext,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    """The QP itself keeps the plan inside the limits: the feasible_step guard is bypassed."""
    monkeypatch.setattr("controllers.mpc.feasible_step", lambda c, start, target, dt: target)
    ref = HoldReference(np.array([0.0, 40.0, 0.0]), np.eye(3))   # needs d = 40 mm, limit 30
    outs = np.array(closed_loop(MpcController(ctx), ref, np.zeros(6), 200))
    room = ctx.max_counts_per_s * PERIOD
    assert np.all(outs >= ctx.min_counts - 1e-3 * room)
    assert np.all(outs <= ctx.max_counts + 1e-3 * room)
    assert np.max(np.abs(np.diff(outs, axis=0)) / room) <= 1.01   # OSQP's tolerance
    assert outs[-1][5] == pytest.approx(ctx.max_counts[5], abs=1.0)
    np.testing.assert_allclose(outs[-1][:5], 0.0, atol=1.0)     # nothing else is disturbed
    np.testing.assert_allclose(outs[-1], outs[-2], atol=1.0)    # settled at the limit


def test_a_start_outside_the_limits_stays_solvable(ctx: ControlContext) -> None:
    u0 = np.zeros(6)
    u0[5] = ctx.max_counts[5] + 3.0 * ctx.max_counts_per_s[5] * PERIOD
    ref = HoldReference(*tip(ctx, u0))
    out = MpcController(ctx).step(make_input(0.0, ref, u0))
    assert np.all(out >= ctx.min_counts) and np.all(out <= ctx.max_counts)


def rms_tracking_mm(ctx: ControlContext, horizon: int) -> float:
    ref = Circle()
    outs = closed_loop(MpcController(ctx, horizon=horizon), ref, np.zeros(6), 100)
    errs = [tip_error(ctx, u, *ref.pose((k + 1) * PERIOD))[0] for k, u in enumerate(outs)]
    return float(np.sqrt(np.mean(np.square(errs))))


def test_preview_tracks_a_moving_reference_better_than_one_step(ctx: ControlContext) -> None:
    """Equal weights: with N = 1 the increment penalty makes the tip lag the 15.7 mm/s circle;
    N = 10 sees the reference coming and spreads the penalty over the plan."""
    one, ten = rms_tracking_mm(ctx, 1), rms_tracking_mm(ctx, 10)
    assert ten < 0.25 * one
    assert ten < 0.1


def test_non_finite_reference_raises_and_leaves_the_next_step_intact(ctx: ControlContext) -> None:
    p_d, R_d = fk(np.array([0.2, 0.1, -0.1, 0.2, 0.0, 1.0]), ctx.geometry)
    good = HoldReference(p_d, R_d)
    a, b = MpcController(ctx), MpcController(ctx)   # b never sees the bad step
    u = np.zeros(6)
    for k in range(10):
        inp = make_input(k * PERIOD, good, u)
        u = a.step(inp)
        np.testing.assert_array_equal(b.step(inp), u)
    t = 10 * PERIOD
    with pytest.raises(ControllerError, match="not finite"):
        a.step(make_input(t, BreaksAt(p_d, R_d, broken_from=t + 4 * PERIOD), u))
    inp = make_input(t, good, u)
    np.testing.assert_array_equal(a.step(inp), b.step(inp))


def test_non_finite_commanded_counts_raise(ctx: ControlContext) -> None:
    u = np.zeros(6)
    u[2] = np.inf
    with pytest.raises(ControllerError):
        MpcController(ctx).step(make_input(0.0, HoldReference(np.zeros(3), np.eye(3)), u))


def test_an_unsolved_qp_raises_with_the_status(ctx: ControlContext) -> None:
    ctl = MpcController(ctx, max_iter=1, eps=1e-9)
    ref = HoldReference(np.array([10.0, 0.0, 0.0]), np.eye(3))
    with pytest.raises(ControllerError, match="maximum iterations"):
        ctl.step(make_input(0.0, ref, np.zeros(6)))
    assert ctl.describe()["solver"]["status"] == "maximum iterations reached"


def test_reset_continues_from_the_commanded_counts(ctx: ControlContext) -> None:
    ctl = MpcController(ctx)
    ref = HoldReference(np.array([8.0, 0.0, 0.0]), np.eye(3))
    closed_loop(ctl, ref, np.zeros(6), 20)
    elsewhere = counts_of(ctx, [-0.3, 0.2, 0.1, -0.2, 0.4, 3.0])
    ctl.reset(make_input(1.0, ref, elsewhere))
    out = ctl.step(make_input(1.0, ref, elsewhere))
    assert np.all(np.abs(out - elsewhere) <= ctx.max_counts_per_s * PERIOD * (1 + 1e-9))


def test_describe_is_json_and_reports_the_solver(ctx: ControlContext) -> None:
    ctl = MpcController(ctx, name="mpc-test", horizon=5, q_rot=0.5)
    closed_loop(ctl, Circle(), np.zeros(6), 5)
    d = json.loads(json.dumps(ctl.describe()))
    assert (d["name"], d["kind"], d["period_s"], d["horizon"]) == ("mpc-test", "mpc", PERIOD, 5)
    assert d["weights"]["q_rot"] == 0.5 and d["weights"]["rot_scale_mm"] == ctx.rot_scale_mm
    assert d["solver"]["status"] in ("solved", "solved inaccurate")
    assert d["solver"]["iterations"] >= 1
    assert d["timing"]["steps"] == 5


@pytest.mark.parametrize("kwargs", [dict(horizon=0), dict(horizon=2.5), dict(period_s=0.0),
                                    dict(p_du=-1.0), dict(q_pos=0.0, q_rot=0.0),
                                    dict(q_rot=math.nan), dict(eps=0.0), dict(max_iter=0),
                                    dict(time_limit_s=-1.0)])
def test_bad_parameters_raise(ctx: ControlContext, kwargs: dict[str, float]) -> None:
    with pytest.raises(ControllerError):
        MpcController(ctx, **kwargs)
