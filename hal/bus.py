"""python-can bus construction from the daemon's bus configuration."""

from __future__ import annotations

from typing import Any

import can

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
    return can.Bus(**bus_kwargs(cfg, port))
