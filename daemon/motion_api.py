"""API methods for controlled motion and controllers: move_to, track, move_counts,
stop_motion, controller.list/load/activate/shadow.

Every motion is checked before anything moves (controllers.preflight: dome, reach, speed;
motor-space paths: soft limits, bending, speed); a refused request changes nothing.
Requests that move wait until the motion is done and report how it ended.
"""

from __future__ import annotations

import asyncio
import math
import time
from functools import partial
from pathlib import Path
from typing import Any, Awaitable, Callable, Protocol

import numpy as np

from controllers.base import ControlContext, ControllerError
from controllers.kinematics import (KINEMATIC_AXES, FloatArray, counts_to_joints, fk,
                                    matrix_to_quaternion, quaternion_to_matrix)
from controllers.preflight import Preflight, PreflightError
from controllers.trajectory import PoseMove, Waypoints, builtin, peak_speed_factor
from daemon.api import ApiServer, app_error, invalid_params, require
from controllers.trajectory import CountsPath
from daemon.control import ControllerRunner, Motion
from daemon.controllers import load_learned
from daemon.robot import CommandError, Robot, RobotState
from safety.workspace import BendingLimit, Dome

ERR_STATE = -32001
ERR_LIMIT = -32002
ERR_TIMEOUT = -32005
ERR_MOTION = -32006        # the motion started but ended in an error (fallback to hold, stop)
ERR_MODEL = -32007         # a model file was rejected
LEAD_S = 0.04              # a motion starts this long after the request (a tick or two)
MAX_DURATION_S = 600.0
TRACKER_GRACE_S = 0.5      # an outcome waits this long for a valid frame (a dropout, a late one)


class Waiter(Protocol):
    """The daemon's wait (service.Daemon._wait): ``signaled`` waits re-check on change
    signals only."""

    def __call__(self, predicate: Callable[[], bool], timeout: float,
                 signaled: bool = False) -> Awaitable[bool]: ...


PathCheck = Callable[..., Preflight]     # check_reference's signature (daemon.path_check)


def _vector(value: Any, n: int, what: str) -> FloatArray:
    if not isinstance(value, list) or len(value) != n or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
        raise invalid_params(f"{what} must be a list of {n} numbers")
    a = np.asarray(value, dtype=float)
    if not np.all(np.isfinite(a)):
        raise invalid_params(f"{what} must be finite")
    return a


def parse_pose(value: Any, present_R: FloatArray) -> tuple[FloatArray, FloatArray]:
    """A CONTRACT pose; without ``quaternion`` the present orientation is kept."""
    if not isinstance(value, dict):
        raise invalid_params("pose must be an object {position, quaternion}")
    unknown = set(value) - {"position", "quaternion"}
    if unknown:
        raise invalid_params(f"pose has unknown keys {sorted(unknown)}")
    p = _vector(value.get("position"), 3, "pose.position")
    if "quaternion" not in value:
        return p, present_R
    q = _vector(value["quaternion"], 4, "pose.quaternion")
    if np.linalg.norm(q) < 1e-6:
        raise invalid_params("pose.quaternion must not be zero")
    return p, quaternion_to_matrix(q)


def _duration(params: Any, key: str = "duration_s") -> float:
    d = require(params, key, float)
    if not (math.isfinite(d) and 0.0 < d <= MAX_DURATION_S):
        raise invalid_params(f"{key} must be in (0, {MAX_DURATION_S:.0f}]")
    return d


def pose_dict(p: FloatArray, R: FloatArray) -> dict[str, list[float]]:
    return {"position": [round(float(v), 4) for v in p],
            "quaternion": [round(float(v), 6) for v in matrix_to_quaternion(R)]}


