"""The controller runner: the active controller at its period, hot swap, shadow, fallback.

Its own thread, ticking at ``controllers.runner_hz`` with absolute deadlines; each
controller steps every ``round(period · runner_hz)`` ticks and its target is handed to the
robot's setpoint stream, which the 250 Hz cycle interpolates and passes through every limit.
The cycle never waits for a controller, and a controller that stops feeding the stream
(hung inference) trips the stream's own deadline in the cycle: FAULT.
Under SCHED_FIFO (``controllers.runner_realtime_priority``, below the cycle and its bus
reader): at normal priority a loaded machine kept it off a core for more than that deadline
(FAULT in the middle of a motion, docs/bench.md), and a runner preempted while it holds the
interpreter lock stalls the cycle with it.

* Swaps (``activate``) happen between two ticks: the new controller is reset from the
  measured history first (bumpless), then replaces the old one; no cycle is involved.
* A shadow controller steps beside the active one on the same inputs, drives nothing, and
  its divergence from the active output is kept for ``status``.
* Fallback chain on a failed step (exception, non-finite or oversize output, ten steps in
  a row over the inference deadline: more CPU than the period, or four periods of wall
  time): the active controller → the Jacobian controller → hold (the motion ends with an
  error and the axes hold their last target) → FAULT if even the stream goes unfed. Each
  step is logged.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
import structlog

from controllers.base import ControlContext, ControlInput, Controller, ControllerError, Reference
from controllers.drive_lag import DriveLagEstimator
from controllers.kinematics import KINEMATIC_AXES, FloatArray, counts_to_joints, fk, pose_error
from controllers.trajectory import CountsPath
from daemon.config import ControllersConfig
from daemon.realtime import request_fifo
from daemon.robot import CommandError, Robot, RobotState

log = structlog.get_logger(__name__)

HISTORY_S = 5.0                  # commanded-counts history kept for warm-ups
FALLBACK = "jacobian"
LATE_STEPS_FAIL = 10             # late steps in a row = a controller that cannot keep up
#                                  (late steps are still used; the stream's own deadline in
#                                  the cycle catches a real hang)
LATE_WALL_PERIODS = 4.0          # a step is late when its own CPU time exceeds the period, or
#                                  its wall time this many periods: on a loaded host the
#                                  daemon's other threads hold the GIL for a step's length, and
#                                  the fallback would be starved alike
TrackerPose = Callable[[], "tuple[FloatArray, FloatArray, float] | None"]   # (p, R, age_s)


@dataclass
class Motion:
    """One move_to / track / move_counts in progress."""

    label: str
    reference: Reference | None = None
    path: CountsPath | None = None
    settle_s: float = 0.3
    done: threading.Event = field(default_factory=threading.Event)
    error: str | None = None
    controller: str | None = None
    steps: int = 0
    started: float = field(default_factory=time.monotonic)
    finished: float | None = None

    @property
    def end_time(self) -> float:
        ref = self.reference if self.reference is not None else self.path
        assert ref is not None
        return ref.end_time + self.settle_s


@dataclass
class Divergence:
    """How far a shadow controller's output is from the active one's (nominal model)."""

    samples: int = 0
    sum_sq_mm: float = 0.0
    max_mm: float = 0.0
    max_deg: float = 0.0
    last_mm: float | None = None
    max_counts: float = 0.0
    failures: int = 0

    def add(self, ctx: ControlContext, active: FloatArray, shadow: FloatArray) -> None:
        pa, Ra = fk(counts_to_joints(active, ctx.geometry, ctx.counts_per_unit), ctx.geometry)
        ps, Rs = fk(counts_to_joints(shadow, ctx.geometry, ctx.counts_per_unit), ctx.geometry)
        e = pose_error(pa, Ra, ps, Rs)
        d = float(np.linalg.norm(e[:3]))
        self.samples += 1
        self.sum_sq_mm += d * d
        self.max_mm = max(self.max_mm, d)
        self.max_deg = max(self.max_deg, math.degrees(float(np.linalg.norm(e[3:]))))
        self.max_counts = max(self.max_counts, float(np.max(np.abs(active - shadow))))
        self.last_mm = d

    def summary(self) -> dict[str, Any]:
        rms = math.sqrt(self.sum_sq_mm / self.samples) if self.samples else None
        return {"samples": self.samples, "rms_mm": None if rms is None else round(rms, 4),
                "max_mm": round(self.max_mm, 4), "max_deg": round(self.max_deg, 4),
                "last_mm": None if self.last_mm is None else round(self.last_mm, 4),
                "max_counts": round(self.max_counts, 1), "failures": self.failures}


class ControllerRunner:
    def __init__(self, robot: Robot, ctx: ControlContext, cfg: ControllersConfig,
                 tracker_pose: TrackerPose, on_change: Callable[[], None] | None = None) -> None:
        self.robot, self.ctx, self.cfg = robot, ctx, cfg
        self._tracker_pose = tracker_pose
        self._on_change = on_change or (lambda: None)
        self.tick_s = 1.0 / cfg.runner_hz
        self.controllers: dict[str, Controller] = {}
        self.active: Controller | None = None
        self.shadow: Controller | None = None
        self.divergence = Divergence()
        self.motion: Motion | None = None
        self.history: deque[list[float]] = deque(maxlen=int(HISTORY_S * cfg.runner_hz))
        self.drive_lag = DriveLagEstimator(ctx.max_counts_per_s)
        self.ticks = 0
        self.late_ticks = 0
        self.fallbacks: list[dict[str, Any]] = []
        self.swap_errors: dict[str, str] = {}      # name -> why its last activation was refused
        self._late_steps: dict[str, int] = {}      # consecutive overrunning steps per controller
        self.last_tick: float | None = None
        self.realtime = False                # granted SCHED_FIFO (set by the thread itself)
        self._lock = threading.Lock()
        self._pending_active: tuple[Controller, threading.Event] | None = None
        self._needs_reset = False            # a new motion: reset the active controller first
        self._shadow_needs_reset = False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="controller", daemon=True)

    # ------------------------------------------------------------------- registry (API side)
    def add(self, controller: Controller) -> None:
        with self._lock:
            if controller.name in self.controllers:
                raise ValueError(f"a controller named {controller.name!r} is already loaded")
            self.controllers[controller.name] = controller

    def get(self, name: str) -> Controller:
        try:
            return self.controllers[name]
        except KeyError:
            raise KeyError(f"unknown controller {name!r}; loaded: "
                           f"{', '.join(sorted(self.controllers))}") from None

    def request_activate(self, name: str) -> threading.Event:
        """Ask for a swap at the next tick boundary; the event is set once it happened."""
        controller = self.get(name)
        done = threading.Event()
        self.swap_errors.pop(name, None)
        with self._lock:
            if self.active is None or not self._thread.is_alive():
                self.active = controller
                done.set()
            else:
                self._pending_active = (controller, done)
        return done

    def set_shadow(self, name: str | None) -> None:
        with self._lock:
            self.shadow = None if name is None else self.get(name)
            self.divergence = Divergence()
            self._shadow_needs_reset = True

    def period_ticks(self, controller: Controller) -> int:
        return max(1, int(round(controller.period_s / self.tick_s)))

    def start_motion(self, motion: Motion) -> None:
        """Take the kinematic axes (robot.begin_stream) and run ``motion`` from the next tick."""
        with self._lock:
            if self.motion is not None and not self.motion.done.is_set():
                raise CommandError(f"a {self.motion.label} is already running")
            active = self.active
            ticks = self.period_ticks(active) if active is not None else 1
            deadline = ticks * self.tick_s * self.cfg.deadline_periods + 0.2
            self.robot.begin_stream(deadline)
            motion.controller = None if motion.path is not None else getattr(active, "name", None)
            self._needs_reset = True
            self.motion = motion
        self._on_change()

    def cancel(self, reason: str) -> None:
        with self._lock:
            motion = self.motion
        if motion is not None and not motion.done.is_set():
            self._finish(motion, reason)

    # ------------------------------------------------------------------- thread
    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(2.0)

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def _run(self) -> None:
        self.realtime = request_fifo(self.cfg.runner_realtime_priority, "controller")
        deadline = time.monotonic()
        while not self._stop.is_set():
            deadline += self.tick_s
            now = time.monotonic()
            if deadline > now:
                self._stop.wait(deadline - now)
            else:
                self.late_ticks += 1
                if now - deadline > self.tick_s:      # far behind (a stall): resynchronise
                    deadline = now
            try:
                self._tick(time.monotonic())
            except Exception as exc:                 # never let the runner die silently
                log.exception("controller.tick_failed", error=str(exc))
                motion = self.motion
                if motion is not None and not motion.done.is_set():
                    self._finish(motion, f"controller runner error: {exc}")

    def _input(self, now: float, reference: Reference) -> ControlInput:
        tp = self._tracker_pose()
        p, R, age = (None, None, None) if tp is None else tp
        goals, measured = self.robot.kinematic_commands()
        return ControlInput(t=now, reference=reference,
                            measured_counts=np.asarray(measured, dtype=float),
                            history=np.asarray(self.history, dtype=float),
                            history_period_s=self.tick_s, tracker_position=p,
                            tracker_rotation=R, tracker_age_s=age,
                            drive_lag_s=self.drive_lag.lag_s)

    def _tick(self, now: float) -> None:
        goals, measured = self.robot.kinematic_commands()
        self.history.append(goals)
        if self.robot.state is RobotState.ENABLED and self.robot.streaming:
            self.drive_lag.update(now, np.asarray(goals), np.asarray(measured, dtype=float))
        else:                               # holding or stopped: the goals are not a path
            self.drive_lag.forget_previous()
        self.ticks += 1
        self.last_tick = now
        motion = self.motion
        self._swap_if_asked(now, motion)
        if motion is None or motion.done.is_set():
            return
        if self.robot.state is not RobotState.ENABLED or not self.robot.streaming:
            self._finish(motion, f"stopped: the robot is {self.robot.state.value}")
            return
        if now >= motion.end_time:
            self._finish(motion, None)
            return
        if motion.path is not None:
            self._push(motion, motion.path.counts(now + self.tick_s), self.tick_s)
            return
        assert motion.reference is not None and self.active is not None
        if self._needs_reset:
            self._needs_reset = False
            self._start_controller(self._input(now, motion.reference), motion)
        if not motion.done.is_set() and self.ticks % self.period_ticks(self.active) == 0:
            self._step(now, motion)

    def _swap_if_asked(self, now: float, motion: Motion | None) -> None:
        with self._lock:
            pending, self._pending_active = self._pending_active, None
        if pending is None:
            return
        controller, done = pending
        if motion is not None and motion.reference is not None and not motion.done.is_set():
            try:
                self._reset(controller, self._input(now, motion.reference))
            except ControllerError as exc:         # refuse the swap; the old one keeps running
                self.swap_errors[controller.name] = str(exc)
                log.warning("controller.swap_refused", name=controller.name, error=str(exc))
                done.set()
                self._on_change()           # the API waits for it on change signals only
                return
            motion.controller = controller.name
        old = self.active
        self.active = controller
        done.set()
        log.info("controller.activated", name=controller.name,
                 previous=None if old is None else old.name, tick=self.ticks)
        self._on_change()

    def _start_controller(self, inp: ControlInput, motion: Motion) -> None:
        """Reset the active controller for a new motion; one that cannot start hands over
        to the fallback like a failed step."""
        assert self.active is not None
        try:
            self._reset(self.active, inp)
        except ControllerError as exc:
            fallback = self.controllers.get(FALLBACK)
            if fallback is None or fallback is self.active:
                self._finish(motion, f"controller {self.active.name} cannot start: {exc}")
                return
            self._record_fallback(self.active.name, FALLBACK, str(exc))
            self.active = fallback
            motion.controller = FALLBACK
            self._reset(fallback, inp)

    def _reset(self, controller: Controller, inp: ControlInput) -> None:
        controller.reset(inp)
        self._shadow_needs_reset = True           # the shadow restarts from the same state

    def _step(self, now: float, motion: Motion) -> None:
        assert motion.reference is not None
        inp = self._input(now, motion.reference)
        out = self._step_with_fallback(inp, motion)
        if out is None:
            return
        period = self.period_ticks(self.active) * self.tick_s   # type: ignore[arg-type]
        if self._push(motion, out, period):
            self._shadow_step(inp, out)

    def _push(self, motion: Motion, counts: FloatArray, duration_s: float) -> bool:
        if not self.robot.push_stream(list(counts), duration_s):
            self._finish(motion, f"stopped: the robot is {self.robot.state.value}")
            return False
        motion.steps += 1
        return True

    def _guarded(self, controller: Controller, inp: ControlInput) -> FloatArray:
        t0, cpu0 = time.perf_counter(), time.thread_time()
        out = np.asarray(controller.step(inp), dtype=float)
        took, cpu = time.perf_counter() - t0, time.thread_time() - cpu0
        timer = getattr(controller, "timer", None)
        if timer is not None:
            timer.add(took)
        if out.shape != (6,) or not np.all(np.isfinite(out)):
            raise ControllerError(f"output is not 6 finite counts: {out!r}")
        period = self.period_ticks(controller) * self.tick_s
        self._check_deadline(controller.name, period, took, cpu)
        step = np.abs(out - inp.commanded_counts)
        room = self.ctx.max_counts_per_s * period * 1.05
        if np.any(step > room):
            i = int(np.argmax(step / room))
            raise ControllerError(f"step of {step[i]:.0f} counts on axis {i} exceeds the "
                                  f"{room[i]:.0f} the velocity limit allows per period")
        return out

    def _check_deadline(self, name: str, period: float, wall_s: float, cpu_s: float) -> None:
        """The inference deadline: LATE_STEPS_FAIL late steps in a row fail the controller."""
        is_late = cpu_s > period or wall_s > LATE_WALL_PERIODS * period
        late = self._late_steps.get(name, 0) + 1 if is_late else 0
        self._late_steps[name] = late
        if late >= LATE_STEPS_FAIL:
            raise ControllerError(f"{late} steps in a row over the inference deadline (period "
                                  f"{period * 1e3:.0f} ms; last step {cpu_s * 1e3:.1f} ms CPU, "
                                  f"{wall_s * 1e3:.1f} ms wall)")

    def _step_with_fallback(self, inp: ControlInput, motion: Motion) -> FloatArray | None:
        active = self.active
        assert active is not None
        try:
            return self._guarded(active, inp)
        except ControllerError as exc:
            failed = active.name
            reason = str(exc)
        fallback = self.controllers.get(FALLBACK)
        if fallback is not None and fallback is not active:
            self._record_fallback(failed, FALLBACK, reason)
            self.active = fallback
            motion.controller = FALLBACK
            fallback.reset(inp)
            try:
                return self._guarded(fallback, inp)
            except ControllerError as exc:
                failed, reason = FALLBACK, str(exc)
        self._record_fallback(failed, "hold", reason)
        self._finish(motion, f"controller {failed} failed ({reason}); holding position")
        return None

    def _record_fallback(self, failed: str, to: str, reason: str) -> None:
        entry = {"from": failed, "to": to, "reason": reason, "time": time.time()}
        self.fallbacks.append(entry)
        del self.fallbacks[:-20]
        log.warning("controller.fallback", **entry)
        self._on_change()

    def _shadow_step(self, inp: ControlInput, active_out: FloatArray) -> None:
        shadow = self.shadow
        if shadow is None:
            return
        try:
            if self._shadow_needs_reset:
                self._shadow_needs_reset = False
                shadow.reset(inp)
            out = self._guarded(shadow, inp)
        except ControllerError as exc:
            self.divergence.failures += 1
            log.info("controller.shadow_failed", name=shadow.name, error=str(exc))
            return
        self.divergence.add(self.ctx, active_out, out)

    def _finish(self, motion: Motion, error: str | None) -> None:
        motion.error = error
        motion.finished = time.monotonic()
        self.robot.end_stream()
        motion.done.set()
        if error is None:
            log.info("motion.done", label=motion.label, controller=motion.controller,
                     steps=motion.steps, seconds=round(motion.finished - motion.started, 3))
        else:
            log.warning("motion.failed", label=motion.label, controller=motion.controller,
                        error=error)
        self._on_change()

    # ------------------------------------------------------------------- status
    def status(self) -> dict[str, Any]:
        active, shadow, motion = self.active, self.shadow, self.motion
        lag = self.drive_lag.lag_s
        return {
            "active": None if active is None else active.name,
            "kind": None if active is None else active.kind,
            "period_s": None if active is None else self.period_ticks(active) * self.tick_s,
            "loaded": sorted(self.controllers),
            "shadow": None if shadow is None else {"name": shadow.name,
                                                   **self.divergence.summary()},
            "motion": None if motion is None else {
                "label": motion.label, "running": not motion.done.is_set(),
                "reference_t0": getattr(motion.reference or motion.path, "t0", None),
                "controller": motion.controller, "steps": motion.steps, "error": motion.error},
            "fallbacks": list(self.fallbacks[-5:]),
            "runner": {"rate_hz": self.cfg.runner_hz, "ticks": self.ticks,
                       "late_ticks": self.late_ticks, "alive": self.alive,
                       "realtime": self.realtime},
            "drive_lag_s": None if lag is None else round(lag, 4),
            "geometry": self.ctx.geometry.to_dict(),
            "limits_counts": {"axes": list(KINEMATIC_AXES),
                              "min": self.ctx.min_counts.tolist(),
                              "max": self.ctx.max_counts.tolist(),
                              "max_per_s": self.ctx.max_counts_per_s.tolist()},
        }

    def describe_all(self) -> list[dict[str, Any]]:
        active, shadow = self.active, self.shadow
        return [{**c.describe(), "name": name, "active": c is active, "shadow": c is shadow,
                 "period_s": self.period_ticks(c) * self.tick_s}
                for name, c in sorted(self.controllers.items())]
