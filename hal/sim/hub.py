"""Loopback TCP hub speaking the socketcand subset that python-can's client uses.

Several processes (daemon, simulator, tools) each open a python-can
``socketcand`` bus against this hub and so share one simulated CAN bus without
needing vcan kernel modules or root.  Only what python-can 4.6.1's
``SocketCanDaemonBus`` needs is implemented: ``hi``, ``open``, ``rawmode``,
``send`` and ``echo``; every other command gets ``< error ... >``.

Semantics:

* Clients that ``< open NAME >`` different names are on separate buses.
* A frame goes to every *other* raw-mode client on the channel, never back to
  the sender (same as python-can's ``virtual`` interface).
* Forwarding to a client starts ``forward_delay`` seconds (50 ms) after its
  rawmode ack.  python-can's handshake compares one whole ``recv(256)`` with
  ``"< ok >"``, so a frame must never share a TCP read with that ack.  Frames
  sent during the delay are *held* and written when forwarding starts (up to
  ``_MAX_HELD`` frames), so a client that talks at once (a daemon sending NMT
  reset right after connecting) still hears the answers.
  :meth:`CanHub.forwarding_clients` / :meth:`CanHub.wait_for_forwarding` tell
  when a client receives live.
* What one read of a client carries goes to each receiver in one write, as soon as it
  is parsed: the seven TPDOs that answer a SYNC cost the reader one wake-up.
* Bus load is accounted per channel with worst-case stuffed frame lengths over
  a sliding 1 s window.  ``frames_total`` counts every frame put on the bus,
  dropped ones included (a lost frame still occupied the wire).

python-can's client parses any ``< error ... >`` it receives as an error frame
and raises ``CanError`` from ``recv`` (it expects a CAN id there); it never
sends bad commands, so only hand-rolled clients ever see error replies.
"""

from __future__ import annotations

import asyncio
import logging
import math
import numbers
import random
import re
import socket
import string
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

log = logging.getLogger(__name__)

LOOPBACK_HOST = "127.0.0.1"
LOAD_WINDOW_S = 1.0
_MAX_COMMAND_BYTES = 1024
_MAX_HELD = 10_000
_READ_CHUNK = 65536
_STD_ID_MAX = 0x7FF
_CANONICAL_SEND = re.compile(rb"send ([0-9A-Fa-f]{3}|[0-9A-Fa-f]{8}) ([0-8])((?: [0-9A-Fa-f]{1,2})*)")
_EXT_ID_MAX = 0x1FFFFFFF


def frame_bits(n_data: int, extended: bool = False) -> int:
    """Worst-case bits on the wire for a classic CAN data frame (incl. stuffing).

    Worst case, not average, so load figures are a safe upper bound.
    """
    if not 0 <= n_data <= 8:
        raise ValueError(f"classic CAN carries 0..8 data bytes, got {n_data}")
    if extended:
        return 67 + 8 * n_data + (54 + 8 * n_data - 1) // 4
    return 47 + 8 * n_data + (34 + 8 * n_data - 1) // 4


class _ProtocolError(Exception):
    """A client command the hub rejects; its text goes into ``< error ... >``."""


@dataclass(eq=False)
class _Client:
    """One TCP connection and its protocol state."""

    writer: asyncio.StreamWriter
    peer: str
    channel: _Channel | None = None
    rawmode: bool = False
    forwarding: bool = False
    forward_timer: asyncio.TimerHandle | None = None
    held: list[bytes] = field(default_factory=list)   # frames waiting for forwarding
    outgoing: list[bytes] = field(default_factory=list)  # this loop turn's frames, one write


@dataclass(eq=False)
class _Channel:
    """One named bus: its members, fault settings and load window."""

    name: str
    clients: set[_Client] = field(default_factory=set)
    drop_probability: float = 0.0
    rng: random.Random = field(default_factory=random.Random)
    frames_total: int = 0
    frames_dropped: int = 0
    window: deque[tuple[float, int]] = field(default_factory=deque)
    window_bits: int = 0

    def prune(self, now: float) -> None:
        """Forget frames older than the load window."""
        horizon = now - LOAD_WINDOW_S
        while self.window and self.window[0][0] <= horizon:
            self.window_bits -= self.window.popleft()[1]


