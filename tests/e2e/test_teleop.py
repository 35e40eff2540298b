"""Teleoperation through `desectd --sim`: a scripted master drives the tip via the runner."""

from __future__ import annotations

import numpy as np
import pytest

from daemon.client import ApiError, status_until

PUSH = [{"op": "hold", "duration_s": 0.3},
        {"op": "reach", "position": [-20.0, 0.0, 20.0], "duration_s": 2.5},
        {"op": "hold", "duration_s": 0.5},
        {"op": "clutch", "pressed": True},
        {"op": "reach", "position": [0.0, 0.0, 0.0], "duration_s": 1.0}]
CLUTCH_AT_S = 0.3 + 2.5 + 0.5  # script time of the clutch press: a stale sample on a slow
                               # host also disengages (hold) for a step, mid-reach


def _wait(d, predicate, timeout=40.0):
    status = status_until(d, predicate, timeout)
    assert predicate(status), f"condition not met; teleop: {status['teleop']}"
    return status


def test_the_master_moves_the_tip_scaled_and_clutch_freezes_it(enabled) -> None:
    d = enabled
    start = d.call("teleop.start", {"master": "scripted", "options": {"script": PUSH},
                                    "scale": 0.3})
    assert start["running"] and start["scale"] == 0.3
    assert "haptic" in d.call("status")["safety"]["liveness"]
    p0 = np.array(_wait(d, lambda s: s["teleop"]["desired"] is not None)
                  ["teleop"]["desired"]["position"])
    _wait(d, lambda s: s["teleop"]["engaged"])
    with pytest.raises(ApiError) as err:                  # not while engaged
        d.call("teleop.scale", {"scale": 0.5})
    assert err.value.code == -32001
    clutched = _wait(d, lambda s: s["teleop"]["engaged_steps"] > 0   # was engaged, now
                     and not s["teleop"]["engaged"]                  # the clutch is pressed
                     and s["teleop"]["master"]["script_time_s"] >= CLUTCH_AT_S)
    moved = np.array(clutched["teleop"]["desired"]["position"]) - p0
    np.testing.assert_allclose(moved, [0.0, 6.0, 6.0], atol=0.3)    # 0.3 × (20 mm away, up)
    d.call("teleop.scale", {"scale": 0.5})                # fine while clutched
    target = p0 + moved                                   # the robot goes there (open loop;
    _wait(d, lambda s: np.linalg.norm(                    # a slow host lags, it gets there)
        np.array(s["sim"]["true_tip_pose"]["position"]) - target) < 3.0)
    stopped = d.call("teleop.stop")
    assert not stopped["running"] and stopped["ended"] == "teleop.stop"
    after = d.call("status")
    assert after["state"] == "ENABLED" and "haptic" not in after["safety"]["liveness"]
    assert after["controller"]["motion"]["running"] is False


def test_an_estop_ends_the_session_and_it_never_resumes(enabled) -> None:
    d = enabled
    d.call("teleop.start", {"master": "scripted", "options": {"script": PUSH}})
    _wait(d, lambda s: s["teleop"]["engaged"])
    d.call("estop")
    ended = _wait(d, lambda s: not s["teleop"]["running"])
    assert "motion ended" in ended["teleop"]["ended"] and ended["teleop"]["force_n"] is not None
    assert ended["teleop"]["master"]["open"] is False


@pytest.mark.parametrize("params, code", [
    ({"master": "nope"}, -32602),
    ({"master": "scripted", "options": {"bogus": 1}}, -32602),
    ({"master": "scripted", "scale": 0.4}, -32602),
    ({"master": "replay", "options": {"path": "/nonexistent.jsonl"}}, None),
])
def test_bad_teleop_requests_change_nothing(enabled, params, code) -> None:
    before = enabled.call("status")["axes"]
    with pytest.raises(ApiError) as err:
        enabled.call("teleop.start", params)
    assert code is None or err.value.code == code
    status = enabled.call("status")
    assert status["teleop"]["running"] is False and not status["controller"]["motion"]
    assert [a["target_counts"] for a in status["axes"]] == [a["target_counts"] for a in before]
