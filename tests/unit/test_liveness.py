"""The liveness registry: deadlines, one report per episode, status for operators."""

from __future__ import annotations

import pytest

from safety.liveness import Liveness


def test_a_source_is_reported_once_when_stale_and_again_after_recovery() -> None:
    seen = {"t": 0.0}
    live = Liveness()
    live.register("node1", 0.1, "FAULT", lambda: seen["t"])
    assert live.check(now=0.05) == []
    assert [s.name for s in live.check(now=0.2)] == ["node1"]
    assert live.check(now=0.3) == []                      # same episode: not again
    seen["t"] = 0.35
    assert live.check(now=0.4) == []                      # back
    assert [s.name for s in live.check(now=0.5)] == ["node1"]


def test_never_heard_counts_from_registration() -> None:
    live = Liveness()
    live.register("pendant", 0.1, "ESTOP", lambda: None)
    src_since = live._sources["pendant"].since
    assert live.check(now=src_since + 0.05) == []
    assert len(live.check(now=src_since + 0.2)) == 1
    assert live.stale(now=src_since + 0.2)[0].name == "pendant"


def test_status_and_duplicates() -> None:
    live = Liveness()
    live.register("can.node1", 0.4, "FAULT", lambda: 1.0)
    st = live.status(now=1.1)["can.node1"]
    assert st == {"alive": True, "age_ms": 100.0, "deadline_ms": 400.0, "reaction": "FAULT"}
    assert live.stale("can.", now=2.0)[0].name == "can.node1"
    assert live.stale("pendant", now=2.0) == []
    with pytest.raises(ValueError):
        live.register("can.node1", 1.0, "x", lambda: None)


def test_a_source_that_came_back_is_settling_for_the_window_asked() -> None:
    seen = {"t": 0.0}
    live = Liveness()
    live.register("can.node5", 0.1, "FAULT", lambda: seen["t"])
    live.register("can.node6", 0.1, "FAULT", lambda: 10.0)
    assert live.check(now=0.2)[0].name == "can.node5"
    assert live.back_within("can.", 0.4, now=0.2) == []       # still stale, not back
    seen["t"] = 0.25
    live.check(now=0.3)                                       # heard again
    assert [s.name for s in live.back_within("can.", 0.4, now=0.6)] == ["can.node5"]
    assert live.back_within("can.", 0.4, now=0.71) == []      # the window is over
    assert live.back_within("pendant", 0.4, now=0.6) == []
