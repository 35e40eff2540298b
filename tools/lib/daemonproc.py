"""Start ``desectd --sim`` for a tool (``--sim``), or use a running daemon (``--socket``)."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import tempfile
from collections.abc import Iterator

from daemon.client import ApiClient, wait_for_daemon
from tools.lib.toolenv import ROOT


@contextlib.contextmanager
def daemon_client(socket_path: str | None, sim: bool, timeout: float = 60.0
                  ) -> Iterator[ApiClient]:
    """Yield a client of a daemon: a fresh ``desectd --sim`` when ``sim``, else ``socket_path``."""
    if not sim:
        with ApiClient(socket_path) as client:
            yield client
        return
    with tempfile.TemporaryDirectory(prefix="desect-tool-", dir="/tmp") as tmp:
        sock = os.path.join(tmp, "desectd.sock")
        log = open(os.path.join(tmp, "desectd.log"), "wb")
        proc = subprocess.Popen([sys.executable, "-m", "daemon", "--sim", "--api-socket", sock],
                                cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
        try:
            client = wait_for_daemon(sock, timeout, alive=lambda: proc.poll() is None)
            with client:
                yield client
        finally:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                try:
                    proc.wait(20)
                except subprocess.TimeoutExpired:
                    proc.kill()
            log.close()