class CanHub:
    """asyncio socketcand-subset server; all public methods are thread-safe
    except :meth:`start`/:meth:`stop`, which run on the hub's event loop."""

    def __init__(
        self,
        host: str = LOOPBACK_HOST,
        port: int = 0,
        bitrate: int = 1_000_000,
        *,
        forward_delay: float = 0.05,
        max_client_buffer: int = 1 << 20,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if bitrate <= 0:
            raise ValueError(f"bitrate must be positive, got {bitrate}")
        self._host = host
        self._requested_port = port
        self.bitrate = bitrate
        self._forward_delay = forward_delay
        self._max_client_buffer = max_client_buffer
        self._clock = clock
        self._server: asyncio.Server | None = None
        self._port: int | None = None
        self._channels: dict[str, _Channel] = {}
        self._clients: set[_Client] = set()
        self._tasks: set[asyncio.Task[None]] = set()
        # Guards channel/client state: stats() and friends run on other threads.
        self._lock = threading.RLock()
        self._changed = threading.Condition(self._lock)
        self._thread: HubThread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._unflushed: list[_Client] = []          # receivers with queued lines (loop only)

    # ------------------------------------------------------------------ lifecycle
    async def start(self) -> None:
        """Bind and listen; clients may connect once this returns."""
        if self._host != LOOPBACK_HOST:
            raise ValueError(
                f"CanHub only binds {LOOPBACK_HOST} (loopback policy), got {self._host!r}"
            )
        if self._server is not None:
            raise RuntimeError("hub already started")
        self._server = await asyncio.start_server(
            self._handle_client, self._host, self._requested_port
        )
        self._port = self._server.sockets[0].getsockname()[1]
        self._loop = asyncio.get_running_loop()
        log.info("can hub listening on %s:%d at %d bit/s", self._host, self._port, self.bitrate)

    async def stop(self) -> None:
        """Stop listening, disconnect every client and wait for their handlers."""
        if self._server is None:
            return
        self._server.close()
        with self._lock:
            clients = list(self._clients)
        for client in clients:
            client.writer.transport.abort()
        if self._tasks:
            await asyncio.gather(*self._tasks, return_exceptions=True)
        await self._server.wait_closed()
        self._server = None
        log.info("can hub on port %d stopped", self._port)

    def start_in_thread(self) -> HubThread:
        """Run the hub on a private event loop thread; returns once listening."""
        if self._thread is not None:
            raise RuntimeError("hub already running in a thread")
        thread = HubThread(self)
        thread.start()
        self._thread = thread
        return thread

    def stop_in_thread(self) -> None:
        """Stop a hub started with :meth:`start_in_thread` and join its thread."""
        if self._thread is None:
            return
        thread, self._thread = self._thread, None
        thread.stop()

    @property
    def port(self) -> int:
        """The TCP port actually bound (useful with ``port=0``)."""
        if self._port is None:
            raise RuntimeError("hub not started")
        return self._port

    # ------------------------------------------------------------------ control
    def set_drop_probability(self, channel: str, p: float, seed: int | None = None) -> None:
        """Lose each frame on ``channel`` with probability ``p`` (for every receiver)."""
        if not isinstance(p, numbers.Real) or math.isnan(p) or not 0.0 <= p <= 1.0:
            raise ValueError(f"drop probability must be within [0, 1], got {p!r}")
        with self._lock:
            chan = self._channel(channel)
            chan.drop_probability = float(p)
            chan.rng = random.Random(seed)

    def forwarding_clients(self, channel: str) -> int:
        """How many clients on ``channel`` currently receive frames."""
        with self._lock:
            return self._forwarding_locked(channel)

    def wait_for_forwarding(self, channel: str, count: int, timeout: float) -> bool:
        """Block until ``count`` clients on ``channel`` receive frames.

        For synchronous callers on a thread other than the hub's loop; returns
        False on timeout.
        """
        with self._changed:
            return self._changed.wait_for(
                lambda: self._forwarding_locked(channel) >= count, timeout
            )

    def wait_until(self, predicate: Callable[[], bool], timeout: float) -> bool:
        """Block until ``predicate()`` holds, re-checked on every frame and client change.

        ``predicate`` may call :meth:`stats` and friends (the lock is re-entrant for them).
        """
        deadline = time.monotonic() + timeout
        with self._changed:
            while not predicate():
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._changed.wait(left)
            return True

    def stats(self, channel: str) -> dict[str, Any]:
        """Traffic counters for one channel; an unknown channel reads as idle."""
        with self._lock:
            chan = self._channels.get(channel)
            if chan is None:
                return self._stats_locked(_Channel(name=channel))
            return self._stats_locked(chan)

    def stats_all(self) -> dict[str, dict[str, Any]]:
        """Traffic counters for every channel the hub has seen."""
        with self._lock:
            return {name: self._stats_locked(chan) for name, chan in self._channels.items()}

    # ------------------------------------------------------------------ internals
    def _channel(self, name: str) -> _Channel:
        """Get or create a channel; caller holds the lock."""
        chan = self._channels.get(name)
        if chan is None:
            chan = self._channels[name] = _Channel(name=name)
        return chan

    def _forwarding_locked(self, channel: str) -> int:
        chan = self._channels.get(channel)
        return 0 if chan is None else sum(c.forwarding for c in chan.clients)

    def _stats_locked(self, chan: _Channel) -> dict[str, Any]:
        chan.prune(self._clock())
        return {
            "frames_total": chan.frames_total,
            "frames_dropped": chan.frames_dropped,
            "frames_per_s": len(chan.window) / LOAD_WINDOW_S,
            "bus_load": chan.window_bits / (self.bitrate * LOAD_WINDOW_S),
            "clients": len(chan.clients),
        }

    async def _handle_client(
        self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter
    ) -> None:
        task = asyncio.current_task()
        assert task is not None
        self._tasks.add(task)
        sock = writer.get_extra_info("socket")
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        client = _Client(writer=writer, peer=str(writer.get_extra_info("peername")))
        with self._lock:
            self._clients.add(client)
        log.info("can hub client %s connected", client.peer)
        self._queue(client, b"< hi >")
        buf = bytearray()
        try:
            while True:
                chunk = await reader.read(_READ_CHUNK)
                if not chunk:
                    break
                buf += chunk
                self._process_read(client, buf)
        except (ConnectionError, OSError) as exc:
            log.info("can hub client %s connection error: %r", client.peer, exc)
        finally:
            self._remove(client)
            writer.close()
            self._tasks.discard(task)
            log.info("can hub client %s disconnected", client.peer)

    def _remove(self, client: _Client) -> None:
        if client.forward_timer is not None:
            client.forward_timer.cancel()
        with self._changed:
            self._clients.discard(client)
            if client.channel is not None:
                client.channel.clients.discard(client)
            client.forwarding = False
            self._changed.notify_all()

    def _process_read(self, client: _Client, buf: bytearray) -> None:
        """One read's commands; the receivers get its frames in one write at once."""
        self._process_buffer(client, buf)
        self._flush_all()

    def _process_buffer(self, client: _Client, buf: bytearray) -> None:
        """Execute every complete ``< ... >`` command in ``buf``; keep the rest.

        Resynchronises on the last ``<`` before each ``>`` so garbage costs one
        error reply and never desynchronises later commands.
        """
        while True:
            end = buf.find(b">")
            if end == -1:
                if len(buf) > _MAX_COMMAND_BYTES:
                    self._reply_error(client, "command too long")
                    buf.clear()
                elif b"<" not in buf and buf.strip():
                    self._reply_error(client, "data outside command")
                    buf.clear()
                return
            start = buf.rfind(b"<", 0, end)
            if start == -1 or buf[:start].strip():
                self._reply_error(client, "data outside command")
            body = bytes(buf[start + 1 : end]) if start != -1 else None
            del buf[: end + 1]
            if body is None or client.writer.is_closing():
                continue
            try:
                self._execute(client, body)
            except _ProtocolError as exc:
                self._reply_error(client, str(exc))

    def _reply_error(self, client: _Client, text: str) -> None:
        log.warning("can hub client %s sent a bad command: %s", client.peer, text)
        self._queue(client, f"< error {text} >".encode("ascii"))

    def _execute(self, client: _Client, body: bytes) -> None:
        if self._send_canonical(client, body):
            return
        try:
            tokens = body.decode("ascii").split()
        except UnicodeDecodeError:
            raise _ProtocolError("non-ascii command") from None
        if not tokens:
            raise _ProtocolError("empty command")
        cmd, args = tokens[0], tokens[1:]
        if cmd == "send":
            self._cmd_send(client, args)
        elif cmd == "open":
            self._cmd_open(client, args)
        elif cmd == "rawmode":
            self._cmd_rawmode(client, args)
        elif cmd == "echo":
            self._queue(client, b"< echo >")
        else:
            raise _ProtocolError("unknown command")

    def _cmd_open(self, client: _Client, args: list[str]) -> None:
        if len(args) != 1:
            raise _ProtocolError("open needs exactly one channel name")
        if client.channel is not None:
            raise _ProtocolError("channel already open")
        with self._changed:
            chan = self._channel(args[0])
            chan.clients.add(client)
            client.channel = chan
            self._changed.notify_all()
        self._queue(client, b"< ok >")

    def _cmd_rawmode(self, client: _Client, args: list[str]) -> None:
        if args:
            raise _ProtocolError("rawmode takes no arguments")
        if client.channel is None:
            raise _ProtocolError("no channel open")
        self._queue(client, b"< ok >")
        if not client.rawmode:
            client.rawmode = True
            loop = asyncio.get_running_loop()
            client.forward_timer = loop.call_later(
                self._forward_delay, self._enable_forwarding, client
            )

    def _enable_forwarding(self, client: _Client) -> None:
        client.forward_timer = None
        with self._changed:
            if client not in self._clients:
                return
            client.forwarding = True
            held, client.held = client.held, []
            self._changed.notify_all()
        for line in held:
            self._queue(client, line)

    def _send_canonical(self, client: _Client, body: bytes) -> bool:
        """The frames python-can sends (3 or 8 id digits, 1 or 2 per byte), parsed at once;
        any other form, and any doubt, goes to the full parser and its error replies."""
        match = _CANONICAL_SEND.fullmatch(body.strip())
        if match is None or client.channel is None:
            return False
        id_text, dlc, data_text = match.groups()
        data = bytes(int(b, 16) for b in data_text.split())
        can_id, extended = int(id_text, 16), len(id_text) == 8
        if len(data) != int(dlc) or can_id > (_EXT_ID_MAX if extended else _STD_ID_MAX):
            return False
        self._broadcast(client.channel, client, can_id, extended, data)
        return True

    def _cmd_send(self, client: _Client, args: list[str]) -> None:
        if client.channel is None:
            raise _ProtocolError("no channel open")
        can_id, extended, data = _parse_send(args)
        self._broadcast(client.channel, client, can_id, extended, data)

    def _broadcast(self, chan: _Channel, sender: _Client, can_id: int, extended: bool,
                   data: bytes) -> None:
        """Put one frame on the bus: account it, maybe lose it, hand it to every other member.

        Runs on the hub's loop thread only.
        """
        wall = time.time()
        sec, usec = int(wall), int((wall % 1) * 1_000_000)
        id_text = f"{can_id:08X}" if extended else f"{can_id:03X}"
        # Trailing field kept even when empty: python-can's parser indexes it.
        line = f"< frame {id_text} {sec}.{usec:06d} {data.hex().upper()} >".encode("ascii")
        with self._lock:
            now = self._clock()
            bits = frame_bits(len(data), extended)
            chan.frames_total += 1
            chan.window.append((now, bits))
            chan.window_bits += bits
            chan.prune(now)
            self._changed.notify_all()             # stats waiters (tests, tools)
            if chan.drop_probability > 0.0 and chan.rng.random() < chan.drop_probability:
                chan.frames_dropped += 1
                return
            receivers = [c for c in chan.clients if c.forwarding and c is not sender]
            for c in chan.clients:
                if c.rawmode and not c.forwarding and c is not sender and len(c.held) < _MAX_HELD:
                    c.held.append(line)
        for receiver in receivers:
            self._queue(receiver, line)

    def _queue(self, receiver: _Client, line: bytes) -> None:
        """Queue a frame or a reply without awaiting, so a slow reader never stalls the bus.

        What one loop turn queues goes out in one write, in order: the seven TPDOs that answer
        a SYNC then cost the reader one wake-up and one segment instead of seven. (A client's
        read is written out as soon as it is parsed.)
        """
        if not self._unflushed:
            assert self._loop is not None
            self._loop.call_soon(self._flush_all)
        if not receiver.outgoing:
            self._unflushed.append(receiver)
        receiver.outgoing.append(line)

    def _flush_all(self) -> None:
        """Write every receiver's queued lines (a no-op when they went out already)."""
        receivers, self._unflushed = self._unflushed, []
        for receiver in receivers:
            self._flush(receiver)

    def _flush(self, receiver: _Client) -> None:
        lines, receiver.outgoing = receiver.outgoing, []
        transport = receiver.writer.transport
        if transport.is_closing():
            return
        receiver.writer.write(b"".join(lines))
        backlog = transport.get_write_buffer_size()
        if backlog > self._max_client_buffer:
            log.warning(
                "can hub client %s disconnected: slow reader, %d bytes queued > %d",
                receiver.peer,
                backlog,
                self._max_client_buffer,
            )
            self._remove(receiver)
            transport.abort()


def _parse_send(args: list[str]) -> tuple[int, bool, bytes]:
    """Parse ``ID DLC B0 .. Bn`` (hex); 8-digit IDs are extended, <=3 standard."""
    if len(args) < 2:
        raise _ProtocolError("send needs id and dlc")
    id_text, dlc_text, byte_texts = args[0], args[1], args[2:]
    if not all(_is_hex(t) for t in args) or any(len(b) > 2 for b in byte_texts):
        raise _ProtocolError("malformed hex in send")
    can_id, dlc = int(id_text, 16), int(dlc_text, 16)
    data = bytes(int(b, 16) for b in byte_texts)
    if len(id_text) == 8:
        extended = True
        if can_id > _EXT_ID_MAX:
            raise _ProtocolError("extended id out of range")
    elif len(id_text) <= 3:
        extended = False
        if can_id > _STD_ID_MAX:
            raise _ProtocolError("standard id out of range")
    else:
        raise _ProtocolError("id must have 3 (standard) or 8 (extended) hex digits")
    if not 0 <= dlc <= 8:
        raise _ProtocolError("dlc must be 0..8")
    if len(data) != dlc:
        raise _ProtocolError("data length does not match dlc")
    return can_id, extended, data


def _is_hex(text: str) -> bool:
    """Strict hex check: ``int(x, 16)`` alone would accept ``0x``, ``_`` and signs."""
    return bool(text) and all(ch in string.hexdigits for ch in text)


class HubThread:
    """Runs a :class:`CanHub` on its own event loop thread for synchronous code."""

    def __init__(self, hub: CanHub, start_timeout: float = 5.0) -> None:
        self.hub = hub
        self._start_timeout = start_timeout
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop_event: asyncio.Event | None = None
        self._ready = threading.Event()
        self._start_error: BaseException | None = None

    @property
    def port(self) -> int:
        """The hub's bound port."""
        return self.hub.port

    def start(self) -> None:
        """Start the thread; returns once the hub listens, re-raises bind errors."""
        if self._thread is not None:
            raise RuntimeError("HubThread already started")
        self._thread = threading.Thread(target=self._run, name="can-hub", daemon=True)
        self._thread.start()
        if not self._ready.wait(self._start_timeout):
            raise TimeoutError("can hub did not start listening in time")
        if self._start_error is not None:
            self._thread.join()
            self._thread = None
            raise self._start_error

    def stop(self, timeout: float = 5.0) -> None:
        """Stop the hub, close all sockets and join the thread."""
        if self._thread is None:
            return
        assert self._loop is not None and self._stop_event is not None
        self._loop.call_soon_threadsafe(self._stop_event.set)
        self._thread.join(timeout)
        if self._thread.is_alive():
            raise TimeoutError("can hub thread did not stop in time")
        self._thread = None

    def __enter__(self) -> HubThread:
        self.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.stop()

    def _run(self) -> None:
        asyncio.run(self._main())

    async def _main(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._stop_event = asyncio.Event()
        try:
            await self.hub.start()
        except BaseException as exc:  # handed to start() in the caller's thread
            self._start_error = exc
            self._ready.set()
            return
        self._ready.set()
        try:
            await self._stop_event.wait()
        finally:
            await self.hub.stop()
