"""The task-space preflight (controllers.preflight) in a process of its own.

Checking a long path is seconds of pure-Python inverse kinematics (one solve per 50 ms of
path). In a thread of the daemon it holds the GIL against the 250 Hz cycle: on a 2-core VM the
check of an 86 s rectangle took 15 s instead of 3 and the cycle missed deadlines throughout. A
child process has its own interpreter, and niced it takes only the CPU the cycle leaves.

Spawned, not forked: the daemon has threads (cycle, CAN, pendant) that a fork would copy in
whatever state they are in. The child holds only its own end of the pipe, so when the daemon
ends, even by SIGKILL, its next read sees end-of-file and it exits.
"""

from __future__ import annotations

import multiprocessing
import os
import threading
from multiprocessing.connection import Connection
from typing import Any

from controllers.preflight import Preflight, PreflightError, check_reference

NICENESS = 10                   # the check yields the CPU to the cycle and the API


class PathCheckUnavailable(RuntimeError):
    """The checking process ended or failed; the request is refused, nothing moved."""


def _serve(conn: Connection) -> None:
    """The child: answer ("ok", Preflight) or ("refused", PreflightError | ValueError) per
    request until the daemon's end of the pipe closes."""
    try:
        os.nice(NICENESS)
    except OSError:
        pass                    # not permitted: still correct, only less polite
    while True:
        try:
            args = conn.recv()
        except (EOFError, OSError):
            return
        try:
            conn.send(("ok", check_reference(*args)))
        except (PreflightError, ValueError) as exc:
            conn.send(("refused", exc))
        except Exception as exc:            # noqa: BLE001 - reported to the caller, not lost
            conn.send(("failed", f"{type(exc).__name__}: {exc}"))


class PathChecker:
    """``check`` blocks until the child answers; call it from a worker thread
    (asyncio.to_thread). One request at a time; a dead child is replaced on the next one."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._process: Any = None
        self._conn: Connection | None = None
        self._closed = False

    def start(self) -> None:
        """Start the child now (it imports numpy for a second or two), so the first motion
        does not wait for it. Idempotent."""
        with self._lock:
            self._ensure_running()

    def _ensure_running(self) -> Connection:
        if self._closed:
            raise PathCheckUnavailable("the daemon is stopping")
        if self._process is not None and self._process.is_alive():
            assert self._conn is not None           # set together with the process
            return self._conn
        self._discard()
        ctx = multiprocessing.get_context("spawn")
        ours, theirs = ctx.Pipe(duplex=True)
        process = ctx.Process(target=_serve, args=(theirs,), name="desectd-path-check",
                              daemon=True)
        process.start()
        theirs.close()
        self._process, self._conn = process, ours
        return ours

    def check(self, *args: Any) -> Preflight:
        """check_reference(ref, t_start, start_counts, ctx, dome) in the child."""
        with self._lock:
            conn = self._ensure_running()
            try:
                conn.send(args)
                kind, value = conn.recv()
            except (EOFError, OSError) as exc:
                code = self._process.exitcode if self._process is not None else None
                self._discard()
                raise PathCheckUnavailable(
                    f"the path check process ended (exit code {code}); "
                    "it is started again for the next request") from exc
        if kind == "ok":
            return value
        if kind == "refused":
            raise value
        raise PathCheckUnavailable(f"the path check failed: {value}")

    def _discard(self) -> None:
        if self._conn is not None:
            self._conn.close()
        if self._process is not None:
            self._process.join(timeout=2.0)
            if self._process.is_alive():
                self._process.kill()
                self._process.join(timeout=2.0)
        self._process, self._conn = None, None

    def close(self) -> None:
        """End the child; a check in progress ends with PathCheckUnavailable at once rather
        than holding up the daemon's shutdown for the seconds it has left."""
        self._closed = True
        process = self._process
        if process is not None and process.is_alive():
            process.terminate()
        with self._lock:
            self._discard()

    @property
    def pid(self) -> int | None:
        return None if self._process is None else self._process.pid
