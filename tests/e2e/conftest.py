"""End to end: `desectd --sim` (and `desect-sim`) as subprocesses, driven through the API."""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from daemon.client import ApiClient, status_until, wait_for_daemon
from safety.pendant import PendantClient, load_key

ROOT = Path(__file__).resolve().parents[2]
KEY_FILE = ROOT / "config" / "estop-sim.key"


@dataclass
class DaemonProc:
    proc: subprocess.Popen[bytes]
    socket: str
    log: Path
    client: ApiClient

    def call(self, method: str, params=None, timeout: float = 30.0):
        return self.client.call(method, params, timeout=timeout)

    def stop(self) -> int:
        self.client.close()
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        return self.proc.wait(20)


def start_daemon(args: list[str], workdir: str) -> DaemonProc:
    sock = os.path.join(workdir, "desectd.sock")
    log = Path(workdir) / "desectd.log"
    with open(log, "wb") as out:
        proc = subprocess.Popen([sys.executable, "-m", "daemon", *args, "--api-socket", sock],
                                cwd=ROOT, stdout=out, stderr=subprocess.STDOUT)
    try:
        client = wait_for_daemon(sock, 60.0, alive=lambda: proc.poll() is None)
    except Exception:
        proc.kill()
        raise AssertionError(f"desectd did not come up:\n{log.read_text()[-3000:]}") from None
    return DaemonProc(proc, sock, log, client)


@pytest.fixture
def workdir() -> Iterator[str]:
    with tempfile.TemporaryDirectory(dir="/tmp", prefix="desect-e2e-") as d:
        yield d


def sim_config(workdir: str, **replace: str) -> Path:
    """config/sim.toml with a free e-stop port and a private counter file, for parallel runs."""
    text = (ROOT / "config" / "sim.toml").read_text()
    text = re.sub(r"(?m)^port = 7701$", "port = 0", text)
    text = re.sub(r'(?m)^key_file = "estop-sim.key"',
                  f'counter_file = "{workdir}/estop-counter"\nkey_file = "{KEY_FILE}"', text)
    text = re.sub(r"(?m)^blackbox_seconds = (.*)$",
                  f'blackbox_seconds = \\1\nblackbox_dir = "{workdir}/blackbox"', text)
    text = re.sub(r"(?m)^record = true$", f'record = true\ndir = "{workdir}/recordings"', text)
    text = text.replace('registration = "registration-sim.toml"',
                        f'registration = "{ROOT}/config/registration-sim.toml"')
    text = text.replace('models_dir = "../models_onnx"', f'models_dir = "{ROOT}/models_onnx"')
    for pattern, value in replace.items():
        text = re.sub(pattern, value, text)
    path = Path(workdir) / "sim.toml"
    path.write_text(text)
    return path


def arm(daemon: DaemonProc) -> None:
    """Release the pendant (a valid ARM!), as an operator does before `reset`."""
    port = daemon.call("status")["safety"]["estop"]["port"]
    pendant = PendantClient("127.0.0.1", port, load_key(KEY_FILE))
    before = daemon.call("status")["safety"]["estop"]["arms"]
    pendant.arm()
    pendant.close()
    if status_until(daemon, lambda s: s["safety"]["estop"]["arms"] > before
                    )["safety"]["estop"]["arms"] == before:
        raise AssertionError("the daemon never saw the ARM!")


@pytest.fixture
def daemon_sim(workdir: str) -> Iterator[DaemonProc]:
    d = start_daemon(["--sim", "--config", str(sim_config(workdir))], workdir)
    try:
        yield d
    finally:
        rc = d.stop()
        assert rc == 0, d.log.read_text()[-3000:]


@pytest.fixture
def enabled(daemon_sim: DaemonProc) -> DaemonProc:
    """A `desectd --sim` released, reset and enabled, as an operator leaves it."""
    arm(daemon_sim)
    daemon_sim.call("reset")
    daemon_sim.call("enable")
    return daemon_sim


def log_events(log: Path) -> list[dict]:
    events = []
    for line in log.read_text().splitlines():
        try:
            events.append(json.loads(line))
        except ValueError:
            continue
    return events


def take_kept_log(stderr: str) -> str:
    """The text of the daemon log a tool kept (its path is on the tool's stderr), removed
    from /tmp: a test that makes a tool keep one must not leave it behind."""
    kept = re.search(r"the tool's daemon log: (\S+)", stderr)
    assert kept, stderr[-2000:]
    try:
        with open(kept.group(1)) as f:
            return f.read()
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.remove(kept.group(1))
