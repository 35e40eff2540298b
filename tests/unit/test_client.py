"""The API client: an unanswered call says which one, and a late answer is not taken for the next."""

from __future__ import annotations

import json
import socket
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest

from daemon.client import ApiClient


@pytest.fixture
def silent_then_answering(tmp_path: Path) -> Iterator[tuple[str, threading.Event]]:
    """A Unix-socket server that answers a request only once ``answer`` is set."""
    path = str(tmp_path / "api.sock")
    server = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    server.bind(path)
    server.listen(1)
    answer = threading.Event()

    def serve() -> None:
        conn, _ = server.accept()
        with conn, conn.makefile("rb") as lines:
            for line in lines:
                req = json.loads(line)
                answer.wait(10.0)
                conn.sendall(json.dumps({"jsonrpc": "2.0", "id": req["id"],
                                         "result": req["method"]}).encode() + b"\n")

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    yield path, answer
    answer.set()
    server.close()


def test_a_call_without_an_answer_names_the_method(silent_then_answering) -> None:
    path, answer = silent_then_answering
    with ApiClient(path) as client:
        with pytest.raises(TimeoutError, match=r"controller\.activate: no answer from the "
                                               r"daemon in 0\.2 s"):
            client.call("controller.activate", {"name": "gru"}, timeout=0.2)
        answer.set()
        assert client.call("status") == "status"      # the late answer is skipped by its id
