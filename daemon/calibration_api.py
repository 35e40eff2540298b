"""``calibration.get`` / ``calibration.zero``: the API side of the axes' zeros (tools/jog)."""

from __future__ import annotations

import asyncio
from typing import Any

import structlog

from daemon import calibration
from daemon.api import ApiServer, app_error, invalid_params
from daemon.calibration import Calibration, CalibrationError
from daemon.config import Config
from daemon.robot import CommandError, Robot
from hal.axes import BringUpError, DriveAxis

log = structlog.get_logger(__name__)

ERR_STATE = -32001
ERR_CALIBRATION = -32008      # the new zero could not be written or applied


class CalibrationApi:
    def __init__(self, config: Config, robot: Robot, current: Calibration) -> None:
        self.config = config
        self.robot = robot
        self.current = current
        self._names = [a.name for a in config.axes]
        self._lock = asyncio.Lock()

    def register(self, api: ApiServer) -> None:
        api.register("calibration.get", self.get)
        api.register("calibration.zero", self.zero)

    async def get(self, params: Any) -> dict[str, Any]:
        return self.current.describe(self._names)

    async def zero(self, params: Any) -> dict[str, Any]:
        """The present position of ``axes`` (default: all) becomes their zero: the drives'
        soft limits are rewritten first, then the file, then the daemon switches over."""
        names = self._axes(params)
        async with self._lock:
            try:
                offsets = self.robot.zero_here(names)
                for name, offset in offsets.items():
                    ax = self.config.axis(name)
                    calibration.check_offset(name, offset, ax.min_counts, ax.max_counts)
            except CommandError as exc:
                raise app_error(ERR_STATE, str(exc)) from None
            except CalibrationError as exc:
                raise app_error(ERR_CALIBRATION, str(exc)) from None
            drives = {a.drive.cfg.name: a.drive for a in self.robot.axes}
            before = {n: drives[n].zero_offset for n in offsets}
            try:
                for name, offset in offsets.items():
                    await asyncio.to_thread(drives[name].write_soft_limits, offset)
                self.robot.apply_zero(offsets)
                new, backup = await asyncio.to_thread(calibration.save, self.current, offsets)
            except (BringUpError, CommandError, OSError) as exc:
                await self._undo(drives, before)
                raise app_error(ERR_CALIBRATION, f"zero not applied: {exc}") from None
            self.current = new
        log.info("calibration.zeroed", path=str(new.path), backup=backup and str(backup),
                 offsets=offsets)
        return {**new.describe(self._names), "backup": backup and str(backup)}

    async def _undo(self, drives: dict[str, DriveAxis], before: dict[str, int]) -> None:
        """Back to the old zeros: the daemon's view first, then the drives' limits."""
        try:
            self.robot.apply_zero(before)
        except CommandError:
            pass                 # never switched (the state changed): nothing to undo there
        for name, offset in before.items():
            await asyncio.to_thread(drives[name].write_soft_limits, offset)

    def _axes(self, params: Any) -> list[str]:
        if params is None or "axes" not in params:
            return list(self._names)
        names = params["axes"] if isinstance(params, dict) else None
        if not isinstance(names, list) or not names or \
                not all(isinstance(n, str) and n in self._names for n in names):
            raise invalid_params(f"axes: a non-empty list of axis names ({', '.join(self._names)})")
        return list(dict.fromkeys(names))
