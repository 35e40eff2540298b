"""Tests for the generic JSON-RPC server in daemon.api (real Unix sockets, no mocks)."""

from __future__ import annotations

import asyncio
import json
import os
import shutil
import socket
import stat
import tempfile
from collections.abc import Coroutine, Iterator
from typing import Any

import pytest
from structlog.testing import capture_logs

from daemon import api
from daemon.api import ApiServer, Connection, RpcError, SocketInUseError, app_error, require

TIMEOUT_S = 10.0


@pytest.fixture
def sock_path() -> Iterator[str]:
    """A short socket path: pytest's tmp_path can exceed the 107-byte AF_UNIX limit."""
    directory = tempfile.mkdtemp(dir="/tmp", prefix="desectapi-")
    yield os.path.join(directory, "api.sock")
    shutil.rmtree(directory, ignore_errors=True)


def run(coro: Coroutine[Any, Any, Any]) -> None:
    """Run one test body with a deadline, closing the clients it left open."""

    async def wrapper() -> None:
        try:
            await asyncio.wait_for(coro, TIMEOUT_S)
        finally:
            for client in Client.opened:
                await client.close()
            Client.opened.clear()

    asyncio.run(wrapper())


class Client:
    opened: list[Client] = []

    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.reader = reader
        self.writer = writer
        Client.opened.append(self)

    @classmethod
    async def connect(cls, path: str) -> Client:
        reader, writer = await asyncio.open_unix_connection(path, limit=8 << 20)
        return cls(reader, writer)

    async def send_raw(self, data: bytes) -> None:
        self.writer.write(data)
        await self.writer.drain()

    async def send(self, message: Any) -> None:
        await self.send_raw(json.dumps(message).encode() + b"\n")

    async def recv(self) -> Any:
        line = await self.reader.readline()
        assert line.endswith(b"\n"), f"connection closed, got {line!r}"
        return json.loads(line)

    async def call(self, method: str, params: Any = None, req_id: Any = 1) -> dict[str, Any]:
        request: dict[str, Any] = {"jsonrpc": "2.0", "id": req_id, "method": method}
        if params is not None:
            request["params"] = params
        await self.send(request)
        return await self.recv()

    async def expect_closed(self) -> None:
        """Read until the server closes; a reset counts (unread input on its side)."""
        try:
            while await self.reader.read(1 << 16):
                pass
        except ConnectionResetError:
            pass

    async def close(self) -> None:
        self.writer.close()
        try:
            await self.writer.wait_closed()
        except ConnectionError:
            pass


class Recorder:
    """Handlers with observable side effects, standing in for robot state."""

    def __init__(self) -> None:
        self.calls: list[Any] = []

    async def record(self, params: Any) -> str:
        self.calls.append(params)
        return "recorded"


async def echo(params: Any) -> Any:
    return params


async def boom(params: Any) -> Any:
    raise RuntimeError("boom")


async def busy(params: Any) -> Any:
    raise app_error(-32001, "robot busy", {"state": "moving"})


async def unserialisable(params: Any) -> Any:
    return {"value": object()}


async def move(params: Any) -> Any:
    return {"speed": require(params, "speed", float), "axis": require(params, "axis", str, default="x")}


def make_server(path: str, recorder: Recorder | None = None, **kwargs: Any) -> ApiServer:
    server = ApiServer(path, **kwargs)
    server.register("echo", echo)
    server.register("boom", boom)
    server.register("busy", busy)
    server.register("unserialisable", unserialisable)
    server.register("move", move)
    server.register("record", (recorder or Recorder()).record)
    return server


