"""A haptic master on another machine, over UDP: the datagrams, the daemon side, the sender.

Why: the Sigma.7 needs the Force Dimension SDK and a USB port; the console it sits on need not be
the cart PC. The device's machine runs :class:`UdpHapticSender` (``tools/haptic-udp``), which
reads any local :class:`~hal.haptic.base.HapticMaster` and sends one state datagram per read;
the daemon's :class:`UdpHapticMaster` receives them on a background thread and sends force
datagrams back to the address the states came from.

All fields big-endian (network order). State, sender -> daemon, 92 bytes::

    magic "DBHS" | version u8 = 1 | reserved u8 = 0 | flags u16 | sequence u64 |
    sender_time f64 (s, sender's monotonic clock) | position 3 x f64 (mm) |
    quaternion 4 x f64 [w, x, y, z] | gripper f64 (0..1) | buttons u32
    flags: bit 0 valid, bit 1 operator present, bit 2 clutch; other bits 0

Force, daemon -> sender, 56 bytes::

    magic "DBHF" | version u8 = 1 | reserved u8 = 0 | flags u16 = 0 | sequence u64 |
    ack u64 (sequence of the newest state accepted) | force 3 x f64 (N) | gripper force f64 (N)

A receiver drops (and counts by reason, never changing its sample) a datagram from another peer
than configured, of the wrong length, magic, version, with reserved bits set, with a non-finite
number, a gripper outside [0, 1] or a quaternion norm off 1 by more than 1e-3, or whose sequence
is not above the last accepted one. Sequences start at the sender's wall clock in microseconds,
so a restarted sender (or daemon) continues above the old numbers and is accepted.

Liveness: the daemon's sample is ``valid=False`` (``stale``) once the newest accepted state is
older than ``stale_after_s`` (default 50 ms); the sender renders zero force once no force
datagram has arrived for ``force_timeout_s`` (default 100 ms), so a dead daemon never leaves a
force on the operator's hand. There is no authentication: keep the link on a dedicated cable or
VLAN (the e-stop pendant and its heartbeat stay the safety path).
"""

from __future__ import annotations

import collections
import math
import select
import socket
import struct
import threading
import time
from dataclasses import dataclass
from typing import Any, Self

import numpy as np
import structlog
from numpy.typing import ArrayLike

from hal.haptic.base import (
    DEFAULT_MAX_FORCE_N, DEFAULT_MAX_GRIPPER_FORCE_N, Clock, FloatArray, HapticMaster,
    HapticSample,
)

__all__ = [
    "DEFAULT_PORT", "STATE_MAGIC", "FORCE_MAGIC", "VERSION", "STATE_SIZE", "FORCE_SIZE",
    "FLAG_VALID", "FLAG_PRESENT", "FLAG_CLUTCH", "DatagramError", "StateDatagram",
    "ForceDatagram", "encode_state", "decode_state", "encode_force", "decode_force",
    "UdpHapticMaster", "UdpHapticSender",
]

log = structlog.get_logger("hal.haptic.udp")

DEFAULT_PORT = 7710
STATE_MAGIC = b"DBHS"
FORCE_MAGIC = b"DBHF"
VERSION = 1
FLAG_VALID, FLAG_PRESENT, FLAG_CLUTCH = 0x1, 0x2, 0x4
_STATE_FLAGS = FLAG_VALID | FLAG_PRESENT | FLAG_CLUTCH
_STATE = struct.Struct(">4sBBHQd3d4ddI")
_FORCE = struct.Struct(">4sBBHQQ3dd")
STATE_SIZE = _STATE.size            # 92
FORCE_SIZE = _FORCE.size            # 56
_QUAT_TOL = 1e-3
_RECV_CHUNK_S = 0.1                 # receive-thread timeout: how fast close() acts


def _initial_sequence() -> int:
    """Wall clock in microseconds: a restarted peer continues above its old sequence."""
    return time.time_ns() // 1000


