"""What a cycle message holds beyond the cycle's own values, and the recording's metadata.

``extras`` runs in the cycle: three attribute reads (the active controller's name, the
runner's motion, the tracker's latest sample), no computing. ``expand`` runs in the recorder
thread and turns them into the message fields: the motion's desired pose (sampled every
``COMMANDED_PERIOD_S``, the controllers' rate: per cycle it cost more than the rest of the
message), the tracker sample through the registration.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from pathlib import Path
from typing import Any, Callable

import structlog

from controllers.kinematics import KINEMATIC_AXES, RobotGeometry, matrix_to_quaternion
from daemon.config import Config
from daemon.control import ControllerRunner
from daemon.live import LiveView
from daemon.telemetry import Recorder, prune, recording_path
from daemon.tracker import Tracker
from daemon.version import code_version

log = structlog.get_logger(__name__)

COMMANDED_PERIOD_S = 0.02    # the desired pose is sampled at the runner's 50 Hz, not per cycle


def file_sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else ""


class CycleSources:
    def __init__(self, runner: Callable[[], ControllerRunner | None],
                 tracker: Callable[[], Tracker | None]) -> None:
        self._runner = runner
        self._tracker = tracker
        self._commanded_motion: Any = None       # expand() runs in the recorder thread only
        self._commanded_t = 0.0
        self._commanded: dict[str, Any] | None = None

    def extras(self) -> tuple[Any, Any, Any]:
        runner, tracker = self._runner(), self._tracker()
        active = None if runner is None or runner.active is None else runner.active.name
        motion = None if runner is None else runner.motion
        return active, motion, None if tracker is None else tracker.latest()

    def expand(self, extras: tuple[Any, Any, Any], t: float) -> dict[str, Any]:
        active, motion, sample = extras
        running = motion is not None and not motion.done.is_set()
        commanded = None
        if running and motion.reference is not None:
            if motion is not self._commanded_motion or t - self._commanded_t >= COMMANDED_PERIOD_S:
                p, R = motion.reference.pose(t)
                self._commanded = {"position": [float(v) for v in p],
                                   "quaternion": matrix_to_quaternion(R).tolist()}
                self._commanded_motion, self._commanded_t = motion, t
            commanded = self._commanded
        tracker = self._tracker()
        measured = None if tracker is None or sample is None else tracker.pose_dict(sample)
        return {"controller": active, "motion": motion.label if running else None,
                "commanded": commanded, "measured": measured,
                "tracker_frame": None if measured is None else sample.frame_number,
                "tracker_age": None if measured is None else round(t - sample.time_monotonic, 4)}


def recording_metadata(config: Config, calibration_path: Path, twin_hash: str) -> dict[str, str]:
    """The MCAP ``desectbot`` record (string values; see daemon.telemetry_schema)."""
    return {
        "axes": json.dumps([a.name for a in config.axes]),
        "counts_per_unit": json.dumps({a.name: a.counts_per_unit for a in config.axes}),
        "cycle_hz": str(config.bus.cycle_hz),
        "dome_radius_mm": str(config.safety.dome_radius_mm),
        "dome_height_mm": str(config.safety.dome_height_mm),
        "config_sha256": file_sha256(Path(config.source)),
        "calibration_sha256": file_sha256(calibration_path),
        "twin_params_hash": twin_hash,
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "code_version": code_version(),
    }


def models_metadata(runner: ControllerRunner) -> dict[str, str]:
    """``desectbot.models``: each loaded learned controller's ONNX sha256."""
    return {d["name"]: d["sha256"] for d in runner.describe_all() if d.get("sha256")}


def start_telemetry(config: Config, sources: CycleSources, metadata: dict[str, str],
                    default_dir: Path) -> tuple[Recorder | None, LiveView | None]:
    """The recorder and the live view the config asks for (either may be off)."""
    cfg = config.telemetry
    if cfg.live and not cfg.record:
        raise ValueError("telemetry.live needs telemetry.record (the recorder thread feeds it)")
    live = None
    if cfg.live:
        kin = [next(i for i, a in enumerate(config.axes) if a.name == n) for n in KINEMATIC_AXES]
        live = LiveView(cfg.live_port, max(1, round(config.bus.cycle_hz / cfg.live_hz)),
                        RobotGeometry.from_dict(dataclasses.asdict(config.kinematics)),
                        [config.axes[i].counts_per_unit for i in kin], kin)
    recorder = None
    if cfg.record:
        directory = config.resolve(cfg.dir) if cfg.dir else default_dir
        directory.mkdir(parents=True, exist_ok=True)
        for gone in prune(directory, cfg.keep_files):
            log.info("telemetry.pruned", path=str(gone))
        recorder = Recorder(recording_path(directory), metadata, sources.expand, sources.extras,
                            live.publish if live is not None else None)
    return recorder, live
