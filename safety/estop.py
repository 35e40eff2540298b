"""Emergency stop: the latch, the stop path, and the UDP pendant listener.

The stop path does not depend on the asyncio loop or the control cycle: the listener is
its own thread blocked in ``recvfrom``, and a ``STOP`` (1) trips a lock-free latch that the
cycle obeys before it sends anything, then (2) sends quick-stop controlwords to every axis
itself, followed by a SYNC so the synchronous RPDOs take effect at once, even with the
cycle hung. With a stop guard (safety/stopguard.py) the guard, a process of its own, reads
the socket and does (2) first, out of this interpreter's lock; the listener then reads what
the guard passes on and latches. Release needs a valid ``ARM!`` after the stop (when a key
is configured) and then the API ``reset``; it never resumes motion.
"""

from __future__ import annotations

import socket
import threading
import time
from collections import Counter
from collections.abc import Callable
from typing import Any

import structlog

from daemon.realtime import request_fifo
from safety.guardlink import GuardGone, GuardLink
from safety.pendant import CounterStore, Kind, Verifier
from safety.stopguard import OVERTAKE_WAIT_S, SEND_LOCK_WAIT_S, GuardStop   # both stop paths

log = structlog.get_logger(__name__)

GUARD_STOP_REASON = "pendant STOP (stop guard)"


class EstopLatch:
    """Set at boot and by every stop; readable without a lock by the cycle."""

    def __init__(self, keyed: bool) -> None:
        self._tripped = threading.Event()
        self._tripped.set()
        self.keyed = keyed
        self.armed = False
        self.reason = "latched at boot"
        self.trips = 0
        self.tripped_at = time.monotonic()
        self.guard_stops = 0                 # the stop guard's stops latched so far
        self._guard_lock = threading.Lock()

    @property
    def tripped(self) -> bool:
        return self._tripped.is_set()

    def trip(self, reason: str) -> None:
        self.armed = False                   # an ARM! from before this stop does not count
        self.reason = reason
        self.tripped_at = time.monotonic()
        # set before counted: a cycle that reads ``trips`` and then ``tripped`` sees either
        # the old count (and drops its frames when the count moved) or the latch set
        self._tripped.set()
        self.trips += 1

    def trip_for_guard(self, number: int, reason: str) -> bool:
        """The stop guard's stop ``number``, latched once by whichever of the cycle (the
        shared count) and the listener (the forwarded STOP) sees it first."""
        if number <= self.guard_stops:       # every cycle asks: no lock for the usual answer
            return False
        with self._guard_lock:
            if number <= self.guard_stops:
                return False
            self.guard_stops = number
            self.trip(reason)
            return True

    def arm(self) -> None:
        if self._tripped.is_set():
            self.armed = True

    def may_release(self) -> bool:
        return not self.keyed or self.armed

    def release(self) -> None:
        """Called by the robot once its reset has succeeded."""
        self.armed = False
        self._tripped.clear()


class StopPath:
    """What a stop does, from any thread: latch first, then the drives directly."""

    def __init__(self, latch: EstopLatch, send_stop: Callable[[], None],
                 send_lock: threading.Lock, overtake_wait_s: float = OVERTAKE_WAIT_S) -> None:
        self.latch = latch
        self._send_stop = send_stop
        self._send_lock = send_lock
        self._overtake_wait_s = overtake_wait_s
        self.last_stop_s: float | None = None     # duration of the last direct stop
        self.last_stop_by: str | None = None      # "daemon" or "stop guard"
        #: time.monotonic() when it began: system-wide, so a bench in another process can
        #: split its latency into the way to this thread, this, and the way to the bus
        self.last_stop_at: float | None = None

    def stop(self, reason: str) -> None:
        t0 = time.monotonic()
        self.latch.trip(reason)
        self._send()
        self._record(t0, time.monotonic() - t0, "daemon", reason)

    def after_guard(self, stop: GuardStop) -> None:
        """A STOP the stop guard has handled: latch (unless the cycle did); the daemon sends
        the quick stops itself only if the guard's bus refused them. The times recorded are
        the guard's: a second copy would only compete with the bus for a core."""
        self.latch.trip_for_guard(stop.number, GUARD_STOP_REASON)
        if not stop.sent:
            self._send()
        self._record(stop.began, stop.took, "stop guard", GUARD_STOP_REASON)

    def _send(self) -> None:
        """The quick stops, under the send lock when it can be had at once; a cycle stuck
        mid-send may write its frames after them, so once it lets go they go again, last."""
        got = self._send_lock.acquire(timeout=SEND_LOCK_WAIT_S)
        try:
            self._send_once()
        finally:
            if got:
                self._send_lock.release()
        if not got and self._send_lock.acquire(timeout=self._overtake_wait_s):
            try:
                self._send_once()
            finally:
                self._send_lock.release()

    def _send_once(self) -> None:
        try:
            self._send_stop()
        except Exception as exc:              # a dead bus must not kill the stop thread
            log.error("estop.send_failed", error=str(exc))

    def _record(self, began: float, took: float, by: str, reason: str) -> None:
        self.last_stop_s = took
        self.last_stop_by = by
        self.last_stop_at = began                 # last: a reader that sees it sees the rest
        log.warning("estop.stop", reason=reason, by=by, stop_us=round(took * 1e6, 1))


