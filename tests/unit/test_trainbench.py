"""tools/bench train: the training loop's epochs timed on a recorded dataset, one number per
epoch, through the command line; a bad request is a usage error that writes nothing."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from tools.lib.toolenv import ROOT

BENCH = [sys.executable, str(ROOT / "tools" / "bench"), "train"]


def test_every_epoch_is_timed_on_the_datasets_training_split(tmp_path: Path) -> None:
    out = tmp_path / "train.json"
    done = subprocess.run([*BENCH, "--max-samples", "1200", "--hidden", "16", "--layers", "1",
                           "--epochs", "3", "--json", str(out)],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    r = json.loads(out.read_text())
    assert r["train_epochs"] == 3 and r["train_threads"] == 1
    assert r["train_batches_per_epoch"] == math.ceil(r["train_windows"] / 64)
    assert 0 < r["train_windows"] < 0.7 * 1200 and r["train_val_windows"] > 0
    lo, mid, hi = (r[f"train_gru_1x16_epoch_s_{k}"] for k in ("min", "p50", "max"))
    assert 0 < lo <= mid <= hi, r
    assert "train_dataset" not in r                  # the JSON is numeric (docs/bench.md)


@pytest.mark.parametrize("args, message", [
    (["--data", "nosuch.npz"], "nosuch.npz"),
    (["--epochs", "0"], "--epochs"),
    (["--threads", "0"], "--threads"),
    (["--max-samples", "0"], "--max-samples"),
    (["--hidden", "many"], "--hidden"),
    (["--kind", "rnn"], "--kind"),
])
def test_a_bad_request_is_a_usage_error_that_writes_nothing(args: list[str], message: str,
                                                            tmp_path: Path) -> None:
    out = tmp_path / "train.json"
    done = subprocess.run([*BENCH, *args, "--json", str(out)], capture_output=True, text=True,
                          timeout=120, cwd=tmp_path)
    assert done.returncode == 2 and message in done.stderr, done.stderr[-2000:]
    assert not out.exists()
