"""NDI Aurora simulator: the Combined API on a pseudo-terminal, as its own process or a thread.

``python -m hal.sim.aurora --link PATH [--rate HZ] [--seed N]`` opens a pty, makes ``PATH`` a
symlink to its slave (a host opens that like ``/dev/ttyUSB0``), logs one ``aurora_sim.ready``
JSON line and serves until SIGTERM/SIGINT, then removes the link. Faults, for tests:

* SIGUSR1 toggles ``tracker_unplug``: the device vanishes (pty master closed, so the host
  sees EIO/hangup; the link is removed like a udev node) and comes back on the next SIGUSR1
  as a freshly powered-up device on a new pty behind the same link.
* SIGUSR2 is a ``tracker_garbage`` burst: the next replies are corrupted (noise, replaced,
  flipped or truncated bytes) until 512 bytes of garbage have gone out.

In-process the same is :class:`AuroraSim` (``start()`` returns the path to open;
``unplug()``, ``replug()``, ``inject_garbage(n)``). :class:`AuroraDevice` is the device
itself without any I/O, so command handling can be tested call by call.

Protocol: ``shared/reference/ndi.md`` (framing §1, commands §3, errors §4, status §5, BX §6,
TX §7, Aurora §8, what peers such as ndicapi/scikit-surgerynditracker need §9). Encoding and
CRCs come from :mod:`hal.ndi`. One sensor (port handle 0x0A) is simulated; its true pose comes
from a pose source and goes through a :class:`MeasurementModel`. Frames are produced at
``rate_hz`` with frame numbers advancing by 8 per frame like a real Aurora's field-generator
counter; BX/TX report the latest frame. Commands are answered at once (a real Aurora takes
~50 ms for INIT and seconds for TSTART); a serial break cannot cross a pty, so the reset is the
``RESET`` command (or :meth:`AuroraDevice.serial_break` in-process).
"""

from __future__ import annotations

import argparse
import collections
import math
import os
import queue
import random
import select
import signal
import sys
import threading
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import structlog

from daemon.logs import configure_logging
from hal.ndi import (
    FRAME_STEP,
    PORT_OUT_OF_VOLUME,
    RESET_REPLY,
    HandlePose,
    NdiCommandError,
    NdiCrcError,
    disabled_pose,
    encode_bx,
    encode_error,
    encode_reply,
    encode_tx,
    missing_pose,
    parse_command,
    valid_pose,
)
from hal.sim.tracker_model import LissajousPose, MeasurementModel, PoseSource

__all__ = ["AuroraDevice", "AuroraSim", "SENSOR_HANDLE", "main"]

log = structlog.get_logger("aurora_sim")

SENSOR_HANDLE = 0x0A
_MAX_COMMAND = 1024        # bytes without CR before the device gives up on a command
_TRUTH_FRAMES = 4096       # true poses kept for ground-truth look-ups (~100 s at 40 Hz)
_GARBAGE_BURST = 512       # bytes per SIGUSR2

# Port status as a real Aurora reports it: plugged, after PINIT, after PENA (ndi.md §5).
_PS_OCCUPIED, _PS_INITIALIZED, _PS_ENABLED = 0x001, 0x01F, 0x03F

# COMM fields: baud, data bits, parity, stop bits, handshake (ndi.md §3).
_COMM_FIELDS = ("01234567A", "01", "012", "01", "01")
_REPLY_OPTIONS = (0x0001, 0x0801)   # what BX/TX report for an Aurora (codec: hal.ndi)
_PRIORITIES = "SDB"

# Errors (ndi.md §4)
E_INVALID, E_TOO_LONG, E_TOO_SHORT, E_CRC = 0x01, 0x02, 0x03, 0x04
E_PARAM_COUNT, E_HANDLE, E_PRIORITY, E_MODE = 0x07, 0x08, 0x09, 0x0C
E_NOT_INITIALIZED_PORT, E_NOT_INITIALIZED, E_RANGE = 0x0E, 0x10, 0x23


class _Reject(Exception):
    """A command the device answers with ERRORxx."""

    def __init__(self, code: int) -> None:
        super().__init__(f"ERROR{code:02X}")
        self.code = code


