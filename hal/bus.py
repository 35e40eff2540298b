"""python-can bus construction from the daemon's bus configuration."""

from __future__ import annotations

import ctypes
import socket
import threading
from collections.abc import Iterator
from contextlib import contextmanager, nullcontext
from typing import Any, ContextManager

import can
from can.interfaces.socketcand.socketcand import (SocketCanDaemonBus,
                                                  convert_can_message_to_ascii_message)

from daemon.config import BusConfig


def bus_kwargs(cfg: BusConfig, port: int | None = None) -> dict[str, Any]:
    """Keyword arguments for ``can.Bus`` (also used by the simulator to join the same bus).

    ``port`` overrides ``cfg.port`` for socketcand when the simulator picked its port.
    """
    if cfg.interface == "socketcan":
        # The bitrate of a SocketCAN device is set with `ip link`, not by the process.
        return {"interface": "socketcan", "channel": cfg.channel}
    if cfg.interface == "virtual":
        return {"interface": "virtual", "channel": cfg.channel}
    chosen = cfg.port if port is None else port
    if chosen == 0:
        raise ValueError("bus.port is 0 and no simulator reported a port: set bus.port")
    # tcp_tune: TCP_NODELAY + QUICKACK; without it Nagle caps the cycle at ~21 Hz.
    return {"interface": "socketcand", "host": cfg.host, "port": chosen,
            "channel": cfg.channel, "tcp_tune": True}


def open_bus(cfg: BusConfig, port: int | None = None) -> can.BusABC:
    kwargs = bus_kwargs(cfg, port)
    if kwargs.pop("interface") == "socketcand":
        return CorkingSocketcandBus(**kwargs)
    return can.Bus(interface=cfg.interface, **kwargs)


_LIBC = ctypes.PyDLL(None, use_errno=True)     # PyDLL: a call keeps the interpreter lock
_LIBC.send.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_size_t, ctypes.c_int]
_LIBC.send.restype = ctypes.c_ssize_t
_LIBC.recv.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_size_t, ctypes.c_int]
_LIBC.recv.restype = ctypes.c_ssize_t
_NOW = socket.MSG_DONTWAIT | socket.MSG_NOSIGNAL


class LockHoldingSocket:
    """The bus's TCP socket, whose sends and reads of data already there keep the
    interpreter lock.

    Python gives the lock up around every socket call, and getting it back costs the
    calling thread a hand-over whenever another thread wants it: with a CPU-bound thread
    in the process, 137 µs p50 for a 300-byte send from a FIFO thread, against 17 µs for
    the system call itself. The cycle sends twice a period (SYNC, its RPDOs) and the bus
    reader reads once per wake-up, each on the path from a deadline to its TPDOs. A call
    that would block (the peer's window full, nothing to read) is left to the plain
    socket, which waits with the lock released as before; so does any error, which the
    plain call then raises as it always did.
    """

    def __init__(self, sock: socket.socket) -> None:
        self._sock = sock

    def fileno(self) -> int:
        return self._sock.fileno()

    def sendall(self, data: bytes) -> None:
        sent = _LIBC.send(self._sock.fileno(), data, len(data), _NOW)
        if sent < len(data):
            self._sock.sendall(data[max(sent, 0):])

    def recv(self, size: int) -> bytes:
        buffer = ctypes.create_string_buffer(size)
        got = _LIBC.recv(self._sock.fileno(), buffer, size, _NOW)
        return buffer.raw[:got] if got > 0 else self._sock.recv(size)

    def __getattr__(self, name: str) -> Any:      # setsockopt, close, getsockname, ...
        return getattr(self._sock, name)


class CorkingSocketcandBus(SocketCanDaemonBus):
    """socketcand whose frames sent inside :meth:`corked` leave in one TCP write.

    The cycle's seven RPDOs and the heartbeat were eight writes, each a system call and a
    hand-back of the GIL that a slow host took milliseconds to return; the stop path's seven
    quick stops and SYNC likewise. Each thread corks on its own: a stop that could not get
    the send lock (a cycle hung inside its own cork) still sends its frames in one write,
    and no thread's frames ever wait for another's cork.
    """

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self._cork = threading.local()          # .lines: this thread's held frames, or None
        # python-can keeps the socket in a private attribute (pinned version; checked here)
        plain = self.__dict__["_SocketCanDaemonBus__socket"]
        self._SocketCanDaemonBus__socket = LockHoldingSocket(plain)

    @contextmanager
    def corked(self) -> Iterator[None]:
        held: list[str] = []
        self._cork.lines = held
        try:
            yield
        finally:
            self._cork.lines = None
            if held:
                self._tcp_send("".join(held))

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        line = convert_can_message_to_ascii_message(msg)
        held = getattr(self._cork, "lines", None)
        if held is not None:
            held.append(line)
        else:
            self._tcp_send(line)


def corked(bus: can.BusABC | None) -> ContextManager[None]:
    """Frames the calling thread sends inside go out together, where the bus can do that."""
    return bus.corked() if isinstance(bus, CorkingSocketcandBus) else nullcontext()
