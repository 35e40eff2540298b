"""The stop guard: the pendant's STOP answered by a process of its own.

Why a process: the daemon's stop thread shares one interpreter lock with the cycle, the
API, the recorder and the controllers, and its latency tail is their work (a CPU-bound
thread, a model session being opened). The guard does nothing but wait on the pendant's
socket. A ``STOP`` goes to the drives from here (quick stop on every axis, then a SYNC),
then on to the daemon, which latches and sends its own copy as before. Every other
datagram is passed on untouched: the daemon verifies ``BEAT`` and ``ARM!`` and keeps the
counter, so the guard holds no key.

Ordering with the cycle (:class:`GuardShared`): the cycle sends its RPDOs holding an
advisory lock on the shared file and, under it, reads the guard's stop count there; the
guard takes the same lock, counts its stop, then sends. No frame the cycle computed before
the stop can follow the guard's quick stops: a cycle stuck mid-send is waited for at most
``SEND_LOCK_WAIT_S``, and then the stop is sent again once that cycle lets go of the lock
(its frames are out by then). The file also carries the targets the cycle sent last, which the
guard's quick stops repeat (a drive in quick stop ignores them; they must still be sane).

If the daemon goes away without its goodbye (killed, crashed), the guard stops the drives
and exits; a guard that dies is seen by the daemon as the end of its link (it latches and
reads the pendant's socket itself from then on).
"""

from __future__ import annotations

import argparse
import fcntl
import json
import mmap
import os
import select
import signal
import socket
import struct
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import can
import structlog
from can.interfaces.socketcand.socketcand import convert_can_message_to_ascii_message

from daemon.logs import configure_logging
from daemon.realtime import request_fifo
from hal.cia402 import RPDO1
from safety.pendant import STOP

log = structlog.get_logger("stopguard")

SEND_LOCK_WAIT_S = 0.002    # a cycle stuck mid-send is waited for this long, then overtaken
OVERTAKE_WAIT_S = 0.05      # and this long more, to send the stop again after its frames
SEND_TIMEOUT_S = 0.05       # a bus write that blocks longer fails (the daemon then sends)
SYNC_COB_ID = 0x080

# guard → daemon messages on the link (SOCK_SEQPACKET: one message per send)
READY, FORWARD, STOPPED = b"R", b"D", b"S"
STOP_HEADER = struct.Struct("<Qdd?")    # GuardStop's fields
# daemon → guard
GOODBYE = b"B"
DAEMON_GONE = "daemon gone"

_COUNT = struct.Struct("<Q")
_TARGET = struct.Struct("<i")


@dataclass(frozen=True)
class GuardStop:
    """One stop the guard made, as it reports it to the daemon."""

    number: int         # its count in the shared file
    began: float        # time.monotonic() (one clock for every process)
    took: float         # seconds to the frames written
    sent: bool          # False: the bus refused them (the daemon sends its own)