@dataclass
class _Port:
    handle: int
    state: str = "occupied"      # occupied -> initialized -> enabled

    @property
    def status(self) -> int:
        return {"occupied": _PS_OCCUPIED, "initialized": _PS_INITIALIZED,
                "enabled": _PS_ENABLED}[self.state]


class AuroraDevice:
    """The Aurora's command interpreter and tracking state; no I/O, no threads.

    ``feed(bytes) -> [reply, ...]`` for a byte stream, ``command(raw) -> reply`` for one
    CR-terminated command, ``serial_break()`` for a line break. ``truth(frame_number)`` is the
    true pose behind a reported frame. ``clock`` drives frames and BEEP (injectable).
    """

    def __init__(self, pose_source: PoseSource | None = None,
                 model: MeasurementModel | None = None, *, rate_hz: float = 40.0,
                 firmware: str = "AURORA Rev 011", api_revision: str = "D.002.007",
                 bx_supported: bool = True, clock: Callable[[], float] = time.monotonic) -> None:
        if rate_hz <= 0:
            raise ValueError("rate_hz must be positive")
        self.model = model or MeasurementModel()
        self.pose_source = pose_source or LissajousPose(
            center_mm=self.model.volume.center, clock=clock)
        self.rate_hz = rate_hz
        self.firmware = firmware
        self.api_revision = api_revision
        self.bx_supported = bx_supported
        self._clock = clock
        self._buffer = bytearray()
        self._truth: collections.OrderedDict[int, tuple[tuple[float, ...], tuple[float, ...]]
                                             | None] = collections.OrderedDict()
        self._handlers: dict[str, Callable[[str], bytes]] = {
            "RESET": self._reset, "INIT": self._init, "COMM": self._comm, "VER": self._ver,
            "APIREV": self._apirev, "GETINFO": self._getinfo, "ECHO": self._echo,
            "BEEP": self._beep, "PHSR": self._phsr, "PHINF": self._phinf, "PHF": self._phf,
            "PINIT": self._pinit, "PENA": self._pena, "PDIS": self._pdis,
            "TSTART": self._tstart, "TSTOP": self._tstop, "BX": self._bx, "TX": self._tx,
        }
        self.power_up()

    # -- power, reset, stream -------------------------------------------------------------

    def power_up(self) -> None:
        """State after power-up or a reset: 9600 8N1, not initialised, the sensor plugged in."""
        self.mode = "reset"               # reset -> (INIT) setup -> (TSTART) tracking
        self.comm = "00000"
        self.ports = {SENSOR_HANDLE: _Port(SENSOR_HANDLE)}
        self._epoch = self._clock()
        self._frame_index = -1
        self._frame: HandlePose | None = None
        self._beep_until = 0.0
        self._buffer.clear()

    def serial_break(self) -> bytes:
        """A serial break on the line: reset, and the ``RESET`` reply."""
        self.power_up()
        return RESET_REPLY

    def feed(self, data: bytes) -> list[bytes]:
        """Bytes from the host in, one reply per complete command out."""
        self._buffer += data
        replies = []
        while (end := self._buffer.find(b"\r")) >= 0:
            raw = bytes(self._buffer[:end + 1])
            del self._buffer[:end + 1]
            replies.append(self.command(raw))
        if len(self._buffer) > _MAX_COMMAND:
            self._buffer.clear()
            replies.append(encode_error(E_TOO_LONG))
        return replies

    def command(self, raw: bytes) -> bytes:
        """The reply to one CR-terminated command, colon form (CRC checked) or space form."""
        if len(raw) > _MAX_COMMAND:
            return encode_error(E_TOO_LONG)
        try:
            cmd = parse_command(raw)
        except NdiCrcError:
            return encode_error(E_CRC)
        except NdiCommandError:
            return encode_error(E_TOO_SHORT if raw.strip() == b"" else E_INVALID)
        handler = self._handlers.get(cmd.name.upper())
        if handler is None:
            return encode_error(E_INVALID)
        try:
            return handler(cmd.params)
        except _Reject as exc:
            return encode_error(exc.code)

    def truth(self, frame_number: int) -> tuple[tuple[float, ...], tuple[float, ...]] | None:
        """The true (position, quaternion) behind a reported frame (None: sensor not seen).
        KeyError for a frame never reported or too old."""
        return self._truth[frame_number]

    # -- helpers ---------------------------------------------------------------------------

    def _need(self, *modes: str) -> None:
        if self.mode not in modes:
            raise _Reject(E_NOT_INITIALIZED if self.mode == "reset" else E_MODE)

    @staticmethod
    def _hex_field(text: str, width: int) -> int:
        if len(text) != width:
            raise _Reject(E_PARAM_COUNT)
        try:
            return int(text, 16)
        except ValueError:
            raise _Reject(E_RANGE) from None

    def _port(self, text: str) -> _Port:
        port = self.ports.get(self._hex_field(text, 2))
        if port is None:
            raise _Reject(E_HANDLE)
        return port

    def _current_frame(self) -> HandlePose:
        """The sensor's entry in the latest frame; a new frame measures anew."""
        index = math.floor((self._clock() - self._epoch) * self.rate_hz)
        if index != self._frame_index or self._frame is None:
            self._frame_index = index
            number = (FRAME_STEP * index) & 0xFFFFFFFF
            true = self.pose_source()
            self._truth.pop(number, None)     # numbers restart after a reset
            if true is None:
                self._truth[number] = None
                entry = missing_pose(SENSOR_HANDLE, _PS_ENABLED, number)
            else:
                pos, quat = (tuple(float(v) for v in true[0]), tuple(float(v) for v in true[1]))
                self._truth[number] = (pos, quat)
                m = self.model.measure(pos, quat)
                status = _PS_ENABLED | (PORT_OUT_OF_VOLUME if m.out_of_volume else 0)
                entry = valid_pose(SENSOR_HANDLE, m.quaternion, m.position_mm, m.error_mm,
                                   status, number)
            while len(self._truth) > _TRUTH_FRAMES:
                self._truth.popitem(last=False)
            self._frame = entry
        return self._frame

    def _tracking_handles(self, params: str) -> list[HandlePose]:
        """Entries of a BX/TX reply: enabled handles with data, initialised ones as disabled."""
        self._need("tracking")
        option = 0x0001 if params == "" else self._hex_field(params, 4)
        if option not in _REPLY_OPTIONS:
            raise _Reject(E_RANGE)
        out = []
        for port in self.ports.values():
            if port.state == "initialized":
                out.append(disabled_pose(port.handle))
            elif port.state == "enabled":
                entry = self._current_frame()
                if entry.valid and entry.out_of_volume and option == 0x0001:
                    # without 0x0800 an out-of-volume sensor is reported MISSING (ndi.md §5)
                    entry = missing_pose(entry.handle, entry.port_status, entry.frame_number)
                out.append(entry)
        return out

    # -- commands --------------------------------------------------------------------------

    def _reset(self, params: str) -> bytes:
        if params not in ("", "0"):
            raise _Reject(E_RANGE)
        return self.serial_break()

    def _init(self, params: str) -> bytes:
        if params:
            raise _Reject(E_PARAM_COUNT)
        self.mode = "setup"
        for port in self.ports.values():
            port.state = "occupied"
        return encode_reply("OKAY")

    def _comm(self, params: str) -> bytes:
        if len(params) != 5:
            raise _Reject(E_PARAM_COUNT)
        if any(c not in allowed for c, allowed in zip(params.upper(), _COMM_FIELDS)):
            raise _Reject(E_RANGE)
        self.comm = params.upper()        # nominal on a pty: the baud does not limit it
        return encode_reply("OKAY")

    def _ver(self, params: str) -> bytes:
        if params not in ("0", "3", "4", "5", "7", "8"):
            raise _Reject(E_PARAM_COUNT if len(params) != 1 else E_RANGE)
        # one text for every processor: scikit-surgerynditracker reads the Freeze Tag line
        return encode_reply("Aurora Control Firmware\nNDI S/N: SIM00001\n"
                            "Characterization Date: 01-01-2024\n"
                            f"Freeze Tag: {self.firmware}\nFreeze Date: 01/01/24\n"
                            "(C) Northern Digital Inc.\n")

    def _apirev(self, params: str) -> bytes:
        return encode_reply(self.api_revision)

    def _getinfo(self, params: str) -> bytes:
        # Aurora firmware of this API generation has no GETINFO; ndicapi then falls back to VER
        raise _Reject(E_INVALID)

    def _echo(self, params: str) -> bytes:
        if not params:
            raise _Reject(E_TOO_SHORT)
        return encode_reply(params)

    def _beep(self, params: str) -> bytes:
        if len(params) != 1:
            raise _Reject(E_PARAM_COUNT)
        if params not in "123456789":
            raise _Reject(E_RANGE)
        now = self._clock()
        if now < self._beep_until:
            return encode_reply("0")          # still beeping
        self._beep_until = now + 0.2 * int(params)
        return encode_reply("1")

    def _phsr(self, params: str) -> bytes:
        self._need("setup", "tracking")
        option = self._hex_field(params or "00", 2)
        wanted = {0x00: ("occupied", "initialized", "enabled"), 0x01: (),
                  0x02: ("occupied",), 0x03: ("initialized",), 0x04: ("enabled",)}.get(option)
        if wanted is None:
            raise _Reject(E_RANGE)
        ports = [p for p in self.ports.values() if p.state in wanted]
        return encode_reply(f"{len(ports):02X}"
                            + "".join(f"{p.handle:02X}{p.status:03X}" for p in ports))

    def _phinf(self, params: str) -> bytes:
        self._need("setup", "tracking")
        if len(params) != 6:
            raise _Reject(E_PARAM_COUNT)
        port = self._port(params[:2])
        option = self._hex_field(params[2:], 4)
        fields = {  # reply-option bit -> field, concatenated in bit order (ndi.md §3)
            0x0001: f"0B000001{'NDI':<12}0013A8E5C20{port.status & 0xFF:02X}",
            0x0002: "00000000",
            0x0004: f"{'SIM 6DOF SENSOR':<20}",
            0x0008: "00",
            0x0010: "00",
            0x0020: f"SIM0000110{port.handle - SENSOR_HANDLE + 1:02d}00",
            0x0040: "00",
        }
        return encode_reply("".join(text for bit, text in fields.items() if option & bit))

    def _phf(self, params: str) -> bytes:
        self._need("setup")
        self._port(params).state = "occupied"   # a wired sensor gets its handle straight back
        return encode_reply("OKAY")

    def _pinit(self, params: str) -> bytes:
        self._need("setup")
        port = self._port(params)
        if port.state == "occupied":            # again after PINIT (scikit does it): OKAY
            port.state = "initialized"
        return encode_reply("OKAY")

    def _pena(self, params: str) -> bytes:
        self._need("setup")
        if len(params) != 3:
            raise _Reject(E_PARAM_COUNT)
        port = self._port(params[:2])
        if params[2].upper() not in _PRIORITIES:
            raise _Reject(E_PRIORITY)
        if port.state == "occupied":
            raise _Reject(E_NOT_INITIALIZED_PORT)
        port.state = "enabled"
        return encode_reply("OKAY")

    def _pdis(self, params: str) -> bytes:
        self._need("setup")
        port = self._port(params)
        if port.state == "occupied":
            raise _Reject(E_NOT_INITIALIZED_PORT)
        port.state = "initialized"
        return encode_reply("OKAY")

    def _tstart(self, params: str) -> bytes:
        self._need("setup")
        if params not in ("", "80"):
            raise _Reject(E_RANGE)
        if params == "80":                      # reset the frame counter
            self._epoch = self._clock()
            self._frame_index = -1
        self.mode = "tracking"
        return encode_reply("OKAY")

    def _tstop(self, params: str) -> bytes:
        self._need("tracking")
        self.mode = "setup"
        return encode_reply("OKAY")

    def _bx(self, params: str) -> bytes:
        if not self.bx_supported:
            raise _Reject(E_INVALID)
        return encode_bx(self._tracking_handles(params))

    def _tx(self, params: str) -> bytes:
        return encode_tx(self._tracking_handles(params))


