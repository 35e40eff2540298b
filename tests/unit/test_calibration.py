"""The calibration file: atomic replace, timestamped backup, clear errors, offset range."""

from __future__ import annotations

import json

import pytest

from daemon import calibration
from daemon.calibration import Calibration, CalibrationError

AXES = ["p1", "p2", "forceps"]


def test_missing_file_means_nothing_is_zeroed(tmp_path) -> None:
    cal = calibration.load(tmp_path / "calibration.json", AXES)
    assert cal.offsets == {} and cal.offset("p1") == 0
    assert cal.describe(AXES)["axes"]["p1"] == {"zero_offset_counts": 0, "zeroed": False}


def test_save_merges_backs_up_and_reads_back(tmp_path) -> None:
    path = tmp_path / "calibration.json"
    first, backup = calibration.save(Calibration(path), {"p1": 120})
    assert backup is None and calibration.load(path, AXES).offsets == {"p1": 120}
    second, backup = calibration.save(first, {"p2": -40})
    assert backup is not None and json.loads(backup.read_text())["axes"] == {
        "p1": {"zero_offset_counts": 120}}
    loaded = calibration.load(path, AXES)
    assert loaded.offsets == {"p1": 120, "p2": -40} == second.offsets
    assert loaded.time == second.time is not None
    assert not list(tmp_path.glob(".*.tmp"))


@pytest.mark.parametrize("text, why", [
    ("{not json", "not usable"),
    ('{"format_version": 2, "axes": {}}', "format_version"),
    ('{"format_version": 1, "axes": {"q9": {"zero_offset_counts": 1}}}', "unknown axis"),
    ('{"format_version": 1, "axes": {"p1": {"zero_offset_counts": 1.5}}}', "integer"),
    ('{"format_version": 1}', "axes"),
])
def test_an_unusable_file_is_a_clear_error(tmp_path, text, why) -> None:
    path = tmp_path / "calibration.json"
    path.write_text(text)
    with pytest.raises(CalibrationError, match=why):
        calibration.load(path, AXES)


def test_a_zero_that_pushes_the_limits_out_of_int32_is_refused() -> None:
    calibration.check_offset("p1", 1000, -500_000, 500_000)
    with pytest.raises(CalibrationError, match="32-bit"):
        calibration.check_offset("p1", 2**31 - 10, -500_000, 500_000)
