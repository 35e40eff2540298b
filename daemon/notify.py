"""Minimal sd_notify(3) client, so the daemon can run as a Type=notify service with a watchdog.

Written here instead of pulling in a library: the protocol is one datagram of
newline-separated KEY=VALUE assignments sent to the AF_UNIX socket named in NOTIFY_SOCKET.
Every method is a no-op outside systemd and reports failure as False instead of raising,
because a lost notification must never take the robot daemon down.
"""

from __future__ import annotations

import os
import socket
import threading
from collections.abc import Mapping

# A send to a datagram socket blocks while the receiver's queue is full; bound that wait so
# a stuck service manager cannot stall the thread that pings the watchdog.
_SEND_TIMEOUT_S = 1.0


def _parse_address(value: str) -> str | bytes | None:
    """AF_UNIX address from NOTIFY_SOCKET: an absolute path, or "@name" (abstract namespace)."""
    if value.startswith("/"):
        return value
    if value.startswith("@") and len(value) > 1:
        return b"\0" + value[1:].encode()
    return None


def _parse_watchdog(environ: Mapping[str, str]) -> float | None:
    """Watchdog interval in seconds, if systemd asked this very process for pings."""
    try:
        usec = int(environ.get("WATCHDOG_USEC", ""))
    except ValueError:
        return None
    if usec <= 0:
        return None
    pid = environ.get("WATCHDOG_PID")
    if pid is not None:
        try:
            if int(pid) != os.getpid():
                return None
        except ValueError:
            return None
    return usec / 1_000_000


class SystemdNotifier:
    """Sends service state to systemd. Safe to share between threads.

    The environment is read once, at construction. Pass `environ` to use something other than
    os.environ.
    """

    def __init__(self, environ: Mapping[str, str] | None = None) -> None:
        env = os.environ if environ is None else environ
        self._address = _parse_address(env.get("NOTIFY_SOCKET", ""))
        self._watchdog_interval_s = _parse_watchdog(env) if self._address is not None else None
        self._socket: socket.socket | None = None
        self._lock = threading.Lock()

    @property
    def enabled(self) -> bool:
        """True when running under a service manager that accepts notifications."""
        return self._address is not None

    @property
    def watchdog_interval_s(self) -> float | None:
        """Watchdog timeout in seconds (ping at about half of it), or None if none applies here."""
        return self._watchdog_interval_s

    def ready(self, status: str) -> bool:
        """Tell systemd that start-up is complete, with a status line."""
        return self._send(f"READY=1\nSTATUS={_one_line(status)}")

    def status(self, text: str) -> bool:
        """Set the free-form status shown by `systemctl status`."""
        return self._send(f"STATUS={_one_line(text)}")

    def watchdog(self) -> bool:
        """Ping the watchdog; does nothing unless systemd expects pings from this process."""
        if self._watchdog_interval_s is None:
            return False
        return self._send("WATCHDOG=1")

    def stopping(self) -> bool:
        """Tell systemd that shutdown has begun."""
        return self._send("STOPPING=1")

    def extend_timeout(self, seconds: float) -> bool:
        """Ask for more time for the current start-up or shutdown step (e.g. a slow homing)."""
        if seconds <= 0:
            raise ValueError(f"timeout extension must be positive: {seconds!r}")
        return self._send(f"EXTEND_TIMEOUT_USEC={round(seconds * 1_000_000)}")

    def close(self) -> None:
        """Release the socket; later calls open a new one."""
        with self._lock:
            if self._socket is not None:
                self._socket.close()
                self._socket = None

    def _send(self, message: str) -> bool:
        if self._address is None:
            return False
        try:
            self._get_socket().sendto(message.encode(), self._address)
        except OSError:
            return False
        return True

    def _get_socket(self) -> socket.socket:
        """The shared socket, opened on first use; sendto on a datagram socket needs no lock."""
        with self._lock:
            if self._socket is None:
                sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                sock.settimeout(_SEND_TIMEOUT_S)
                self._socket = sock
            return self._socket


def _one_line(text: str) -> str:
    """Keep a value on one line: a newline would start a new assignment in the protocol."""
    return " ".join(text.splitlines())