class _Action:
    """A call handed to the serving thread, with its outcome."""

    def __init__(self, fn: Callable[[], None]) -> None:
        self.fn = fn
        self.done = threading.Event()
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            self.fn()
        except Exception as exc:
            self.error = exc
        self.done.set()


class AuroraSim:
    """An :class:`AuroraDevice` served on a pty by a background thread, with faults.

    ``link`` (recommended) is a symlink kept pointing at the current pty slave - after
    ``replug()`` the pty is a new one, so only the link survives an unplug. ``start()``
    returns the path to open: the link, or the slave itself without a link.
    """

    def __init__(self, link: str | os.PathLike[str] | None = None, *, rate_hz: float = 40.0,
                 seed: int = 0, pose_source: PoseSource | None = None,
                 model: MeasurementModel | None = None, **device_options: Any) -> None:
        self.link = Path(link) if link is not None else None
        self.device = AuroraDevice(pose_source, model or MeasurementModel(seed),
                                   rate_hz=rate_hz, **device_options)
        self._rng = random.Random(seed)
        self._lock = threading.Lock()             # device state and garbage budget
        self._garbage_left = 0
        self._master: int | None = None
        self._slave: int | None = None
        self.slave_path: str | None = None
        self._actions: queue.SimpleQueue[_Action] = queue.SimpleQueue()
        self._wake_r = self._wake_w = -1         # wakes the serving thread for an action
        self._thread: threading.Thread | None = None
        self._running = False
        self.replies_dropped = 0

    # -- lifecycle -------------------------------------------------------------------------

    def start(self) -> str:
        """Open the pty (and the link) and serve it from a thread; returns the path to open."""
        if self.link is not None and self.link.exists() and not self.link.is_symlink():
            raise FileExistsError(f"{self.link} exists and is not a symlink; not replacing it")
        self._plug()
        self._running = True
        self._wake_r, self._wake_w = os.pipe()
        self._thread = threading.Thread(target=self._serve, name="aurora-sim", daemon=True)
        self._thread.start()
        return str(self.link) if self.link is not None else str(self.slave_path)

    def stop(self) -> None:
        """Stop serving, close the pty and remove the link (idempotent)."""
        if self._thread is not None:
            self._do(self._halt)
            self._thread.join(5.0)
            self._thread = None
            os.close(self._wake_r)
            os.close(self._wake_w)
        self._unplug_now()

    def __enter__(self) -> AuroraSim:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- faults ----------------------------------------------------------------------------

    @property
    def model(self) -> MeasurementModel:
        return self.device.model

    @property
    def plugged(self) -> bool:
        return self._master is not None

    def unplug(self) -> None:
        """``tracker_unplug``: close the pty (host sees EIO/hangup) and remove the link."""
        self._do(self._unplug_now)

    def replug(self) -> None:
        """Back from ``unplug()``: a freshly powered-up device on a new pty behind the link."""
        self._do(self._plug)

    def toggle_unplug(self) -> None:
        self._do(lambda: self._plug() if self._master is None else self._unplug_now())

    def inject_garbage(self, n_bytes: int = _GARBAGE_BURST) -> None:
        """``tracker_garbage``: corrupt the next replies until ``n_bytes`` of them went out."""
        with self._lock:
            self._garbage_left += n_bytes

    @property
    def garbage_left(self) -> int:
        """Bytes of garbage still to go out (0: the burst is over)."""
        return max(0, self._garbage_left)

    def clear(self) -> None:
        """Remove injected faults: replug if unplugged, stop a garbage burst."""
        with self._lock:
            self._garbage_left = 0
        if self._master is None:
            self.replug()

    def true_pose(self, frame_number: int) -> tuple[tuple[float, ...], tuple[float, ...]] | None:
        """Ground truth behind a reported frame (see :meth:`AuroraDevice.truth`)."""
        with self._lock:
            return self.device.truth(frame_number)

    # -- serving thread --------------------------------------------------------------------

    def _do(self, action: Callable[[], None]) -> None:
        """Run ``action`` on the serving thread (it owns the fds) and wait for it; its
        exception, if any, is raised here."""
        if self._thread is None or threading.current_thread() is self._thread:
            action()
            return
        job = _Action(action)
        self._actions.put(job)
        os.write(self._wake_w, b"x")
        if not job.done.wait(5.0):
            raise TimeoutError("aurora simulator thread did not respond")
        if job.error is not None:
            raise job.error

    def _halt(self) -> None:
        self._running = False

    def _plug(self) -> None:
        if self._master is not None:
            return
        master, slave = os.openpty()
        tty.setraw(slave)       # no echo/line editing before (and between) the host's opens
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        self.slave_path = os.ttyname(slave)
        with self._lock:
            self.device.power_up()
        if self.link is not None:
            tmp = self.link.with_name(f".{self.link.name}.{os.getpid()}.tmp")
            tmp.unlink(missing_ok=True)
            os.symlink(self.slave_path, tmp)
            os.replace(tmp, self.link)
        log.info("aurora_sim.plugged", slave=self.slave_path,
                 link=str(self.link) if self.link else None)

    def _unplug_now(self) -> None:
        if self._master is None:
            return
        if self.link is not None and self.link.is_symlink() and \
                os.readlink(self.link) == self.slave_path:
            self.link.unlink()
        for fd in (self._master, self._slave):
            if fd is not None:
                os.close(fd)
        self._master = self._slave = None
        log.info("aurora_sim.unplugged", slave=self.slave_path)

    def _serve(self) -> None:
        while self._running:
            fds = [self._wake_r] + ([self._master] if self._master is not None else [])
            ready, _, _ = select.select(fds, [], [])
            if self._wake_r in ready:
                os.read(self._wake_r, 64)
                while not self._actions.empty():
                    self._actions.get().run()
            if self._master is not None and self._master in ready:
                try:
                    data = os.read(self._master, 4096)
                except BlockingIOError:
                    continue
                with self._lock:
                    replies = self.device.feed(data)
                for reply in replies:
                    self._send(self._corrupt(reply))

    def _send(self, data: bytes) -> None:
        """One write per reply (ndicapi sizes a BX frame from its first read); a host that
        does not read loses replies, as with a UART."""
        assert self._master is not None
        try:
            os.write(self._master, data)
        except BlockingIOError:
            self.replies_dropped += 1

    def _corrupt(self, reply: bytes) -> bytes:
        with self._lock:
            if self._garbage_left <= 0:
                return reply
            rng = self._rng
            kind = rng.choice(("noise", "replace", "flip", "truncate"))
            if kind == "noise":
                out = rng.randbytes(rng.randint(1, 16)) + reply
            elif kind == "replace":
                out = rng.randbytes(len(reply))
            elif kind == "flip":
                b = bytearray(reply)
                for i in rng.sample(range(len(b)), min(len(b), rng.randint(1, 3))):
                    b[i] ^= rng.randint(1, 255)
                out = bytes(b)
            else:
                cut = rng.randint(1, len(reply) - 1)     # something arrives: not silence
                out = reply[:cut] + rng.randbytes(rng.randint(0, 8))
            self._garbage_left -= len(out)
            return out


