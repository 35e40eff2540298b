"""A tool's private ``desectd --sim`` (tools/lib/daemonproc.py) dies with the tool, and its
log outlives it when the tool asks (it recovered from a fault)."""

from __future__ import annotations

import os
import select
import shutil
import signal
import subprocess
import sys

from tests.e2e.conftest import ROOT, take_kept_log

TOOL = """
import sys
from tools.lib.daemonproc import daemon_client
with daemon_client(None, True) as client:
    print(client.call("status")["pid"], flush=True)
    sys.stdin.read()                       # until the test kills this process
"""


def test_a_killed_tool_takes_its_simulated_daemon_with_it() -> None:
    tool = subprocess.Popen([sys.executable, "-c", TOOL], cwd=ROOT, stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)
    try:
        pid = int(tool.stdout.readline())                 # the daemon is up, answering
        daemon = os.pidfd_open(pid)
        # The tool's temporary folder (the daemon's log is its stdout): SIGKILL leaves it.
        folder = os.path.dirname(os.readlink(f"/proc/{pid}/fd/1"))
        assert os.path.basename(folder).startswith("desect-tool-"), folder
    except BaseException:
        tool.kill()
        raise
    try:
        assert select.select([daemon], [], [], 0)[0] == []
        tool.kill()                                       # SIGKILL: the tool cleans up nothing
        tool.wait(10)
        # Its orderly stop (disable, close the simulator) ends it; the pidfd turns readable.
        exited = select.select([daemon], [], [], 30.0)[0]
        if not exited:
            signal.pidfd_send_signal(daemon, signal.SIGKILL)
        assert exited, "the tool's daemon outlived the tool"
    finally:
        os.close(daemon)
        shutil.rmtree(folder, ignore_errors=True)


def test_the_daemon_log_is_kept_when_the_tool_asks() -> None:
    tool = ("from tools.lib.daemonproc import daemon_client\n"
            "with daemon_client(None, True, keep_log_if=lambda: True) as client:\n"
            "    print(client.call('status')['pid'], flush=True)\n")
    done = subprocess.run([sys.executable, "-c", tool], cwd=ROOT, capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "api server listening" in take_kept_log(done.stderr)   # the daemon's own lines
