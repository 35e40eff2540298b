"""tools/bench isolation: the cycle brought up alone against a fresh simulator, measured in
equal windows with no load, a CPU-bound thread beside it and the same load in a process of
its own; every window accounts for all its periods and each load really burned CPU."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from tools.lib.toolenv import ROOT

SECONDS = 1.0
CYCLE_HZ = 250


def test_each_window_counts_its_periods_under_the_load_it_names(tmp_path: Path) -> None:
    out = tmp_path / "iso.json"
    done = subprocess.run([sys.executable, str(ROOT / "tools" / "bench"), "isolation",
                           "--seconds", str(SECONDS), "--rounds", "1", "--json", str(out)],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    r = json.loads(out.read_text())
    assert r["isolation_rounds"] == 1 and r["commit"] and "cores" in r["machine"]
    periods = SECONDS * CYCLE_HZ
    for load in ("none", "thread", "process"):
        seen = r[f"isolation_{load}_cycles"] + r[f"isolation_{load}_missed_deadlines"]
        assert 0.95 * periods <= seen <= 1.05 * periods + 2, (load, r)   # none lost or extra
        assert r[f"isolation_{load}_overruns"] <= r[f"isolation_{load}_missed_deadlines"]
        assert r[f"isolation_{load}_windows_with_misses"] == \
            int(r[f"isolation_{load}_missed_deadlines"] > 0)
    assert r["isolation_none_load_cpu_s"] == 0
    assert r["isolation_thread_load_cpu_s"] > 0.2 * SECONDS     # it shares the lock with the cycle
    assert r["isolation_process_load_cpu_s"] > 0.5 * SECONDS


def test_a_window_of_no_length_is_a_usage_error() -> None:
    done = subprocess.run([sys.executable, str(ROOT / "tools" / "bench"), "isolation",
                           "--seconds", "0"], cwd=ROOT, capture_output=True, text=True,
                          timeout=60)
    assert done.returncode != 0 and "--seconds must be > 0" in done.stderr
