"""The black box ring: order after wrapping, and what a killed process leaves behind."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

from safety.blackbox import BlackBox

AXES = ["a", "b"]


def _fill(box: BlackBox, cycles: range) -> None:
    for k in cycles:
        box.record(k, "ENABLED", [0x27, 0x27], [0x0F, 0x0F], [k, -k], [k + 1, -k - 1])


def test_ring_keeps_the_last_rows_oldest_first(tmp_path: Path) -> None:
    box = BlackBox(tmp_path, AXES, rows=100)
    _fill(box, range(250))
    rows = box.rows()
    assert list(rows["cycle"]) == list(range(150, 250))
    assert (rows["position"][:, 1] == -rows["cycle"]).all()
    path = box.dump("test")
    saved = np.load(path)
    assert (saved["rows"] == rows).all() and "test" in str(saved["meta"][0])
    box.close()


def test_rows_survive_a_killed_process(tmp_path: Path) -> None:
    code = (f"import os, sys; sys.path.insert(0, {str(Path(__file__).parents[2])!r});"
            "from pathlib import Path; from safety.blackbox import BlackBox;"
            f"b = BlackBox(Path({str(tmp_path)!r}), ['a', 'b'], rows=50);"
            "[b.record(k, 'FAULT', [8, 8], [0, 0], [k, k], [k, k]) for k in range(70)];"
            "os.kill(os.getpid(), 9)")
    proc = subprocess.run([sys.executable, "-c", code])
    assert proc.returncode == -9                    # no flush, no clean-up
    box = BlackBox(tmp_path, AXES, rows=50)         # the next process saves them first
    assert box.recovered is not None and box.recovered.name.endswith("-unclean.npz")
    saved = np.load(box.recovered)
    assert list(saved["rows"]["cycle"]) == list(range(20, 70))
    assert (saved["rows"]["state"] == BlackBox.STATES.index("FAULT")).all()
    assert "did not stop cleanly" in str(saved["meta"][0])
    assert len(box.rows()) == 0                     # and starts its own ring empty


def test_a_new_run_dumps_only_its_own_cycles(tmp_path: Path) -> None:
    """The earlier run's higher cycle numbers sorted after this run's, as if the newest."""
    first = BlackBox(tmp_path, AXES, rows=100)
    _fill(first, range(1000, 1100))
    first.close()
    second = BlackBox(tmp_path, AXES, rows=100)
    assert second.recovered is None                 # a clean stop leaves nothing to save
    _fill(second, range(30))
    saved = np.load(second.dump("fault"))
    assert list(saved["rows"]["cycle"]) == list(range(30))


def test_skipped_cycle_numbers_leave_no_lap_old_rows(tmp_path: Path) -> None:
    box = BlackBox(tmp_path, AXES, rows=10)
    _fill(box, range(0, 10))
    _fill(box, range(10, 30, 2))                    # late cycles: every other number missed
    assert list(box.rows()["cycle"]) == list(range(20, 30, 2))


def test_a_ring_of_another_shape_starts_over(tmp_path: Path) -> None:
    _fill(BlackBox(tmp_path, AXES, rows=10), range(5))
    assert len(BlackBox(tmp_path, AXES + ["c"], rows=10).rows()) == 0
