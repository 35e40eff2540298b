"""The timed control cycle: a dedicated thread on absolute deadlines.

asyncio cannot be the clock (its timers round up to whole milliseconds, so wake-ups are
~0.7 ms late at p50). This thread sleeps to just before each deadline and spins the rest,
which is < 1 us late at p50 on an idle core. Deadlines are absolute (t0 + k*T); when the
body overruns, the missed deadlines are skipped and counted, never burst.
"""

from __future__ import annotations

import ctypes
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Callable

import numpy as np
import structlog

from daemon.realtime import request_fifo

log = structlog.get_logger(__name__)

SPIN_MARGIN_S = 0.0003      # sleep until this long before the deadline, then spin
PR_SET_TIMERSLACK = 29      # prctl: the kernel may delay this thread's wake-ups by the slack
STATS_WINDOW = 7500         # periods kept for percentiles: 30 s at 250 Hz
STATS_REFRESH_S = 0.5       # percentiles at most this old: each costs ms of GIL on a slow host


@dataclass(frozen=True)
class Tick:
    index: int          # cycle number since start
    deadline: float     # the absolute time this cycle was due (time.monotonic)
    started: float      # when the body started
    overrun_streak: int  # consecutive overruns just before this cycle


@dataclass(frozen=True)
class CycleStats:
    rate_hz: float
    cycles: int
    overruns: int
    missed_deadlines: int
    period_p50_us: float
    period_p99_us: float
    period_max_us: float
    body_p99_us: float

    def as_dict(self) -> dict[str, float | int]:
        return dict(self.__dict__)


class TimerClock:
    """The cycle keeps its own time: absolute deadlines on the monotonic clock."""

    def wait(self, deadline: float, period_s: float) -> None:
        _sleep_until(deadline)


class BusSyncClock:
    """The cycle is clocked by SYNC frames seen on the bus.

    Used when something else produces the SYNC: the kernel's broadcast manager on SocketCAN
    (no Python jitter at all) or another SYNC master. ``on_sync`` runs in the CAN reader
    thread; ``hook`` runs there first, so per-SYNC bookkeeping happens before any reply.
    """

    def __init__(self, hook: Callable[[], None] = lambda: None) -> None:
        self._event = threading.Event()
        self.hook = hook
        self.syncs = 0

    def on_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        self.hook()
        self.syncs += 1
        self._event.set()

    def wait(self, deadline: float, period_s: float) -> None:
        """Until the next SYNC; a missing SYNC lets the cycle run one period late, not hang."""
        self._event.wait(max(0.0, deadline - time.monotonic()) + period_s)
        self._event.clear()


class CycleThread:
    """Runs ``body(tick)`` every ``period_s`` seconds in its own thread until stopped."""

    def __init__(self, period_s: float, body: Callable[[Tick], None], name: str = "cycle",
                 realtime_priority: int = 0, clock: TimerClock | BusSyncClock | None = None
                 ) -> None:
        self.period_s = period_s
        self.clock = clock or TimerClock()
        self._body = body
        self._name = name
        self._rt_priority = realtime_priority
        self.realtime = False          # granted SCHED_FIFO (set by the thread itself)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._periods: deque[float] = deque(maxlen=STATS_WINDOW)
        self._bodies: deque[float] = deque(maxlen=STATS_WINDOW)
        self._percentiles: tuple[float, dict[str, float]] | None = None   # (when, values)
        self.cycles = 0
        self.overruns = 0
        self.missed_deadlines = 0      # deadlines skipped after overruns (no cycle ran)
        self.consecutive_overruns = 0
        self.error: BaseException | None = None
        self._reset_pending = False
        self.last_start: float | None = None
        self._cycle_done = threading.Condition()

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name=self._name, daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 2.0) -> None:
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout)

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def wait_cycles(self, count: int, timeout: float) -> bool:
        """Block until ``count`` more cycles completed (for tools and tests, not the cycle)."""
        with self._cycle_done:
            goal = self.cycles + count
            return self._cycle_done.wait_for(lambda: self.cycles >= goal or not self.alive, timeout) \
                and self.cycles >= goal

    def _try_realtime(self) -> None:
        """Tighten this thread's timing: 1 ns timer slack (default 50 us), optional FIFO.

        The spin margin is short on purpose: on a VM whose vCPUs get descheduled in
        proportion to the CPU they burn, a long spin causes more late cycles than it saves.
        """
        try:
            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_TIMERSLACK, 1, 0, 0, 0)
        except (OSError, AttributeError):
            log.info("cycle.timerslack_unavailable")
        self.realtime = request_fifo(self._rt_priority, "cycle")

    def _run(self) -> None:
        self._try_realtime()
        period = self.period_s
        t0 = time.monotonic() + period
        k = 0
        last_start: float | None = None
        while not self._stop.is_set():
            deadline = t0 + k * period
            self.clock.wait(deadline, period)
            started = time.monotonic()
            self.last_start = started
            if self._reset_pending:
                self._reset_pending, last_start = False, None
            if last_start is not None:
                self._periods.append(started - last_start)
            last_start = started
            try:
                self._body(Tick(k, deadline, started, self.consecutive_overruns))
            except BaseException as exc:          # the cycle must report, not vanish
                self.error = exc
                log.exception("cycle.body_failed")
                break
            finished = time.monotonic()
            self._bodies.append(finished - started)
            k += 1
            if finished > t0 + k * period:
                missed = int((finished - t0) // period) + 1 - k
                self.overruns += 1
                self.missed_deadlines += missed
                self.consecutive_overruns += 1
                k += missed
            else:
                self.consecutive_overruns = 0
            with self._cycle_done:
                self.cycles += 1
                self._cycle_done.notify_all()
        with self._cycle_done:
            self._cycle_done.notify_all()

    def reset_stats(self) -> None:
        """Start a fresh measurement window (benchmarks); counters restart from zero."""
        self._periods.clear()
        self._bodies.clear()
        self._percentiles = None
        self.overruns = 0
        self.missed_deadlines = 0
        self._reset_pending = True

    def stats(self) -> CycleStats:
        """Counters as they are; percentiles at most ``STATS_REFRESH_S`` old. A client polling
        status at 20 Hz made the API thread hold the GIL ~9 % of the time for them alone."""
        now = time.monotonic()
        if self._percentiles is None or now - self._percentiles[0] >= STATS_REFRESH_S:
            self._percentiles = (now, self._compute_percentiles())
        return CycleStats(rate_hz=1.0 / self.period_s, cycles=self.cycles,
                          overruns=self.overruns, missed_deadlines=self.missed_deadlines,
                          **self._percentiles[1])

    def _compute_percentiles(self) -> dict[str, float]:
        periods = np.fromiter(self._periods, dtype=float) * 1e6 if self._periods else np.zeros(1)
        bodies = np.fromiter(self._bodies, dtype=float) * 1e6 if self._bodies else np.zeros(1)
        return {"period_p50_us": float(np.percentile(periods, 50)),
                "period_p99_us": float(np.percentile(periods, 99)),
                "period_max_us": float(periods.max()),
                "body_p99_us": float(np.percentile(bodies, 99))}


def _sleep_until(deadline: float) -> None:
    """Hybrid wait: coarse sleep, then spin to the deadline.

    The spin calls sleep(0), which releases the GIL on every turn: the CAN reader thread
    can deliver frames meanwhile instead of waiting out a switch interval.
    """
    remaining = deadline - time.monotonic() - SPIN_MARGIN_S
    if remaining > 0:
        time.sleep(remaining)
    while time.monotonic() < deadline:
        time.sleep(0)
