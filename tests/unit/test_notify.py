"""sd_notify client against a real AF_UNIX datagram socket standing in for systemd."""

from __future__ import annotations

import os
import socket
import tempfile
import threading
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from daemon.notify import SystemdNotifier

RECV_TIMEOUT_S = 5.0


class FakeSystemd:
    """The receiving end of NOTIFY_SOCKET."""

    def __init__(self, sock: socket.socket, notify_socket: str) -> None:
        self.sock = sock
        self.notify_socket = notify_socket

    def recv(self) -> bytes:
        self.sock.settimeout(RECV_TIMEOUT_S)
        return self.sock.recv(4096)

    def assert_nothing_queued(self) -> None:
        # A local datagram is queued before sendto() returns, so no waiting is needed.
        self.sock.setblocking(False)
        with pytest.raises(BlockingIOError):
            self.sock.recv(4096)


@pytest.fixture
def path_systemd() -> Iterator[FakeSystemd]:
    # A short directory of our own: AF_UNIX paths are limited to 107 bytes.
    with tempfile.TemporaryDirectory(prefix="sdn") as directory:
        path = str(Path(directory) / "notify")
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        sock.bind(path)
        fake = FakeSystemd(sock, path)
        try:
            yield fake
        finally:
            fake.sock.close()


@pytest.fixture
def abstract_systemd() -> Iterator[FakeSystemd]:
    name = f"desectbot-test-{uuid.uuid4().hex}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(b"\0" + name.encode())
    fake = FakeSystemd(sock, "@" + name)
    try:
        yield fake
    finally:
        fake.sock.close()


@pytest.fixture(params=["path", "abstract"])
def systemd(request: pytest.FixtureRequest) -> FakeSystemd:
    fake: FakeSystemd = request.getfixturevalue(f"{request.param}_systemd")
    return fake


@pytest.fixture
def notifier(systemd: FakeSystemd) -> Iterator[SystemdNotifier]:
    n = SystemdNotifier({"NOTIFY_SOCKET": systemd.notify_socket})
    yield n
    n.close()


def test_messages_are_the_exact_datagrams(systemd: FakeSystemd, notifier: SystemdNotifier) -> None:
    assert notifier.enabled
    assert notifier.ready("7 drives operational")
    assert systemd.recv() == b"READY=1\nSTATUS=7 drives operational"
    assert notifier.status("homing drive 3")
    assert systemd.recv() == b"STATUS=homing drive 3"
    assert notifier.stopping()
    assert systemd.recv() == b"STOPPING=1"
    assert notifier.extend_timeout(2.5)
    assert systemd.recv() == b"EXTEND_TIMEOUT_USEC=2500000"


def test_status_stays_on_one_line(systemd: FakeSystemd, notifier: SystemdNotifier) -> None:
    assert notifier.status("fault\nREADY=1")
    assert systemd.recv() == b"STATUS=fault READY=1"


def test_extend_timeout_rejects_non_positive(notifier: SystemdNotifier) -> None:
    with pytest.raises(ValueError, match="positive"):
        notifier.extend_timeout(0)


def test_reads_os_environ_by_default(monkeypatch: pytest.MonkeyPatch, systemd: FakeSystemd) -> None:
    monkeypatch.setenv("NOTIFY_SOCKET", systemd.notify_socket)
    monkeypatch.setenv("WATCHDOG_USEC", "2000000")
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    n = SystemdNotifier()
    try:
        assert n.watchdog_interval_s == 2.0
        assert n.watchdog()
        assert systemd.recv() == b"WATCHDOG=1"
    finally:
        n.close()


@pytest.mark.parametrize(
    ("extra", "interval"),
    [
        ({"WATCHDOG_USEC": "500000"}, 0.5),
        ({"WATCHDOG_USEC": "500000", "WATCHDOG_PID": "<self>"}, 0.5),
        ({"WATCHDOG_USEC": "500000", "WATCHDOG_PID": "<other>"}, None),
        ({"WATCHDOG_USEC": "500000", "WATCHDOG_PID": "x"}, None),
        ({"WATCHDOG_USEC": "0"}, None),
        ({"WATCHDOG_USEC": "soon"}, None),
        ({}, None),
    ],
)
def test_watchdog_interval(
    systemd: FakeSystemd, extra: dict[str, str], interval: float | None
) -> None:
    pids = {"<self>": str(os.getpid()), "<other>": str(os.getpid() + 1)}
    env = {"NOTIFY_SOCKET": systemd.notify_socket}
    env.update({key: pids.get(value, value) for key, value in extra.items()})
    n = SystemdNotifier(env)
    try:
        assert n.watchdog_interval_s == interval
        assert n.watchdog() is (interval is not None)
        if interval is None:
            systemd.assert_nothing_queued()
        else:
            assert systemd.recv() == b"WATCHDOG=1"
    finally:
        n.close()


@pytest.mark.parametrize(
    "env",
    [
        {},
        {"NOTIFY_SOCKET": ""},
        {"NOTIFY_SOCKET": "@"},
        {"NOTIFY_SOCKET": "relative/path"},
        {"NOTIFY_SOCKET": "vsock:2:1234"},
        {"WATCHDOG_USEC": "500000"},
    ],
)
def test_no_op_outside_systemd(env: dict[str, str]) -> None:
    n = SystemdNotifier(env)
    assert not n.enabled
    assert n.watchdog_interval_s is None
    assert not n.ready("up")
    assert not n.status("x")
    assert not n.watchdog()
    assert not n.stopping()
    assert not n.extend_timeout(1)
    n.close()


def test_os_errors_become_false(tmp_path: Path) -> None:
    n = SystemdNotifier({"NOTIFY_SOCKET": str(tmp_path / "absent")})
    assert n.enabled
    assert not n.ready("up")
    assert not n.status("still nobody listening")
    n.close()


def test_survives_a_restarted_receiver(path_systemd: FakeSystemd) -> None:
    n = SystemdNotifier({"NOTIFY_SOCKET": path_systemd.notify_socket})
    try:
        assert n.status("one")
        assert path_systemd.recv() == b"STATUS=one"
        path_systemd.sock.close()
        os.unlink(path_systemd.notify_socket)
        assert not n.status("lost")
        path_systemd.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        path_systemd.sock.bind(path_systemd.notify_socket)
        assert n.status("two")
        assert path_systemd.recv() == b"STATUS=two"
    finally:
        n.close()


def test_concurrent_senders_never_mix_datagrams(
    systemd: FakeSystemd, notifier: SystemdNotifier
) -> None:
    threads, per_thread = 8, 50
    results: list[bool] = []
    results_lock = threading.Lock()

    def send(t: int) -> None:
        ok = [notifier.status(f"thread {t} message {i}") for i in range(per_thread)]
        with results_lock:
            results.extend(ok)

    workers = [threading.Thread(target=send, args=(t,)) for t in range(threads)]
    for w in workers:
        w.start()
    # Drain while they send: the receive queue of a datagram socket is short.
    received = {systemd.recv() for _ in range(threads * per_thread)}
    for w in workers:
        w.join(timeout=RECV_TIMEOUT_S)
    expected = {
        f"STATUS=thread {t} message {i}".encode() for t in range(threads) for i in range(per_thread)
    }
    assert received == expected
    assert results == [True] * (threads * per_thread)
