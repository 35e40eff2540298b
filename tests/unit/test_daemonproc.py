"""tools/lib/daemonproc.py: the warning a tool prints when the daemon's cycle cannot keep up."""

from __future__ import annotations

from typing import Any

from tools.lib.daemonproc import late_cycle_warning


class Status:
    def __init__(self, cycles: int, missed: int) -> None:
        self.loop = {"rate_hz": 250.0, "cycles": cycles, "missed_deadlines": missed,
                     "period_p99_us": 17000.0}

    def call(self, method: str, params: Any = None) -> dict:
        assert method == "status"
        return {"loop": self.loop}


def test_a_cycle_that_misses_many_deadlines_is_reported_and_a_healthy_one_is_not() -> None:
    late = late_cycle_warning(Status(cycles=82, missed=69))           # this session's VM
    assert late is not None and "missed 69 of 151 deadlines" in late and "17.0 ms" in late
    assert late_cycle_warning(Status(cycles=7000, missed=480)) is None  # a busy but fine VM
    assert late_cycle_warning(Status(cycles=10, missed=10)) is None     # too early to say
