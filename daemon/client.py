"""A small blocking JSON-RPC client for desectd, for tools and tests.

One connection, requests in order; server-push notifications that arrive meanwhile are
kept in ``notifications`` (tools that ``subscribe`` read them with :meth:`next_notification`).
"""

from __future__ import annotations

import itertools
import json
import socket
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

from daemon.api import default_socket_path


def motion_timeout(duration_s: float) -> float:
    """How long a client waits for a motion's answer: the daemon checks a task-space path
    sample by sample (controllers/preflight.py) before it starts it, and on a busy 2-core VM
    that took up to 0.2 s per second of path while it ran in a thread (an 86 s track answered
    after 101 s); in its own process (daemon/path_check.py) about 0.05 s. The wait grows with
    the duration instead of a fixed margin."""
    return 1.5 * duration_s + 20.0


def status_until(client: Any, predicate: Callable[[dict[str, Any]], bool],
                 timeout_s: float = 20.0) -> dict[str, Any]:
    """``status`` again and again (each a round trip, so no sleep) until ``predicate`` holds
    or ``timeout_s`` has passed; the last status, for the caller to check. Bounded by time,
    not by a count of calls: a count shrinks as a wait whenever ``status`` gets faster (it
    did, 5x, when the simulator's truth stopped costing a round trip to the bus)."""
    deadline = time.monotonic() + timeout_s
    while True:
        status = client.call("status")
        if predicate(status) or time.monotonic() > deadline:
            return status


class ApiError(Exception):
    """The daemon answered with a JSON-RPC error."""

    def __init__(self, code: int, message: str, data: Any = None) -> None:
        super().__init__(f"error {code}: {message}")
        self.code, self.message, self.data = code, message, data


class Unreachable(ConnectionError):
    """Nothing listens on the socket: nothing was sent."""


class LineReader:
    """Newline-framed reads with an overall deadline (None waits forever)."""

    def __init__(self, sock: socket.socket) -> None:
        self._sock = sock
        self._buf = bytearray()

    def readline(self, deadline: float | None) -> bytes | None:
        """One line without its newline, or None at end of stream."""
        searched = 0
        while (end := self._buf.find(b"\n", searched)) < 0:
            searched = len(self._buf)
            if deadline is None:
                self._sock.settimeout(None)
            else:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise TimeoutError
                self._sock.settimeout(remaining)
            chunk = self._sock.recv(65536)
            if not chunk:
                return None
            self._buf += chunk
        line = bytes(self._buf[:end])
        del self._buf[: end + 1]
        return line


class ApiClient:
    def __init__(self, path: str | None = None, timeout: float = 30.0) -> None:
        self.path = path or default_socket_path()
        self.timeout = timeout
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            self._sock.connect(self.path)
        except OSError as exc:
            self._sock.close()
            raise Unreachable(f"cannot connect to {self.path}: {exc.strerror or exc}") from None
        self._reader = LineReader(self._sock)
        self._ids = itertools.count(1)
        self.notifications: deque[dict[str, Any]] = deque()

    def call(self, method: str, params: Any = None, timeout: float | None = None) -> Any:
        req_id = next(self._ids)
        request: dict[str, Any] = {"jsonrpc": "2.0", "id": req_id, "method": method}
        if params is not None:
            request["params"] = params
        self._sock.sendall(json.dumps(request).encode() + b"\n")
        wait = timeout or self.timeout
        deadline = time.monotonic() + wait
        while True:
            try:
                message = self._read(deadline)
            except TimeoutError:
                raise TimeoutError(f"{method}: no answer from the daemon in {wait:g} s") from None
            if "method" in message:
                self.notifications.append(message)
            elif message.get("id") in (req_id, None):
                if "error" in message:
                    err = message["error"]
                    raise ApiError(err.get("code"), err.get("message"), err.get("data"))
                return message.get("result")

    def next_notification(self, timeout: float) -> dict[str, Any] | None:
        if self.notifications:
            return self.notifications.popleft()
        try:
            message = self._read(time.monotonic() + timeout)
        except TimeoutError:
            return None
        return message if "method" in message else None

    def _read(self, deadline: float) -> dict[str, Any]:
        line = self._reader.readline(deadline)
        if line is None:
            raise ConnectionError("connection closed by the daemon")
        return json.loads(line)

    def close(self) -> None:
        self._sock.close()

    def __enter__(self) -> ApiClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def wait_for_daemon(path: str, timeout: float, alive: Callable[[], bool] = lambda: True
                    ) -> ApiClient:
    """Connect once the daemon answers ``status``; give up when ``alive()`` turns False."""
    deadline = time.monotonic() + timeout
    pause = threading.Event()
    while True:
        try:
            client = ApiClient(path)
            client.call("status", timeout=max(0.1, deadline - time.monotonic()))
            return client
        except (Unreachable, ConnectionError, TimeoutError):
            if time.monotonic() > deadline or not alive():
                raise
        pause.wait(0.1)
