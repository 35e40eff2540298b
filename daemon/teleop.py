"""A teleoperation session: the haptic master drives the tip through the active controller.

Its own thread at ``teleop.rate_hz``: read the master, map it (controllers.teleop), publish
the desired pose as the running motion's reference (the controller runner steps the active
controller on it at its own rate, and the 250 Hz cycle applies every limit), command the
forceps, send the boundary force back. The session ends, with the master's force zeroed, on
``teleop.stop``, when the robot leaves ENABLED, or when the motion ends for any other reason
(a controller fallback to hold, a fault); it never restarts by itself.

A master that goes silent or invalid (``teleop.stale_s``) disengages at once: the tip holds,
the force is zero, and the operator re-engages by clutching once the samples are back.
"""

from __future__ import annotations

import math
import threading
import time
from typing import Any

import numpy as np
import structlog

from controllers.kinematics import FloatArray
from controllers.teleop import TeleopCommand, TeleopMapping
from daemon.control import ControllerRunner, Motion
from daemon.robot import CommandError, Robot
from hal.haptic.base import HapticMaster, HapticSample

log = structlog.get_logger(__name__)

LIVENESS = "haptic"


class LiveReference:
    """The teleop's latest desired pose as a controller reference (one attribute swap per
    update, so the runner thread always reads a consistent pair)."""

    end_time = math.inf

    def __init__(self, position: FloatArray, rotation: FloatArray) -> None:
        self._pose = (position, rotation)

    def set(self, position: FloatArray, rotation: FloatArray) -> None:
        self._pose = (position, rotation)

    def pose(self, t: float) -> tuple[FloatArray, FloatArray]:
        return self._pose


class ForcepsMap:
    """Gripper opening 0..1 → forceps counts between ``closed`` and ``open``."""

    def __init__(self, axis: str, closed: float, open_: float) -> None:
        self.axis, self.closed, self.open = axis, closed, open_

    def counts(self, gripper: float) -> float:
        return self.closed + min(max(gripper, 0.0), 1.0) * (self.open - self.closed)


class TeleopSession:
    def __init__(self, robot: Robot, runner: ControllerRunner, master: HapticMaster,
                 mapping: TeleopMapping, forceps: ForcepsMap | None, rate_hz: float,
                 stale_s: float) -> None:
        self.robot = robot
        self.runner = runner
        self.master = master
        self.mapping = mapping
        self.forceps = forceps
        self.period_s = 1.0 / rate_hz
        self.stale_s = stale_s
        self.reference = LiveReference(mapping.position, mapping.rotation)
        self.motion = Motion("teleop", reference=self.reference, settle_s=0.0)
        self.steps = 0
        self.engaged_steps = 0
        self.last_valid: float | None = None
        self.last_command: TeleopCommand | None = None
        self.ended: str | None = None
        self.forceps_errors = 0
        self._ending = False
        self._stop = threading.Event()
        self._end_lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name="teleop", daemon=True)

    def start(self) -> None:
        """Take the kinematic axes (raises CommandError when that is refused) and run."""
        self.runner.start_motion(self.motion)
        self.robot.liveness.register(LIVENESS, self.stale_s, "teleop disengages: the tip holds, "
                                     "zero force; clutch to re-engage", lambda: self.last_valid)
        self._thread.start()

    def stop(self, reason: str = "teleop.stop") -> None:
        self._stop.set()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(2.0)
        self._end(reason)

    @property
    def running(self) -> bool:
        return self.ended is None

    def _run(self) -> None:
        deadline = time.monotonic()
        while not self._stop.is_set():
            if self.motion.done.is_set():
                self._end(f"motion ended: {self.motion.error or 'done'}")
                return
            try:
                self._step(time.monotonic())
            except Exception as exc:            # a broken master must not leave force applied
                log.exception("teleop.step_failed", error=str(exc))
                self.runner.cancel(f"teleop error: {exc}")
                self._end(f"teleop error: {exc}")
                return
            deadline += self.period_s
            now = time.monotonic()
            if deadline < now - self.period_s:   # far behind (a stall): resynchronise
                deadline = now
            self._stop.wait(max(0.0, deadline - now))

    def _step(self, now: float) -> None:
        sample = self.master.read()
        if self._usable(sample, now):
            self.last_valid = now
            cmd = self.mapping.step(sample.t, sample.position, sample.rotation, sample.gripper,
                                    sample.operator_present, sample.clutch)
        else:
            cmd = self.mapping.hold()
        self.reference.set(cmd.position, cmd.rotation)
        self.master.set_force(cmd.force)
        if cmd.engaged and self.forceps is not None:
            self._command_forceps(cmd.gripper)
        self.last_command = cmd
        self.steps += 1
        self.engaged_steps += cmd.engaged

    def _usable(self, sample: HapticSample, now: float) -> bool:
        return sample.valid and now - sample.t <= self.stale_s

    def _command_forceps(self, gripper: float) -> None:
        assert self.forceps is not None
        try:
            self.robot.move_axis(self.forceps.axis, round(self.forceps.counts(gripper)))
        except CommandError:
            self.forceps_errors += 1            # the robot left ENABLED: the motion ends too

    def _end(self, reason: str) -> None:
        """Release everything, then publish ``ended``: a reader that sees the session
        ended also sees the master closed and zero force."""
        with self._end_lock:                    # the thread and teleop.stop may both end it
            if self._ending:
                return
            self._ending = True
        self.runner.cancel(reason)
        self.robot.liveness.unregister(LIVENESS)
        try:
            self.master.set_force(np.zeros(3))
        finally:
            self.master.close()
            self.ended = reason
        log.info("teleop.ended", reason=reason, steps=self.steps)

    def status(self) -> dict[str, Any]:
        cmd = self.last_command
        return {
            "running": self.running, "ended": self.ended, "master": self.master.status(),
            "scale": self.mapping.scale, "engaged": bool(cmd and cmd.engaged),
            "at_boundary": bool(cmd and cmd.at_boundary),
            "force_n": None if cmd is None else [round(float(v), 3) for v in cmd.force],
            "desired": None if cmd is None else {"position": cmd.position.round(4).tolist()},
            "steps": self.steps, "engaged_steps": self.engaged_steps,
            "forceps_errors": self.forceps_errors,
        }