class GuardShared:
    """A small file both processes map: the guard's stop count, the cycle's last targets,
    and the advisory lock (``flock``) that orders their sends."""

    def __init__(self, path: Path, axes: int, fd: int) -> None:
        self.path = path
        self.axes = axes
        self._fd = fd
        self._map = mmap.mmap(fd, self.size(axes))

    @staticmethod
    def size(axes: int) -> int:
        return _COUNT.size + axes * _TARGET.size

    @classmethod
    def create(cls, directory: Path, axes: int) -> GuardShared:
        directory.mkdir(parents=True, exist_ok=True)
        path = directory / f"stopguard-{os.getpid()}"
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_TRUNC, 0o600)
        os.ftruncate(fd, cls.size(axes))
        return cls(path, axes, fd)

    @classmethod
    def open(cls, path: Path, axes: int) -> GuardShared:
        """The guard's own open of the file: flock excludes per open, not per process."""
        fd = os.open(path, os.O_RDWR)
        if os.fstat(fd).st_size != cls.size(axes):
            os.close(fd)
            raise ValueError(f"{path}: not a stop guard file for {axes} axes")
        return cls(path, axes, fd)

    def lock(self, timeout_s: float) -> bool:
        """Take the send lock; False when it could not be had within ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                return True
            except BlockingIOError:
                if time.monotonic() >= deadline:
                    return False
                time.sleep(50e-6)

    def unlock(self) -> None:
        fcntl.flock(self._fd, fcntl.LOCK_UN)

    def stops(self) -> int:
        return _COUNT.unpack_from(self._map, 0)[0]

    def add_stop(self) -> int:
        number = self.stops() + 1
        _COUNT.pack_into(self._map, 0, number)
        return number

    def targets(self) -> list[int]:
        return [_TARGET.unpack_from(self._map, _COUNT.size + i * _TARGET.size)[0]
                for i in range(self.axes)]

    def write_targets(self, targets: Sequence[int]) -> None:
        struct.pack_into(f"<{self.axes}i", self._map, _COUNT.size, *targets)

    def close(self, remove: bool = False) -> None:
        if not self._map.closed:
            self._map.close()
            os.close(self._fd)
        if remove:
            self.path.unlink(missing_ok=True)


@dataclass(frozen=True)
class GuardSpec:
    """What the guard needs to know, passed as JSON on its command line."""

    bus: dict[str, Any]          # hal.bus.bus_kwargs of the daemon's bus
    cob_ids: list[int]           # every axis's RPDO1, in the order of the shared targets
    controlword: int             # the configured stop reaction's controlword
    shared: str                  # GuardShared path
    realtime_priority: int = 0
    overtake_wait_s: float = OVERTAKE_WAIT_S

    def to_json(self) -> str:
        return json.dumps(asdict(self))

    @classmethod
    def from_json(cls, text: str) -> GuardSpec:
        return cls(**json.loads(text))


class SocketcandSender:
    """Sends on a socketcand bus without receiving: the channel stays in BCM mode, so the
    server forwards nothing to this client and there is nothing to read or parse."""

    def __init__(self, host: str, port: int, channel: str, timeout_s: float = 5.0) -> None:
        self._sock = socket.create_connection((host, port), timeout=timeout_s)
        self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._expect(b"< hi >")
        self._sock.sendall(f"< open {channel} >".encode("ascii"))
        self._expect(b"< ok >")
        self._sock.settimeout(SEND_TIMEOUT_S)   # a stalled server must not hang the guard

    def _expect(self, reply: bytes) -> None:
        got = b""
        while reply not in got:
            chunk = self._sock.recv(256)
            if not chunk or len(got) > 4096:
                raise ConnectionError(f"socketcand server did not answer {reply!r}: {got!r}")
            got += chunk

    def send(self, messages: Sequence[can.Message]) -> None:
        self._sock.sendall("".join(convert_can_message_to_ascii_message(m)
                                   for m in messages).encode("ascii"))

    def close(self) -> None:
        self._sock.close()


class CanSender:
    """Any other python-can bus (SocketCAN on the cart); whatever it receives is never read."""

    def __init__(self, kwargs: dict[str, Any]) -> None:
        self._bus = can.Bus(**kwargs)

    def send(self, messages: Sequence[can.Message]) -> None:
        for message in messages:
            self._bus.send(message)

    def close(self) -> None:
        self._bus.shutdown()


def open_sender(bus: dict[str, Any]) -> SocketcandSender | CanSender:
    kwargs = dict(bus)
    if kwargs.get("interface") == "socketcand":
        return SocketcandSender(kwargs["host"], kwargs["port"], kwargs["channel"])
    return CanSender(kwargs)


def stop_frames(cob_ids: Sequence[int], controlword: int, targets: Sequence[int]
                ) -> list[can.Message]:
    """Quick stop on every axis, then a SYNC so the synchronous RPDOs apply now, not at the
    next cycle's (whoever produces SYNC: the daemon's own stop does the same)."""
    frames = [can.Message(arbitration_id=cob, data=RPDO1.pack(controlword, target),
                          is_extended_id=False) for cob, target in zip(cob_ids, targets)]
    frames.append(can.Message(arbitration_id=SYNC_COB_ID, data=b"", is_extended_id=False))
    return frames


def guard_stop(shared: GuardShared, sender: SocketcandSender | CanSender, spec: GuardSpec
               ) -> GuardStop:
    """Count the stop and send it, in that order under the send lock. A cycle that held the
    lock too long (stuck mid-send) may write its frames after ours: once it lets go they
    are out, and the stop goes again, last (a drive whose 0x605A allows it would otherwise
    leave quick stop on that cycle's enable)."""
    began = time.monotonic()
    got = shared.lock(SEND_LOCK_WAIT_S)
    try:
        number = shared.add_stop()
        frames = stop_frames(spec.cob_ids, spec.controlword, shared.targets())
        sender.send(frames)
    finally:
        if got:
            shared.unlock()
    took = time.monotonic() - began
    if not got and shared.lock(spec.overtake_wait_s):
        try:
            sender.send(frames)
        finally:
            shared.unlock()
    return GuardStop(number, began, took, sent=True)


class Guard:
    """The guard's loop: pendant datagrams in, stops out, everything on to the daemon."""

    def __init__(self, spec: GuardSpec, udp: socket.socket, link: socket.socket) -> None:
        self.spec = spec
        self._udp = udp
        self._udp.setblocking(False)
        self._link = link
        self._link.setblocking(False)       # a hung daemon never blocks the next STOP
        self.shared = GuardShared.open(Path(spec.shared), len(spec.cob_ids))
        self.sender = open_sender(spec.bus)

    def serve(self) -> str:
        """Until the daemon's goodbye ("goodbye") or the end of its link (DAEMON_GONE)."""
        self._forward(READY)
        while True:
            readable, _, _ = select.select([self._udp, self._link], [], [])
            if self._udp in readable:
                self._read_pendant()
            if self._link in readable:
                try:
                    message = self._link.recv(16)
                except BlockingIOError:
                    continue
                if message == GOODBYE:
                    return "goodbye"
                if not message:
                    self._stop()
                    return DAEMON_GONE

    def _read_pendant(self) -> None:
        try:
            data = self._udp.recv(2048)
        except BlockingIOError:                  # select said readable; nothing is lost
            return
        if data[:4] == STOP:
            stop = self._stop()
            self._forward(STOPPED + STOP_HEADER.pack(stop.number, stop.began, stop.took,
                                                     stop.sent) + data)
        else:
            self._forward(FORWARD + data)

    def _stop(self) -> GuardStop:
        began = time.monotonic()
        try:
            return guard_stop(self.shared, self.sender, self.spec)
        except (OSError, can.CanError) as exc:
            log.error("stopguard.send_failed", error=str(exc))
            return GuardStop(self.shared.stops(), began, time.monotonic() - began, sent=False)

    def _forward(self, message: bytes) -> None:
        try:
            self._link.send(message)
        except OSError:     # full (a hung daemon: its cycle reads the stop count itself),
            pass            # or gone (select shows the link's end next)

    def close(self) -> None:
        self.sender.close()
        self.shared.close()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m safety.stopguard",
                                description="the daemon's stop guard (started by desectd)")
    p.add_argument("--spec", required=True, help="GuardSpec as JSON")
    p.add_argument("--udp-fd", type=int, required=True, help="the pendant's bound UDP socket")
    p.add_argument("--link-fd", type=int, required=True, help="SOCK_SEQPACKET to the daemon")
    args = p.parse_args(argv)
    spec = GuardSpec.from_json(args.spec)
    # it ends with the daemon (goodbye, or the link's end), never on a signal to a group
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    configure_logging("info")
    realtime = request_fifo(spec.realtime_priority, "stopguard")
    guard = Guard(spec, socket.socket(fileno=args.udp_fd), socket.socket(fileno=args.link_fd))
    log.info("stopguard.started", axes=len(spec.cob_ids), realtime=realtime)
    try:
        reason = guard.serve()
        log.info("stopguard.exit", reason=reason, stops=guard.shared.stops())
    finally:
        guard.close()
    if reason == DAEMON_GONE:                    # it cannot remove the file any more
        Path(spec.shared).unlink(missing_ok=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
