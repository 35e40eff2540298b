"""tools/bench plant: a learned controller in closed loop on the twin's plant. The numbers
are reproducible, the run-in settles the tendons the models were trained on (the GRU tracks
better after it), and a bad request is a usage error."""

from __future__ import annotations

import subprocess
import sys

import pytest

from tools.lib.plantbench import run_plant_bench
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


@pytest.mark.parametrize("args, message", [
    (["--tasks", "nosuch"], "nosuch"),
    (["--models", str(ROOT / "README.md")], "README.md"),
    (["--drive-lag-ms", "-5"], "--drive-lag-ms"),
])
def test_a_bad_request_is_a_usage_error(args: list[str], message: str) -> None:
    done = subprocess.run([sys.executable, str(ROOT / "tools" / "bench"), "plant", "--quick",
                           "--run-in-s", "0", *args], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 2 and message in done.stderr, done.stderr[-2000:]
