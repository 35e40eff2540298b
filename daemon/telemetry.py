"""Telemetry: every control cycle to an MCAP file, a decimated view to a live Foxglove server.

The cycle only appends a tuple of values it already has (and references to the runner's
motion and the tracker's latest sample) to a deque; the recorder thread turns each into
one JSON message on ``/control/cycle`` (fields: ``daemon.telemetry_schema``) and sends it
down a pipe to the writer process (``daemon.mcap_writer``), which compresses and writes
the file: compression in this process held the interpreter lock for milliseconds per
chunk, locking the cycle out. If the recorder ever falls ``MAX_BACKLOG`` cycles behind,
further cycles are counted as ``dropped`` (shown in ``status.telemetry``) rather than
letting memory grow: the cycle never waits for the disk.

The daemon dying, however, costs nothing it had sent: the writer finishes the file when
its input ends. The writer dying costs what its pipe held and its unfinished chunk (about
2 s); the recorder then starts a new writer on a new file (``-1``, ``-2``, ... after the
name) with the same metadata. Readers handle a file without its end
(tools/lib/recording.py).
"""

from __future__ import annotations

import collections
import json
import os
import select
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable

import structlog

from daemon.mcap_writer import MESSAGE, READY_LINE, frame, metadata_frame
from daemon.procstat import process_cpu_s
from daemon.telemetry_schema import METADATA_NAME

log = structlog.get_logger(__name__)

MAX_BACKLOG = 25_000            # cycles (100 s at 250 Hz) before new ones are dropped
DRAIN_PERIOD_S = 0.02
WRITER_START_S = 20.0           # for the writer process to open its file
WRITER_CLOSE_S = 10.0           # for it to finish the file once its input ends
MAX_WRITER_STARTS = 4           # writer processes one recorder starts before it gives up

# (cycle, seq, t, state, statusword, controlword, position, target, extras)
Row = tuple[int, int, float, str, list[int], list[int], list[int], list[int], Any]
Expand = Callable[[Any, float], dict[str, Any]]     # extras, t → the message's other fields


def recording_path(directory: Path, now: float | None = None) -> Path:
    stamp = time.strftime("%Y%m%dT%H%M%S", time.localtime(now))
    return directory / f"desectd-{stamp}-{os.getpid()}.mcap"


def continued_path(first: Path, part: int) -> Path:
    """Where the recording goes on after its writer was lost ``part`` times."""
    return first.with_name(f"{first.stem}-{part}{first.suffix}")


def prune(directory: Path, keep: int) -> list[Path]:
    """Delete the oldest recordings beyond ``keep`` (0 = keep all); returns what went."""
    if keep <= 0:
        return []
    files = sorted(directory.glob("desectd-*.mcap"), key=lambda p: p.stat().st_mtime)
    gone = files[:max(0, len(files) - keep)]
    for path in gone:
        path.unlink(missing_ok=True)
    return gone


class WriterLost(Exception):
    """The writer process is gone (or never came up); the message says how."""