class PendantListener:
    """UDP listener thread: STOP, BEAT and ARM! per CONTRACT.md."""

    def __init__(self, bind: str, port: int, verifier: Verifier, store: CounterStore,
                 stop_path: StopPath, heartbeat_timeout_s: float = 0.0,
                 realtime_priority: int = 0) -> None:
        self._verifier = verifier
        self._realtime_priority = realtime_priority
        self._store = store
        self._stop_path = stop_path
        self._hb_timeout = heartbeat_timeout_s
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind((bind, port))
        self._sock.settimeout(self._poll_interval())
        self.port = self._sock.getsockname()[1]
        self._closing = threading.Event()
        self._thread = threading.Thread(target=self._run, name="estop-udp", daemon=True)
        self.stats: Counter[str] = Counter()
        self.changed = threading.Condition()     # notified after every datagram (tools, tests)
        self.last_beat: float | None = None
        self._beat_lost = False
        self.realtime = False                    # runs under SCHED_FIFO (status)
        self.guard: GuardLink | None = None      # the stop guard, if one was started
        self.guard_lost = False                  # it died: this thread reads the socket

    def _poll_interval(self) -> float:
        return max(0.005, min(0.05, self._hb_timeout / 4)) if self._hb_timeout > 0 else 0.5

    def start(self) -> None:
        self._thread.start()
        log.info("estop.listening", port=self.port, heartbeat_timeout_s=self._hb_timeout)

    def close(self) -> None:
        self._closing.set()
        if self._thread.ident is not None:       # a start that failed never ran it
            self._thread.join(2.0)
        if self.guard is not None:
            self.guard.close()
        self._sock.close()

    @property
    def socket(self) -> socket.socket:
        """The bound pendant socket (handed to the stop guard)."""
        return self._sock

    def attach_guard(self, guard: GuardLink) -> None:
        """Before :meth:`start`: the guard reads the socket; this thread reads the guard."""
        self.guard = guard

    def _run(self) -> None:
        self.realtime = request_fifo(self._realtime_priority, "estop-udp")
        started = time.monotonic()
        while not self._closing.is_set():
            try:
                received = self._receive()
            except OSError:
                if self._closing.is_set():
                    return
                raise
            if received is not None:
                self._handle(*received)
            self._check_heartbeat(started)
            with self.changed:
                self.changed.notify_all()

    def _receive(self) -> tuple[bytes, GuardStop | None] | None:
        """The next datagram (and the guard's record when it stopped for it), or None."""
        if self.guard is None or self.guard_lost:
            try:
                return self._sock.recvfrom(2048)[0], None
            except TimeoutError:
                return None
        try:
            message = self.guard.receive(self._poll_interval())
        except GuardGone as exc:
            self._guard_lost(str(exc))
            return None
        return None if message is None else (message.datagram, message.stop)

    def _guard_lost(self, why: str) -> None:
        """The guard died: latch, and read the pendant's socket from this thread again."""
        self.guard_lost = True
        log.error("estop.guard_lost", reason=why)
        self._stop_path.stop("the stop guard died: the daemon reads the pendant itself")

    def _handle(self, data: bytes, guard_stop: GuardStop | None = None) -> None:
        verdict = self._verifier.check(data)
        if verdict.kind is Kind.STOP:
            if guard_stop is None:
                self._stop_path.stop("pendant STOP")
            else:
                self._stop_path.after_guard(guard_stop)
            self.stats["stop"] += 1          # after: a reader that sees it sees the stop's record
            return
        if verdict.kind is Kind.REJECTED:
            assert verdict.reason is not None
            self.stats[f"rejected_{verdict.reason.value}"] += 1
            return
        assert verdict.counter is not None
        self._store.store(verdict.counter)          # before acting: a replay stays a replay
        if verdict.kind is Kind.BEAT:
            self.stats["beat"] += 1
            self.last_beat = time.monotonic()
            self._beat_lost = False
        else:
            self.stats["arm"] += 1
            self._stop_path.latch.arm()

    def _check_heartbeat(self, started: float) -> None:
        if self._hb_timeout <= 0 or self._beat_lost:
            return
        last = self.last_beat if self.last_beat is not None else started
        if time.monotonic() - last > self._hb_timeout:
            self._beat_lost = True
            self.stats["heartbeat_lost"] += 1
            self._stop_path.stop(f"pendant heartbeat lost (> {self._hb_timeout * 1000:.0f} ms)")

    def wait_for(self, predicate: Callable[[], bool], timeout: float) -> bool:
        with self.changed:
            return self.changed.wait_for(predicate, timeout)

    def status(self) -> dict[str, Any]:
        rejected = {k.removeprefix("rejected_"): v for k, v in self.stats.items()
                    if k.startswith("rejected_")}
        age = None if self.last_beat is None else (time.monotonic() - self.last_beat) * 1000
        return {"port": self.port, "stops": self.stats["stop"], "beats": self.stats["beat"],
                "arms": self.stats["arm"], "heartbeat_lost": self.stats["heartbeat_lost"],
                "rejected": rejected, "rejected_total": sum(rejected.values()),
                "heartbeat_age_ms": None if age is None else round(age, 1),
                "last_counter": self._verifier.last_counter, "realtime": self.realtime,
                "guard": None if self.guard is None else {
                    "pid": self.guard.proc.pid, "alive": self.guard.alive,
                    "lost": self.guard_lost}}
