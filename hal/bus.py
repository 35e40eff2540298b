"""python-can bus construction from the daemon's bus configuration."""

from __future__ import annotations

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
