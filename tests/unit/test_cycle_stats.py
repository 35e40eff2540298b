"""CycleThread.stats: live counters, percentiles refreshed at most every STATS_REFRESH_S."""

from __future__ import annotations

import pytest

from daemon import cycle
from daemon.cycle import CycleThread


def test_counters_are_live_and_percentiles_at_most_the_refresh_age(monkeypatch) -> None:
    now = [1000.0]
    monkeypatch.setattr(cycle.time, "monotonic", lambda: now[0])
    thread = CycleThread(0.004, lambda tick: None)
    thread._periods.extend([0.004] * 10)
    thread._bodies.extend([0.001] * 10)
    first = thread.stats()
    assert first.period_p50_us == pytest.approx(4000.0)
    thread._periods.extend([0.010] * 1000)           # the window changes...
    thread.cycles, thread.overruns = 1010, 3
    cached = thread.stats()                          # ...within the refresh age: same numbers
    assert cached.period_p50_us == first.period_p50_us
    assert (cached.cycles, cached.overruns) == (1010, 3)   # the counters are not cached
    now[0] += cycle.STATS_REFRESH_S
    assert thread.stats().period_p50_us == pytest.approx(10000.0)
    thread.reset_stats()                             # a benchmark's fresh window: at once
    assert thread.stats().period_max_us == 0.0
