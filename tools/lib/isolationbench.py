"""The cycle alone beside the simulator: what sharing the interpreter lock costs it.

Brings the bus and the drives up against a fresh simulator (``daemon.drivebus``, as desectd
does) and runs ``Robot.cycle`` in the daemon's cycle thread, with the daemon's FIFO
priorities, switch interval and frozen heap, but with nothing else of the daemon in the
process; the robot stays latched in ESTOP, its axes held. Then, in turn for ``rounds``,
equal windows of: no load; a CPU-bound Python thread in this process (what ``sim.load``
puts in the daemon); the same load in a process of its own. Why: the daemon's cycle misses
deadlines under load because every other thread of the daemon shares its interpreter lock
(docs/architecture.md); this measures what moving the cycle into a process of its own would
buy, and what would still be missed (the machine's and the simulated bus's share), before
that is built. Interleaved, because this VM's own misses drift within minutes.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import resource
import sys
import threading
import time
from collections.abc import Iterator
from typing import Any

import canopen
import numpy as np

from daemon.config import load_config
from daemon.cpuload import burn_cpu, load_process
from daemon.cycle import CycleThread
from daemon.drivebus import connect_bus, make_drives
from daemon.robot import Robot
from daemon.service import SWITCH_INTERVAL_S, make_cycle
from daemon.simlink import SimProcess
from hal.axes import bring_up
from tools.lib.toolenv import ROOT

LOADS = ("none", "thread", "process")
COUNTERS = ("cycles", "missed_deadlines", "overruns", "tpdo_late_cycles")
LOAD_MARGIN_S = 0.5             # the load outlasts its window: the window sees it throughout


def run_isolation_bench(seconds: float, rounds: int) -> dict[str, Any]:
    if seconds <= 0 or rounds < 1:
        raise SystemExit("isolation: --seconds must be > 0 and --rounds >= 1")
    return asyncio.run(_run(seconds, rounds))


async def _run(seconds: float, rounds: int) -> dict[str, Any]:
    config_path = ROOT / "config" / "sim.toml"
    config = load_config(config_path)
    sim = await SimProcess.start(str(config_path), config.sim.start_timeout_s)
    network = canopen.Network()
    try:
        reader_realtime = connect_bus(network, config, sim.endpoint["can_endpoint"]["port"])
        drives = make_drives(config, network)
        await asyncio.to_thread(bring_up, network, drives)
        robot = Robot(config, network, drives, produces_sync=config.sync_source == "cycle")
        cycle = make_cycle(config, network, robot)
        sys.setswitchinterval(SWITCH_INTERVAL_S)
        gc.collect()
        gc.freeze()
        cycle.start()
        try:
            if not await asyncio.to_thread(cycle.wait_cycles, 3, 2.0):
                raise SystemExit("isolation: the cycle did not start")
            totals = {load: np.zeros(len(COUNTERS) + 2) for load in LOADS}
            for _ in range(rounds):
                for load in LOADS:
                    totals[load] += await asyncio.to_thread(_window, cycle, robot, load, seconds)
            realtime = cycle.realtime and reader_realtime
        finally:
            cycle.stop()
    finally:
        if network.bus is not None:
            network.disconnect()
        await sim.close()
    out: dict[str, Any] = {"isolation_seconds": seconds, "isolation_rounds": rounds,
                           "isolation_realtime": int(realtime)}
    for load, total in totals.items():
        out.update({f"isolation_{load}_{k}": int(v) for k, v in zip(COUNTERS, total)})
        out[f"isolation_{load}_windows_with_misses"] = int(total[-2])
        out[f"isolation_{load}_load_cpu_s"] = round(float(total[-1]), 3)
    return out


def _counters(cycle: CycleThread, robot: Robot) -> np.ndarray:
    return np.array([cycle.cycles, cycle.missed_deadlines, cycle.overruns,
                     robot.tpdo_late_cycles], dtype=float)


def _window(cycle: CycleThread, robot: Robot, load: str, seconds: float) -> np.ndarray:
    """The counters over ``seconds`` under ``load``, then whether any deadline was missed
    and the CPU seconds the load burned (its whole run, margin included)."""
    cpu: list[float] = []
    with _load(load, seconds + LOAD_MARGIN_S, cpu):
        before = _counters(cycle, robot)
        time.sleep(seconds)             # the window itself: what is measured
        delta = _counters(cycle, robot) - before
    return np.concatenate([delta, [float(delta[1] > 0), sum(cpu)]])


@contextlib.contextmanager
def _load(load: str, seconds: float, cpu: list[float]) -> Iterator[None]:
    """Yield once the load burns; on exit wait for it to end and append its CPU seconds."""
    if load == "none":
        yield
        return
    if load == "thread":
        def burn() -> None:
            t0 = time.thread_time()
            burn_cpu(seconds)
            cpu.append(time.thread_time() - t0)
        thread = threading.Thread(target=burn, name="isolation-load", daemon=True)
        thread.start()
        yield
        thread.join()
        return
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    proc = load_process(seconds)
    try:
        yield
    finally:
        proc.wait()
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu.append(after.ru_utime - before.ru_utime + after.ru_stime - before.ru_stime)
