"""calibration.zero through `desectd --sim`: the present position becomes zero, the file is
written, and the drive keeps its physical place (the twin's truth does not move)."""

from __future__ import annotations

import json

import pytest

from daemon.client import ApiError
from tests.e2e.conftest import arm


def _axis(d, name: str) -> dict:
    return next(a for a in d.call("status")["axes"] if a["name"] == name)


def test_zero_here_makes_the_present_position_zero(daemon_sim) -> None:
    d = daemon_sim
    arm(d)
    d.call("reset")
    d.call("enable")
    d.call("jog", {"axis": "translation", "counts": 45000, "wait": True})
    with pytest.raises(ApiError) as err:                  # not while enabled
        d.call("calibration.zero", {"axes": ["translation"]})
    assert err.value.code == -32001
    d.call("disable")
    before = d.call("status")["sim"]["true_tip_pose"]["position"]
    raw = _axis(d, "translation")["position_counts"]
    assert abs(raw - 45000) < 50
    result = d.call("calibration.zero", {"axes": ["translation"]})
    assert result["axes"]["translation"] == {"zero_offset_counts": raw, "zeroed": True}
    assert result["axes"]["prox_0"]["zeroed"] is False and result["backup"] is None
    doc = json.loads(open(result["path"]).read())
    assert doc["axes"] == {"translation": {"zero_offset_counts": raw}}
    assert abs(_axis(d, "translation")["position_counts"]) < 50
    d.call("enable")                                      # holds: nothing moves
    d.call("jog", {"axis": "translation", "counts": -45000, "wait": True})
    d.call("disable")
    assert abs(_axis(d, "translation")["position_counts"] + 45000) < 50
    after = d.call("status")["sim"]["true_tip_pose"]["position"]
    assert abs(after[1] - before[1]) > 1.5               # it really moved back physically
    assert d.call("calibration.get")["axes"]["translation"]["zero_offset_counts"] == raw


def test_bad_axes_are_refused(daemon_sim) -> None:
    with pytest.raises(ApiError) as err:
        daemon_sim.call("calibration.zero", {"axes": ["nope"]})
    assert err.value.code == -32602
    assert daemon_sim.call("calibration.get")["time"] is None
