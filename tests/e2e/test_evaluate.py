"""tools/evaluate end to end: its own `desectd --sim`, the quick rectangle with the Jacobian,
the contract's JSON, the report beside the paper's numbers, the figures."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from tests.e2e.conftest import take_kept_log
from tools.lib.evaluation import paper

ROOT = Path(__file__).resolve().parents[2]
VECTORS = ("mae_pos_mm", "std_pos_mm", "mae_ori_deg", "std_ori_deg")


def _evaluate(*args: str, timeout: float = 300.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, str(ROOT / "tools" / "evaluate"), *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)


@pytest.mark.timeout(320)
def test_quick_rectangle_with_the_jacobian_on_the_twin(tmp_path: Path) -> None:
    out, md, figs = tmp_path / "eval.json", tmp_path / "results.md", tmp_path / "figures"
    done = _evaluate("--sim", "--quick", "--controllers", "jacobian", "--tasks", "rectangle",
                     "--runs", "1", "--json", str(out), "--report", str(md), "--figures", str(figs))
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-3000:]
    doc = json.loads(out.read_text())
    assert isinstance(doc["machine"], str) and isinstance(doc["commit"], str)
    result, = doc["results"]
    assert result["controller"] == "jacobian" and result["task"] == "rectangle"
    assert result["runs"] == 1 and result["failures"] == []
    assert doc["run_in_s"] == 5.0                            # --quick: a short tendon run-in
    assert result["run_in"]["seconds"] >= 5.0 and result["run_in"]["slider_travel_mm"] > 0.5
    lag, = result["run_drive_lag_s"]                         # the daemon measured its drives
    assert 0.0 < lag < 0.2, lag
    for metrics in (result, result["truth"]):
        for key in ("rmse_pos_mm", "rmse_ori_deg"):
            assert isinstance(metrics[key], float) and math.isfinite(metrics[key])
        for key in VECTORS:
            assert len(metrics[key]) == 3 and all(math.isfinite(v) and v >= 0 for v in metrics[key])
        assert metrics["samples"] > 100                      # ~20 Hz over ~18 s
    assert 0.0 < result["truth"]["rmse_pos_mm"] < 5.0, result   # the open-loop model error
    assert result["truth"]["rmse_ori_deg"] < 10.0, result
    text = md.read_text()
    jacobian = paper.row("rectangle", "jacobian")
    assert jacobian is not None and f"{jacobian.rmse_pos_mm:.2f}" in text
    assert doc["commit"] in text and "--quick" in text and "5 s tendon run-in" in text
    assert (figs / "rectangle.png").stat().st_size > 10_000
    assert "figures/rectangle.png" in text


def test_an_unknown_controller_is_refused_clearly(tmp_path: Path) -> None:
    done = _evaluate("--sim", "--quick", "--controllers", "jacobian,nosuch", "--tasks",
                     "rectangle", "--runs", "1", timeout=120)
    assert done.returncode == 1 and "nosuch" in done.stderr and "not loaded" in done.stderr
    assert "api server listening" in take_kept_log(done.stderr)   # a failed tool keeps it


@pytest.mark.timeout(320)
def test_quick_peg_transfer_teleoperated_with_the_gru(tmp_path: Path) -> None:
    out, md = tmp_path / "peg.json", tmp_path / "results.md"
    done = _evaluate("--sim", "--quick", "--controllers", "gru", "--tasks", "peg_transfer",
                     "--json", str(out), "--report", str(md))
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-3000:]
    result, = json.loads(out.read_text())["results"]
    assert result["task"] == "peg_transfer" and result["controller"] == "gru"
    assert result["attempts"] == 4 and result["failures"] == [], result["failures"]
    assert result["success"] >= 3, result["transfers"]
    assert 0.5 < result["mean_transfer_s"] < 25.0
    assert result["rmse_pos_mm"] <= 1.5                       # inside the tolerance when held
    text = md.read_text()
    assert "## Peg transfer" in text and "11.8" in text and "120/120" in text


def test_only_the_tables_need_no_robot(tmp_path: Path) -> None:
    out, md = tmp_path / "tables.json", tmp_path / "tables.md"
    done = _evaluate("--tasks", "", "--tables", "hysteresis,ablation", "--ablation-json",
                     str(tmp_path / "missing.json"), "--json", str(out), "--report", str(md),
                     timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "table ablation left out" in done.stderr            # said, not fatal
    doc = json.loads(out.read_text())
    assert doc["results"] == [] and set(doc["tables"]) == {"hysteresis"}
    assert "## Table I" in md.read_text() and "desectd" not in done.stdout
