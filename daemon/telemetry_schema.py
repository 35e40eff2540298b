"""What a recording holds: the channels of a desectd MCAP file and their JSON messages.

Shared by the recorder (``daemon.telemetry``) and everything that reads recordings
(``tools/plot-session``, ``tools/recording-to-dataset``), so both sides name the same fields.

Every control cycle is one message on ``/control/cycle`` (CONTRACT.md), JSON encoded, its
MCAP log time the cycle's wall clock in ns:

=================  =========================================================================
``cycle``          the cycle's deadline number (a gap = deadlines the loop skipped after an
                   overrun: no cycle ran, nothing was sent; ``status.loop.missed_deadlines``)
``seq``            consecutive number of the cycles that ran (a gap = cycles the recorder
                   lost: ``status.telemetry.dropped``)
``t``              monotonic time of the cycle, s
``state``          ESTOP | DISABLED | ENABLING | ENABLED | FAULT
``controller``     the active controller's name (null without a runner)
``motion``         the running motion's label (move_to, track, teleop, ...) or null
``position``       drive positions, counts, in ``axes`` order (metadata)
``target``         targets sent this cycle, counts
``statusword``     CiA 402 statuswords
``controlword``    controlwords sent
``commanded``      the running motion's desired tip pose ``{position, quaternion}`` (sampled at
                   the runner's 50 Hz) or null
``measured``       the latest valid tracker pose (task frame) or null
``tracker_frame``  the Aurora frame number of ``measured`` (null when none)
``tracker_age``    seconds since that tracker sample (null when none)
=================  =========================================================================

Poses are ``{"position": [x, y, z] mm, "quaternion": [w, x, y, z]}`` in the task frame.
The file's ``desectbot`` metadata record (MCAP metadata: string values) holds ``axes`` (JSON
list of names), ``counts_per_unit`` (JSON {name: counts per mm or deg}), ``cycle_hz``,
``dome_radius_mm``, ``dome_height_mm``, ``config_sha256``, ``calibration_sha256``, ``twin_params_hash`` (sim mode; "" on hardware),
``started`` (ISO 8601) and ``code_version``; a second record, ``desectbot.models``, written once
the controllers are loaded, maps each learned controller's name to its ONNX file's sha256.
"""

from __future__ import annotations

from typing import Any

CYCLE_TOPIC = "/control/cycle"
METADATA_NAME = "desectbot"
MODELS_METADATA = "desectbot.models"      # {controller name: sha256 of its ONNX file}
SCHEMA_NAME = "desectbot.ControlCycle"

_POSE = {"type": ["object", "null"],
         "properties": {"position": {"type": "array", "items": {"type": "number"}},
                        "quaternion": {"type": "array", "items": {"type": "number"}}}}
_COUNTS = {"type": "array", "items": {"type": "integer"}}

CYCLE_SCHEMA: dict[str, Any] = {
    "title": SCHEMA_NAME,
    "type": "object",
    "properties": {
        "cycle": {"type": "integer"},
        "seq": {"type": "integer"},
        "t": {"type": "number"},
        "state": {"type": "string"},
        "controller": {"type": ["string", "null"]},
        "motion": {"type": ["string", "null"]},
        "position": _COUNTS,
        "target": _COUNTS,
        "statusword": _COUNTS,
        "controlword": _COUNTS,
        "commanded": _POSE,
        "measured": _POSE,
        "tracker_frame": {"type": ["integer", "null"]},
        "tracker_age": {"type": ["number", "null"]},
    },
    "required": ["cycle", "seq", "t", "state", "position", "target"],
}
