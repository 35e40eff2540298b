"""Tests for desectctl against a real ApiServer running in a background thread."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from daemon.api import ApiServer, Connection, app_error
from daemon.ctl import main

REPO_ROOT = Path(__file__).resolve().parents[2]
TIMEOUT_S = 10.0


class ThreadedServer:
    """An ApiServer on its own event loop thread, as desectd would run it."""

    def __init__(self, path: str, **kwargs: Any) -> None:
        self.path = path
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.server = ApiServer(path, **kwargs)
        self.subscriber: Connection | None = None
        self.subscribed = threading.Event()
        self.server.register("echo", self._echo)
        self.server.register("fail", self._fail)
        self.server.register("hang", self._hang)
        self.server.register("subscribe", self._subscribe, pass_connection=True)
        self._running = False

    async def _echo(self, params: Any) -> Any:
        return params

    async def _fail(self, params: Any) -> Any:
        raise app_error(-32001, "robot busy", {"state": "moving"})

    async def _hang(self, params: Any) -> Any:
        await asyncio.Event().wait()  # until stop() cancels it

    async def _subscribe(self, params: Any, conn: Connection) -> bool:
        conn.notify("state", {"seq": 0})  # queued ahead of the response
        self.subscriber = conn
        self.subscribed.set()
        return True

    def notify(self, method: str, params: Any) -> None:
        assert self.subscriber is not None
        self.loop.call_soon_threadsafe(self.subscriber.notify, method, params)

    def start(self) -> ThreadedServer:
        self.thread.start()
        asyncio.run_coroutine_threadsafe(self.server.start(), self.loop).result(TIMEOUT_S)
        self._running = True
        return self

    def stop(self) -> None:
        if self._running:
            self._running = False
            asyncio.run_coroutine_threadsafe(self.server.stop(), self.loop).result(TIMEOUT_S)
            self.loop.call_soon_threadsafe(self.loop.stop)
            self.thread.join(TIMEOUT_S)
            self.loop.close()


@pytest.fixture
def sock_path() -> Iterator[str]:
    """A short socket path: pytest's tmp_path can exceed the 107-byte AF_UNIX limit."""
    directory = tempfile.mkdtemp(dir="/tmp", prefix="desectctl-")
    yield os.path.join(directory, "api.sock")
    shutil.rmtree(directory, ignore_errors=True)


@pytest.fixture
def server(sock_path: str) -> Iterator[ThreadedServer]:
    threaded = ThreadedServer(sock_path).start()
    yield threaded
    threaded.stop()


def ctl(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "daemon.ctl", *args],
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
        cwd=REPO_ROOT,
        env=env,
    )


@contextlib.contextmanager
def sigint_deliverable() -> Iterator[None]:
    """Children inherit an ignored SIGINT (e.g. pytest started in the background),
    and Python then never raises KeyboardInterrupt; make sure it is not ignored."""
    previous = signal.getsignal(signal.SIGINT)
    if previous is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        yield
    finally:
        if previous is signal.SIG_IGN:
            signal.signal(signal.SIGINT, previous)


def test_result_exit_0(server: ThreadedServer) -> None:
    proc = ctl("--socket", server.path, "echo", '{"a": [1, 2]}')
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == json.dumps({"a": [1, 2]}, indent=2) + "\n"
    assert proc.stderr == ""

    proc = ctl("--socket", server.path, "echo")
    assert (proc.returncode, proc.stdout) == (0, "null\n")


def test_rpc_errors_exit_1(server: ThreadedServer) -> None:
    proc = ctl("--socket", server.path, "nope")
    assert proc.returncode == 1
    assert proc.stdout == ""
    assert proc.stderr == "error -32601: method not found: nope\n"

    proc = ctl("--socket", server.path, "fail", "[]")
    assert proc.returncode == 1
    assert proc.stderr.startswith("error -32001: robot busy\n")
    assert '"moving"' in proc.stderr


@pytest.mark.parametrize("params", ["[1", "5", '"text"', "null"])
def test_bad_params_argument_exits_1_without_calling(sock_path: str, params: str) -> None:
    proc = ctl("--socket", sock_path, "echo", params)  # no server: nothing may be sent
    assert proc.returncode == 1
    assert "PARAMS_JSON" in proc.stderr


def test_usage_errors_exit_1(sock_path: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--socket", sock_path]) == 1
    assert "METHOD" in capsys.readouterr().err
    assert main(["--socket", sock_path, "--timeout", "0", "echo"]) == 1
    assert "--timeout" in capsys.readouterr().err


def test_cannot_connect_exits_2(sock_path: str) -> None:
    proc = ctl("--socket", sock_path, "echo")
    assert proc.returncode == 2
    assert "cannot connect" in proc.stderr

    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(sock_path)  # a socket file nobody listens on: connection refused
    stale.close()
    proc = ctl("--socket", sock_path, "echo")
    assert proc.returncode == 2
    assert "cannot connect" in proc.stderr


def test_default_socket_from_xdg_runtime_dir(sock_path: str) -> None:
    runtime_dir = os.path.dirname(sock_path)
    threaded = ThreadedServer(os.path.join(runtime_dir, "desectd.sock")).start()
    try:
        proc = ctl("echo", "[3]", env={**os.environ, "XDG_RUNTIME_DIR": runtime_dir})
    finally:
        threaded.stop()
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout) == [3]


def test_timeout_exits_1(server: ThreadedServer) -> None:
    proc = ctl("--socket", server.path, "--timeout", "0.2", "hang")
    assert proc.returncode == 1
    assert "no response within 0.2 s" in proc.stderr


def test_request_too_large_exits_1(sock_path: str, capsys: pytest.CaptureFixture[str]) -> None:
    threaded = ThreadedServer(sock_path, max_request_bytes=100).start()
    try:
        assert main(["--socket", sock_path, "echo", json.dumps(["x" * 200])]) == 1
    finally:
        threaded.stop()
    assert capsys.readouterr().err.startswith("error -32600: request too large")


@pytest.mark.timeout(30)
def test_follow_prints_notifications_until_ctrl_c(server: ThreadedServer) -> None:
    with sigint_deliverable():
        proc = subprocess.Popen(
            [sys.executable, "-m", "daemon.ctl", "--socket", server.path, "--follow", "subscribe"],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            cwd=REPO_ROOT,
        )
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline() == "true\n"
        # the notification that raced ahead of the result is printed after it
        assert json.loads(proc.stdout.readline()) == {"jsonrpc": "2.0", "method": "state", "params": {"seq": 0}}
        assert server.subscribed.wait(TIMEOUT_S)
        server.notify("state", {"seq": 1})
        assert json.loads(proc.stdout.readline()) == {"jsonrpc": "2.0", "method": "state", "params": {"seq": 1}}
        proc.send_signal(signal.SIGINT)
        assert proc.wait(TIMEOUT_S) == 0
    finally:
        proc.kill()
        proc.communicate()


@pytest.mark.timeout(30)
def test_follow_exits_1_when_daemon_goes_away(server: ThreadedServer) -> None:
    proc = subprocess.Popen(
        [sys.executable, "-m", "daemon.ctl", "--socket", server.path, "--follow", "subscribe"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=REPO_ROOT,
    )
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline() == "true\n"
        server.stop()
        out, err = proc.communicate(timeout=TIMEOUT_S)
        assert proc.returncode == 1
        assert "connection closed by daemon" in err
    finally:
        proc.kill()
        proc.communicate()
