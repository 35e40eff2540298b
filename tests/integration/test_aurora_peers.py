"""The simulated Aurora with widely used open-source NDI host libraries as clients."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def aurora_link(tmp_path: Path) -> Iterator[str]:
    link = str(tmp_path / "aurora")
    proc = subprocess.Popen([sys.executable, "-m", "hal.sim.aurora", "--link", link],
                            cwd=ROOT, stdout=subprocess.PIPE, text=True)
    try:
        for line in proc.stdout:
            if "aurora_sim.ready" in line:
                assert json.loads(line)["link"] == link
                break
        yield link
    finally:
        proc.terminate()
        assert proc.wait(10) == 0


def test_ndicapi_connects_enables_and_tracks(aurora_link: str) -> None:
    import ndicapy
    assert ndicapy.ndiProbe(aurora_link) == ndicapy.NDI_OKAY
    dev = ndicapy.ndiOpen(aurora_link)
    assert dev is not None
    try:
        assert ndicapy.ndiCommand(dev, "INIT:").startswith("OKAY")
        assert ndicapy.ndiCommand(dev, "PHSR:02") is not None
        handles = [ndicapy.ndiGetPHSRHandle(dev, i)
                   for i in range(ndicapy.ndiGetPHSRNumberOfHandles(dev))]
        assert handles
        for h in handles:
            assert ndicapy.ndiCommand(dev, "PINIT:%02X" % h).startswith("OKAY")
            assert ndicapy.ndiCommand(dev, "PENA:%02XD" % h).startswith("OKAY")
        assert ndicapy.ndiCommand(dev, "TSTART:").startswith("OKAY")
        frames = []
        for _ in range(5):
            ndicapy.ndiCommand(dev, "TX:0801")
            h = bytes([handles[0]])
            frames.append(ndicapy.ndiGetTXFrame(dev, h))
            transform = ndicapy.ndiGetTXTransform(dev, h)
        assert all(isinstance(f, int) for f in frames) and frames == sorted(frames)
        q = transform[:4]
        assert math.isclose(sum(c * c for c in q), 1.0, rel_tol=1e-3)
        assert ndicapy.ndiCommand(dev, "TSTOP:").startswith("OKAY")
        assert ndicapy.ndiGetError(dev) == ndicapy.NDI_OKAY
    finally:
        ndicapy.ndiClose(dev)


def test_scikit_surgerynditracker_tracks(aurora_link: str) -> None:
    from sksurgerynditracker.nditracker import NDITracker
    tracker = NDITracker({"tracker type": "aurora", "serial port": aurora_link,
                          "use quaternions": True})
    try:
        tracker.start_tracking()
        port, _t, frames, tracking, quality = tracker.get_frame()
        assert len(port) >= 1 and len(tracking) == len(port)
        pose = tracking[0].ravel()
        assert len(pose) == 7 and not any(math.isnan(v) for v in pose)
        assert math.isclose(sum(c * c for c in pose[:4]), 1.0, rel_tol=1e-3)
        tracker.stop_tracking()
    finally:
        tracker.close()
