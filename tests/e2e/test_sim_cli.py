"""`desect-sim` as its own process: what it leaves behind."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys

from tests.e2e.conftest import ROOT


def test_a_stopped_simulator_removes_the_folder_it_made_for_its_sockets() -> None:
    sim = subprocess.Popen([sys.executable, "-m", "hal.sim"], cwd=ROOT, stdout=subprocess.PIPE,
                           stderr=subprocess.DEVNULL, text=True)
    try:
        assert sim.stdout is not None
        ready = next(json.loads(line) for line in sim.stdout if '"sim.ready"' in line)
        folder = os.path.dirname(ready["control_socket"])
        assert os.path.exists(ready["control_socket"]) and os.path.islink(ready["tracker_port"])
        sim.send_signal(signal.SIGTERM)
        assert sim.wait(20) == 0
        assert not os.path.exists(folder)
    finally:
        if sim.poll() is None:
            sim.kill()
