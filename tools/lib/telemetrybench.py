"""``tools/bench telemetry``: what recording every cycle costs, and whether it loses any.

Two parts, both printed and written as flat JSON (docs/bench.md):

* in process: :meth:`daemon.telemetry.Recorder.record` (what the cycle pays) timed per call
  with the daemon's own row shapes, while the recorder thread writes them;
* end to end: a ``desectd --sim`` that records and serves the live view while the robot tracks
  a circle; the recorder thread's and the writer process's CPU time over the window as
  shares of one core (``status.telemetry.recorder_cpu_s``, ``writer_cpu_s``), then, after the daemon stopped, the file read back:
  cycles that ran but are missing (gaps of ``seq``) and deadlines the loop skipped.
"""

from __future__ import annotations

import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from daemon.telemetry import Recorder
from tools.lib.daemonproc import daemon_client, ready_robot
from tools.lib.recording import load_cycles
from tools.lib.swapbench import client_track

AXES = 7


def record_call_cost(calls: int = 20_000) -> dict[str, float]:
    """The cycle's side: µs per ``record`` call (p50, p99) with a realistic row."""
    def expand(extras: Any, t: float) -> dict[str, Any]:
        pose = {"position": [1.0, 8.0, 0.5], "quaternion": [1.0, 0.0, 0.0, 0.0]}
        return {"controller": "gru", "motion": "track", "commanded": pose, "measured": pose,
                "tracker_frame": 1, "tracker_age": 0.01}

    with tempfile.TemporaryDirectory(prefix="desect-bench-") as tmp:
        rec = Recorder(Path(tmp) / "bench.mcap", {}, expand, lambda: ("gru", None, None))
        sw, pos = [0x1237] * AXES, list(range(AXES))
        times = np.empty(calls)
        for k in range(calls):
            t0 = time.perf_counter()
            rec.record(k, "ENABLED", sw, [15] * AXES, pos, pos)
            times[k] = time.perf_counter() - t0
            if k % 250 == 249:                       # 250 Hz: let the recorder keep up
                threading.Event().wait(0.0005)
        rec.close()
        cpu = rec.cpu_s
    return {"record_call_us_p50": round(float(np.percentile(times, 50)) * 1e6, 2),
            "record_call_us_p99": round(float(np.percentile(times, 99)) * 1e6, 2),
            "recorder_cpu_us_per_cycle": round(cpu / calls * 1e6, 2)}


def run_telemetry_bench(key: bytes | None, seconds: float) -> dict[str, Any]:
    with daemon_client(None, True) as client:
        ready_robot(client, key)
        client.call("move_to", {"pose": {"position": [0.0, 10.0, 0.0],
                                         "quaternion": [1.0, 0.0, 0.0, 0.0]},
                                "duration_s": 3.0}, timeout=30.0)   # circles around (0, 10, 0)
        before = client.call("status")
        path = before["telemetry"]["recording"]
        if path is None:
            raise SystemExit("the daemon does not record (telemetry.record = false)")
        mover = threading.Thread(target=_track_for, args=(client.path, seconds), daemon=True)
        t0 = time.monotonic()
        mover.start()
        mover.join(seconds + 30.0)
        after = client.call("status")
        wall = time.monotonic() - t0
        live_url = after["telemetry"]["live_url"]
    cpu = after["telemetry"]["recorder_cpu_s"] - before["telemetry"]["recorder_cpu_s"]
    writer_cpu = after["telemetry"]["writer_cpu_s"] - before["telemetry"]["writer_cpu_s"]
    cycles = load_cycles(path)
    return {"seconds": round(wall, 2), "live": live_url is not None,
            "recorder_cpu_percent_of_core": round(100.0 * cpu / wall, 2),
            "writer_cpu_percent_of_core": round(100.0 * writer_cpu / wall, 2),
            "cycles_recorded": len(cycles),
            "lost_cycles": sum(g.missing for g in cycles.lost()),
            "skipped_deadlines": sum(g.missing for g in cycles.skipped()),
            "dropped_reported": after["telemetry"]["dropped"],
            "recording_truncated": cycles.recording.truncated}


def _track_for(path: str, seconds: float) -> None:
    """Circles until ``seconds`` have passed (each ``track`` call is one period)."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        client_track(path, 8.0)
