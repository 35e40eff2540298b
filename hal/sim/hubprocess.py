"""The simulated CAN bus as a process of its own: the socketcand hub alone in its interpreter.

Why: inside the simulator's process the hub's thread shared one interpreter lock with the
drives, the twin and the Aurora, and a frame waited for whichever thread held it (the e-stop
bench measured the hub's wake-up at p99 0.87-1.07 ms there against 0.26-0.29 ms alone,
docs/bench.md). On the cart this leg is the kernel's CAN stack and the wire; a hub that runs
nothing else comes closer to one. The simulator's drives are a socketcand client like the
daemon.

Control, JSON-RPC on a Unix socket: ``bus.stats`` ``{"channel"}`` (CanHub.stats) and
``bus.drop`` ``{"channel", "probability", "seed"}`` (every receiver loses the frame, as on
a disturbed wire). Ready: one JSON line on ``--ready-fd``. It ends on SIGTERM or SIGINT, or
when the pipe its parent holds on its stdin closes (the parent died).
"""

from __future__ import annotations

import argparse
import asyncio
import signal
import subprocess
import sys
from typing import Any

import structlog

from daemon.api import ApiServer, invalid_params, require
from daemon.childproc import announce_ready, spawn_ready, terminate
from daemon.client import ApiClient
from daemon.logs import configure_logging
from daemon.realtime import request_fifo
from hal.sim.hub import CanHub

log = structlog.get_logger("desect-sim-bus")


class HubProcess:
    """The parent's end: start the hub's process, ask it, stop it. ``stats`` and
    ``set_drop_probability`` block for one round trip; call them off any latency path."""

    def __init__(self, proc: subprocess.Popen[bytes], ready: dict[str, Any]) -> None:
        self._proc = proc
        self.pid = proc.pid
        self.port: int = ready["port"]
        self.realtime: bool = ready["realtime"]
        self._control: str = ready["control_socket"]

    @classmethod
    async def start(cls, control_socket: str, bitrate: int, port: int = 0,
                    realtime_priority: int = 0, timeout_s: float = 10.0) -> HubProcess:
        cmd = [sys.executable, "-m", "hal.sim.hubprocess", "--control-socket", control_socket,
               "--bitrate", str(bitrate), "--port", str(port),
               "--realtime-priority", str(realtime_priority)]
        # stdin: a pipe only this process holds; its end tells the hub that we died
        proc, ready = await spawn_ready(cmd, "the simulated bus", timeout_s,
                                        stdin=subprocess.PIPE)
        log.info("sim.bus_ready", pid=proc.pid, port=ready["port"], realtime=ready["realtime"])
        return cls(proc, ready)

    def _call(self, method: str, params: dict[str, Any]) -> Any:
        with ApiClient(self._control) as client:
            return client.call(method, params, timeout=5.0)

    def stats(self, channel: str) -> dict[str, Any]:
        return self._call("bus.stats", {"channel": channel})

    def set_drop_probability(self, channel: str, p: float, seed: int | None = None) -> None:
        params: dict[str, Any] = {"channel": channel, "probability": p}
        if seed is not None:
            params["seed"] = seed
        self._call("bus.drop", params)

    async def stop(self) -> None:
        await terminate(self._proc)
        if self._proc.stdin is not None:
            self._proc.stdin.close()


def _parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m hal.sim.hubprocess",
                                description="the simulated CAN bus (started by desect-sim)")
    p.add_argument("--control-socket", required=True)
    p.add_argument("--bitrate", type=int, default=1_000_000)
    p.add_argument("--port", type=int, default=0, help="TCP port on 127.0.0.1 (0 = any)")
    p.add_argument("--realtime-priority", type=int, default=0, help="SCHED_FIFO, 0 = none")
    p.add_argument("--ready-fd", type=int, default=None)
    return p.parse_args(argv)


def _register(api: ApiServer, hub: CanHub) -> None:
    async def stats(params: Any) -> dict[str, Any]:
        return hub.stats(require(params, "channel", str))

    async def drop(params: Any) -> dict[str, Any]:
        channel = require(params, "channel", str)
        probability = require(params, "probability", float)
        try:
            hub.set_drop_probability(channel, probability,
                                     seed=require(params, "seed", int, default=None))
        except ValueError as exc:
            raise invalid_params(str(exc)) from None
        return {"channel": channel, "probability": probability}

    api.register("bus.stats", stats)
    api.register("bus.drop", drop)


async def _serve(args: argparse.Namespace) -> int:
    hub = CanHub(port=args.port, bitrate=args.bitrate)
    await hub.start()
    api = ApiServer(args.control_socket)
    _register(api, hub)
    await api.start()
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    parent = asyncio.StreamReader()
    await loop.connect_read_pipe(lambda: asyncio.StreamReaderProtocol(parent), sys.stdin)
    watcher = asyncio.create_task(_until_eof(parent, stop))
    realtime = request_fifo(args.realtime_priority, "sim-hub")   # last: on the hub's thread
    announce_ready({"port": hub.port, "control_socket": args.control_socket,
                    "realtime": realtime}, args.ready_fd)
    await stop.wait()
    watcher.cancel()
    await api.stop()
    await hub.stop()
    return 0


async def _until_eof(reader: asyncio.StreamReader, stop: asyncio.Event) -> None:
    """The parent's pipe on stdin: its end means the parent is gone."""
    while await reader.read(4096):
        pass
    log.warning("sim.bus_parent_gone")
    stop.set()


def main(argv: list[str] | None = None) -> int:
    args = _parse_args(argv)
    configure_logging("info")
    return asyncio.run(_serve(args))


if __name__ == "__main__":
    sys.exit(main())
