"""The tip pose from the NDI Aurora, in the task frame, for status and the controllers.

The driver's own thread does the serial I/O; this keeps only the latest sample and turns it
into a task-frame pose through the registration. An invalid sample (missing, out of volume,
stale, corrupt, disconnected) is reported as such: the last good pose is never shown instead.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from controllers.kinematics import quaternion_to_matrix

from daemon.config import TrackerConfig
from hal.aurora import AuroraDriver
from hal.registration import Registration


class Tracker:
    def __init__(self, cfg: TrackerConfig, port: str, registration: Registration) -> None:
        self.cfg = cfg
        self.registration = registration
        self.driver = AuroraDriver(port, cfg.baud, rate_hz=cfg.rate_hz,
                                   realtime_priority=cfg.realtime_priority)
        self._pose_cache: tuple[Any, dict[str, Any] | None] | None = None

    def start(self) -> None:
        self.driver.start()

    def close(self) -> None:
        self.driver.close()

    def tip(self, sample: Any = None) -> Any:
        """(latest sample or ``sample``, the tip handle if it is valid else None)."""
        sample = self.driver.latest if sample is None else sample
        if sample is None or not sample.valid or len(sample.handles) <= self.cfg.handle:
            return sample, None
        handle = sample.handles[self.cfg.handle]
        if handle.status != "valid" or handle.position_mm is None or handle.quaternion is None:
            return sample, None
        return sample, handle

    def last_valid(self) -> float | None:
        """Monotonic time of the latest sample if it is valid (liveness), else None."""
        sample, handle = self.tip()
        return None if handle is None else sample.time_monotonic

    def task_pose(self) -> tuple[np.ndarray, np.ndarray, float] | None:
        """(position mm, rotation matrix, age s) of the tip in the task frame, or None when
        the latest sample is not valid (the controllers' feedback input)."""
        sample = self.driver.latest
        pose = self.pose_dict(sample)
        if pose is None:
            return None
        return (np.asarray(pose["position"], dtype=float),
                quaternion_to_matrix(pose["quaternion"]), time.monotonic() - sample.time_monotonic)

    def latest(self) -> Any:
        """The driver's latest sample (a reference: telemetry expands it later)."""
        return self.driver.latest

    def pose_dict(self, sample: Any = None) -> dict[str, Any] | None:
        """The tip of ``sample`` (default: the latest) as a task-frame pose, None if invalid.
        Kept for the last sample: at 40 Hz it is asked for by every recorded cycle (250 Hz),
        by status and by the redundancy check."""
        sample, handle = self.tip(sample)
        cached = self._pose_cache
        if cached is not None and cached[0] is sample:
            return cached[1]
        pose = None
        if handle is not None:
            p, q = self.registration.to_task(np.array(handle.position_mm),
                                             np.array(handle.quaternion))
            pose = {"position": p, "quaternion": q}
        self._pose_cache = (sample, pose)
        return pose

    def status(self) -> dict[str, Any]:
        sample = self.driver.latest
        pose = self.pose_dict(sample)
        reason = None
        if pose is None:
            reason = "no sample yet" if sample is None else (sample.reason or "tip handle not valid")
        return {"valid": pose is not None, "pose": pose, "frame": "task",
                "frame_number": None if sample is None else sample.frame_number,
                "reason": reason, "port": self.driver.port,
                "connected": self.driver.connected,
                "counts": dict(self.driver.counts),
                "realtime": self.driver.realtime,
                "registration_residual_mm": self.registration.residual_mm}
