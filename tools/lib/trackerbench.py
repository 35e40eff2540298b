"""Tracker stream: the simulated Aurora in its own process, read by the daemon's driver.

Frame numbers step by 8 per frame at the device rate (NDI), so a gap larger than one step
is a lost frame; the driver reports each new frame once.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from hal.aurora import AuroraDriver
from tools.lib.toolenv import ROOT

FRAME_STEP = 8


def run_tracker_bench(seconds: float, rate_hz: float = 40.0) -> dict[str, float]:
    with tempfile.TemporaryDirectory(prefix="desect-trk-", dir="/tmp") as tmp:
        link = str(Path(tmp) / "aurora")
        sim = subprocess.Popen([sys.executable, "-m", "hal.sim.aurora", "--link", link,
                                "--rate", str(rate_hz)], cwd=ROOT, stdout=subprocess.PIPE,
                               text=True)
        try:
            for line in sim.stdout:
                if "aurora_sim.ready" in line and json.loads(line)["link"] == link:
                    break
            driver = AuroraDriver(link, rate_hz=rate_hz).start()
            q = driver.subscribe(maxsize=100_000)
            frames, times, invalid = [], [], 0
            t_end = None
            while True:
                sample = q.get(timeout=10.0)
                if sample is None:
                    break
                if sample.valid and sample.frame_number is not None:
                    if t_end is None:
                        t_end = time.monotonic() + seconds      # count from the first frame
                    frames.append(sample.frame_number)
                    times.append(sample.time_monotonic)
                else:
                    invalid += t_end is not None
                if t_end is not None and time.monotonic() > t_end:
                    break
            driver.close()
        finally:
            sim.terminate()
            sim.wait(10)
    f = np.array(frames)
    steps = np.diff(f) // FRAME_STEP
    gaps = np.diff(np.array(times)) * 1e3
    expected = int((f[-1] - f[0]) // FRAME_STEP) + 1
    return {"tracker_seconds": seconds, "tracker_rate_hz": rate_hz,
            "tracker_frames_received": int(f.size), "tracker_frames_expected": expected,
            "tracker_frames_lost": int((steps - 1).clip(min=0).sum()),
            "tracker_invalid_samples": invalid,
            "tracker_interval_p50_ms": float(np.percentile(gaps, 50)),
            "tracker_interval_p99_ms": float(np.percentile(gaps, 99)),
            "tracker_interval_max_ms": float(gaps.max())}
