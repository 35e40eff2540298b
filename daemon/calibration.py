"""The axes' calibrated zeros: a small JSON file the daemon owns, apart from the config.

``tools/jog`` jogs each axis until the tip is straight and in the calibration band, then
"zero here" records each drive's raw position as that axis's zero. From then on every count
the daemon shows, limits and commands is measured from that zero (``DriveAxis.zero_offset``).
The file is replaced atomically (temporary file, fsync, rename) after the previous one has
been copied to a timestamped backup beside it, so a crash or a wrong zero loses nothing::

    {"format_version": 1, "time": "2026-12-15T15:40:00+00:00",
     "axes": {"p1": {"zero_offset_counts": 1234}, ...}}

An axis missing from the file is not zeroed (offset 0). A file that exists but cannot be read
stops the daemon with a clear error: running on a silently dropped calibration would move
every axis by its old offset.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

FORMAT_VERSION = 1
INT32 = (-(2**31), 2**31 - 1)


class CalibrationError(ValueError):
    """The calibration file or a requested zero is not usable."""


@dataclass
class Calibration:
    path: Path
    offsets: dict[str, int] = field(default_factory=dict)   # zeroed axes only
    time: str | None = None

    def offset(self, axis: str) -> int:
        return self.offsets.get(axis, 0)

    def describe(self, axis_names: list[str]) -> dict[str, Any]:
        return {"path": str(self.path), "time": self.time,
                "axes": {n: {"zero_offset_counts": self.offset(n), "zeroed": n in self.offsets}
                         for n in axis_names}}


def load(path: Path, axis_names: list[str]) -> Calibration:
    """The calibration at ``path``; a missing file means no axis is zeroed yet."""
    if not path.exists():
        return Calibration(path)
    try:
        doc = json.loads(path.read_text())
        if doc.get("format_version") != FORMAT_VERSION:
            raise CalibrationError(f"format_version {doc.get('format_version')!r}, "
                                   f"expected {FORMAT_VERSION}")
        offsets = {}
        for name, entry in doc["axes"].items():
            if name not in axis_names:
                raise CalibrationError(f"unknown axis {name!r}")
            value = entry["zero_offset_counts"]
            if isinstance(value, bool) or not isinstance(value, int):
                raise CalibrationError(f"{name}: zero_offset_counts must be an integer")
            offsets[name] = value
        return Calibration(path, offsets, doc.get("time"))
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        raise CalibrationError(f"calibration file {path} is not usable: {exc}") from exc


def check_offset(axis: str, offset: int, min_counts: int, max_counts: int) -> None:
    """A zero whose soft limits no longer fit the drive's 32-bit position is refused."""
    if not (INT32[0] <= min_counts + offset and max_counts + offset <= INT32[1]):
        raise CalibrationError(f"{axis}: a zero at {offset} counts puts its soft limits "
                               "outside the drive's 32-bit position range")


def save(calibration: Calibration, offsets: dict[str, int]) -> tuple[Calibration, Path | None]:
    """Write the new zeros (merged over the old ones); returns it and the backup's path."""
    path = calibration.path
    now = datetime.now(timezone.utc)
    merged = {**calibration.offsets, **offsets}
    doc = {"format_version": FORMAT_VERSION, "time": now.isoformat(timespec="seconds"),
           "axes": {n: {"zero_offset_counts": v} for n, v in sorted(merged.items())}}
    path.parent.mkdir(parents=True, exist_ok=True)
    backup = None
    if path.exists():
        backup = path.with_name(f"{path.name}.{now.strftime('%Y%m%dT%H%M%S.%fZ')}.bak")
        shutil.copy2(path, backup)
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w") as f:
        json.dump(doc, f, indent=1)
        f.write("\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return Calibration(path, merged, doc["time"]), backup
