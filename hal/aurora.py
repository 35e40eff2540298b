"""NDI Aurora host driver: serial I/O in its own thread, samples to asyncio or thread consumers.

The thread runs the Combined API session (``shared/reference/ndi.md`` §3, §9.3, §11): reset
(serial break, or the ``RESET`` command where the line cannot carry a break - a pty never
does), ``INIT``, an optional ``COMM`` baud change, ``VER``/``APIREV`` (logged), ``PHSR`` ->
``PHF``/``PINIT``/``PHINF``/``PENA`` for every port handle the device reports, ``TSTART``,
then ``BX:0801`` polls at the device's frame rate (``TX:0801`` if the device rejects BX).
Every reply's CRC is checked by :mod:`hal.ndi`. On EIO, hangup or a silent device it
reports ``disconnected``, reopens the port path periodically (a USB adapter, or the
simulator's symlink, may come back) and runs the whole sequence again; ``close()`` sends
``TSTOP``.

Each new device frame becomes one :class:`TrackerSample`. A sample is valid only when every
enabled sensor was measured inside the characterised volume; otherwise it is invalid with a
``reason`` and carries no substitute pose - consumers never get the last good value back:

``missing`` (sensor not seen), ``out_of_volume`` / ``partially_out_of_volume`` (port status
0x40 / 0x80; the device's pose is still in ``handles``), ``no_sensor`` (no enabled handle),
``system_status`` (hardware failure / field generator disconnected), ``stale`` (the frame
number has not advanced for ``stale_after_s``), ``corrupt`` (CRC or framing error),
``disconnected``.

Polls that return an already reported frame are not new readings: they are re-polled a
quarter period later (which locks the poll phase just after the device's frame boundary) and
only become a ``stale`` sample when no new frame arrives in time. Missed device frames show as
frame-number gaps (a real Aurora counts 8 per frame).
"""

from __future__ import annotations

import asyncio
import collections
import os
import queue
import threading
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass

import serial
import structlog

from daemon.realtime import request_fifo
from hal.ndi import (
    BX_START,
    FRAME_STEP,
    RESET_REPLY,
    SYS_HARDWARE_CHANGE,
    SYS_HARDWARE_FAILURE,
    BxReply,
    HandlePose,
    NdiDeviceError,
    NdiError,
    Reply,
    TxReply,
    crc16,
    encode_command,
    parse_bx,
    parse_reply,
    parse_tx,
)

__all__ = ["AuroraDriver", "TrackerSample", "COMM_BAUD_CODES"]

log = structlog.get_logger("hal.aurora")

# COMM baud codes (ndi.md §3); the other COMM fields stay 8N1, no handshake (BX needs 8 bits).
COMM_BAUD_CODES = {9600: "0", 14400: "1", 19200: "2", 38400: "3", 57600: "4", 115200: "5",
                   921600: "6", 1228739: "7", 230400: "A"}
_REPLY_OPTION = "0801"        # transforms + status, out-of-volume sensors still reported
_SLOW_COMMANDS = {"PINIT": 5.0, "TSTART": 5.0}   # real Aurora: up to 2.6 s / 2 s (ndi.md §3)
_CHUNK_S = 0.05               # serial read granularity: how fast close() and deadlines act
_GAP_S = 0.1                  # silence inside a reply that makes it corrupt (ndicapi: 0.1 s)
_TRIES = 3                    # attempts per setup command when the reply is corrupt
_TOOL_PRIORITY = {"01": "S", "03": "B"}   # PENA priority by tool main type (PLUS, sawNDI)
_BX_UNSUPPORTED = (0x01, 0x32, 0x33)   # invalid command / operation / feature: use TX


@dataclass(frozen=True)
class TrackerSample:
    """One reading. ``handles`` are the device's entries for this frame (empty when there is
    no trustworthy reply); use a pose only when ``valid`` - ``reason`` says why not."""

    time_monotonic: float
    frame_number: int | None
    handles: list[HandlePose]
    valid: bool
    reason: str | None


class _Disconnected(Exception):
    """The port or the device is gone; reopen and run the sequence again."""


class _Stopping(Exception):
    """close() was called while the thread waited."""


class _NoReply(Exception):
    """No complete reply before the deadline; ``partial`` is what did arrive."""

    def __init__(self, partial: bytes) -> None:
        super().__init__(f"no complete reply ({len(partial)} bytes arrived)")
        self.partial = partial


