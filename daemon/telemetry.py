"""Telemetry: every control cycle to an MCAP file, a decimated view to a live Foxglove server.

The cycle only appends a tuple of values it already has (and references to the runner's
motion and the tracker's latest sample) to a deque; the recorder thread turns each into
one JSON message on ``/control/cycle`` (fields: ``daemon.telemetry_schema``) and hands it
to the foxglove-sdk MCAP writer, whose chunks are compressed and written off the Python
side. If the recorder ever falls ``MAX_BACKLOG`` cycles behind, further cycles are counted
as ``dropped`` (shown in ``status.telemetry``) rather than letting memory grow: the cycle
never waits for the disk.

A crash loses at most the chunk being filled (``CHUNK_BYTES``, about 10 s at 250 Hz); the
black box keeps the last seconds anyway. Readers handle such a file (tools/lib/recording.py).
"""

from __future__ import annotations

import collections
import os
import threading
import time
from pathlib import Path
from typing import Any, Callable

import foxglove
import structlog
from foxglove.mcap import MCAPWriteOptions

from daemon.telemetry_schema import CYCLE_SCHEMA, CYCLE_TOPIC, METADATA_NAME

log = structlog.get_logger(__name__)

MAX_BACKLOG = 25_000            # cycles (100 s at 250 Hz) before new ones are dropped
CHUNK_BYTES = 256 * 1024
DRAIN_PERIOD_S = 0.02

# (cycle, seq, t, state, statusword, controlword, position, target, extras)
Row = tuple[int, int, float, str, list[int], list[int], list[int], list[int], Any]
Expand = Callable[[Any, float], dict[str, Any]]     # extras, t → the message's other fields


def recording_path(directory: Path, now: float | None = None) -> Path:
    stamp = time.strftime("%Y%m%dT%H%M%S", time.localtime(now))
    return directory / f"desectd-{stamp}-{os.getpid()}.mcap"


def prune(directory: Path, keep: int) -> list[Path]:
    """Delete the oldest recordings beyond ``keep`` (0 = keep all); returns what went."""
    if keep <= 0:
        return []
    files = sorted(directory.glob("desectd-*.mcap"), key=lambda p: p.stat().st_mtime)
    gone = files[:max(0, len(files) - keep)]
    for path in gone:
        path.unlink(missing_ok=True)
    return gone


class Recorder:
    """The recorder thread; ``record`` is what the cycle calls."""

    def __init__(self, path: Path, metadata: dict[str, str], expand: Expand,
                 extras: Callable[[], Any], live: Callable[[dict[str, Any]], None] | None = None
                 ) -> None:
        self.path = path
        self._expand = expand
        self._extras = extras
        self._live = live
        self._rows: collections.deque[Row] = collections.deque()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self.seq = 0                 # cycles handed to record(), dropped ones included
        self.recorded = 0
        self.dropped = 0
        self.errors = 0
        self.cpu_s = 0.0             # the recorder thread's own CPU time (encoding + writing)
        path.parent.mkdir(parents=True, exist_ok=True)
        self._context = foxglove.Context()
        self._writer = foxglove.open_mcap(path, context=self._context,
                                          writer_options=MCAPWriteOptions(chunk_size=CHUNK_BYTES))
        self._writer.write_metadata(METADATA_NAME, metadata)
        self._channel = foxglove.Channel(CYCLE_TOPIC, schema=CYCLE_SCHEMA, context=self._context)
        self._thread = threading.Thread(target=self._run, name="telemetry", daemon=True)
        self._thread.start()

    def record(self, cycle: int, state: str, statusword: list[int], controlword: list[int],
               position: list[int], target: list[int]) -> None:
        """Cycle thread: one append, no encoding, no I/O."""
        self.seq += 1
        if len(self._rows) >= MAX_BACKLOG:
            self.dropped += 1
            return
        self._rows.append((cycle, self.seq, time.monotonic(), state, statusword, controlword,
                           position, target, self._extras()))

    def write_metadata(self, name: str, values: dict[str, str]) -> None:
        if values:
            self._writer.write_metadata(name, values)

    def close(self) -> None:
        """Write what is queued, then the MCAP summary."""
        self._stop.set()
        self._wake.set()
        self._thread.join(10.0)
        self._writer.close()

    def status(self) -> dict[str, Any]:
        return {"recorded": self.recorded, "dropped": self.dropped, "errors": self.errors,
                "backlog": len(self._rows), "recorder_cpu_s": round(self.cpu_s, 3)}

    def _run(self) -> None:
        while True:
            stopping = self._stop.is_set()
            self._drain()
            if stopping:
                return
            self._wake.wait(DRAIN_PERIOD_S)

    def _drain(self) -> None:
        start = time.thread_time()
        self._write_queued()
        self.cpu_s += time.thread_time() - start

    def _write_queued(self) -> None:
        offset = time.time() - time.monotonic()        # log time: the cycle's wall clock
        while self._rows:
            cycle, seq, t, state, sw, cw, pos, target, extras = self._rows.popleft()
            try:
                msg = {"cycle": cycle, "seq": seq, "t": t, "state": state, "position": pos,
                       "target": target, "statusword": sw, "controlword": cw,
                       **self._expand(extras, t)}
                self._channel.log(msg, log_time=int((t + offset) * 1e9))
                if self._live is not None:
                    self._live(msg)
            except Exception as exc:          # one bad row must not end the recording
                self.errors += 1
                if self.errors == 1:
                    log.exception("telemetry.row_failed", error=str(exc), cycle=cycle)
                continue
            self.recorded += 1
