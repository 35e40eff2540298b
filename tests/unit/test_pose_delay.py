"""tools/lib/training/latency: the tracked pose's lag behind the commands is found in a
recording where it is known, and the recording re-paired with it interpolates the pose and
drops what it cannot pair."""

from __future__ import annotations

import numpy as np
import pytest

from controllers.base import ControlContext
from controllers.dataset import Dataset
from controllers.kinematics import counts_to_joints, fk, joints_to_counts, matrix_to_quaternion
from daemon.config import load_config
from tools.lib.toolenv import ROOT
from tools.lib.training.latency import STEP_S, estimate_pose_delay, with_pose_delay

CTX = ControlContext.from_config(load_config(ROOT / "config" / "sim.toml"))
RATE_HZ = 10.0


def _recording(lag_s: float, n: int = 400, still: bool = False) -> Dataset:
    """Bending circles sampled at 10 Hz; the 'tracked' pose is the nominal model's tip at the
    counts commanded ``lag_s`` earlier (plus a constant offset, which is not a lag)."""
    t = np.arange(n) / RATE_HZ

    def counts(time: np.ndarray) -> np.ndarray:
        a = (0.0 if still else 2.0 * np.pi / 8.0) * time           # one circle in 8 s
        bend = np.radians(40.0)
        q = np.stack([bend * np.cos(a), bend * np.sin(a), 0.5 * bend * np.sin(a),
                      0.5 * bend * np.cos(a), np.zeros_like(time), np.full_like(time, 10.0)],
                     axis=-1).reshape(-1, 6)
        return np.array([joints_to_counts(row, CTX.geometry, CTX.counts_per_unit) for row in q])

    poses = [fk(counts_to_joints(u, CTX.geometry, CTX.counts_per_unit), CTX.geometry)
             for u in counts(t - lag_s)]
    valid = np.ones(n, dtype=bool)
    valid[100] = False
    position = np.array([p for p, _ in poses]) + np.array([0.3, -0.2, 0.1])
    quaternion = np.array([matrix_to_quaternion(R) for _, R in poses])
    position[~valid], quaternion[~valid] = np.nan, np.nan
    arrays = {"t_s": t, "commanded_counts": counts(t), "measured_counts": counts(t),
              "tracker_valid": valid, "tracker_position": position,
              "tracker_quaternion": quaternion, "true_position": position.copy(),
              "true_quaternion": quaternion.copy(), "in_dome": np.ones(n, dtype=bool),
              "usable": valid.copy()}
    return Dataset(arrays, {"rate_hz": RATE_HZ}, "sha")


@pytest.mark.parametrize("lag_s", [0.0, 0.04, 0.075, 0.12])
def test_the_lag_of_the_tracked_pose_is_found(lag_s: float) -> None:
    assert estimate_pose_delay(_recording(lag_s), CTX) == pytest.approx(lag_s, abs=STEP_S)


def test_a_recording_at_rest_has_no_lag_to_find() -> None:
    assert estimate_pose_delay(_recording(0.1, still=True), CTX) == 0.0


def test_the_re_paired_recording_holds_the_pose_that_followed_each_command() -> None:
    lagged = _recording(0.05)
    paired = with_pose_delay(lagged, 0.05)
    exact = _recording(0.0)
    a, b = paired.arrays, exact.arrays
    ok = a["tracker_valid"]
    # the pose half a sample later is interpolated between two samples: chord error only
    assert np.max(np.abs(a["tracker_position"][ok] - b["tracker_position"][ok])) < 0.05
    dots = np.abs(np.sum(a["tracker_quaternion"][ok] * b["tracker_quaternion"][ok], axis=1))
    assert np.min(dots) > np.cos(np.radians(0.1) / 2)
    # a pose next to the lost sample, and the last one (nothing after it), cannot be paired
    assert not ok[99] and not ok[100] and ok[98] and ok[101] and not ok[-1]
    assert not a["usable"][99] and np.all(a["usable"] == (lagged.arrays["usable"] & ok))
    assert np.all(np.isnan(a["tracker_position"][~ok]))
    assert with_pose_delay(lagged, 0.0) is lagged
    assert np.array_equal(a["commanded_counts"], lagged.arrays["commanded_counts"])


def _played(counts: np.ndarray, width: float) -> np.ndarray:
    """Each axis through a play (backlash) of ``width`` counts: the output moves only once
    the input has taken up the gap, so it lags by width / speed."""
    out = counts.copy()
    for k in range(1, len(counts)):
        out[k] = np.clip(out[k - 1], counts[k] - width / 2, counts[k] + width / 2)
    return out


def test_the_plays_speed_dependent_lag_is_not_taken_for_latency() -> None:
    """A recording at several speeds through a play: the whole recording's best shift grows
    with the play, the estimate stays at the constant latency."""
    lag_s, n = 0.04, 1600
    t = np.arange(n) / RATE_HZ
    rate = np.repeat([0.25, 0.5, 1.0, 2.0], n // 4) * 2.0 * np.pi / 8.0   # rad/s, in blocks
    fine = np.arange(0.0, t[-1] + 1.0, 0.001)
    phase = np.interp(fine, t, np.cumsum(rate) / RATE_HZ)
    bend = np.radians(40.0)
    q = np.stack([bend * np.cos(phase), bend * np.sin(phase), 0.5 * bend * np.sin(phase),
                  0.5 * bend * np.cos(phase), np.zeros_like(phase), np.full_like(phase, 10.0)], 1)
    counts_fine = np.array([joints_to_counts(row, CTX.geometry, CTX.counts_per_unit) for row in q])
    played = _played(counts_fine, width=0.02 * np.ptp(counts_fine[:, 0]))
    commanded = counts_fine[np.searchsorted(fine, t)]
    seen = played[np.searchsorted(fine, t - lag_s).clip(0)]
    poses = [fk(counts_to_joints(u, CTX.geometry, CTX.counts_per_unit), CTX.geometry) for u in seen]
    position = np.array([p for p, _ in poses])
    arrays = {"t_s": t, "commanded_counts": commanded, "measured_counts": commanded,
              "tracker_valid": np.ones(n, dtype=bool), "tracker_position": position,
              "tracker_quaternion": np.array([matrix_to_quaternion(R) for _, R in poses]),
              "true_position": position.copy(), "in_dome": np.ones(n, dtype=bool),
              "usable": np.ones(n, dtype=bool)}
    arrays["true_quaternion"] = arrays["tracker_quaternion"].copy()
    recording = Dataset(arrays, {"rate_hz": RATE_HZ}, "sha")
    assert estimate_pose_delay(recording, CTX) == pytest.approx(lag_s, abs=2 * STEP_S)