def _parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m hal.sim.aurora",
                                description=__doc__.splitlines()[0])
    p.add_argument("--link", required=True, help="symlink to create for the pty slave")
    p.add_argument("--rate", type=float, default=40.0, help="frame rate in Hz (default 40)")
    p.add_argument("--seed", type=int, default=0, help="measurement-model and garbage seed")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = _parse_args(argv)
    configure_logging("info")
    # Handlers, not sigwait: numpy's BLAS threads exist before main() and could receive a
    # process signal that only the main thread blocks. SimpleQueue.put is reentrant.
    pending: queue.SimpleQueue[int] = queue.SimpleQueue()
    for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGUSR1, signal.SIGUSR2):
        signal.signal(sig, lambda signum, frame: pending.put(signum))
    sim = AuroraSim(args.link, rate_hz=args.rate, seed=args.seed)
    try:
        path = sim.start()
    except OSError as exc:
        print(f"aurora sim: {exc}", file=sys.stderr)
        return 1
    log.info("aurora_sim.ready", link=path, slave=sim.slave_path, pid=os.getpid(),
             rate_hz=args.rate)
    try:
        while (sig := pending.get()) not in (signal.SIGTERM, signal.SIGINT):
            if sig == signal.SIGUSR1:
                sim.toggle_unplug()
            else:
                sim.inject_garbage(_GARBAGE_BURST)
                log.info("aurora_sim.garbage", n_bytes=_GARBAGE_BURST)
    finally:
        sim.stop()
    log.info("aurora_sim.stopped")
    return 0


if __name__ == "__main__":
    sys.exit(main())