def test_default_socket_path(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("XDG_RUNTIME_DIR", "/run/user/1000")
    assert api.default_socket_path() == "/run/user/1000/desectd.sock"
    monkeypatch.delenv("XDG_RUNTIME_DIR")
    assert api.default_socket_path() == "/run/desectd/desectd.sock"
    monkeypatch.setenv("XDG_RUNTIME_DIR", "")
    assert api.default_socket_path() == "/run/desectd/desectd.sock"


def test_valid_calls(sock_path: str) -> None:
    async def body() -> None:
        async with make_server(sock_path) as server:
            assert stat.S_IMODE(os.stat(sock_path).st_mode) == 0o660
            client = await Client.connect(sock_path)
            response = await client.call("echo", {"a": [1, "ü"]}, req_id=7)
            assert response == {"jsonrpc": "2.0", "id": 7, "result": {"a": [1, "ü"]}}
            assert await client.call("echo", [1, 2], req_id="abc") == {"jsonrpc": "2.0", "id": "abc", "result": [1, 2]}
            assert await client.call("echo", req_id=None) == {"jsonrpc": "2.0", "id": None, "result": None}
            assert await client.call("echo", {}, req_id=1.5) == {"jsonrpc": "2.0", "id": 1.5, "result": {}}
            assert server.connections == 1
            await client.close()
            assert await server.wait_connections(lambda n: n == 0, 5.0)

    run(body())


def test_unknown_method(sock_path: str) -> None:
    async def body() -> None:
        async with make_server(sock_path):
            client = await Client.connect(sock_path)
            response = await client.call("nope", req_id=3)
            assert response["id"] == 3
            assert response["error"]["code"] == api.METHOD_NOT_FOUND
            assert "nope" in response["error"]["message"]

    run(body())


@pytest.mark.parametrize(
    "line",
    [
        b'{"jsonrpc": "2.0", "method": "record"\n',
        b"not json\n",
        b'{"jsonrpc": "2.0", "id": 1, "method": "record", "params": [NaN]}\n',
        b'{"jsonrpc": "2.0", "method": "record", "params": ["\xff"]}\n',
        b"\xef\xbb\xbf{}\n",
        b"[" * 100_000 + b"\n",
    ],
    ids=["truncated", "garbage", "nan", "bad-utf8", "bom", "deep-nesting"],
)
def test_parse_error_keeps_connection_and_state(sock_path: str, line: bytes) -> None:
    recorder = Recorder()

    async def body() -> None:
        async with make_server(sock_path, recorder):
            client = await Client.connect(sock_path)
            await client.send_raw(line)
            response = await client.recv()
            assert response["id"] is None
            assert response["error"]["code"] == api.PARSE_ERROR
            assert response["error"]["message"].startswith("parse error")
            assert (await client.call("echo", [1]))["result"] == [1]
            assert recorder.calls == []

    run(body())


@pytest.mark.parametrize(
    ("request_", "expected_id"),
    [
        (1, None),
        ("record", None),
        ({"id": 1, "method": "record"}, 1),
        ({"jsonrpc": "1.0", "id": 1, "method": "record"}, 1),
        ({"jsonrpc": 2.0, "id": 1, "method": "record"}, 1),
        ({"jsonrpc": "2.0", "id": 1}, 1),
        ({"jsonrpc": "2.0", "id": 1, "method": 5}, 1),
        ({"jsonrpc": "2.0", "id": 1, "method": "record", "params": "x"}, 1),
        ({"jsonrpc": "2.0", "id": 1, "method": "record", "params": None}, 1),
        ({"jsonrpc": "2.0", "id": {"x": 1}, "method": "record"}, None),
        ({"jsonrpc": "2.0", "id": True, "method": "record"}, None),
        # invalid even without an id, so it is not a notification and gets a reply
        ({"jsonrpc": "2.0", "method": 1, "params": "bar"}, None),
        ([], None),
    ],
)
def test_invalid_request(sock_path: str, request_: Any, expected_id: Any) -> None:
    recorder = Recorder()

    async def body() -> None:
        async with make_server(sock_path, recorder):
            client = await Client.connect(sock_path)
            await client.send(request_)
            response = await client.recv()
            assert response == {"jsonrpc": "2.0", "id": expected_id, "error": response["error"]}
            assert response["error"]["code"] == api.INVALID_REQUEST
            assert response["error"]["message"]
            assert (await client.call("echo", [1]))["result"] == [1]
            assert recorder.calls == []

    run(body())


def test_batch(sock_path: str) -> None:
    recorder = Recorder()

    async def body() -> None:
        async with make_server(sock_path, recorder):
            client = await Client.connect(sock_path)
            await client.send(
                [
                    {"jsonrpc": "2.0", "id": 1, "method": "echo", "params": [1]},
                    {"jsonrpc": "2.0", "method": "record", "params": ["n"]},
                    1,
                    {"jsonrpc": "2.0", "id": "x", "method": "nope"},
                    {"jsonrpc": "2.0", "id": 2, "method": "boom"},
                ]
            )
            responses = await client.recv()
            assert [r["id"] for r in responses] == [1, None, "x", 2]
            assert responses[0]["result"] == [1]
            assert [r.get("error", {}).get("code") for r in responses] == [
                None,
                api.INVALID_REQUEST,
                api.METHOD_NOT_FOUND,
                api.INTERNAL_ERROR,
            ]
            assert recorder.calls == [["n"]]

            # a batch of notifications only gets no reply at all
            await client.send([{"jsonrpc": "2.0", "method": "record", "params": [i]} for i in range(3)])
            assert (await client.call("echo", ["after"]))["result"] == ["after"]
            assert recorder.calls == [["n"], [0], [1], [2]]

    run(body())


def test_notification_gets_no_reply(sock_path: str) -> None:
    recorder = Recorder()

    async def body() -> None:
        async with make_server(sock_path, recorder):
            client = await Client.connect(sock_path)
            await client.send({"jsonrpc": "2.0", "method": "record", "params": {"n": 1}})
            await client.send({"jsonrpc": "2.0", "method": "nope"})
            await client.send({"jsonrpc": "2.0", "method": "boom"})
            # requests of a connection run in order, so the notifications are done here
            assert await client.call("echo", ["next"], req_id=9) == {"jsonrpc": "2.0", "id": 9, "result": ["next"]}
            assert recorder.calls == [{"n": 1}]

    run(body())


def test_blank_lines_and_unterminated_last_line(sock_path: str) -> None:
    async def body() -> None:
        async with make_server(sock_path):
            client = await Client.connect(sock_path)
            await client.send_raw(b"\n  \r\n")
            await client.send_raw(b'{"jsonrpc": "2.0", "id": 4, "method": "echo", "params": [4]}')
            client.writer.write_eof()
            assert (await client.recv())["result"] == [4]
            assert await client.reader.read() == b""

    run(body())


def test_oversized_line_closes_only_that_connection(sock_path: str) -> None:
    async def body() -> None:
        async with make_server(sock_path) as server:
            other = await Client.connect(sock_path)
            assert (await other.call("echo", ["before"]))["result"] == ["before"]
            big = await Client.connect(sock_path)
            with capture_logs() as logs:
                big.writer.write(b'{"jsonrpc": "2.0", "id": 1, "method": "echo", "params": ["' + b"x" * (1 << 20))
                response = await big.recv()
                await big.expect_closed()
            assert response["id"] is None
            assert response["error"]["code"] == api.INVALID_REQUEST
            assert "too large" in response["error"]["message"]
            assert any(entry["event"].startswith("api request too large") for entry in logs)
            assert (await other.call("echo", ["after"]))["result"] == ["after"]
            fresh = await Client.connect(sock_path)
            assert (await fresh.call("echo", ["fresh"]))["result"] == ["fresh"]
            assert await server.wait_connections(lambda n: n == 2, 5.0)

    run(body())


def test_request_size_limit_is_exact(sock_path: str) -> None:
    limit = 200

    def padded(size: int) -> bytes:
        line = b'{"jsonrpc": "2.0", "id": 1, "method": "echo"}'
        return line[:-1] + b" " * (size - len(line)) + b"}\n"

    async def body() -> None:
        async with make_server(sock_path, max_request_bytes=limit):
            client = await Client.connect(sock_path)
            await client.send_raw(padded(limit))
            assert (await client.recv())["id"] == 1
            await client.send_raw(padded(limit + 1))
            assert "too large" in (await client.recv())["error"]["message"]
            await client.expect_closed()

    run(body())


def test_handler_errors_map_to_error_objects(sock_path: str) -> None:
    async def body() -> None:
        async with make_server(sock_path):
            client = await Client.connect(sock_path)
            with capture_logs() as logs:
                error = (await client.call("boom"))["error"]
            assert error["code"] == api.INTERNAL_ERROR
            assert "boom" in error["message"]
            assert any(entry["event"] == "api handler failed" and entry["method"] == "boom" for entry in logs)

            error = (await client.call("busy"))["error"]
            assert error == {"code": -32001, "message": "robot busy", "data": {"state": "moving"}}

            error = (await client.call("unserialisable"))["error"]
            assert error["code"] == api.INTERNAL_ERROR
            assert "serialisable" in error["message"]

            error = (await client.call("move", {"axis": "y"}))["error"]
            assert error == {"code": api.INVALID_PARAMS, "message": "missing required param 'speed'"}
            assert (await client.call("move", {"speed": 2}))["result"] == {"speed": 2.0, "axis": "x"}

    run(body())


def test_slow_handler_does_not_block_other_clients(sock_path: str) -> None:
    async def body() -> None:
        started, release = asyncio.Event(), asyncio.Event()

        async def slow(params: Any) -> str:
            started.set()
            await release.wait()
            return "moved"

        server = make_server(sock_path)
        server.register("slow", slow)
        async with server:
            mover, other = await Client.connect(sock_path), await Client.connect(sock_path)
            await mover.send({"jsonrpc": "2.0", "id": 1, "method": "slow"})
            await mover.send({"jsonrpc": "2.0", "id": 2, "method": "echo", "params": ["queued"]})
            await started.wait()
            assert (await other.call("echo", ["free"]))["result"] == ["free"]
            release.set()
            # one connection's requests are answered in order
            assert (await mover.recv())["result"] == "moved"
            assert (await mover.recv())["result"] == ["queued"]

    run(body())


def test_notify_pushes_to_subscriber(sock_path: str) -> None:
    async def body() -> None:
        subscribed: asyncio.Queue[Connection] = asyncio.Queue()

        async def subscribe(params: Any, conn: Connection) -> bool:
            conn.notify("state", {"seq": 0})  # may be queued before the response
            subscribed.put_nowait(conn)
            return True

        server = make_server(sock_path)
        server.register("subscribe", subscribe, pass_connection=True)
        async with server:
            client = await Client.connect(sock_path)
            await client.send({"jsonrpc": "2.0", "id": 1, "method": "subscribe"})
            assert await client.recv() == {"jsonrpc": "2.0", "method": "state", "params": {"seq": 0}}
            assert (await client.recv())["result"] is True
            conn = await subscribed.get()
            assert conn.notify("state", {"seq": 1})
            assert conn.notify("tick")
            assert await client.recv() == {"jsonrpc": "2.0", "method": "state", "params": {"seq": 1}}
            assert await client.recv() == {"jsonrpc": "2.0", "method": "tick"}
            with pytest.raises(TypeError):
                conn.notify("state", {"bad": object()})
            with pytest.raises(TypeError):
                conn.notify("state", 5)  # type: ignore[arg-type]

            assert not conn.closed.done()
            await client.close()
            await conn.closed
            assert not conn.notify("state", {"seq": 2})

    run(body())


@pytest.mark.parametrize("limits", [{"max_queued_messages": 20}, {"max_queued_bytes": 256 << 10}])
def test_slow_consumer_is_dropped(sock_path: str, limits: dict[str, int]) -> None:
    async def body() -> None:
        subscribed: asyncio.Queue[Connection] = asyncio.Queue()

        async def subscribe(params: Any, conn: Connection) -> bool:
            subscribed.put_nowait(conn)
            return True

        server = make_server(sock_path, **limits)
        server.register("subscribe", subscribe, pass_connection=True)
        async with server:
            other = await Client.connect(sock_path)
            lagging = await Client.connect(sock_path)
            assert (await lagging.call("subscribe"))["result"] is True
            conn = await subscribed.get()
            payload = {"blob": "x" * (32 << 10)}
            loop = asyncio.get_running_loop()
            left = [10_000]

            def publish() -> None:  # one notification per loop turn: the writer runs between
                left[0] -= 1
                if conn.notify("state", payload) and left[0] > 0:
                    loop.call_soon(publish)

            with capture_logs() as logs:
                loop.call_soon(publish)  # the lagging client never reads
                await asyncio.wait_for(asyncio.shield(conn.closed), 10.0)
            assert conn.closed.done()
            assert any(entry["event"] == "dropping slow api client" for entry in logs)
            await lagging.expect_closed()
            assert (await other.call("echo", ["alive"]))["result"] == ["alive"]
            assert await server.wait_connections(lambda n: n == 1, 5.0)

    run(body())


def test_stale_socket_file_is_replaced(sock_path: str) -> None:
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(sock_path)
    stale.close()  # leaves the file behind with nobody listening

    async def body() -> None:
        async with make_server(sock_path):
            client = await Client.connect(sock_path)
            assert (await client.call("echo", [1]))["result"] == [1]
        assert not os.path.exists(sock_path)

    run(body())


def test_live_server_is_not_replaced(sock_path: str) -> None:
    async def body() -> None:
        async with make_server(sock_path):
            with pytest.raises(SocketInUseError, match="already listening"):
                await make_server(sock_path).start()
            client = await Client.connect(sock_path)
            assert (await client.call("echo", [1]))["result"] == [1]

    run(body())


def test_non_socket_file_is_not_replaced(sock_path: str) -> None:
    with open(sock_path, "w") as f:
        f.write("keep me")

    async def body() -> None:
        with pytest.raises(SocketInUseError, match="not a socket"):
            await make_server(sock_path).start()

    run(body())
    with open(sock_path) as f:
        assert f.read() == "keep me"


def test_start_creates_parent_dir(sock_path: str) -> None:
    nested = os.path.join(os.path.dirname(sock_path), "run", "api.sock")

    async def body() -> None:
        async with make_server(nested):
            client = await Client.connect(nested)
            assert (await client.call("echo", [1]))["result"] == [1]

    run(body())


def test_stop_closes_clients_cancels_handlers_and_removes_socket(sock_path: str) -> None:
    async def body() -> None:
        started, cancelled = asyncio.Event(), asyncio.Event()

        async def hang(params: Any) -> None:
            started.set()
            try:
                await asyncio.Event().wait()
            except asyncio.CancelledError:
                cancelled.set()
                raise

        server = make_server(sock_path)
        server.register("hang", hang)
        await server.start()
        idle, busy_client = await Client.connect(sock_path), await Client.connect(sock_path)
        await busy_client.send({"jsonrpc": "2.0", "id": 1, "method": "hang"})
        await started.wait()
        await server.stop()
        assert cancelled.is_set()
        assert server.connections == 0
        assert not os.path.exists(sock_path)
        await idle.expect_closed()
        await busy_client.expect_closed()
        await server.stop()  # idempotent

    run(body())


def test_require() -> None:
    assert require({"n": 3}, "n", int) == 3
    assert require({"n": 3}, "n", float) == 3.0
    assert isinstance(require({"n": 3}, "n", float), float)
    assert require({"n": None}, "n", (int, type(None))) is None
    assert require(None, "n", int, default=5) == 5
    assert require({"flag": True}, "flag", bool) is True
    cases: list[tuple[Any, str]] = [
        ({"n": True}, "param 'n' must be integer, got boolean"),
        ({"n": "3"}, "param 'n' must be integer, got string"),
        ({}, "missing required param 'n'"),
        ([3], "params must be an object"),
    ]
    for params, message in cases:
        with pytest.raises(RpcError) as excinfo:
            require(params, "n", int)
        assert excinfo.value.code == api.INVALID_PARAMS
        assert excinfo.value.message == message


def test_error_helpers_and_register_checks(sock_path: str) -> None:
    assert app_error(-32000, "x").code == -32000
    assert app_error(-32099, "x", {"d": 1}).to_dict() == {"code": -32099, "message": "x", "data": {"d": 1}}
    for code in (-31999, -32100, api.INTERNAL_ERROR):
        with pytest.raises(ValueError):
            app_error(code, "x")
    assert api.invalid_params("bad").to_dict() == {"code": -32602, "message": "bad"}

    server = ApiServer(sock_path)
    server.register("echo", echo)
    for name in ("echo", "rpc.discover", ""):
        with pytest.raises(ValueError):
            server.register(name, echo)
