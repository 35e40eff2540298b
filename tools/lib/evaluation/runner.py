"""Drives the daemon through the tasks and samples what it reports (tools/evaluate).

Per controller, task and run: ``controller.activate`` (every run again: a fallback leaves the
daemon on the Jacobian), ``move_to`` the common home pose, then per leg ``move_to`` its first
pose and ``track`` its points on one connection while a second connection samples ``status``
at ``SAMPLE_HZ`` (the tracker's pose and the twin's truth). The sample time is the middle of
each ``status`` round trip; ``status`` carries no sample time of its own. The track's
``controller.motion.reference_t0`` (the daemon's CLOCK_MONOTONIC, shared by every process on
the machine) places the samples on the reference.
"""

from __future__ import annotations

import math
import re
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from controllers.kinematics import FloatArray, matrix_to_quaternion, quaternion_to_matrix, so3_log
from daemon.client import ApiClient, ApiError, motion_timeout
from tools.lib.evaluation import run_in
from tools.lib.evaluation.tasks import HOME, Leg, Task

SAMPLE_HZ = 20.0
ERR_LIMIT = -32002             # daemon/motion_api.py: a limit (dome, reach, velocity, ...)
MOVE_MM_S = 3.0                # move_to between legs (not evaluated): gentle
MOVE_DEG_S = 15.0
MIN_MOVE_S = 2.0
RECOVERY_CHECK_S = 1.0         # after reset + enable, the robot must stay ENABLED this long
_NEEDS = re.compile(r"allow at least ([0-9.]+) s")
_NAN_POSE = (np.full(3, math.nan), np.full((3, 3), math.nan))


class EvaluationError(RuntimeError):
    """Something that ends the evaluation; the message says what to do."""


@dataclass
class LegRecord:
    """The samples of one ``track`` call. Arrays are NaN where the pose was not reported."""

    leg: Leg
    reference_t0: float
    t: FloatArray              # (n,) monotonic s
    tracker_p: FloatArray      # (n, 3) mm
    tracker_R: FloatArray      # (n, 3, 3)
    truth_p: FloatArray
    truth_R: FloatArray
    controller: str | None     # the motion's controller at its end (a fallback shows here)
    drive_lag_s: float | None = None   # the daemon's estimate of the drives' lag at its end


@dataclass
class RunRecord:
    """One run of a task with a controller: its legs, and how it ended."""

    controller: str
    task: Task
    index: int
    legs: list[LegRecord] = field(default_factory=list)
    failure: str | None = None
    duration_s: float = 0.0
    fallbacks: list[str] = field(default_factory=list)   # the daemon's, during the run

    @property
    def problem(self) -> str | None:
        """Why the run does not count (it ended in an error, or the daemon fell back to
        another controller), or None."""
        if self.failure is not None:
            return f"run {self.index + 1}: {self.failure}"
        other = {rec.controller for rec in self.legs} - {self.controller}
        if other:
            why = "; ".join(dict.fromkeys(self.fallbacks))
            return (f"run {self.index + 1}: the daemon fell back to "
                    + ", ".join(sorted(map(str, other))) + (f" ({why})" if why else ""))
        return None


def _pose(value: dict[str, Any] | None) -> tuple[FloatArray, FloatArray]:
    if not value:
        return _NAN_POSE
    return np.asarray(value["position"], dtype=float), quaternion_to_matrix(value["quaternion"])


def controller_kinds(client: ApiClient, names: list[str]) -> dict[str, str]:
    """name -> kind for each requested controller; EvaluationError naming any not loaded."""
    listed = {c["name"]: c["kind"] for c in client.call("controller.list")}
    missing = [n for n in names if n not in listed]
    if missing:
        raise EvaluationError(
            f"controller(s) {', '.join(missing)} not loaded in the daemon (loaded: "
            f"{', '.join(listed)}); learned models are the .onnx files in models_onnx/ "
            "(tools/train makes them) or what controller.load added")
    return {n: listed[n] for n in names}


