"""Tracker stream: the simulated Aurora in its own process, read by the daemon's driver
(``run_tracker_bench``), or the tracker of a whole ``desectd`` (``run_daemon_tracker_bench``).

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
from typing import Any

import numpy as np

from daemon.client import ApiClient
from hal.aurora import AuroraDriver
from hal.ndi import FRAME_STEP
from tools.lib.toolenv import ROOT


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


def run_daemon_tracker_bench(client: ApiClient, seconds: float) -> dict[str, float]:
    """The tracker as the daemon receives it, read from ``status.tracker`` (its driver's
    counts and frame numbers) at the start and after ``seconds``, the 250 Hz cycle running."""
    first = _tracker_status(client, need_frame=True)
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:                 # status read once a second, as a UI does
        time.sleep(min(1.0, max(0.0, t_end - time.monotonic())))
        _tracker_status(client)
    last = _tracker_status(client, need_frame=True)
    counts = {k: last["counts"].get(k, 0) - first["counts"].get(k, 0)
              for k in set(first["counts"]) | set(last["counts"])}
    produced = ((last["frame_number"] - first["frame_number"]) % 2 ** 32) // FRAME_STEP
    invalid = sum(v for k, v in counts.items()
                  if k not in ("valid", "connections", "repolls", "missed_frames"))
    return {"daemon_tracker_seconds": seconds,
            "daemon_tracker_frames_received": counts.get("valid", 0),
            "daemon_tracker_frames_expected": produced,
            "daemon_tracker_frames_lost": counts.get("missed_frames", 0),
            "daemon_tracker_invalid_samples": invalid,
            "daemon_tracker_reconnects": counts.get("connections", 0),
            "daemon_tracker_realtime": int(last["realtime"])}


def _tracker_status(client: ApiClient, need_frame: bool = False,
                    timeout: float = 10.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    while True:
        tracker = client.call("status")["tracker"]
        if tracker is None:
            raise SystemExit("the daemon has no tracker (tracker.enabled = false)")
        if not need_frame or tracker["frame_number"] is not None:
            return tracker
        if time.monotonic() > deadline:
            raise SystemExit("the daemon's tracker reports no frame")
        time.sleep(0.1)
