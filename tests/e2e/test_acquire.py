"""tools/acquire end to end against its own `desectd --sim`: a short run, a valid dataset."""

from __future__ import annotations

import subprocess
import sys

import numpy as np

from controllers.dataset import load
from tests.e2e.conftest import ROOT


def test_a_short_acquisition_writes_a_valid_dataset(tmp_path) -> None:
    out = tmp_path / "run.npz"
    proc = subprocess.run([sys.executable, str(ROOT / "tools" / "acquire"), "--sim",
                           "--duration", "6", "--rate", "10", "--seed", "4", "--out", str(out),
                           "--no-progress"], cwd=ROOT, capture_output=True, text=True,
                          timeout=180)
    assert proc.returncode == 0, proc.stderr[-2000:]
    ds = load(out)
    a = ds.arrays
    assert len(ds) == 60 and ds.meta["rate_hz"] == 10.0 and ds.meta["seed"] == 4
    assert ds.meta["twin_params_hash"] and ds.meta["source"] == "sim"
    assert a["usable"].sum() >= 30                       # the start at home is on the dome's edge
    assert np.all(a["usable"] <= (a["tracker_valid"] & a["in_dome"]))
    moved = np.abs(np.diff(a["commanded_counts"], axis=0)).sum()
    assert moved > 10_000                                # the excitation really moved the axes
    ok = a["tracker_valid"]
    err = np.linalg.norm(a["tracker_position"][ok] - a["true_position"][ok], axis=1)
    assert np.all(err < 5.0)                             # the tracker sees the twin's tip
    assert not list(tmp_path.glob("*.tmp"))


def test_acquire_refuses_bad_arguments(tmp_path) -> None:
    proc = subprocess.run([sys.executable, str(ROOT / "tools" / "acquire"), "--rate", "0"],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "--rate" in proc.stderr
