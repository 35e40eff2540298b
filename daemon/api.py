"""JSON-RPC 2.0 server on a Unix stream socket, one JSON object per line.

The server is generic: it knows nothing about robots. The application
registers async handlers by method name; the server does framing, request
validation, error mapping and per-client output queues for server push.

Concurrency model: connections are served concurrently, but the requests of
one connection (and the members of one batch) run strictly in order, one at a
time, so a client always gets its responses in request order and a slow
handler only delays its own client. Handlers of different clients do run
interleaved on the same event loop and must be written with that in mind.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import stat
from collections import deque
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Any

import structlog

log = structlog.get_logger(__name__)

PARSE_ERROR = -32700
INVALID_REQUEST = -32600
METHOD_NOT_FOUND = -32601
INVALID_PARAMS = -32602
INTERNAL_ERROR = -32603
#: Range reserved for application errors raised by handlers.
APP_ERROR_MIN = -32099
APP_ERROR_MAX = -32000

Params = dict[str, Any] | list[Any] | None
Handler = Callable[..., Awaitable[Any]]

_FALLBACK_SOCKET_PATH = "/run/desectd/desectd.sock"
# How long a closing connection may take to hand its queued output to the
# kernel before it is aborted; bounds shutdown against clients that stop reading.
_FLUSH_TIMEOUT_S = 5.0
# Timeout for probing whether an existing socket file has a live server.
_PROBE_TIMEOUT_S = 1.0

_JSON_TYPE_NAMES: dict[type, str] = {
    dict: "object",
    list: "array",
    str: "string",
    int: "integer",
    float: "number",
    bool: "boolean",
    type(None): "null",
}
_MISSING: Any = object()


def default_socket_path() -> str:
    """Per-user runtime dir when there is one (user sessions), else the system path."""
    runtime_dir = os.environ.get("XDG_RUNTIME_DIR")
    if runtime_dir:
        return os.path.join(runtime_dir, "desectd.sock")
    return _FALLBACK_SOCKET_PATH


class RpcError(Exception):
    """A JSON-RPC error to send back; handlers raise it for expected failures."""

    def __init__(self, code: int, message: str, data: Any = None) -> None:
        super().__init__(message)
        self.code = code
        self.message = message
        self.data = data

    def to_dict(self) -> dict[str, Any]:
        """The JSON-RPC error object."""
        error: dict[str, Any] = {"code": self.code, "message": self.message}
        if self.data is not None:
            error["data"] = self.data
        return error


def invalid_params(message: str, data: Any = None) -> RpcError:
    """A -32602 error, for handlers rejecting their params."""
    return RpcError(INVALID_PARAMS, message, data)


def app_error(code: int, message: str, data: Any = None) -> RpcError:
    """An application error; refuses codes outside -32000..-32099 so they cannot
    be mistaken for protocol errors."""
    if not APP_ERROR_MIN <= code <= APP_ERROR_MAX:
        raise ValueError(f"application error code {code} not in {APP_ERROR_MIN}..{APP_ERROR_MAX}")
    return RpcError(code, message, data)


class SocketInUseError(RuntimeError):
    """Another server is live on the socket path (or the path is not a socket)."""


def require(params: Params, key: str, type_: type | tuple[type, ...], *, default: Any = _MISSING) -> Any:
    """Return ``params[key]`` checked against ``type_``, raising a -32602 naming the key.

    ``params`` must be an object (``None`` counts as empty). With ``default`` the
    key is optional. ``bool`` is not accepted as a number unless asked for, and
    an integer is accepted (and converted) where ``float`` is asked for, since
    JSON does not distinguish ``1`` from ``1.0``.
    """
    if params is None:
        params = {}
    if not isinstance(params, dict):
        raise invalid_params("params must be an object")
    if key not in params:
        if default is not _MISSING:
            return default
        raise invalid_params(f"missing required param '{key}'")
    value = params[key]
    types = type_ if isinstance(type_, tuple) else (type_,)
    if not (isinstance(value, bool) and bool not in types):
        if float in types and type(value) is int:
            return float(value)
        if isinstance(value, types):
            return value
    wanted = " or ".join(_JSON_TYPE_NAMES.get(t, t.__name__) for t in types)
    got = _JSON_TYPE_NAMES.get(type(value), type(value).__name__)
    raise invalid_params(f"param '{key}' must be {wanted}, got {got}")


def _encode(message: Any) -> str:
    """Compact, strict JSON (no NaN); ASCII so lone surrogates cannot break UTF-8."""
    return json.dumps(message, allow_nan=False, separators=(",", ":"))


def _error_text(req_id: Any, error: RpcError) -> str:
    return _encode({"jsonrpc": "2.0", "id": req_id, "error": error.to_dict()})


def _reject_constant(name: str) -> Any:
    raise ValueError(f"{name} is not valid JSON")


def _valid_id(value: Any) -> bool:
    return value is None or isinstance(value, str) or (isinstance(value, (int, float)) and not isinstance(value, bool))


class Connection:
    """One client connection; handed to handlers registered with ``pass_connection``.

    ``closed`` is a future that completes when the connection ends for any
    reason, so subscription owners can clean up (``await conn.closed`` or
    ``conn.closed.add_done_callback``). It is a plain future: wrap it in
    ``asyncio.shield`` before putting a timeout on it.
    """

    def __init__(
        self, conn_id: int, writer: asyncio.StreamWriter, max_queued_messages: int, max_queued_bytes: int
    ) -> None:
        self.id = conn_id
        self.closed: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        self._writer = writer
        self._max_queued_messages = max_queued_messages
        self._max_queued_bytes = max_queued_bytes
        self._queue: deque[bytes] = deque()
        self._queued_bytes = 0
        self._wakeup = asyncio.Event()
        self._closing = False
        self._write_task = asyncio.create_task(self._write_loop(), name=f"api-conn-{conn_id}-writer")

    def notify(self, method: str, params: Params = None) -> bool:
        """Queue a notification to this client without waiting for it to be sent.

        Returns False when the connection is (or just got) closed, e.g. dropped
        as a slow consumer; the caller should then forget the subscriber.
        Raises TypeError/ValueError if ``params`` is not JSON-serialisable.
        """
        if params is not None and not isinstance(params, (dict, list)):
            raise TypeError("notification params must be a dict, a list or None")
        message: dict[str, Any] = {"jsonrpc": "2.0", "method": method}
        if params is not None:
            message["params"] = params
        return self._send(_encode(message))

    def _send(self, text: str) -> bool:
        """Queue one line; drop the connection if its backlog exceeds the bounds."""
        if self.closed.done() or self._closing:
            return False
        data = text.encode() + b"\n"
        self._queue.append(data)
        self._queued_bytes += len(data)
        self._wakeup.set()
        if len(self._queue) > self._max_queued_messages or self._queued_bytes > self._max_queued_bytes:
            log.warning(
                "dropping slow api client",
                conn=self.id,
                queued_messages=len(self._queue),
                queued_bytes=self._queued_bytes,
            )
            self._abort()
            return False
        return True

    async def _write_loop(self) -> None:
        """Move queued lines to the transport, waiting whenever the client lags."""
        try:
            while True:
                while not self._queue:
                    if self._closing:
                        return
                    self._wakeup.clear()
                    await self._wakeup.wait()
                batch = list(self._queue)
                self._queue.clear()
                self._queued_bytes = 0
                self._writer.writelines(batch)
                await self._writer.drain()
        except ConnectionError:
            self._abort()

    def _mark_closed(self) -> None:
        if not self.closed.done():
            self.closed.set_result(None)

    def _abort(self) -> None:
        """Close now, discarding queued output."""
        self._mark_closed()
        self._writer.transport.abort()
        if self._write_task is not asyncio.current_task():
            self._write_task.cancel()

    async def _close(self) -> None:
        """Close after handing queued output to the kernel (bounded wait)."""
        if not self.closed.done():
            self._closing = True
            self._wakeup.set()
            try:
                async with asyncio.timeout(_FLUSH_TIMEOUT_S):
                    await self._write_task
                    self._writer.close()
                    await self._writer.wait_closed()
            except TimeoutError:
                log.warning("api client not reading; aborting", conn=self.id)
            except OSError:
                pass  # client already gone; nothing left to deliver
        self._abort()


@dataclass(frozen=True)
class _Method:
    handler: Handler
    pass_connection: bool


class ApiServer:
    """Serves registered JSON-RPC methods on a Unix socket (see module docstring).

    A request line longer than ``max_request_bytes`` (excluding the newline)
    gets a -32600 "request too large" error, after which that connection is
    closed because the stream cannot be resynchronised. A client whose unsent
    output exceeds ``max_queued_messages`` lines or ``max_queued_bytes`` is
    dropped as a slow consumer.
    """

    def __init__(
        self,
        path: str,
        max_request_bytes: int = 1 << 20,
        *,
        max_queued_messages: int = 1000,
        max_queued_bytes: int = 4 << 20,
    ) -> None:
        self.path = path
        self._max_request_bytes = max_request_bytes
        self._max_queued_messages = max_queued_messages
        self._max_queued_bytes = max_queued_bytes
        self._methods: dict[str, _Method] = {}
        self._server: asyncio.AbstractServer | None = None
        self._socket_inode: int | None = None
        self._conns: dict[Connection, asyncio.Task[Any]] = {}
        self._conn_waiters: list[asyncio.Future[None]] = []
        self._next_conn_id = 0

    @property
    def connections(self) -> int:
        """Number of currently connected clients."""
        return len(self._conns)

    def _connections_changed(self) -> None:
        waiters, self._conn_waiters = self._conn_waiters, []
        for fut in waiters:
            if not fut.done():
                fut.set_result(None)

    async def wait_connections(self, predicate: Callable[[int], bool], timeout: float) -> bool:
        """Wait until ``predicate(connections)`` holds, re-checked on every connect/close."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout
        while not predicate(len(self._conns)):
            fut: asyncio.Future[None] = loop.create_future()
            self._conn_waiters.append(fut)
            try:
                await asyncio.wait_for(fut, max(0.0, deadline - loop.time()))
            except asyncio.TimeoutError:
                return predicate(len(self._conns))
        return True

    def register(self, name: str, handler: Handler, *, pass_connection: bool = False) -> None:
        """Expose ``handler`` as method ``name``.

        The handler is awaited as ``handler(params)``, or ``handler(params, conn)``
        with ``pass_connection``; ``params`` is the request's dict, list or None,
        unvalidated (see ``require``). Its return value is the result; raising
        RpcError sends that error, any other exception becomes -32603.
        """
        if not name or name.startswith("rpc."):
            raise ValueError(f"invalid method name {name!r} (empty or reserved 'rpc.' prefix)")
        if name in self._methods:
            raise ValueError(f"method {name!r} already registered")
        self._methods[name] = _Method(handler, pass_connection)

    async def start(self) -> None:
        """Bind and listen; replaces a stale socket file but never a live server."""
        if self._server is not None:
            raise RuntimeError("api server already started")
        parent = os.path.dirname(self.path)
        if parent:
            os.makedirs(parent, mode=0o750, exist_ok=True)
        await self._remove_stale_socket()
        self._server = await asyncio.start_unix_server(self._serve, path=self.path, limit=self._max_request_bytes)
        os.chmod(self.path, 0o660)
        self._socket_inode = os.stat(self.path).st_ino
        log.info("api server listening", path=self.path)

    async def stop(self) -> None:
        """Stop listening, close every client (cancelling their in-flight handlers)
        and remove the socket file. Do not await it from inside a handler: it
        would cancel that handler's own connection; schedule it instead."""
        if self._server is None:
            return
        server, self._server = self._server, None
        server.close()
        self._unlink_own_socket()
        tasks = list(self._conns.values())
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        await server.wait_closed()
        log.info("api server stopped", path=self.path)

    async def __aenter__(self) -> ApiServer:
        await self.start()
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        await self.stop()

    async def _remove_stale_socket(self) -> None:
        try:
            mode = os.lstat(self.path).st_mode
        except FileNotFoundError:
            return
        if not stat.S_ISSOCK(mode):
            raise SocketInUseError(f"{self.path} exists and is not a socket; refusing to replace it")
        try:
            _, writer = await asyncio.wait_for(asyncio.open_unix_connection(self.path), _PROBE_TIMEOUT_S)
        except (ConnectionRefusedError, FileNotFoundError):
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.path)
            log.info("removed stale api socket", path=self.path)
            return
        except TimeoutError:
            raise SocketInUseError(f"a server on {self.path} accepts connections but is not responding") from None
        writer.close()
        raise SocketInUseError(f"another server is already listening on {self.path}")

    def _unlink_own_socket(self) -> None:
        """Remove the socket file unless someone else has replaced it since."""
        try:
            if os.stat(self.path).st_ino == self._socket_inode:
                os.unlink(self.path)
        except FileNotFoundError:
            pass

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self._next_conn_id += 1
        conn = Connection(self._next_conn_id, writer, self._max_queued_messages, self._max_queued_bytes)
        self._conns[conn] = asyncio.current_task()  # type: ignore[assignment]
        self._connections_changed()
        log.debug("api client connected", conn=conn.id, clients=len(self._conns))
        try:
            await self._read_requests(conn, reader)
            await conn._close()
        except asyncio.CancelledError:
            # stop() cancels us. Finish normally rather than cancelled: Python 3.11's
            # start_unix_server done-callback calls task.exception(), which raises
            # (and gets logged as an error) for a cancelled task.
            conn._abort()
        except Exception:
            log.exception("api connection failed", conn=conn.id)
            conn._abort()
        finally:
            await asyncio.gather(conn._write_task, return_exceptions=True)
            del self._conns[conn]
            self._connections_changed()
            log.debug("api client disconnected", conn=conn.id, clients=len(self._conns))

    async def _read_requests(self, conn: Connection, reader: asyncio.StreamReader) -> None:
        """Handle lines in order until EOF, an unrecoverable framing error or a drop."""
        while not conn.closed.done():
            try:
                line = await reader.readuntil(b"\n")
            except asyncio.IncompleteReadError as exc:
                if exc.partial:  # last request without a trailing newline
                    await self._reply(conn, exc.partial)
                return
            except asyncio.LimitOverrunError:
                log.warning("api request too large; closing connection", conn=conn.id, limit=self._max_request_bytes)
                error = RpcError(INVALID_REQUEST, f"request too large (limit {self._max_request_bytes} bytes)")
                conn._send(_error_text(None, error))
                return
            except ConnectionError:
                return
            await self._reply(conn, line)

    async def _reply(self, conn: Connection, line: bytes) -> None:
        reply = await self._handle_line(line, conn)
        if reply is not None:
            conn._send(reply)

    async def _handle_line(self, line: bytes, conn: Connection) -> str | None:
        """The reply text for one line (single or batch), None if nothing is owed."""
        try:
            text = line.decode("utf-8")
        except UnicodeDecodeError as exc:
            return _error_text(None, RpcError(PARSE_ERROR, f"parse error: invalid UTF-8 at byte {exc.start}"))
        if not text.strip():
            return None  # tolerate blank lines from interactive clients (socat, nc)
        try:
            message = json.loads(text, parse_constant=_reject_constant)
        except (ValueError, RecursionError) as exc:
            return _error_text(None, RpcError(PARSE_ERROR, f"parse error: {exc}"))
        if not isinstance(message, list):
            return await self._dispatch(message, conn)
        if not message:
            return _error_text(None, RpcError(INVALID_REQUEST, "invalid request: empty batch"))
        replies = [reply for item in message if (reply := await self._dispatch(item, conn)) is not None]
        return "[" + ",".join(replies) + "]" if replies else None

    async def _dispatch(self, request: Any, conn: Connection) -> str | None:
        """Validate and run one request; the response text, None for a notification."""
        if not isinstance(request, dict):
            return _error_text(None, RpcError(INVALID_REQUEST, "invalid request: not a JSON object"))
        is_notification = "id" not in request
        req_id = request.get("id")
        if not _valid_id(req_id):
            return _error_text(None, RpcError(INVALID_REQUEST, "invalid request: id must be a string, number or null"))
        if request.get("jsonrpc") != "2.0":
            return _error_text(req_id, RpcError(INVALID_REQUEST, 'invalid request: jsonrpc must be "2.0"'))
        name = request.get("method")
        if not isinstance(name, str):
            return _error_text(req_id, RpcError(INVALID_REQUEST, "invalid request: method must be a string"))
        params = request.get("params")
        if "params" in request and not isinstance(params, (dict, list)):
            return _error_text(req_id, RpcError(INVALID_REQUEST, "invalid request: params must be an object or array"))

        method = self._methods.get(name)
        try:
            if method is None:
                raise RpcError(METHOD_NOT_FOUND, f"method not found: {name}")
            if method.pass_connection:
                result = await method.handler(params, conn)
            else:
                result = await method.handler(params)
        except RpcError as exc:
            error = exc
        except Exception as exc:
            log.exception("api handler failed", method=name, conn=conn.id)
            error = RpcError(INTERNAL_ERROR, f"internal error in {name}: {type(exc).__name__}: {exc}")
        else:
            if is_notification:
                return None
            try:
                return _encode({"jsonrpc": "2.0", "id": req_id, "result": result})
            except (TypeError, ValueError, RecursionError) as exc:
                log.error("api result not JSON-serialisable", method=name, conn=conn.id, error=str(exc))
                error = RpcError(INTERNAL_ERROR, f"internal error in {name}: result is not JSON-serialisable: {exc}")
        return None if is_notification else _error_text(req_id, error)