class Runner:
    """One daemon: ``client`` samples, ``motion`` makes the blocking motion calls.

    ``recover`` (sim only) brings the robot back to ENABLED after a run ended in a fault;
    without it such a run ends the evaluation (on hardware the operator decides).
    """

    def __init__(self, client: ApiClient, motion: ApiClient, sample_hz: float = SAMPLE_HZ,
                 recover: Callable[[], None] | None = None) -> None:
        self.client, self.motion, self.recover = client, motion, recover
        self.period_s = 1.0 / sample_hz
        self._last_target: tuple[FloatArray, FloatArray] | None = None

    @contextmanager
    def restoring_controller(self) -> Iterator[None]:
        """Leave the daemon with the controller it had."""
        before = self.client.call("status")["controller"]["active"]
        try:
            yield
        finally:
            if before is not None:
                try:
                    self.client.call("controller.activate", {"name": before})
                except (ApiError, OSError):
                    pass                # the daemon is gone or refuses: nothing to restore

    def attempts(self, controller: str, task: Task, index: int, retries: int
                 ) -> Iterator[RunRecord]:
        """Run ``index``, and again after a problem, up to ``retries`` times (on a busy
        machine the twin's timing faults are not the controller's); yields every attempt."""
        for _ in range(1 + retries):
            run = self.run(controller, task, index)
            yield run
            if run.problem is None:
                return

    def run(self, controller: str, task: Task, index: int) -> RunRecord:
        """One run of ``task`` with ``controller``; a run that ended in an error (a fault, a
        fallback to hold) is returned with ``failure`` set."""
        record = RunRecord(controller, task, index)
        started, wall_start = time.monotonic(), time.time()
        try:
            self.client.call("controller.activate", {"name": controller})
            self.move_to(np.asarray(HOME, dtype=float), np.eye(3))
            for leg in task.legs:
                self.move_to(leg.positions[0], leg.rotations[0])
                record.legs.append(self.track(leg))
        except ApiError as exc:
            if exc.code == ERR_LIMIT:
                raise EvaluationError(f"{task.name} with {controller}: {exc.message}"
                                      + (" (try a lower --speed)" if "velocity" in exc.message
                                         else "")) from None
            record.failure = self.recover_after(exc.message)
        record.duration_s = time.monotonic() - started
        record.fallbacks = [f"{f['from']} → {f['to']}: {f['reason']}"   # wall-clock stamps
                            for f in self.client.call("status")["controller"].get("fallbacks", [])
                            if f["time"] >= wall_start]
        return record

    def run_in(self, seconds: float) -> dict[str, Any]:
        """The tendon run-in (:mod:`tools.lib.evaluation.run_in`) that precedes a controller's
        runs; one that ends in a fault is recovered like a run and says so (``failure``)."""
        try:
            return run_in.run_in(self.client, self.motion, seconds)
        except ApiError as exc:
            return {"seconds": 0.0, "slider_travel_mm": 0.0,
                    "failure": self.recover_after(exc.message)}

    def recover_after(self, why: str) -> str:
        """Back to ENABLED if the robot left it; ``why`` with the faults that made it leave."""
        if self.client.call("status")["state"] == "ENABLED":
            return why
        why = f"{why} ({self._faults()})"
        if self.recover is None:
            raise EvaluationError(f"the robot left ENABLED: {why}")
        self.recover()
        self._last_target = None
        if not self._stays_enabled():
            raise EvaluationError(f"the robot does not stay ENABLED after reset and enable, its "
                                  f"cause is still there: {self._faults()} (first: {why})")
        return why

    def _faults(self) -> str:
        status = self.client.call("status")
        return f"{status['state']}: " + "; ".join(f["message"] for f in status["faults"][-2:])

    def _stays_enabled(self, seconds: float = RECOVERY_CHECK_S) -> bool:
        """A latched cause that is still there (a posture at a limit) faults again at once."""
        pause = threading.Event()
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            if self.client.call("status")["state"] != "ENABLED":
                return False
            pause.wait(0.05)
        return True

    def move_to(self, p: FloatArray, R: FloatArray) -> None:
        """Not evaluated, so slow and sure: a duration from the distance, and if the daemon
        still finds it too fast, the time its refusal names."""
        duration = self._move_duration(p, R)
        pose = {"position": p.tolist(), "quaternion": matrix_to_quaternion(R).tolist()}
        try:
            self.motion.call("move_to", {"pose": pose, "duration_s": duration},
                             timeout=motion_timeout(duration))
        except ApiError as exc:
            needed = _NEEDS.search(exc.message)
            if exc.code != ERR_LIMIT or needed is None:
                raise
            duration = float(needed.group(1)) * 1.2
            self.motion.call("move_to", {"pose": pose, "duration_s": duration},
                             timeout=motion_timeout(duration))
        self._last_target = (p, R)

    def _move_duration(self, p: FloatArray, R: FloatArray) -> float:
        if self._last_target is None:
            tracked = self.client.call("status")["tracker"]["pose"]
            here = _pose(tracked) if tracked else (np.asarray(HOME, dtype=float), np.eye(3))
        else:
            here = self._last_target
        dist = float(np.linalg.norm(p - here[0]))
        angle = math.degrees(float(np.linalg.norm(so3_log(R @ here[1].T))))
        return max(MIN_MOVE_S, dist / MOVE_MM_S + angle / MOVE_DEG_S)

    def track(self, leg: Leg) -> LegRecord:
        """``track`` the leg on the motion connection while sampling ``status`` here."""
        outcome: dict[str, Any] = {}

        def move() -> None:
            try:
                outcome["reply"] = self.motion.call("track", leg.track_params(),
                                                    timeout=motion_timeout(leg.duration_s))
            except Exception as exc:            # handed to the sampling thread below
                outcome["error"] = exc

        worker = threading.Thread(target=move, name="evaluate-track", daemon=True)
        t, tracker, truth = [], [], []
        worker.start()
        due = time.monotonic()
        while worker.is_alive():
            before = time.monotonic()
            status = self.client.call("status")
            after = time.monotonic()
            t.append(0.5 * (before + after))
            tracker.append(_pose(status["tracker"]["pose"]))
            truth.append(_pose((status.get("sim") or {}).get("true_tip_pose")))
            due = max(due + self.period_s, after)   # after a stall: no burst to catch up
            worker.join(max(0.0, due - time.monotonic()))
        if "error" in outcome:
            raise outcome["error"]
        self._last_target = (leg.positions[-1], leg.rotations[-1])
        controller = self.client.call("status")["controller"]
        motion = controller.get("motion") or {}
        t0 = motion.get("reference_t0")
        if motion.get("label") != "track" or t0 is None:
            raise EvaluationError("the daemon reports no controller.motion.reference_t0 for the "
                                  "track (a desectd older than tools/evaluate?)")
        return LegRecord(leg, float(t0), np.array(t),
                         np.array([p for p, _ in tracker]), np.array([R for _, R in tracker]),
                         np.array([p for p, _ in truth]), np.array([R for _, R in truth]),
                         outcome["reply"].get("controller"), controller.get("drive_lag_s"))
