"""Read desectd telemetry recordings (MCAP, one JSON message per control cycle).

The layout is ``daemon/telemetry_schema.py``. Files are read as a stream, front to back, with
``mcap``'s :class:`~mcap.stream_reader.StreamReader` (what ``make_reader`` uses for a
non-seekable source), never through the summary: a daemon that crashed leaves no summary or
footer, and such a file must still give every complete message it holds. A file that stops
mid-record (or runs into garbage) ends there; :attr:`Recording.truncated` says so.

``open_recording`` checks the file (MCAP, the cycle channel with its schema, the metadata);
``iter_cycles`` yields the decoded messages; ``load_cycles`` packs them into numpy arrays
(NaN where a field is null) for plotting and conversion; ``lost_cycles`` finds the gaps of
the cycle counter.
"""

from __future__ import annotations

import json
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from mcap.exceptions import (EndOfFile, InvalidMagic, McapError, RecordLengthLimitExceeded,
                             UnsupportedCompressionError)
from mcap.records import Channel, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from daemon.telemetry_schema import CYCLE_TOPIC, METADATA_NAME, MODELS_METADATA, SCHEMA_NAME

#: Metadata values that are JSON text and values that are numbers (the rest stay strings).
JSON_METADATA = ("axes", "counts_per_unit")
FLOAT_METADATA = ("cycle_hz", "dome_radius_mm", "dome_height_mm")
REQUIRED_FIELDS = ("cycle", "seq", "t", "state", "position", "target")


class RecordingError(ValueError):
    """The file is not a desectd recording this code can read; the message says why."""


@dataclass(frozen=True)
class Gap:
    """``missing`` cycles lost after cycle ``after`` (the counter jumped)."""

    after: int
    missing: int


@dataclass(frozen=True)
class Recording:
    path: Path
    metadata: dict[str, Any]      # the ``desectbot`` record, values decoded ({} if absent),
                                  # and "models" from ``desectbot.models`` when there is one
    messages: int                 # complete messages on the cycle channel
    truncated: bool               # no footer: the recorder did not close the file
    end_reason: str               # why the stream ended ("" for a complete file)

    @property
    def axes(self) -> list[str]:
        return list(self.metadata.get("axes") or [])

    def require(self, *keys: str) -> None:
        """RecordingError unless the metadata has all ``keys`` (a tool's prerequisites)."""
        missing = [k for k in keys if k not in self.metadata]
        if missing:
            raise RecordingError(f"{self.path}: recording metadata lacks {missing}")


@dataclass
class Cycles:
    """N cycles as arrays, oldest first. Poses and tracker fields are NaN where null;
    ``statusword``/``controlword`` are -1 where a message has none."""

    axes: list[str]
    t0: float                     # t of the recording's first cycle (time origin)
    cycle: np.ndarray             # (N,) int64, deadline number (gaps: skipped deadlines)
    seq: np.ndarray               # (N,) int64, cycles that ran (gaps: lost by the recorder)
    t: np.ndarray                 # (N,) monotonic s
    log_time_ns: np.ndarray       # (N,) int64 wall clock
    state: np.ndarray             # (N,) str
    controller: np.ndarray        # (N,) object: str or None
    motion: np.ndarray            # (N,) object: str or None
    position: np.ndarray          # (N, A) counts
    target: np.ndarray            # (N, A) counts
    statusword: np.ndarray        # (N, A) int64
    controlword: np.ndarray       # (N, A) int64
    commanded_position: np.ndarray    # (N, 3) mm
    commanded_quaternion: np.ndarray  # (N, 4) [w, x, y, z]
    measured_position: np.ndarray     # (N, 3) mm
    measured_quaternion: np.ndarray   # (N, 4)
    tracker_frame: np.ndarray     # (N,) float (NaN: none)
    tracker_age: np.ndarray       # (N,) s
    recording: Recording          # where they come from (metadata, truncation)

    def __len__(self) -> int:
        return len(self.cycle)

    @property
    def t_rel(self) -> np.ndarray:
        """Seconds since the recording's first cycle."""
        return self.t - self.t0

    def axis(self, name: str) -> int:
        """Column of axis ``name`` in ``position``/``target``."""
        try:
            return self.axes.index(name)
        except ValueError:
            raise RecordingError(f"the recording has no axis {name!r} (axes {self.axes})") from None

    def lost(self) -> list[Gap]:
        """Cycles that ran but the recorder lost (gaps of ``seq``)."""
        return lost_cycles(self.seq)

    def skipped(self) -> list[Gap]:
        """Deadlines the loop skipped after an overrun (gaps of ``cycle``: nothing ran)."""
        return lost_cycles(self.cycle)


def lost_cycles(cycle: np.ndarray) -> list[Gap]:
    """The gaps of a cycle counter: where it jumps by more than one. A counter that goes
    back (not expected within one recording) is not counted as a loss."""
    c = np.asarray(cycle, dtype=np.int64)
    if len(c) < 2:
        return []
    step = np.diff(c)
    return [Gap(int(c[i]), int(step[i] - 1)) for i in np.nonzero(step > 1)[0]]