def _frames_between(earlier: int, later: int) -> int:
    """Device frames produced between two frame numbers read in turn (uint32 wrap-around)."""
    return max(0, (later - earlier) % 2 ** 32 // FRAME_STEP - 1)


def _is_pty(port: str) -> bool:
    return os.path.realpath(port).startswith("/dev/pts/")


def _phsr_handles(reply: Reply) -> list[int]:
    """Port handles of a PHSR reply: ``NN`` then NN x (``hh`` + 3-hex status)."""
    text = reply.text
    count = int(text[:2], 16)
    if len(text) != 2 + 5 * count:
        raise NdiError(f"malformed PHSR reply {text!r}")
    return [int(text[2 + 5 * i:4 + 5 * i], 16) for i in range(count)]


def _classify(handles: list[HandlePose], system_status: int) -> str | None:
    """Why a frame is not a valid reading (None: it is)."""
    if system_status & (SYS_HARDWARE_FAILURE | SYS_HARDWARE_CHANGE):
        return "system_status"
    active = [h for h in handles if h.status != "disabled"]
    if not active:
        return "no_sensor"
    for h in active:
        if h.out_of_volume:
            return "out_of_volume"
        if not h.valid:
            return "missing"
        if h.partially_out_of_volume:
            return "partially_out_of_volume"
    return None


class AuroraDriver:
    """Driver for one Aurora on a serial port (``/dev/ttyUSB0``, or the simulator's link).

    ``baud`` is the rate used for tracking. ``change_baud`` (default: off on a pty, on
    otherwise) resets to the device's 9600 and switches both ends to ``baud`` with ``COMM``;
    without it the port stays at ``baud``. ``reset``: ``"auto"`` (break, or the ``RESET``
    command on a pty), ``"break"`` or ``"command"``. ``rate_hz`` is the device's frame rate,
    which is also the poll rate.

    ``start()`` starts the thread; consume with ``async for s in driver.poses()`` or, from a
    thread, ``q = driver.subscribe()`` and ``q.get()`` (None once closed). ``close()`` stops.
    ``latest`` is the newest sample; ``counts`` counts samples by reason (``valid`` for valid
    ones), ``connections``, ``repolls`` and ``missed_frames`` (device frames between two that
    were read, never seen: BX returns only the latest one); ``device_info`` has VER, APIREV
    and the handles. ``realtime_priority`` (1-99) asks SCHED_FIFO for the I/O thread, so a
    busy machine delays its polls less (refused: logged, normal priority; ``realtime``).
    """

    def __init__(self, port: str, baud: int = 115200, *, rate_hz: float = 40.0,
                 change_baud: bool | None = None, reset: str = "auto",
                 reply_timeout_s: float = 0.5, reset_timeout_s: float = 7.0,
                 retry_interval_s: float = 0.5, stale_after_s: float | None = None,
                 realtime_priority: int = 0) -> None:
        if baud not in COMM_BAUD_CODES:
            raise ValueError(f"baud {baud} is not an NDI COMM rate {sorted(COMM_BAUD_CODES)}")
        if reset not in ("auto", "break", "command"):
            raise ValueError("reset must be 'auto', 'break' or 'command'")
        self.port = port
        self.baud = baud
        self.rate_hz = rate_hz
        self.change_baud = (not _is_pty(port)) if change_baud is None else change_baud
        self.reset_mode = reset
        self.reply_timeout_s = reply_timeout_s
        self.reset_timeout_s = reset_timeout_s
        self.retry_interval_s = retry_interval_s
        self.stale_after_s = 3.0 / rate_hz if stale_after_s is None else stale_after_s
        self.realtime_priority = realtime_priority
        self.realtime = False
        self.device_info: dict[str, object] = {}
        self.latest: TrackerSample | None = None
        self.counts: collections.Counter[str] = collections.Counter()
        self._ser: serial.Serial | None = None
        self._tracking = False
        self._use_tx = False
        # consumer key -> callback on the driver thread; replaced, never mutated (no lock to read)
        self._listeners: dict[object, Callable[[TrackerSample | None], None]] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._final = False               # close(): the last commands may still wait for replies
        self._thread: threading.Thread | None = None
        self._closed = False

    # -- lifecycle and consumers ----------------------------------------------------------

    def start(self) -> AuroraDriver:
        """Start the I/O thread (it connects, and reconnects, on its own)."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="aurora", daemon=True)
            self._thread.start()
        return self

    def close(self) -> None:
        """TSTOP, close the port, end every consumer's stream."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(10.0)
            self._thread = None
        self._closed = True
        self._emit(None)

    def __enter__(self) -> AuroraDriver:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def connected(self) -> bool:
        """True while tracking (between TSTART and a disconnection)."""
        return self._tracking

    @property
    def poll_command(self) -> str:
        """``BX``, or ``TX`` after the device rejected BX."""
        return "TX" if self._use_tx else "BX"

    def subscribe(self, maxsize: int = 256) -> queue.Queue[TrackerSample | None]:
        """A queue that gets every sample (oldest dropped when full) and None after close()."""
        q: queue.Queue[TrackerSample | None] = queue.Queue(maxsize)

        def put(sample: TrackerSample | None) -> None:
            while True:
                try:
                    q.put_nowait(sample)
                    return
                except queue.Full:
                    try:
                        q.get_nowait()
                    except queue.Empty:
                        pass

        self._add_listener(q, put)
        return q

    def unsubscribe(self, q: queue.Queue[TrackerSample | None]) -> None:
        self._remove_listener(q)

    async def poses(self, maxsize: int = 256) -> AsyncIterator[TrackerSample]:
        """Every sample from now on, until close(); never blocks the event loop."""
        loop = asyncio.get_running_loop()
        q: asyncio.Queue[TrackerSample | None] = asyncio.Queue()

        def put(sample: TrackerSample | None) -> None:      # on the loop
            if q.qsize() >= maxsize:
                q.get_nowait()
            q.put_nowait(sample)

        def push(sample: TrackerSample | None) -> None:     # on the driver thread
            loop.call_soon_threadsafe(put, sample)

        self._add_listener(q, push)
        try:
            while (sample := await q.get()) is not None:
                yield sample
        finally:
            self._remove_listener(q)

    def _add_listener(self, key: object, fn: Callable[[TrackerSample | None], None]) -> None:
        with self._lock:
            self._listeners = {**self._listeners, key: fn}
        if self._closed:
            fn(None)

    def _remove_listener(self, key: object) -> None:
        with self._lock:
            self._listeners = {k: f for k, f in self._listeners.items() if k is not key}

    def _emit(self, sample: TrackerSample | None) -> None:
        for key, fn in self._listeners.items():
            try:
                fn(sample)
            except RuntimeError:       # its event loop is closed
                self._remove_listener(key)

    def _publish(self, frame_number: int | None, handles: list[HandlePose],
                 reason: str | None) -> None:
        sample = TrackerSample(time.monotonic(), frame_number, handles, reason is None, reason)
        self.latest = sample
        self.counts[reason or "valid"] += 1
        self._emit(sample)

    # -- the I/O thread -------------------------------------------------------------------

    def _run(self) -> None:
        self.realtime = request_fifo(self.realtime_priority, "aurora")
        reported = False                # the current outage has been logged as a warning
        while not self._stop.is_set():
            try:
                self._open()
                self._connect()
                reported = False
                self.counts["connections"] += 1
                self._stream()
            except _Stopping:
                break
            except Exception as exc:    # _Disconnected, NdiError, OSError - or a bug: keep going
                if self._stop.is_set():
                    break
                (log.debug if reported else log.warning)(
                    "aurora.disconnected", port=self.port, error=f"{type(exc).__name__}: {exc}",
                    retry_s=self.retry_interval_s)
                reported = True
                self._tracking = False
                self._publish(None, [], "disconnected")
                self._close_port()
                self._stop.wait(self.retry_interval_s)
        self._shutdown()

    def _open(self) -> None:
        self._use_tx = False
        self._ser = serial.Serial(self.port, 9600 if self.change_baud else self.baud,
                                  timeout=_CHUNK_S, exclusive=True)
        self._ser.reset_input_buffer()

    def _close_port(self) -> None:
        if self._ser is not None:
            try:
                self._ser.close()
            except OSError:
                pass
            self._ser = None

    def _shutdown(self) -> None:
        """Leave the device idle at its default line settings, then close."""
        if self._ser is not None and self._tracking:
            self._tracking = False
            self._final = True
            try:
                self._command("TSTOP")
                if self.change_baud:
                    self._command("COMM", "00000")
            except (_Disconnected, NdiError, OSError) as exc:
                log.info("aurora.tstop_failed", error=str(exc))
        self._close_port()

    def _connect(self) -> None:
        self._reset()
        try:
            self._command("INIT")
        except NdiDeviceError:          # e.g. still tracking for a host that died
            self._command("TSTOP", check=False)
            self._command("INIT")
        if self.change_baud:
            self._command("COMM", COMM_BAUD_CODES[self.baud], "0000")
            self._stop.wait(0.1)                # the device switches after its OKAY
            assert self._ser is not None
            self._ser.baudrate = self.baud
        info: dict[str, object] = {}
        for name, args in (("VER", ("0",)), ("APIREV", ())):
            try:
                info[name.lower()] = self._command(name, *args).text
            except NdiDeviceError as exc:
                info[name.lower()] = None
                log.info("aurora.info_unavailable", command=name, error=str(exc))
        for handle in _phsr_handles(self._command("PHSR", "01")):
            self._command("PHF", f"{handle:02X}")
        for _ in range(4):        # splitters reveal more handles once others are initialised
            pending = _phsr_handles(self._command("PHSR", "02"))
            if not pending:
                break
            for handle in pending:
                try:
                    self._command("PINIT", f"{handle:02X}")
                except NdiDeviceError as exc:
                    log.warning("aurora.pinit_failed", handle=handle, error=str(exc))
        for handle in _phsr_handles(self._command("PHSR", "03")):
            try:
                tool = self._command("PHINF", f"{handle:02X}", "0001").text[:2]
            except NdiDeviceError:
                tool = ""
            self._command("PENA", f"{handle:02X}", _TOOL_PRIORITY.get(tool, "D"))
        enabled = _phsr_handles(self._command("PHSR", "04"))
        if not enabled:
            log.warning("aurora.no_sensor", port=self.port)
        self._command("TSTART")
        self._tracking = True
        info["handles"] = enabled
        self.device_info = info
        ver = str(info.get("ver") or "")
        log.info("aurora.connected", port=self.port, baud=self.baud,
                 firmware=next((line.split(":", 1)[1].strip() for line in ver.split("\n")
                                if line.startswith("Freeze Tag:")), None),
                 api_revision=info.get("apirev"), handles=[f"{h:02X}" for h in enabled])

    def _reset(self) -> None:
        """Break (where the line carries one) else the RESET command; both answer RESET.
        A device that answers RESET with an error is alive at this baud; INIT will do."""
        assert self._ser is not None
        if self.reset_mode == "break" or (self.reset_mode == "auto" and not _is_pty(self.port)):
            try:
                self._ser.send_break(0.3)
                if self._read_ascii(time.monotonic() + self.reset_timeout_s) == RESET_REPLY:
                    return
            except (_NoReply, OSError) as exc:
                log.info("aurora.break_no_reset", error=str(exc))
        bauds = [9600, self.baud] if self.change_baud else [self.baud]
        for baud in bauds:
            self._ser.baudrate = baud
            try:
                reply = self._command("RESET", "0", check=False)
            except _Disconnected:
                continue
            if reply.kind in ("reset", "error"):
                self._ser.baudrate = 9600 if self.change_baud and reply.kind == "reset" else baud
                return
        raise _Disconnected("no answer to break or RESET")

    def _command(self, name: str, *args: str, check: bool = True) -> Reply:
        """Send one command and return its CRC-checked reply; ERRORxx raises NdiDeviceError
        (``check``). Corrupt replies are retried; silence is a disconnection."""
        timeout = max(self.reply_timeout_s, _SLOW_COMMANDS.get(name, 0.0))
        raw = encode_command(name, *args)
        for attempt in range(_TRIES):
            try:
                self._send(raw)
                reply = parse_reply(self._read_ascii(time.monotonic() + timeout))
            except _NoReply as exc:
                if not exc.partial:
                    raise _Disconnected(f"no reply to {name}") from None
                log.info("aurora.corrupt_reply", command=name, attempt=attempt, error=str(exc))
                self._drain()
                continue
            except NdiError as exc:
                log.info("aurora.corrupt_reply", command=name, attempt=attempt, error=str(exc))
                self._drain()
                continue
            if reply.kind == "reset" and name != "RESET":
                raise _Disconnected(f"device reset itself (reply to {name})")
            return reply.raise_for_error() if check else reply
        raise _Disconnected(f"{_TRIES} corrupt replies to {name}")

    def _stream(self) -> None:
        period = 1.0 / self.rate_hz
        last_frame: int | None = None
        last_new = time.monotonic()
        due = last_new
        while True:
            if self._stop.wait(max(0.0, due - time.monotonic())):
                raise _Stopping()
            reply = self._poll()
            now = time.monotonic()
            if reply is None:                              # corrupt, already reported
                due = max(due + period, now)
                continue
            frame = reply.frame_number
            if frame is not None and last_frame is not None and \
                    not 0 < (frame - last_frame) % 2 ** 32 < 2 ** 31:
                self.counts["repolls"] += 1
                if now - last_new >= self.stale_after_s:
                    self._publish(frame, [], "stale")
                    last_new = now
                due = now + period / 4
                continue
            if frame is not None and last_frame is not None:
                self.counts["missed_frames"] += _frames_between(last_frame, frame)
            last_frame, last_new = frame, now
            handles = list(reply.handles)
            self._publish(frame, handles, _classify(handles, reply.system_status))
            due = max(due + period, now)              # late: poll at once, no catch-up burst

    def _poll(self) -> BxReply | TxReply | None:
        """One BX (or TX) exchange; None after publishing a ``corrupt`` sample."""
        raw = encode_command(self.poll_command, _REPLY_OPTION)
        deadline = time.monotonic() + self.reply_timeout_s
        try:
            self._send(raw)
            if self._use_tx:
                return parse_tx(self._read_ascii(deadline))
            return parse_bx(self._read_bx(deadline))
        except NdiDeviceError as exc:
            if exc.code not in _BX_UNSUPPORTED or self._use_tx:
                raise _Disconnected(f"device error while tracking: {exc}") from None
            log.warning("aurora.tx_fallback", error=str(exc))
            self._use_tx = True
            return self._poll()
        except _NoReply as exc:
            if not exc.partial:
                raise _Disconnected("device stopped answering") from None
            error: Exception = exc
        except NdiError as exc:
            error = exc
        log.debug("aurora.corrupt_reply", error=str(error))
        self._publish(None, [], "corrupt")
        self._drain()
        return None

    # -- bytes on the line ----------------------------------------------------------------

    def _send(self, raw: bytes) -> None:
        assert self._ser is not None
        self._ser.reset_input_buffer()          # whatever is left belongs to no request
        self._ser.write(raw)

    def _read_some(self, n: int, deadline: float, buf: bytearray) -> None:
        """Append up to ``n`` bytes (at least one). _NoReply at the deadline, or sooner when
        a reply that has started pauses for _GAP_S (a device sends a reply in one go)."""
        assert self._ser is not None
        start = time.monotonic()
        while True:
            if self._stop.is_set() and not self._final:
                raise _Stopping()
            chunk = self._ser.read(min(n, max(1, self._ser.in_waiting)))
            if chunk:
                buf += chunk
                return
            now = time.monotonic()
            if now >= deadline or (buf and now - start >= _GAP_S):
                raise _NoReply(bytes(buf))

    def _read_ascii(self, deadline: float, buf: bytearray | None = None) -> bytes:
        """Bytes up to and including the CR that ends an ASCII reply."""
        buf = bytearray() if buf is None else buf
        while not buf.endswith(b"\r"):
            self._read_some(4096, deadline, buf)
            if b"\r" in buf[:-1]:
                break                  # more after a CR: garbage, parse_reply will say so
        return bytes(buf)

    def _read_bx(self, deadline: float) -> bytes:
        """A BX frame (C4 A5, length, header CRC, body, body CRC) or an ASCII reply."""
        buf = bytearray()
        while len(buf) < 6:
            self._read_some(6 - len(buf), deadline, buf)
            if not BX_START.startswith(bytes(buf[:2])):
                if buf[:1] in (b"E", b"R"):                 # ERRORxx, RESET
                    return self._read_ascii(deadline, buf)
                return bytes(buf)                           # garbage: parse_bx rejects it
        if crc16(buf[:4]) != int.from_bytes(buf[4:6], "little"):
            return bytes(buf)            # bad header, length untrustworthy: parse_bx rejects it
        total = int.from_bytes(buf[2:4], "little") + 8
        while len(buf) < total:
            self._read_some(total - len(buf), deadline, buf)
        return bytes(buf)

    def _drain(self) -> None:
        """After garbage: read until the line has been quiet for one read chunk."""
        assert self._ser is not None
        while self._ser.read(max(1, self._ser.in_waiting)):
            if self._stop.is_set() and not self._final:
                raise _Stopping()
