"""tools/acquire end to end against its own `desectd --sim`: a short run, a valid dataset."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from controllers.dataset import load
from tests.e2e.conftest import ROOT


def test_a_short_acquisition_writes_a_valid_dataset(tmp_path) -> None:
    """With a focused excitation space, which the metadata then records."""
    out = tmp_path / "run.npz"
    proc = subprocess.run([sys.executable, str(ROOT / "tools" / "acquire"), "--sim",
                           "--duration", "6", "--rate", "10", "--seed", "4", "--out", str(out),
                           "--no-progress", "--focus-point=-6,8,0", "--min-tilt", "20",
                           "--max-bend", "88"], cwd=ROOT, capture_output=True, text=True,
                          timeout=180)
    assert proc.returncode == 0, proc.stderr[-2000:]
    ds = load(out)
    a = ds.arrays
    assert len(ds) == 60 and ds.meta["rate_hz"] == 10.0 and ds.meta["seed"] == 4
    assert ds.meta["twin_params_hash"] and ds.meta["source"] == "sim"
    space = ds.meta["excitation"]
    assert space["focus_points"] == [[-6.0, 8.0, 0.0]] and space["min_tilt_deg"] == 20.0
    assert space["max_bend_deg"] == 88.0 and space["tilt_deg"] == 35.0      # the default
    assert a["usable"].sum() >= 30                       # the start at home is on the dome's edge
    assert np.all(a["usable"] <= (a["tracker_valid"] & a["in_dome"]))
    moved = np.abs(np.diff(a["commanded_counts"], axis=0)).sum()
    assert moved > 10_000                                # the excitation really moved the axes
    ok = a["tracker_valid"]
    err = np.linalg.norm(a["tracker_position"][ok] - a["true_position"][ok], axis=1)
    assert np.all(err < 5.0)                             # the tracker sees the twin's tip
    assert not list(tmp_path.glob("*.tmp"))


@pytest.mark.parametrize("args, says", [
    (["--rate", "0"], "--rate"),
    (["--max-bend", "95"], "max_bend_deg must be in (0, 90)"),
    (["--min-tilt", "40"], "min_tilt_deg <= tilt_deg"),
    (["--focus-point", "1,2"], "need X,Y,Z"),
    (["--focus-point=0,8,0", "--task-fraction", "0"], "need task_fraction > 0"),
])
def test_acquire_refuses_bad_arguments_before_it_starts(args: list[str], says: str) -> None:
    proc = subprocess.run([sys.executable, str(ROOT / "tools" / "acquire"), "--sim", *args],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and says in proc.stderr, proc.stderr