class WriterProcess:
    """One ``daemon.mcap_writer`` child and the pipe to it; used by the recorder thread only
    (after ``__init__``), so frames are never interleaved."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.proc = subprocess.Popen([sys.executable, "-m", "daemon.mcap_writer", str(path)],
                                      stdin=subprocess.PIPE, stdout=subprocess.PIPE, bufsize=0)
        assert self.proc.stdin is not None and self.proc.stdout is not None
        ready, _, _ = select.select([self.proc.stdout], [], [], WRITER_START_S)
        line = self.proc.stdout.readline() if ready else b""
        self.proc.stdout.close()
        if line != READY_LINE:
            self.proc.kill()
            raise WriterLost(f"the MCAP writer for {path} did not start (exit code "
                             f"{self.proc.wait()}; its error is in the log above)")

    def send(self, data: bytes) -> None:
        """All of ``data`` down the pipe (blocking, the lock released), or WriterLost."""
        assert self.proc.stdin is not None
        view = memoryview(data)
        try:
            while view:
                view = view[os.write(self.proc.stdin.fileno(), view):]
        except OSError as exc:
            raise WriterLost(f"the MCAP writer for {self.path} is gone "
                             f"(exit code {self.proc.poll()}): {exc}") from exc

    def cpu_s(self) -> float:
        """Its CPU time so far (user + system; 0.0 where /proc has none)."""
        try:
            return process_cpu_s(self.proc.pid)
        except OSError:
            return 0.0

    def close(self) -> int | None:
        """End its input and wait for it to finish the file; its exit code."""
        assert self.proc.stdin is not None
        try:
            self.proc.stdin.close()
        except OSError:
            pass
        try:
            return self.proc.wait(WRITER_CLOSE_S)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.wait()


class Recorder:
    """The recorder thread; ``record`` is what the cycle calls."""

    def __init__(self, path: Path, metadata: dict[str, str], expand: Expand,
                 extras: Callable[[], Any], live: Callable[[dict[str, Any]], None] | None = None
                 ) -> None:
        self.path = path
        self._first_path = path
        self._expand = expand
        self._extras = extras
        self._live = live
        self._rows: collections.deque[Row] = collections.deque()
        self._metadata: dict[str, dict[str, str]] = {METADATA_NAME: metadata}  # for a new file
        self._new_metadata: collections.deque[bytes] = collections.deque()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self.seq = 0                 # cycles handed to record(), dropped ones included
        self.recorded = 0
        self.dropped = 0
        self.errors = 0
        self.writer_starts = 0
        self.cpu_s = 0.0             # the recorder thread's own CPU time (encoding + sending)
        path.parent.mkdir(parents=True, exist_ok=True)
        self._writer: WriterProcess | None = self._start_writer()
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
        """A further metadata record (also written again to a continued file)."""
        if values:
            self._metadata[name] = dict(values)
            self._new_metadata.append(metadata_frame(name, values))
            self._wake.set()

    def close(self) -> None:
        """Write what is queued, then let the writer finish the file."""
        self._stop.set()
        self._wake.set()
        self._thread.join(10.0)
        if self._writer is not None:
            code, self._writer = self._writer.close(), None
            if code != 0:
                log.error("telemetry.writer_failed", path=str(self.path), exit_code=code)

    def status(self) -> dict[str, Any]:
        writer = self._writer
        return {"recorded": self.recorded, "dropped": self.dropped, "errors": self.errors,
                "backlog": len(self._rows), "recorder_cpu_s": round(self.cpu_s, 3),
                "writer_pid": self.writer_pid,
                "writer_cpu_s": 0.0 if writer is None else round(writer.cpu_s(), 3),
                "writer_restarts": max(0, self.writer_starts - 1)}

    @property
    def writer_pid(self) -> int | None:
        """The writer process (None once recording stopped)."""
        writer = self._writer
        return None if writer is None else writer.proc.pid

    def _start_writer(self) -> WriterProcess:
        """A writer on the next file, given every metadata record so far."""
        path = continued_path(self._first_path, self.writer_starts) if self.writer_starts \
            else self._first_path
        self.writer_starts += 1
        writer = WriterProcess(path)
        self._new_metadata.clear()
        try:
            writer.send(b"".join(metadata_frame(n, v) for n, v in list(self._metadata.items())))
        except WriterLost:
            writer.close()
            raise
        self.path = path
        return writer

    def _run(self) -> None:
        while True:
            stopping = self._stop.is_set()
            self._drain()
            if stopping:
                return
            self._wake.wait(DRAIN_PERIOD_S)
            self._wake.clear()

    def _drain(self) -> None:
        start = time.thread_time()
        batch, rows = self._encode_queued()
        self.cpu_s += time.thread_time() - start
        if self._writer is None:
            self.dropped += rows
            return
        try:
            self._writer.send(batch)
            self.recorded += rows
        except WriterLost as exc:
            self.dropped += rows
            self._writer_lost(exc)

    def _writer_lost(self, exc: WriterLost) -> None:
        """Go on in a new file, or, after MAX_WRITER_STARTS, stop recording (every further
        cycle counted as dropped)."""
        assert self._writer is not None
        code, self._writer = self._writer.close(), None
        log.error("telemetry.writer_lost", error=str(exc), exit_code=code,
                  starts=self.writer_starts)
        if self._stop.is_set():
            return
        if self.writer_starts >= MAX_WRITER_STARTS:
            log.error("telemetry.recording_stopped", starts=self.writer_starts)
            return
        try:
            self._writer = self._start_writer()
            log.info("telemetry.continued", path=str(self.path))
        except WriterLost as again:
            log.error("telemetry.recording_stopped", error=str(again))

    def _encode_queued(self) -> tuple[bytes, int]:
        """The queued metadata and cycles as frames for the writer; and how many cycles."""
        frames = [self._new_metadata.popleft() for _ in range(len(self._new_metadata))]
        offset = time.time() - time.monotonic()        # log time: the cycle's wall clock
        rows = 0
        while self._rows:
            cycle, seq, t, state, sw, cw, pos, target, extras = self._rows.popleft()
            try:
                msg = {"cycle": cycle, "seq": seq, "t": t, "state": state, "position": pos,
                       "target": target, "statusword": sw, "controlword": cw,
                       **self._expand(extras, t)}
                frames.append(frame(MESSAGE, json.dumps(msg).encode(), int((t + offset) * 1e9)))
                if self._live is not None:
                    self._live(msg)
            except Exception as exc:          # one bad row must not end the recording
                self.errors += 1
                if self.errors == 1:
                    log.exception("telemetry.row_failed", error=str(exc), cycle=cycle)
                continue
            rows += 1
        return b"".join(frames), rows
