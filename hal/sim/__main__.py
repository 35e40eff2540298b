"""``desect-sim``: the simulator as its own process, so a daemon can use it like hardware.

It runs the loopback socketcand hub (in a process of its own, hal/sim/hubprocess.py), the
simulated drives and Aurora, and a JSON-RPC control socket (``sim.fault``, ``sim.clear``,
``sim.info``). When ready it writes one JSON line with its endpoints to stdout, or to the
file descriptor given by ``--ready-fd``.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import signal
import sys
import tempfile
from typing import Any

import structlog

from daemon.api import ApiServer, invalid_params
from daemon.childproc import announce_ready
from daemon.config import ConfigError, default_sim_config_path, load_config
from daemon.logs import configure_logging
from hal.sim.hubprocess import HubProcess
from hal.registration import Registration
from hal.sim.aurora import AuroraSim
from hal.sim.simulator import HubProcessTransport, Simulator

TRACKER_FAULTS = ("tracker_unplug", "tracker_garbage")

log = structlog.get_logger("desect-sim")


def _parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="desect-sim", description=__doc__.splitlines()[0])
    p.add_argument("--config", default=str(default_sim_config_path()),
                   help="daemon config whose axes are simulated (default: config/sim.toml)")
    p.add_argument("--port", type=int, default=0, help="hub TCP port on 127.0.0.1 (0 = any)")
    p.add_argument("--control-socket", default=None, help="Unix socket for sim.fault etc.")
    p.add_argument("--tracker-link", default=None,
                   help="symlink to the simulated Aurora's pty (default: beside the control socket)")
    p.add_argument("--ready-fd", type=int, default=None,
                   help="write the ready line to this inherited fd instead of stdout")
    p.add_argument("--orphan-exit-s", type=float, default=None,
                   help="exit this long after the parent process died (used by desectd --sim)")
    return p.parse_args(argv)


class SimService:
    """Bus (its own process) + drives + Aurora + control socket, started and stopped
    together."""

    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.config = load_config(args.config)
        self.hub: HubProcess | None = None
        # without a given socket: a folder of this run only, removed on stop (with the
        # Aurora's pty link), so runs do not pile up folders in /tmp
        self._run_dir = None if args.control_socket else tempfile.TemporaryDirectory(
            prefix="desect-sim-")
        self.control_path = args.control_socket or os.path.join(self._run_dir.name,
                                                                "control.sock")
        self.api = ApiServer(self.control_path)
        self.sim: Simulator | None = None
        self.aurora: AuroraSim | None = None
        self._registration: Registration | None = None

    async def start(self) -> dict[str, Any]:
        self.hub = await HubProcess.start(
            self.control_path + ".bus",
            self.config.bus.bitrate, self.args.port, self.config.sim.hub_realtime_priority)
        channel = self.config.bus.channel
        self.sim = Simulator(self.config,
                             HubProcessTransport(self.hub, channel, self.config.sim.seed))
        self.sim.start()
        tracker_port = self._start_aurora()
        self.api.register("sim.fault", self._fault)
        self.api.register("sim.clear", self._clear)
        self.api.register("sim.info", self._info)
        self.api.register("sim.truth", self._truth)
        await self.api.start()
        return {"event": "sim.ready", "pid": os.getpid(),
                "can_endpoint": {"host": "127.0.0.1", "port": self.hub.port, "channel": channel},
                "control_socket": self.control_path, "tracker_port": tracker_port}

    def _start_aurora(self) -> str | None:
        """The simulated Aurora on a pty, reporting the twin's tip through the registration
        (the inverse of the daemon's calibration file) and the measurement model."""
        tracker = self.config.tracker
        if not tracker.enabled:
            return None
        self._registration = Registration.from_toml(self.config.resolve(tracker.registration))
        link = self.args.tracker_link or os.path.join(os.path.dirname(self.control_path),
                                                      "aurora")
        self.aurora = AuroraSim(link, rate_hz=tracker.rate_hz, seed=self.config.sim.seed,
                                pose_source=self._tip_in_tracker_frame)
        return self.aurora.start()

    def _tip_in_tracker_frame(self) -> tuple[Any, Any] | None:
        assert self.sim is not None and self._registration is not None
        tip = self.sim.tracked_tip
        return None if tip is None else self._registration.to_tracker(*tip)

    async def stop(self) -> None:
        await self.api.stop()
        if self.aurora is not None:
            await asyncio.to_thread(self.aurora.stop)
        if self.sim is not None:
            await asyncio.to_thread(self.sim.stop)
        if self.hub is not None:
            await self.hub.stop()
        if self._run_dir is not None:
            self._run_dir.cleanup()

    async def _fault(self, params: Any) -> dict[str, Any]:
        assert self.sim is not None
        kind = params.get("kind") if isinstance(params, dict) else None
        if kind in TRACKER_FAULTS:
            if self.aurora is None:
                raise invalid_params(f"{kind}: the tracker is not simulated (tracker.enabled)")
            if kind == "tracker_unplug":
                self.aurora.unplug()
            else:
                self.aurora.inject_garbage(int(params.get("bytes", 2000)))
            self.sim.faults.append({"kind": kind})
            return {"kind": kind}
        try:
            return await asyncio.to_thread(self.sim.inject_request, params)
        except ValueError as exc:
            raise invalid_params(str(exc)) from None

    async def _clear(self, params: Any) -> dict[str, Any]:
        assert self.sim is not None
        if self.aurora is not None and not self.aurora.plugged:
            self.aurora.replug()
        await asyncio.to_thread(self.sim.clear)
        return {"cleared": True}

    async def _truth(self, params: Any) -> dict[str, Any]:
        """Only the twin's tip: what the daemon's ``status`` carries. Unlike ``sim.info`` it
        takes no lock and asks the bus process nothing, so a client polling ``status``
        costs the simulator little."""
        assert self.sim is not None
        return {"true_tip_pose": self.sim.true_tip_pose()}

    async def _info(self, params: Any) -> dict[str, Any]:
        assert self.sim is not None and self.hub is not None
        info = await asyncio.to_thread(self.sim.info)        # round trips to the bus process
        bus = await asyncio.to_thread(self.hub.stats, self.config.bus.channel)
        return {**info, "bus": bus, "hub_realtime": self.hub.realtime, "bus_pid": self.hub.pid}


async def _watch_parent(parent: int, grace_s: float, stop: asyncio.Event) -> None:
    """Outlive a killed daemon long enough to show the drives stopping, then go."""
    while os.getppid() == parent:
        await asyncio.sleep(0.5)
    log.warning("sim.parent_gone", exit_in_s=grace_s)
    await asyncio.sleep(grace_s)
    stop.set()


async def _main(args: argparse.Namespace) -> int:
    service = SimService(args)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    announce_ready(await service.start(), args.ready_fd)
    watcher = None
    if args.orphan_exit_s is not None:
        watcher = asyncio.create_task(_watch_parent(os.getppid(), args.orphan_exit_s, stop))
    await stop.wait()
    if watcher is not None:
        watcher.cancel()
    await service.stop()
    return 0


def main(argv: list[str] | None = None) -> int:
    args = _parse_args(argv)
    configure_logging("info")
    sys.setswitchinterval(0.0001)    # the bus reader and the drive clock share the GIL
    try:
        return asyncio.run(_main(args))
    except ConfigError as exc:
        print(f"desect-sim: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