def open_recording(path: str | Path) -> Recording:
    """Check a recording and read its metadata (one streaming pass, no JSON decoding)."""
    scan = _Scan(Path(path))
    count = sum(1 for _ in scan.messages())
    return scan.recording(count)


def iter_cycles(path: str | Path) -> Iterator[tuple[int, dict[str, Any]]]:
    """(log time ns, message dict) of each complete cycle message, in file order."""
    scan = _Scan(Path(path))
    yield from _decoded(scan)
    scan.recording(0)                    # a file without the cycle channel is an error


def load_cycles(source: str | Path | Recording, t_from: float | None = None,
                t_to: float | None = None) -> Cycles:
    """The cycles with ``t_from <= t - t0 <= t_to`` (s since the first cycle) as arrays,
    in one pass over the file."""
    scan = _Scan(source.path if isinstance(source, Recording) else Path(source))
    path = scan.path
    rows: dict[str, list[Any]] = {k: [] for k in _ROW_KEYS}
    t0: float | None = None
    width: int | None = None
    count = 0
    for log_time, m in _decoded(scan):
        count += 1
        t0 = float(m["t"]) if t0 is None else t0
        rel = float(m["t"]) - t0
        if (t_from is not None and rel < t_from) or (t_to is not None and rel > t_to):
            continue
        width = width or len(m["position"])
        if len(m["position"]) != width or len(m["target"]) != width:
            raise RecordingError(f"{path}: cycle {m['cycle']} has {len(m['position'])} "
                                 f"positions and {len(m['target'])} targets for {width} axes")
        _add_row(rows, log_time, m, width)
    rec = source if isinstance(source, Recording) else scan.recording(count)
    n = len(rows["cycle"])
    width = width or len(rec.axes)
    if rec.axes and len(rec.axes) != width:
        raise RecordingError(f"{path}: the metadata names {len(rec.axes)} axes, the messages "
                             f"carry {width}")
    axes = rec.axes or [f"axis{i}" for i in range(width)]

    def arr(key: str, dtype: Any, cols: int = 0) -> np.ndarray:
        return np.asarray(rows[key], dtype=dtype).reshape((n, cols) if cols else (n,))

    return Cycles(
        axes=axes, t0=t0 or 0.0, cycle=arr("cycle", np.int64), seq=arr("seq", np.int64),
        t=arr("t", float),
        log_time_ns=arr("log_time_ns", np.int64), state=np.asarray(rows["state"], dtype=str),
        controller=_objects(rows["controller"]), motion=_objects(rows["motion"]),
        position=arr("position", float, width), target=arr("target", float, width),
        statusword=arr("statusword", np.int64, width),
        controlword=arr("controlword", np.int64, width),
        commanded_position=arr("commanded_position", float, 3),
        commanded_quaternion=arr("commanded_quaternion", float, 4),
        measured_position=arr("measured_position", float, 3),
        measured_quaternion=arr("measured_quaternion", float, 4),
        tracker_frame=arr("tracker_frame", float), tracker_age=arr("tracker_age", float),
        recording=rec)


_ROW_KEYS = ("cycle", "seq", "t", "log_time_ns", "state", "controller", "motion", "position", "target",
             "statusword", "controlword", "commanded_position", "commanded_quaternion",
             "measured_position", "measured_quaternion", "tracker_frame", "tracker_age")
_NAN3, _NAN4 = [float("nan")] * 3, [float("nan")] * 4


def _add_row(rows: dict[str, list[Any]], log_time: int, m: dict[str, Any], width: int) -> None:
    rows["cycle"].append(m["cycle"])
    rows["seq"].append(m["seq"])
    rows["t"].append(m["t"])
    rows["log_time_ns"].append(log_time)
    rows["state"].append(m["state"])
    rows["controller"].append(m.get("controller"))
    rows["motion"].append(m.get("motion"))
    rows["position"].append(m["position"])
    rows["target"].append(m["target"])
    for key in ("statusword", "controlword"):
        words = m.get(key)
        rows[key].append(words if words is not None and len(words) == width else [-1] * width)
    for key in ("commanded", "measured"):
        pose = m.get(key)
        rows[f"{key}_position"].append(pose["position"] if pose else _NAN3)
        rows[f"{key}_quaternion"].append(pose["quaternion"] if pose else _NAN4)
    for key in ("tracker_frame", "tracker_age"):
        value = m.get(key)
        rows[key].append(float("nan") if value is None else value)


