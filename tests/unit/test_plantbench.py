"""tools/bench plant: a learned controller in closed loop on the twin's plant. The numbers
are reproducible, the run-in settles the tendons the models were trained on (the GRU tracks
better after it), and a bad request is a usage error."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from daemon.config import load_config
from tools.lib.plantbench import BenchTracker, run_plant_bench
from tools.lib.toolenv import ROOT

GRU = ROOT / "models_onnx" / "gru.onnx"


def test_the_run_in_settles_the_tendons_and_the_numbers_repeat() -> None:
    fresh = run_plant_bench([GRU], ["rectangle"], run_in_s=0.0, quick=True)
    settled = run_plant_bench([GRU], ["rectangle"], run_in_s=60.0, quick=True)
    again = run_plant_bench([GRU], ["rectangle"], run_in_s=60.0, quick=True)
    assert settled == again                                   # deterministic
    key = "plant_gru_rectangle_rmse_pos_mm"
    assert 0.3 < settled[key] < fresh[key] - 0.1, (settled, fresh)
    assert settled["plant_gru_run_in_travel_mm"] > 20.0
    assert "plant_gru_run_in_travel_mm" not in fresh


def test_drives_that_lag_are_measured_and_read_ahead_of() -> None:
    """With drives 50 ms behind, the estimate finds them and the lead gives back the
    Lissajous' loss; without lag nothing is estimated and the lead changes nothing."""
    def bench(lag_s: float, lead_s: float) -> dict:
        return run_plant_bench([GRU], ["lissajous"], run_in_s=0.0, quick=True,
                               drive_lag_s=lag_s, lead_max_s=lead_s)
    key = "plant_gru_lissajous_rmse_pos_mm"
    prompt, lagging, led = bench(0.0, 0.1), bench(0.05, 0.0), bench(0.05, 0.1)
    assert prompt["plant_gru_estimated_lag_s"] < 0.005
    assert prompt[key] == bench(0.0, 0.0)[key]
    assert 0.04 < led["plant_gru_estimated_lag_s"] < 0.06, led
    assert led[key] < lagging[key] - 0.03 and lagging[key] > prompt[key], (prompt, lagging, led)
    truth = prompt["plant_gru_lissajous_truth_rmse_pos_mm"]    # the registration apart
    assert truth != prompt[key] and abs(truth - prompt[key]) < 0.3, prompt


def test_the_hybrid_closes_the_loop_on_the_benchs_tracker() -> None:
    """--hybrid: GRU_hybrid, fed back by the bench's simulated tracker, tracks the quick
    Lissajous well where the GRU alone has not been run in; the numbers repeat; frames that
    arrive 0.3 s late (unreported in their age, as in the daemon) take the gain away."""
    def bench(latency_s: float) -> dict:
        return run_plant_bench([GRU], ["lissajous"], run_in_s=0.0, quick=True, hybrid=True,
                               tracker_latency_s=latency_s)
    prompt, late = bench(0.03), bench(0.3)
    key, alone = "plant_gru_hybrid_lissajous_rmse_pos_mm", "plant_gru_lissajous_rmse_pos_mm"
    assert prompt == bench(0.03)                               # deterministic
    assert prompt[key] < 0.6 * prompt[alone], prompt
    assert late[key] > prompt[key] + 0.5 and late[key] != late[alone], (prompt, late)
    assert prompt["plant_tracker_latency_s"] == 0.03


def test_the_benchs_tracker_reports_frames_at_its_rate_and_latency() -> None:
    """Frames are taken once per tracker period (a stall gives no burst), each through the
    measurement model, seen only ``latency_s`` after it was taken, its age from then."""
    config = load_config(ROOT / "config" / "sim.toml")
    tracker = BenchTracker(config, latency_s=0.03)
    period = 1.0 / config.tracker.rate_hz
    p, q = np.array([1.0, 10.0, 2.0]), np.array([1.0, 0.0, 0.0, 0.0])
    tracker.sample(0.0, p, q)
    assert tracker.latest(-0.001) is None and tracker.latest(0.029) is None
    position, rotation, age = tracker.latest(0.04)
    assert age == pytest.approx(0.01)
    assert 0.0 < np.linalg.norm(position - p) < 3.0           # distorted, not the pose
    received = set()
    for t in np.arange(0.005, 1.0, 0.005):
        tracker.sample(float(t), p, q)
        seen = tracker.latest(t + 0.03)
        received.add(round(t + 0.03 - seen[2], 6))
    assert abs(len(received) - 1.0 / period) <= 1
    tracker.sample(5.0, p, q)                                  # after a stall: one frame
    tracker.sample(5.001, p, q)
    assert tracker.latest(5.04)[2] == pytest.approx(0.01)
    slow = BenchTracker(config, latency_s=1.0)                 # 40 frames on the way
    for t in np.arange(0.0, 2.0, 0.005):
        slow.sample(float(t), p, q)
        if t >= 1.0:
            assert slow.latest(float(t))[2] < period, t        # the frame taken 1 s ago


@pytest.mark.parametrize("args, message", [
    (["--tasks", "nosuch"], "nosuch"),
    (["--models", str(ROOT / "README.md")], "README.md"),
    (["--drive-lag-ms", "-5"], "--drive-lag-ms"),
    (["--lead-max-ms", "250"], "learned_lead_max_s 0.25 is outside the config's [0.0, 0.2]"),
    (["--hybrid", "--tracker-latency-ms", "-1"], "--tracker-latency-ms"),
])
def test_a_bad_request_is_a_usage_error(args: list[str], message: str) -> None:
    done = subprocess.run([sys.executable, str(ROOT / "tools" / "bench"), "plant", "--quick",
                           "--run-in-s", "0", *args], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 2 and message in done.stderr, done.stderr[-2000:]