class DatagramError(ValueError):
    """A datagram that is dropped; ``reason`` is the counter it goes to."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


@dataclass(frozen=True)
class StateDatagram:
    seq: int
    sender_time: float
    position: tuple[float, float, float]
    rotation: tuple[float, float, float, float]
    gripper: float
    buttons: int
    valid: bool
    operator_present: bool
    clutch: bool


@dataclass(frozen=True)
class ForceDatagram:
    seq: int
    ack: int
    force: tuple[float, float, float]
    gripper_force: float


def encode_state(seq: int, sender_time: float, s: HapticSample) -> bytes:
    flags = ((FLAG_VALID if s.valid else 0) | (FLAG_PRESENT if s.operator_present else 0)
             | (FLAG_CLUTCH if s.clutch else 0))
    return _STATE.pack(STATE_MAGIC, VERSION, 0, flags, seq, sender_time, *s.position.tolist(),
                       *s.rotation.tolist(), s.gripper, s.buttons & 0xFFFFFFFF)


def _header(data: bytes, size: int, magic: bytes) -> None:
    if len(data) != size:
        raise DatagramError("length", f"{len(data)} bytes, expected {size}")
    if data[:4] != magic:
        raise DatagramError("magic", repr(data[:4]))
    if data[4] != VERSION:
        raise DatagramError("version", f"{data[4]}, this code speaks {VERSION}")
    if data[5] != 0:
        raise DatagramError("flags", f"reserved byte {data[5]}")


def decode_state(data: bytes) -> StateDatagram:
    """Parse and check one state datagram (everything but the sequence order)."""
    _header(data, STATE_SIZE, STATE_MAGIC)
    (_, _, _, flags, seq, st, px, py, pz, qw, qx, qy, qz, g, buttons) = _STATE.unpack(data)
    if flags & ~_STATE_FLAGS:
        raise DatagramError("flags", f"0x{flags:04x}")
    nums = (st, px, py, pz, qw, qx, qy, qz, g)
    if not all(math.isfinite(v) for v in nums):
        raise DatagramError("non_finite")
    norm = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    if abs(norm - 1.0) > _QUAT_TOL:
        raise DatagramError("range", f"quaternion norm {norm}")
    if not 0.0 <= g <= 1.0:
        raise DatagramError("range", f"gripper {g}")
    q = (qw / norm, qx / norm, qy / norm, qz / norm)
    if q[0] < 0.0:
        q = (-q[0], -q[1], -q[2], -q[3])
    return StateDatagram(seq, st, (px, py, pz), q, g, buttons, bool(flags & FLAG_VALID),
                         bool(flags & FLAG_PRESENT), bool(flags & FLAG_CLUTCH))


def encode_force(seq: int, ack: int, force_n: ArrayLike, gripper_force_n: float) -> bytes:
    fx, fy, fz = (float(v) for v in np.asarray(force_n, dtype=float).reshape(3))
    return _FORCE.pack(FORCE_MAGIC, VERSION, 0, 0, seq, ack, fx, fy, fz, float(gripper_force_n))


def decode_force(data: bytes) -> ForceDatagram:
    _header(data, FORCE_SIZE, FORCE_MAGIC)
    (_, _, _, flags, seq, ack, fx, fy, fz, fg) = _FORCE.unpack(data)
    if flags:
        raise DatagramError("flags", f"0x{flags:04x}")
    if not all(math.isfinite(v) for v in (fx, fy, fz, fg)):
        raise DatagramError("non_finite")
    return ForceDatagram(seq, ack, (fx, fy, fz), fg)


def _resolve(host: str, port: int) -> tuple[socket.AddressFamily, tuple[Any, ...]]:
    family, _, _, _, addr = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)[0]
    return family, addr


class UdpHapticMaster(HapticMaster):
    """The daemon's side: binds ``host:port`` (default 127.0.0.1:7710; port 0 picks one, see
    :attr:`address`) and receives state datagrams on a thread; ``read()`` only looks at the
    newest accepted one. ``sender_host``: accept datagrams from that address only.
    ``datagrams`` counts ``accepted`` and every drop reason. Forces go back to the address of
    the newest accepted state.
    """

    kind = "udp"

    def __init__(self, *, host: str = "127.0.0.1", port: int = DEFAULT_PORT,
                 stale_after_s: float = 0.05, sender_host: str | None = None,
                 name: str = "udp", max_force_n: float = DEFAULT_MAX_FORCE_N,
                 max_gripper_force_n: float = DEFAULT_MAX_GRIPPER_FORCE_N,
                 clock: Clock = time.monotonic) -> None:
        super().__init__(name=name, max_force_n=max_force_n,
                         max_gripper_force_n=max_gripper_force_n, clock=clock)
        if not 0 <= int(port) <= 65535:
            raise ValueError(f"port must be 0..65535, not {port!r}")
        if not (math.isfinite(float(stale_after_s)) and float(stale_after_s) > 0.0):
            raise ValueError(f"stale_after_s must be finite and > 0, not {stale_after_s!r}")
        self.host, self.port = host, int(port)
        self.stale_after_s = float(stale_after_s)
        self.sender_host = sender_host
        self._sender_ip: str | None = None
        self.datagrams: collections.Counter[str] = collections.Counter()
        self.peer: tuple[Any, ...] | None = None
        self.last_state: StateDatagram | None = None
        self._sample: HapticSample | None = None
        self._last_seq: int | None = None
        self._force_seq = _initial_sequence()
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._cv = threading.Condition()
        self._processed = 0

    @property
    def address(self) -> tuple[Any, ...]:
        """The bound (host, port); valid after open()."""
        if self._sock is None:
            raise RuntimeError("not open")
        return self._sock.getsockname()

    def _open(self) -> None:
        family, addr = _resolve(self.host, self.port)
        if self.sender_host is not None:
            self._sender_ip = _resolve(self.sender_host, 0)[1][0]
        sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            sock.bind(addr)
        except OSError as exc:
            sock.close()
            raise OSError(f"haptic UDP: cannot bind {self.host}:{self.port}: {exc}") from exc
        sock.settimeout(_RECV_CHUNK_S)
        self._sock = sock
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"haptic-{self.name}", daemon=True)
        self._thread.start()
        log.info("haptic.udp.listening", address=self.address)

    def _run(self) -> None:
        sock = self._sock
        assert sock is not None
        while not self._stop.is_set():
            try:
                data, addr = sock.recvfrom(2048)
            except TimeoutError:
                continue
            except OSError:
                if self._stop.is_set():
                    break
                continue
            self._handle(data, addr)

    def _handle(self, data: bytes, addr: tuple[Any, ...]) -> None:
        now = self.clock()
        try:
            if self._sender_ip is not None and addr[0] != self._sender_ip:
                raise DatagramError("peer", str(addr))
            d = decode_state(data)
            if self._last_seq is not None and d.seq <= self._last_seq:
                raise DatagramError("sequence", f"{d.seq} after {self._last_seq}")
        except DatagramError as exc:
            self.datagrams[exc.reason] += 1
            if self.datagrams[exc.reason] == 1:
                log.warning("haptic.udp.dropped", reason=exc.reason, detail=str(exc), peer=addr)
        else:
            self._last_seq = d.seq
            self.last_state = d
            self.peer = addr
            if d.valid:
                self._sample = HapticSample(now, d.position, d.rotation, d.gripper, d.buttons,
                                            d.operator_present, d.clutch, True)
                self.last_sample_time = now
            else:
                self._sample = HapticSample.invalid(now, "sender_invalid")
            self.datagrams["accepted"] += 1
        with self._cv:
            self._processed += 1
            self._cv.notify_all()

    def wait_datagrams(self, count: int, timeout_s: float) -> bool:
        """Wait until ``count`` datagrams in all (accepted or dropped) have been handled."""
        with self._cv:
            return self._cv.wait_for(lambda: self._processed >= count, timeout_s)

    def _read(self) -> HapticSample:
        s = self._sample
        now = self.clock()
        if s is None:
            return HapticSample.invalid(now, "no_data")
        if now - s.t > self.stale_after_s:
            return HapticSample.invalid(now, "stale")
        return s

    def _apply_force(self, force_n: FloatArray, gripper_force_n: float) -> None:
        peer, sock = self.peer, self._sock
        if peer is None or sock is None:
            self.counts["forces_no_peer"] += 1
            return
        ack = self._last_seq or 0
        data = encode_force(self._force_seq, ack, force_n, gripper_force_n)
        self._force_seq += 1
        try:
            sock.sendto(data, peer)
            self.counts["forces_sent"] += 1
        except OSError as exc:
            self.counts["force_send_errors"] += 1
            if self.counts["force_send_errors"] == 1:
                log.warning("haptic.udp.force_send_failed", peer=peer, error=str(exc))

    def _close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def status(self) -> dict[str, Any]:
        st = super().status()
        sock = self._sock
        st.update(peer=list(self.peer) if self.peer else None, datagrams=dict(self.datagrams),
                  stale_after_s=self.stale_after_s,
                  port=sock.getsockname()[1] if sock is not None else self.port)
        return st


class UdpHapticSender:
    """The device machine's side: forwards ``master``'s samples to ``host:port`` and renders
    the forces that come back (to ``master.set_force``, which clamps to its own limit).

    ``step()`` reads once, sends once, applies any forces waiting (no blocking); ``start()``
    runs steps at ``rate_hz`` on a thread, waiting for forces between steps. Without a force
    datagram for ``force_timeout_s`` the master gets zero force. ``counts``: ``sent``,
    ``send_errors``, ``refused`` (nobody listening), ``forces`` (applied), drop reasons,
    ``force_timeouts``; ``rtt_s``: state-to-force round trip of the newest force.
    """

    def __init__(self, master: HapticMaster, host: str = "127.0.0.1",
                 port: int = DEFAULT_PORT, *, rate_hz: float = 1000.0,
                 force_timeout_s: float = 0.1, bind_host: str | None = None,
                 clock: Clock = time.monotonic) -> None:
        if not (math.isfinite(float(rate_hz)) and 0.0 < float(rate_hz) <= 10_000.0):
            raise ValueError(f"rate_hz must be in (0, 10000], not {rate_hz!r}")
        if not (math.isfinite(float(force_timeout_s)) and float(force_timeout_s) > 0.0):
            raise ValueError(f"force_timeout_s must be finite and > 0, not {force_timeout_s!r}")
        self.master = master
        self.rate_hz = float(rate_hz)
        self.force_timeout_s = float(force_timeout_s)
        self.clock = clock
        family, self.target = _resolve(host, port)
        self._sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            self._sock.bind((bind_host if bind_host is not None else
                             ("::" if family == socket.AF_INET6 else "0.0.0.0"), 0))
            self._sock.connect(self.target)        # the kernel drops datagrams from others
        except OSError:
            self._sock.close()
            raise
        self._sock.setblocking(False)
        self.counts: collections.Counter[str] = collections.Counter()
        self.rtt_s: float | None = None
        self.last_force_time: float | None = None
        self.last_force: FloatArray = np.zeros(3)
        self._seq = _initial_sequence()
        self._force_seq: int | None = None
        self._sent: collections.OrderedDict[int, float] = collections.OrderedDict()
        self._force_on = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._closed = False

    @property
    def address(self) -> tuple[Any, ...]:
        return self._sock.getsockname()

    def step(self) -> HapticSample:
        """One read, one state datagram, then the forces that are already waiting."""
        if not self.master.is_open:
            self.master.open()
        s = self.master.read()
        now = self.clock()
        seq, self._seq = self._seq, self._seq + 1
        self._sent[seq] = now
        while len(self._sent) > 1024:
            self._sent.popitem(last=False)
        try:
            self._sock.send(encode_state(seq, now, s))
            self.counts["sent"] += 1
        except ConnectionRefusedError:
            self.counts["refused"] += 1           # ICMP port unreachable from an earlier send
        except OSError:
            self.counts["send_errors"] += 1
        self.poll_forces(0.0)
        return s

    def poll_forces(self, timeout_s: float = 0.0) -> int:
        """Apply the force datagrams that arrive within ``timeout_s``; returns how many."""
        applied = 0
        deadline = time.monotonic() + max(0.0, timeout_s)
        while True:
            remaining = deadline - time.monotonic()
            readable, _, _ = select.select([self._sock], [], [], max(0.0, remaining))
            if not readable:
                break
            while True:
                try:
                    data = self._sock.recv(2048)
                except (BlockingIOError, InterruptedError):
                    break
                except ConnectionRefusedError:
                    self.counts["refused"] += 1
                    continue
                except OSError:
                    self.counts["recv_errors"] += 1
                    break
                applied += self._handle_force(data)
            if applied or remaining <= 0.0:
                break
        self._watchdog()
        return applied

    def _handle_force(self, data: bytes) -> int:
        try:
            d = decode_force(data)
            if self._force_seq is not None and d.seq <= self._force_seq:
                raise DatagramError("sequence", f"{d.seq} after {self._force_seq}")
        except DatagramError as exc:
            self.counts[exc.reason] += 1
            return 0
        self._force_seq = d.seq
        now = self.clock()
        self.last_force = self.master.set_force(d.force, d.gripper_force)
        self.last_force_time = now
        self._force_on = bool(np.any(self.last_force) or d.gripper_force)
        sent = self._sent.get(d.ack)
        if sent is not None:
            self.rtt_s = now - sent
        self.counts["forces"] += 1
        return 1

    def _watchdog(self) -> None:
        if not self._force_on or self.last_force_time is None:
            return
        if self.clock() - self.last_force_time > self.force_timeout_s:
            self.last_force = self.master.set_force(np.zeros(3), 0.0)
            self._force_on = False
            self.counts["force_timeouts"] += 1
            log.warning("haptic.udp.force_timeout", timeout_s=self.force_timeout_s)

    def start(self) -> Self:
        """Run ``step()`` at ``rate_hz`` on a thread (forces are applied between steps)."""
        if self._thread is None:
            if not self.master.is_open:
                self.master.open()
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="haptic-sender", daemon=True)
            self._thread.start()
        return self

    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        deadline = time.monotonic()
        while not self._stop.is_set():
            try:
                self.step()
            except Exception as exc:           # a device hiccup must not end the forwarding
                self.counts["step_errors"] += 1
                if self.counts["step_errors"] == 1:
                    log.exception("haptic.udp.step_failed", error=str(exc))
            deadline += period
            now = time.monotonic()
            if deadline < now:
                self.counts["late"] += 1
                deadline = now
            while not self._stop.is_set() and (left := deadline - time.monotonic()) > 0:
                self.poll_forces(left)

    def close(self, *, close_master: bool = False) -> None:
        """Stop, zero the master's force, close the socket (and the master if asked)."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
        try:
            if self.master.is_open:
                self.master.set_force(np.zeros(3), 0.0)
        finally:
            self._sock.close()
            if close_master:
                self.master.close()

    def status(self) -> dict[str, Any]:
        return {"target": list(self.target), "counts": dict(self.counts), "rtt_s": self.rtt_s,
                "force_n": self.last_force.tolist(), "master": self.master.status()}

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
