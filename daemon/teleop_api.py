"""``teleop.start / stop / scale / status``: the API of a teleoperation session."""

from __future__ import annotations

import asyncio
from typing import Any, Callable

import numpy as np

from controllers.kinematics import FloatArray
from controllers.teleop import SCALES, TeleopMapping, TeleopSettings
from daemon.api import ApiServer, app_error, invalid_params, require
from daemon.config import Config
from daemon.control import ControllerRunner
from daemon.robot import CommandError, Robot, RobotState
from daemon.teleop import ForcepsMap, TeleopSession
from hal.haptic.base import HapticUnavailable
from hal.haptic.factory import make_master
from safety.workspace import Dome

ERR_STATE = -32001
ERR_DEVICE = -32009          # the haptic master cannot be opened

StartPose = Callable[[FloatArray], "tuple[FloatArray, FloatArray]"]


class TeleopApi:
    def __init__(self, config: Config, robot: Robot, runner: ControllerRunner, dome: Dome,
                 start_pose: StartPose) -> None:
        self.config = config
        self.robot = robot
        self.runner = runner
        self.dome = dome
        self.start_pose = start_pose
        self.session: TeleopSession | None = None

    def register(self, api: ApiServer) -> None:
        api.register("teleop.start", self.start)
        api.register("teleop.stop", self.stop)
        api.register("teleop.scale", self.scale)
        api.register("teleop.status", self.get_status)

    def status(self) -> dict[str, Any]:
        return {"running": False} if self.session is None else self.session.status()

    async def get_status(self, params: Any) -> dict[str, Any]:
        return self.status()

    async def start(self, params: Any) -> dict[str, Any]:
        """``{master?: kind, options?: {...}, scale?}``: open the master, take the robot."""
        cfg = self.config.teleop
        kind = require(params or {}, "master", str, default=cfg.master)
        options = require(params or {}, "options", dict, default={})
        scale = require(params or {}, "scale", float, default=cfg.scale)
        if scale not in SCALES:
            raise invalid_params(f"scale must be one of {SCALES}")
        if self.session is not None and self.session.running:
            raise app_error(ERR_STATE, "a teleop session is already running (teleop.stop)")
        if self.robot.state is not RobotState.ENABLED or self.robot.streaming:
            raise app_error(ERR_STATE, "teleop needs ENABLED and no motion running")
        try:
            master = make_master(kind, **options)
        except ValueError as exc:
            raise invalid_params(str(exc)) from None
        try:
            await asyncio.to_thread(master.open)
        except (HapticUnavailable, OSError) as exc:
            raise app_error(ERR_DEVICE, f"haptic master {kind!r}: {exc}") from None
        session = self._session(master, scale)
        try:
            session.start()
        except CommandError as exc:
            master.close()
            raise app_error(ERR_STATE, str(exc)) from None
        self.session = session
        return session.status()

    def _session(self, master: Any, scale: float) -> TeleopSession:
        cfg = self.config.teleop
        settings = TeleopSettings(scale=scale, max_step_mm=cfg.max_step_mm,
                                  max_step_deg=cfg.max_step_deg, forceps_rate=cfg.forceps_rate,
                                  wall_stiffness_n_per_mm=cfg.wall_stiffness_n_per_mm,
                                  wall_damping_n_s_per_mm=cfg.wall_damping_n_s_per_mm,
                                  max_force_n=cfg.max_force_n)
        goals, _ = self.robot.kinematic_commands()
        p0, R0 = self.start_pose(np.asarray(goals, dtype=float))
        forceps = None
        gripper = 0.0
        if cfg.forceps_axis:
            forceps = ForcepsMap(cfg.forceps_axis, cfg.forceps_closed_counts,
                                 cfg.forceps_open_counts)
            now = next(a.target for a in self.robot.axes if a.cfg.name == cfg.forceps_axis)
            span = forceps.open - forceps.closed
            gripper = 0.0 if span == 0 else (now - forceps.closed) / span
        mapping = TeleopMapping(settings, self.dome, p0, R0, gripper)
        return TeleopSession(self.robot, self.runner, master, mapping, forceps, cfg.rate_hz,
                             cfg.stale_s)

    async def stop(self, params: Any) -> dict[str, Any]:
        if self.session is None or not self.session.running:
            return self.status()
        await asyncio.to_thread(self.session.stop)
        return self.status()

    async def scale(self, params: Any) -> dict[str, Any]:
        scale = require(params, "scale", float)
        if self.session is None or not self.session.running:
            raise app_error(ERR_STATE, "no teleop session running")
        try:
            self.session.mapping.set_scale(scale)
        except ValueError as exc:
            raise app_error(ERR_STATE, str(exc)) from None
        return self.status()
