"""The daemon's end of the stop guard (safety/stopguard.py): start it, read what it passes
on, say goodbye. Used by the pendant listener thread only."""

from __future__ import annotations

import select
import socket
import subprocess
import sys
from dataclasses import dataclass

import structlog

from safety.stopguard import (FORWARD, GOODBYE, READY, STOP_HEADER, STOPPED, GuardShared,
                              GuardSpec, GuardStop)

log = structlog.get_logger(__name__)

_MAX_MESSAGE = 1 + STOP_HEADER.size + 2048


class GuardGone(Exception):
    """The guard's link ended: the guard died or was killed."""


@dataclass(frozen=True)
class GuardMessage:
    datagram: bytes
    stop: GuardStop | None = None        # for a STOP: what the guard did about it


class GuardLink:
    """A running guard process and the socket pair to it."""

    def __init__(self, proc: subprocess.Popen[bytes], sock: socket.socket,
                 shared: GuardShared) -> None:
        self.proc = proc
        self._sock = sock
        self.shared = shared

    @classmethod
    def spawn(cls, spec: GuardSpec, udp: socket.socket, shared: GuardShared,
              timeout_s: float = 5.0) -> GuardLink:
        """Start the guard on the pendant's bound socket; returns once it is on the bus."""
        ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        cmd = [sys.executable, "-m", "safety.stopguard", "--spec", spec.to_json(),
               "--udp-fd", str(udp.fileno()), "--link-fd", str(theirs.fileno())]
        # its own session: a Ctrl-C to the daemon's terminal must not end the stop path
        # before the daemon has stopped the drives; it ends with the daemon's goodbye
        proc = subprocess.Popen(cmd, pass_fds=(udp.fileno(), theirs.fileno()),
                                stdin=subprocess.DEVNULL, start_new_session=True)
        theirs.close()
        ours.settimeout(timeout_s)
        try:
            first = ours.recv(_MAX_MESSAGE)
        except TimeoutError:
            first = b"timeout"
        if first != READY:
            proc.kill()
            code = proc.wait()
            ours.close()
            raise RuntimeError(f"the stop guard did not start (exit {code}, said {first!r})")
        ours.settimeout(None)
        log.info("stopguard.ready", pid=proc.pid)
        return cls(proc, ours, shared)

    def receive(self, timeout_s: float) -> GuardMessage | None:
        """The next forwarded datagram, None after ``timeout_s``; GuardGone when it died."""
        readable, _, _ = select.select([self._sock], [], [], timeout_s)
        if not readable:
            return None
        try:
            message = self._sock.recv(_MAX_MESSAGE)
        except OSError as exc:
            raise GuardGone(str(exc)) from None
        if not message:
            raise GuardGone(f"exit {self.proc.poll()}")
        tag, body = message[:1], message[1:]
        if tag == STOPPED:
            return GuardMessage(body[STOP_HEADER.size:],
                                GuardStop(*STOP_HEADER.unpack_from(body)))
        if tag == FORWARD:
            return GuardMessage(body)
        raise GuardGone(f"the guard sent an unknown message {message[:8]!r}")

    @property
    def alive(self) -> bool:
        return self.proc.poll() is None

    def close(self, timeout_s: float = 2.0) -> None:
        """Goodbye (the guard exits without stopping anything), then wait for it."""
        try:
            self._sock.send(GOODBYE)
        except OSError:
            pass
        try:
            self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self._sock.close()
        self.shared.close(remove=True)
