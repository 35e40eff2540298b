"""The controller runner on the in-process rig: motions, hot swap, shadow, fallback, deadline."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest

from controllers.base import ControlContext, ControllerError, HoldReference
from controllers.jacobian import JacobianController
from controllers.kinematics import counts_to_joints, fk
from controllers.trajectory import PoseMove
from controllers.trajectory import CountsPath
from daemon.control import ControllerRunner, Motion
from daemon.controllers import builtin_controllers
from daemon.robot import CommandError, RobotState


class Failing:
    """A controller whose steps fail on demand (stands in for a broken model)."""

    kind = "gru"

    def __init__(self, ctx: ControlContext, name: str = "broken", fail: bool = True) -> None:
        self.inner = JacobianController(ctx, name=name)
        self.name, self.period_s, self.fail = name, self.inner.period_s, fail
        self.steps = 0

    def reset(self, inp) -> None:
        self.inner.reset(inp)

    def step(self, inp):
        self.steps += 1
        if self.fail:
            raise ControllerError("non-finite output")
        return self.inner.step(inp)

    def describe(self) -> dict:
        return {"name": self.name, "kind": self.kind}


class Hanging(Failing):
    """A controller whose inference never returns until released."""

    def __init__(self, ctx: ControlContext) -> None:
        super().__init__(ctx, "hanging", fail=False)
        self.entered, self.release = threading.Event(), threading.Event()

    def step(self, inp):
        self.entered.set()
        self.release.wait(30.0)
        return super().step(inp)


class Slow(Failing):
    """A controller whose steps take 1.5 periods: of its own CPU, or waiting (as when the
    daemon's other threads hold the GIL on a loaded host)."""

    def __init__(self, ctx: ControlContext, busy: bool) -> None:
        super().__init__(ctx, "slow", fail=False)
        self.busy = busy

    def step(self, inp):
        if self.busy:
            end = time.thread_time() + 1.5 * self.period_s
            while time.thread_time() < end:
                pass
        else:
            threading.Event().wait(1.5 * self.period_s)
        return super().step(inp)


@pytest.fixture
def runner(rig) -> Iterator[ControllerRunner]:
    rig.enable()
    ctx = ControlContext.from_config(rig.config)
    r = ControllerRunner(rig.robot, ctx, rig.config.controllers, lambda: None)
    for c in builtin_controllers(ctx, rig.config.controllers):
        r.add(c)
    r.request_activate("jacobian")
    r.start()
    yield r
    r.stop()


def _model_pose(runner: ControllerRunner) -> tuple[np.ndarray, np.ndarray]:
    goals, _ = runner.robot.kinematic_commands()
    ctx = runner.ctx
    return fk(counts_to_joints(np.asarray(goals), ctx.geometry, ctx.counts_per_unit), ctx.geometry)


def _move(runner: ControllerRunner, target, duration: float = 1.5) -> Motion:
    p0, R0 = _model_pose(runner)
    ref = PoseMove(p0, R0, np.asarray(target, dtype=float), R0, time.monotonic() + 0.04, duration)
    motion = Motion("move_to", reference=ref, settle_s=0.2)
    runner.start_motion(motion)
    return motion


def _wait(rig, event: threading.Event, seconds: float) -> bool:
    return rig.wait_for(event.is_set, cycles=int(seconds * rig.config.bus.cycle_hz))


def _limit_violations(rig) -> int:
    return sum(a.limiter.violations for a in rig.robot.axes)


@pytest.mark.parametrize("name", ["jacobian", "mpc"])
def test_a_move_reaches_the_target_on_the_model_within_every_limit(rig, runner, name) -> None:
    assert _wait(rig, runner.request_activate(name), 1.0)
    motion = _move(runner, [2.0, 6.0, 1.5])
    assert _wait(rig, motion.done, 6.0) and motion.error is None, motion.error
    p, _ = _model_pose(runner)
    assert np.linalg.norm(p - [2.0, 6.0, 1.5]) < 0.05
    assert rig.wait_for(lambda: all(abs(a.drive.position - a.profile.goal) < 50
                                    for a in rig.robot.axes[:6]))
    assert _limit_violations(rig) == 0 and rig.state() is RobotState.ENABLED
    assert not rig.robot.streaming                        # the axes are back to holding


def test_hot_swap_mid_motion_is_bumpless_and_the_motion_finishes(rig, runner) -> None:
    motion = _move(runner, [-2.0, 8.0, 2.0], duration=2.0)
    assert rig.wait_for(lambda: motion.steps >= 20)
    for name in ("mpc", "jacobian", "mpc"):
        assert _wait(rig, runner.request_activate(name), 1.0)
    assert _wait(rig, motion.done, 6.0) and motion.error is None, motion.error
    assert motion.controller == "mpc"
    assert _limit_violations(rig) == 0                    # no jump at any of the swaps


def test_a_failing_controller_falls_back_to_jacobian_and_the_motion_goes_on(rig, runner) -> None:
    runner.add(Failing(runner.ctx))
    assert _wait(rig, runner.request_activate("broken"), 1.0)
    motion = _move(runner, [1.0, 5.0, 0.0])
    assert _wait(rig, motion.done, 6.0) and motion.error is None, motion.error
    assert runner.active.name == "jacobian" and motion.controller == "jacobian"
    assert runner.fallbacks[0]["from"] == "broken" and runner.fallbacks[0]["to"] == "jacobian"
    assert "non-finite" in runner.fallbacks[0]["reason"]


def test_when_the_fallback_fails_too_the_robot_holds(rig, runner) -> None:
    runner.controllers["jacobian"] = Failing(runner.ctx, name="jacobian")
    assert _wait(rig, runner.request_activate("jacobian"), 1.0)
    before = [a.profile.goal for a in rig.robot.axes]
    motion = _move(runner, [1.0, 5.0, 0.0])
    assert _wait(rig, motion.done, 3.0)
    assert "holding position" in motion.error
    assert runner.fallbacks[-1]["to"] == "hold"
    assert rig.state() is RobotState.ENABLED and not rig.robot.streaming
    assert [a.profile.goal for a in rig.robot.axes] == pytest.approx(before, abs=1)


def test_a_hung_controller_trips_the_inference_deadline_fault(rig, runner) -> None:
    hanging = Hanging(runner.ctx)
    runner.add(hanging)
    assert _wait(rig, runner.request_activate("hanging"), 1.0)
    motion = _move(runner, [1.0, 5.0, 0.0])
    try:
        assert _wait(rig, hanging.entered, 2.0)
        assert rig.wait_for(lambda: rig.state() is RobotState.FAULT, cycles=1000)
        assert "controller_deadline" in rig.fault_codes()
    finally:
        hanging.release.set()
    assert _wait(rig, motion.done, 2.0) and "FAULT" in motion.error
    assert not rig.robot.streaming


def _move_with_slow(rig, runner: ControllerRunner, busy: bool, duration: float
                    ) -> tuple[Slow, Motion]:
    slow = Slow(runner.ctx, busy=busy)
    runner.add(slow)
    assert _wait(rig, runner.request_activate("slow"), 1.0)
    motion = _move(runner, [1.0, 5.0, 0.0], duration=duration)
    assert _wait(rig, motion.done, 8.0) and motion.error is None, motion.error
    return slow, motion


def test_a_controller_that_needs_more_cpu_than_its_period_falls_back(rig, runner) -> None:
    slow, _ = _move_with_slow(rig, runner, busy=True, duration=3.0)
    assert runner.fallbacks[0]["from"] == "slow" and runner.fallbacks[0]["to"] == "jacobian"
    assert "inference deadline" in runner.fallbacks[0]["reason"]
    assert slow.steps == 10                      # exactly LATE_STEPS_FAIL late steps


def test_a_controller_kept_waiting_past_its_period_is_not_failed(rig, runner) -> None:
    slow, motion = _move_with_slow(rig, runner, busy=False, duration=1.0)
    assert runner.fallbacks == [] and motion.controller == "slow" and slow.steps >= 20


def test_shadow_runs_beside_and_drives_nothing(rig, runner) -> None:
    runner.add(Failing(runner.ctx, name="candidate", fail=False))
    runner.set_shadow("candidate")
    motion = _move(runner, [2.0, 6.0, 0.0])
    assert _wait(rig, motion.done, 6.0) and motion.error is None
    shadow = runner.status()["shadow"]
    assert shadow["name"] == "candidate" and shadow["samples"] >= 20
    assert shadow["max_mm"] < 0.01              # the same law: no divergence
    assert runner.active.name == "jacobian" and runner.controllers["candidate"].steps >= 20


def test_an_estop_ends_the_motion_and_nothing_resumes(rig, runner) -> None:
    motion = _move(runner, [-3.0, 9.0, 0.0], duration=3.0)
    assert rig.wait_for(lambda: motion.steps >= 10)
    rig.robot.estop("test")
    assert _wait(rig, motion.done, 2.0) and "ESTOP" in motion.error
    assert not rig.robot.streaming
    with pytest.raises(CommandError):
        runner.start_motion(Motion("move_to", reference=HoldReference(np.zeros(3), np.eye(3))))


def test_jog_of_a_kinematic_axis_is_refused_during_a_motion(rig, runner) -> None:
    motion = _move(runner, [-1.0, 6.0, 0.0], duration=2.0)
    assert rig.wait_for(lambda: motion.steps >= 5)
    with pytest.raises(CommandError, match="task-space motion is running"):
        rig.robot.jog("prox_0", 100)
    rig.robot.jog("forceps", 100)                       # not a kinematic axis
    assert _wait(rig, motion.done, 6.0)


def _follow_counts_path(rig, runner: ControllerRunner) -> np.ndarray:
    """A 1.5 s motor-space path from the present goals, followed to its end; its target."""
    goals, _ = rig.robot.kinematic_commands()
    target = np.array(goals) + [20000, -20000, 10000, 0, 500, 100000]
    path = CountsPath(time.monotonic() + 0.04, np.array([0.0, 1.5]), np.vstack([goals, target]))
    motion = Motion("move_counts", path=path, settle_s=0.2)
    runner.start_motion(motion)
    assert _wait(rig, motion.done, 5.0) and motion.error is None
    return target


def test_a_counts_path_is_followed_through_the_stream(rig, runner) -> None:
    target = _follow_counts_path(rig, runner)
    assert rig.robot.kinematic_commands()[0] == pytest.approx(list(target), abs=2)
    assert _limit_violations(rig) == 0


class Recording(Failing):
    """A working controller that keeps the drive lag of each input it was given."""

    def __init__(self, ctx: ControlContext) -> None:
        super().__init__(ctx, "recording", fail=False)
        self.lags: list[float | None] = []

    def step(self, inp):
        self.lags.append(inp.drive_lag_s)
        return super().step(inp)


def test_the_drives_lag_is_measured_while_streaming_and_handed_to_the_controllers(
        rig, runner) -> None:
    assert runner.status()["drive_lag_s"] is None              # nothing has moved yet
    _follow_counts_path(rig, runner)
    lag = runner.status()["drive_lag_s"]
    assert lag is not None and 0.0 < lag < 0.2, lag           # the TPDOs trail the goals
    recording = Recording(runner.ctx)
    runner.add(recording)
    assert _wait(rig, runner.request_activate("recording"), 1.0)
    moved = _move(runner, [1.0, 7.0, 1.0])
    assert _wait(rig, moved.done, 6.0) and moved.error is None, moved.error
    assert recording.lags and all(x is not None and 0.0 < x < 0.2 for x in recording.lags)


class RefusesToStart(Failing):
    """A model whose warm-up output already trips a guard."""

    def __init__(self, ctx: ControlContext) -> None:
        super().__init__(ctx, "refuses", fail=False)

    def reset(self, inp) -> None:
        raise ControllerError("warm-up output is not finite")


def test_a_swap_the_new_controller_refuses_keeps_the_old_one(rig, runner) -> None:
    runner.add(RefusesToStart(runner.ctx))
    motion = _move(runner, [1.0, 6.0, 0.0], duration=2.0)
    assert rig.wait_for(lambda: motion.steps >= 5)
    assert _wait(rig, runner.request_activate("refuses"), 1.0)
    assert runner.active.name == "jacobian" and "not finite" in runner.swap_errors["refuses"]
    assert _wait(rig, motion.done, 6.0) and motion.error is None