def _decoded(scan: _Scan) -> Iterator[tuple[int, dict[str, Any]]]:
    for msg in scan.messages():
        try:
            data = json.loads(msg.data)
        except (UnicodeDecodeError, ValueError) as exc:
            raise RecordingError(f"{scan.path}: a {CYCLE_TOPIC} message is not JSON: {exc}"
                                 ) from None
        if not isinstance(data, dict) or any(k not in data for k in REQUIRED_FIELDS):
            raise RecordingError(f"{scan.path}: a {CYCLE_TOPIC} message lacks the fields "
                                 f"{list(REQUIRED_FIELDS)} of {SCHEMA_NAME}")
        yield msg.log_time, data


def _objects(values: list[Any]) -> np.ndarray:
    out = np.empty(len(values), dtype=object)
    out[:] = values
    return out


class _Scan:
    """One front-to-back pass over the records; collects metadata, finds the cycle channel
    and notes where (and why) an incomplete file ends."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.metadata: dict[str, Any] = {}
        self.channel_id: int | None = None
        self.end_reason = ""
        self._schemas: dict[int, Schema] = {}

    def messages(self) -> Iterator[Message]:
        try:
            fh = open(self.path, "rb")
        except OSError as exc:
            raise RecordingError(f"{self.path}: cannot open: {exc}") from None
        with fh:
            records = StreamReader(fh).records
            try:
                first = next(records)
            except (InvalidMagic, McapError, struct.error, EOFError, StopIteration) as exc:
                raise RecordingError(f"{self.path}: not an MCAP file ({exc or 'empty'})") from None
            if not isinstance(first, Header):
                raise RecordingError(f"{self.path}: not an MCAP file (no header record)")
            seen_footer = False
            while True:
                try:
                    record = next(records)
                except StopIteration:
                    break
                except UnsupportedCompressionError as exc:
                    raise RecordingError(f"{self.path}: {exc} (install the mcap package's "
                                         "compression dependencies: zstandard, lz4)") from None
                except Exception as exc:        # noqa: BLE001 - any damage ends the stream
                    if not seen_footer:
                        self.end_reason = _end_reason(exc)
                    break
                if isinstance(record, Footer):
                    seen_footer = True
                elif isinstance(record, Schema):
                    self._schemas[record.id] = record
                elif isinstance(record, Channel) and record.topic == CYCLE_TOPIC:
                    self._check_channel(record)
                    self.channel_id = record.id
                elif isinstance(record, Metadata) and record.name == METADATA_NAME:
                    self.metadata.update(decode_metadata(record.metadata, self.path))
                elif isinstance(record, Metadata) and record.name == MODELS_METADATA:
                    self.metadata["models"] = dict(record.metadata)
                elif isinstance(record, Message) and record.channel_id == self.channel_id:
                    yield record
            if not seen_footer and not self.end_reason:
                self.end_reason = "no footer"

    def recording(self, messages: int) -> Recording:
        """What the finished pass found; RecordingError if it found no cycle channel."""
        if self.channel_id is None and self.metadata and self.end_reason:
            raise RecordingError(f"{self.path}: a desectd recording without a complete "
                                 f"{CYCLE_TOPIC} message: the recorder stopped before it "
                                 f"finished its first chunk ({self.end_reason})")
        if self.channel_id is None:
            raise RecordingError(f"{self.path}: no {CYCLE_TOPIC} channel: not a desectd "
                                 "recording" + (f" (the file ends early: {self.end_reason})"
                                                if self.end_reason not in ("", "no footer")
                                                else ""))
        return Recording(self.path, self.metadata, messages, self.end_reason != "",
                         self.end_reason)

    def _check_channel(self, channel: Channel) -> None:
        schema = self._schemas.get(channel.schema_id)
        got = (channel.message_encoding, schema.name if schema else None,
               schema.encoding if schema else None)
        if got != ("json", SCHEMA_NAME, "jsonschema"):
            raise RecordingError(
                f"{self.path}: {CYCLE_TOPIC} is (message encoding, schema, schema encoding) "
                f"{got}, expected ('json', {SCHEMA_NAME!r}, 'jsonschema'): not a recording "
                "this reader knows")


def _end_reason(exc: Exception) -> str:
    """Why a stream stopped, in words (the recorder's unfinished chunk is the usual one:
    its header holds a placeholder length until the chunk is closed)."""
    if isinstance(exc, RecordLengthLimitExceeded):
        return "the recorder never finished its last chunk (its messages are lost)"
    if isinstance(exc, (EndOfFile, struct.error)):
        return "the file stops inside a record"
    return f"a damaged record ({type(exc).__name__}: {exc})"


def decode_metadata(raw: dict[str, str], path: Path | str = "") -> dict[str, Any]:
    """The string values of the ``desectbot`` record as Python values."""
    out: dict[str, Any] = dict(raw)
    try:
        for key in JSON_METADATA:
            if key in out:
                out[key] = json.loads(out[key])
        for key in FLOAT_METADATA:
            if key in out:
                out[key] = float(out[key])
    except ValueError as exc:
        raise RecordingError(f"{path}: metadata {key!r} = {raw[key]!r} is malformed: {exc}"
                             ) from None
    return out
