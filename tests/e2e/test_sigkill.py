"""Daemon killed with SIGKILL: the drives stop by themselves (0x1016 + 0x6007 at work)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from daemon.client import ApiClient
from tests.e2e.conftest import ROOT, arm, sim_config, start_daemon


def _moving_then_killed(workdir: str, kill_guard: bool) -> tuple[dict, float, Path]:
    """A daemon jogging the translation slider on its own desect-sim, then SIGKILLed (and
    its stop guard too when ``kill_guard``: systemd ends the whole unit so); returns the
    drives once all are at rest, the seconds that took, and the daemon's config."""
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
        guard = daemon.call("status")["safety"]["estop"]["guard"]
        assert guard["alive"], guard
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
            if kill_guard:                               # frozen first: neither may see
                os.kill(guard["pid"], signal.SIGSTOP)    # the other die and stop the drives
            daemon.proc.kill()                           # SIGKILL: no clean-up of any kind
            if kill_guard:
                os.kill(guard["pid"], signal.SIGKILL)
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
            assert info["6"]["position"] < 600000        # the move did not run to its end
            return info, stopped, cfg
    finally:
        if daemon is not None and daemon.proc.poll() is None:
            daemon.proc.kill()
        sim.terminate()
        sim.wait(10)


def test_drives_stop_by_themselves_when_the_daemon_dies(workdir) -> None:
    """The daemon and its stop guard killed together: the drives' heartbeat consumer."""
    info, stopped, cfg = _moving_then_killed(workdir, kill_guard=True)
    from daemon.config import load_config
    consumer_s = load_config(cfg).bus.consumer_heartbeat_ms / 1000.0
    assert stopped < consumer_s + 1.0, stopped        # heartbeat timeout + ramp, generous
    assert info["6"]["error_code"] == 0x8130          # the drive saw the heartbeat loss


def test_the_stop_guard_stops_the_drives_when_the_daemon_alone_dies(workdir) -> None:
    """A crash of the daemon's process only: its guard sees the link end and quick-stops."""
    info, _stopped, _cfg = _moving_then_killed(workdir, kill_guard=False)
    assert all(d["controlword"] == 0x02 for d in info.values()), info   # the guard's
    exits = [json.loads(line) for line in (Path(workdir) / "desectd.log").read_text()
             .splitlines() if '"stopguard.exit"' in line]
    assert [e["reason"] for e in exits] == ["daemon gone"]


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
