"""Tracker-vs-model redundancy: a distance and a latency threshold."""

from __future__ import annotations

from safety.redundancy import Redundancy


def test_agreement_within_the_distance_never_faults() -> None:
    r = Redundancy(distance_mm=10.0, latency_s=0.2)
    for k in range(100):
        assert r.update(k * 0.025, (0, 0, 0), (6.0, 0, 0), 0.01) is None
    assert r.last_distance_mm == 6.0


def test_disagreement_faults_only_after_the_latency() -> None:
    r = Redundancy(distance_mm=10.0, latency_s=0.2)
    assert r.update(0.0, (0, 0, 0), (0, 12.0, 0), 0.01) is None
    assert r.update(0.1, (0, 0, 0), (0, 12.0, 0), 0.01) is None
    msg = r.update(0.25, (0, 0, 0), (0, 12.0, 0), 0.01)
    assert msg.startswith("tracker and model disagree by 12.0 mm")


def test_a_brief_glitch_is_forgiven() -> None:
    r = Redundancy(distance_mm=10.0, latency_s=0.2)
    assert r.update(0.0, (0, 0, 0), (0, 0, 20.0), 0.01) is None
    assert r.update(0.1, (0, 0, 0), (0, 0, 1.0), 0.01) is None       # back in agreement
    assert r.update(0.25, (0, 0, 0), (0, 0, 20.0), 0.01) is None     # the clock restarted


def test_a_missing_or_late_tracker_faults_after_the_latency() -> None:
    r = Redundancy(distance_mm=10.0, latency_s=0.2)
    assert r.update(0.0, (0, 0, 0), None, None) is None
    assert "no valid tracker sample" in r.update(0.3, (0, 0, 0), None, None)
    r.reset()
    assert r.update(1.0, (0, 0, 0), (0, 0, 0), 0.5) is None            # stale sample
    assert "no valid tracker sample" in r.update(1.25, (0, 0, 0), (0, 0, 0), 0.7)