class MotionApi:
    def __init__(self, robot: Robot, runner: ControllerRunner, ctx: ControlContext, dome: Dome,
                 bending: BendingLimit, wait: Waiter, settle_s: float, feedback_kinds: set[str],
                 tracker_pose: Callable[[], Any] | None, check_path: PathCheck) -> None:
        """``tracker_pose`` is None without a tracker (then there is nothing to wait for);
        ``check_path`` blocks for the preflight's seconds (it runs in a worker thread)."""
        self.robot, self.runner, self.ctx, self.dome, self.bending = robot, runner, ctx, dome, bending
        self._check_path = check_path
        self._wait, self.settle_s = wait, settle_s
        self._feedback_kinds = feedback_kinds
        self._tracker_pose = tracker_pose or (lambda: None)
        self._has_tracker = tracker_pose is not None

    def register(self, api: ApiServer) -> None:
        for name in ("move_to", "track", "move_counts", "stop_motion", "controller.list",
                     "controller.load", "controller.activate", "controller.shadow"):
            api.register(name, getattr(self, name.replace(".", "_")))

    # ----------------------------------------------------------------- helpers
    def _require_enabled(self) -> None:
        if self.robot.state is not RobotState.ENABLED:
            raise app_error(ERR_STATE, f"motion needs ENABLED, state is {self.robot.state.value}")
        if self.robot.streaming:
            raise app_error(ERR_STATE, "a motion is already running (stop_motion ends it)")

    def start_pose(self, start_counts: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Where a task-space motion starts: the tracker's tip for the feedback controllers
        (when valid), else the nominal model at the present command."""
        active = self.runner.active
        if active is not None and active.kind in self._feedback_kinds:
            seen = self._tracker_pose()
            if seen is not None:
                return seen[0], seen[1]
        ctx = self.ctx
        return fk(counts_to_joints(start_counts, ctx.geometry, ctx.counts_per_unit), ctx.geometry)

    async def _run(self, motion: Motion, timeout_s: float) -> dict[str, Any]:
        try:
            self.runner.start_motion(motion)
        except CommandError as exc:
            raise app_error(ERR_STATE, str(exc)) from None
        if not await self._wait(motion.done.is_set, timeout_s, signaled=True):
            self.runner.cancel("timed out")
            raise app_error(ERR_TIMEOUT, f"{motion.label} did not finish within {timeout_s:.1f} s")
        if motion.error is not None:
            raise app_error(ERR_MOTION, f"{motion.label} ended: {motion.error}")
        return {"controller": motion.controller, "steps": motion.steps,
                "duration_s": round((motion.finished or time.monotonic()) - motion.started, 3)}

    async def _outcome(self, target_p: FloatArray, target_R: FloatArray) -> dict[str, Any]:
        """How well the motion ended: the command's nominal tip and the tracker's tip vs the
        target. The tracker's error is None only when no valid frame comes within
        TRACKER_GRACE_S: one late or missing frame at the end should not hide the answer."""
        if self._has_tracker:
            await self._wait(lambda: self._tracker_pose() is not None, TRACKER_GRACE_S)
        goals, _ = self.robot.kinematic_commands()
        ctx = self.ctx
        p, R = fk(counts_to_joints(np.asarray(goals), ctx.geometry, ctx.counts_per_unit),
                  ctx.geometry)
        out: dict[str, Any] = {"target": pose_dict(target_p, target_R),
                               "model_error_mm": round(float(np.linalg.norm(p - target_p)), 4),
                               "tracker_error_mm": None}
        seen = self._tracker_pose()
        if seen is not None:
            out["tracker_error_mm"] = round(float(np.linalg.norm(seen[0] - target_p)), 4)
        return out

    async def _task_motion(self, label: str, make_reference: Callable[[float], Any],
                           start_counts: FloatArray) -> dict[str, Any]:
        """Check the reference, then start it LEAD_S from now: it is built again with its
        start time after the check, which takes seconds on a long path, so the motion does
        not begin with the reference already that far ahead of the robot."""
        t0 = time.monotonic() + LEAD_S
        try:
            pre = await asyncio.to_thread(self._check_path, make_reference(t0), t0, start_counts,
                                          self.ctx, self.dome)
        except PreflightError as exc:
            raise app_error(ERR_LIMIT, f"{label} refused: {exc}") from None
        except ValueError as exc:
            raise invalid_params(str(exc)) from None
        reference = make_reference(time.monotonic() + LEAD_S)
        motion = Motion(label, reference=reference, settle_s=self.settle_s)
        result = await self._run(motion, reference.end_time - time.monotonic() + self.settle_s + 3.0)
        end_p, end_R = reference.pose(reference.end_time)
        return {**result, **await self._outcome(end_p, end_R),
                "peak_speed_fraction": round(pre.peak_speed_fraction, 3)}

    # ----------------------------------------------------------------- methods
    async def move_to(self, params: Any) -> dict[str, Any]:
        self._require_enabled()
        duration = _duration(params)
        start_counts = np.asarray(self.robot.kinematic_commands()[0], dtype=float)
        p0, R0 = self.start_pose(start_counts)
        p1, R1 = parse_pose(require(params, "pose", dict), R0)
        return await self._task_motion(
            "move_to", lambda t0: PoseMove(p0, R0, p1, R1, t0, duration), start_counts)

    async def track(self, params: Any) -> dict[str, Any]:
        """A built-in trajectory (``trajectory``: circle | square, ``size_mm``, ``period_s``)
        or a point list (``points`` [[x, y, z], ...], ``times`` [s, ...] from the start;
        optional ``quaternions``), starting from the present tip."""
        self._require_enabled()
        start_counts = np.asarray(self.robot.kinematic_commands()[0], dtype=float)
        p0, R0 = self.start_pose(start_counts)
        make: Callable[[float], Any]
        try:
            if "trajectory" in (params or {}):
                size = require(params, "size_mm", float, default=None)
                period = require(params, "period_s", float, default=None)
                name = require(params, "trajectory", str)
                builtin(name, p0, R0, 0.0, size_mm=size, period_s=period)   # bad: refused here
                make = partial(builtin, name, p0, R0, size_mm=size, period_s=period)
            else:
                points = require(params, "points", list)
                times = require(params, "times", list)
                if not points or len(points) != len(times) or len(points) > 100_000:
                    raise invalid_params("points and times: equal, non-zero lengths")
                pts = [_vector(pt, 3, "each point") for pt in points]
                quats = require(params, "quaternions", list, default=None)
                Rs = None if quats is None else [quaternion_to_matrix(_vector(q, 4, "quaternion"))
                                                 for q in quats]
                # The present tip is the first waypoint, so the path starts where the robot is.
                ts = [0.0] + [float(_vector([t], 1, "each time")[0]) for t in times]
                rotations = None if Rs is None else [R0, *Rs]
                Waypoints(0.0, ts, [p0, *pts], rotations)                  # bad: refused here
                make = partial(Waypoints, times=ts, positions=[p0, *pts], rotations=rotations)
        except ValueError as exc:
            raise invalid_params(str(exc)) from None
        return await self._task_motion("track", make, start_counts)

    async def move_counts(self, params: Any) -> dict[str, Any]:
        """Motor space: ``counts`` (6 numbers, or {axis: counts}) over ``duration_s``, or
        ``waypoints`` [[6 counts], ...] reached at ``times`` [s, ...]; each point at rest."""
        self._require_enabled()
        start = np.asarray(self.robot.kinematic_commands()[0], dtype=float)
        if "waypoints" in (params or {}):
            rows = require(params, "waypoints", list)
            times = require(params, "times", list)
            if not rows or len(rows) != len(times) or len(rows) > 100_000:
                raise invalid_params("waypoints and times: equal, non-zero lengths")
            targets = np.array([_vector(r, 6, "each waypoint") for r in rows])
            ts = np.array([0.0] + [float(_vector([t], 1, "each time")[0]) for t in times])
        else:
            targets = self._counts_target(require(params, "counts", (list, dict)), start)[None, :]
            ts = np.array([0.0, _duration(params)])
        counts = np.vstack([start, targets])
        try:
            path = CountsPath(time.monotonic() + LEAD_S, ts, counts)
        except ValueError as exc:
            raise invalid_params(str(exc)) from None
        self._check_counts_path(counts, ts)
        motion = Motion("move_counts", path=path, settle_s=self.settle_s)
        result = await self._run(motion, float(ts[-1]) + self.settle_s + 3.0)
        return {**result, "target_counts": [round(float(v)) for v in counts[-1]]}

    def _counts_target(self, value: Any, start: FloatArray) -> FloatArray:
        if isinstance(value, list):
            return _vector(value, 6, "counts")
        target = start.copy()
        for name, v in value.items():
            if name not in KINEMATIC_AXES:
                raise invalid_params(f"unknown kinematic axis {name!r} (known: {list(KINEMATIC_AXES)})")
            target[KINEMATIC_AXES.index(name)] = float(_vector([v], 1, f"counts.{name}")[0])
        return target

    def _check_counts_path(self, counts: FloatArray, ts: FloatArray) -> None:
        ctx = self.ctx
        present = counts[0]                    # outside a limit already: may come back only
        lo, hi = np.minimum(ctx.min_counts, present), np.maximum(ctx.max_counts, present)
        for row in counts[1:]:
            for i, name in enumerate(KINEMATIC_AXES):
                if not lo[i] <= row[i] <= hi[i]:
                    raise app_error(ERR_LIMIT, f"soft limit: {name} to {row[i]:.0f} counts is "
                                    f"outside [{ctx.min_counts[i]:.0f}, {ctx.max_counts[i]:.0f}]")
            _, violation = self.bending.clip(list(row), present)
            if violation is not None:
                raise app_error(ERR_LIMIT, f"bending limit: {violation}")
        speed = peak_speed_factor * np.abs(np.diff(counts, axis=0)) / np.diff(ts)[:, None]
        worst = float(np.max(speed / ctx.max_counts_per_s))
        if worst > 0.9:
            raise app_error(ERR_LIMIT, f"velocity limit: the path needs {worst:.0%} of an axis's "
                            "velocity limit; give it more time")

    async def stop_motion(self, params: Any) -> dict[str, Any]:
        running = self.robot.streaming
        self.runner.cancel("stopped by request (stop_motion)")
        return {"stopped": running}

    async def controller_list(self, params: Any) -> list[dict[str, Any]]:
        return self.runner.describe_all()

    async def controller_load(self, params: Any) -> dict[str, Any]:
        path = require(params, "path", str)
        name = require(params, "name", str, default=None)
        try:
            added = await asyncio.to_thread(load_learned, self.runner, self.ctx, Path(path), name)
        except (ControllerError, ValueError, OSError) as exc:
            raise app_error(ERR_MODEL, str(exc)) from None
        return {"name": added[0], "hybrid": added[1]}

    async def controller_activate(self, params: Any) -> dict[str, Any]:
        name = require(params, "name", str)
        previous = None if self.runner.active is None else self.runner.active.name
        try:
            done = self.runner.request_activate(name)
        except KeyError as exc:
            raise invalid_params(str(exc.args[0])) from None
        if not await self._wait(done.is_set, 2.0, signaled=True):
            raise app_error(ERR_TIMEOUT, f"the swap to {name} did not happen within 2 s")
        refused = self.runner.swap_errors.get(name)
        if refused is not None:
            raise app_error(ERR_MODEL, f"{name} refused to take over ({refused}); "
                            f"{previous} stays active")
        return {"active": name, "previous": previous}

    async def controller_shadow(self, params: Any) -> dict[str, Any]:
        name = require(params, "name", (str, type(None)), default=None)
        try:
            self.runner.set_shadow(name)
        except KeyError as exc:
            raise invalid_params(str(exc.args[0])) from None
        return {"shadow": name}


__all__ = ["MotionApi", "parse_pose", "pose_dict"]
