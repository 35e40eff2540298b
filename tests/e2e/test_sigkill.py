"""Daemon killed with SIGKILL: the drives stop by themselves (0x1016 + 0x6007 at work)."""

from __future__ import annotations

import json
import subprocess
import sys
import time

from daemon.client import ApiClient
from tests.e2e.conftest import ROOT, arm, sim_config, start_daemon


def test_drives_stop_by_themselves_when_the_daemon_dies(workdir) -> None:
    sim = subprocess.Popen([sys.executable, "-m", "hal.sim", "--control-socket",
                            f"{workdir}/sim.sock"], cwd=ROOT, stdout=subprocess.PIPE,
                           stderr=subprocess.DEVNULL, text=True)
    daemon = None
    try:
        ready = None
        for line in sim.stdout:                          # structured logs, then the ready line
            if '"sim.ready"' in line:
                ready = json.loads(line)
                break
        assert ready is not None, "desect-sim never became ready"
        port = ready["can_endpoint"]["port"]
        cfg = sim_config(workdir, **{r"(?m)^port = 0 .*$": f"port = {port}",
                                     r'(?m)^port = "".*$': f'port = "{ready["tracker_port"]}"'})
        daemon = start_daemon(["--config", str(cfg)], workdir)
        arm(daemon)
        daemon.call("reset")
        daemon.call("enable")
        daemon.call("jog", {"axis": "translation", "counts": 600000})
        with ApiClient(ready["control_socket"]) as simctl:
            moving = False
            for _ in range(5000):                        # until the slider is under way
                drive = simctl.call("sim.info")["drives"]["6"]
                if drive["velocity"] > 1000:
                    moving = True
                    break
            assert moving, drive
            daemon.proc.kill()                           # SIGKILL: no clean-up of any kind
            killed_at = time.monotonic()
            daemon.proc.wait(10)
            stopped = None
            while time.monotonic() - killed_at < 5.0:
                info = simctl.call("sim.info")["drives"]
                if all(d["state"] in ("SWITCH ON DISABLED", "QUICK STOP ACTIVE")
                       and d["velocity"] == 0 for d in info.values()):
                    stopped = time.monotonic() - killed_at
                    break
            assert stopped is not None, info
            final = info["6"]["position"]
            assert final < 600000                         # the move did not run to its end
            from daemon.config import load_config
            consumer_s = load_config(cfg).bus.consumer_heartbeat_ms / 1000.0
            assert stopped < consumer_s + 1.0, stopped    # heartbeat timeout + ramp, generous
            assert info["6"]["error_code"] == 0x8130      # the drive saw the heartbeat loss
    finally:
        if daemon is not None and daemon.proc.poll() is None:
            daemon.proc.kill()
        sim.terminate()
        sim.wait(10)


def test_daemon_exits_with_an_error_when_the_bus_goes_away(workdir) -> None:
    """The simulator (and its hub) dies: the daemon latches a bus error and exits 1."""
    # Its socket and tracker link in workdir: killed, it leaves nothing in /tmp.
    sim = subprocess.Popen([sys.executable, "-m", "hal.sim", "--control-socket",
                            f"{workdir}/sim.sock"], cwd=ROOT, stdout=subprocess.PIPE,
                           stderr=subprocess.DEVNULL, text=True)
    daemon = None
    try:
        ready = next(json.loads(line) for line in sim.stdout if '"sim.ready"' in line)
        cfg = sim_config(workdir, **{r"(?m)^port = 0 .*$":
                                     f"port = {ready['can_endpoint']['port']}",
                                     r'(?m)^port = "".*$': f'port = "{ready["tracker_port"]}"'})
        daemon = start_daemon(["--config", str(cfg)], workdir)
        sim.kill()
        sim.wait(10)
        assert daemon.proc.wait(30) == 1
        assert "desectd.bus_lost" in daemon.log.read_text()
    finally:
        if daemon is not None and daemon.proc.poll() is None:
            daemon.proc.kill()
        if sim.poll() is None:
            sim.kill()
