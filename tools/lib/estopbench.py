"""E-stop latency: UDP STOP sent → quick-stop controlwords of all axes seen on the bus.

The observer is an independent python-can client of the simulator's hub, in this
process; latency is measured on this process's monotonic clock from just before the
``sendto`` to the reception of the last of the axes' RPDOs carrying quick stop (0x02).
The observer is the instrument (on the cart, a bus analyser with its own clock): it runs
under SCHED_FIFO above everything it measures, where allowed, so that it does not queue
for a core behind the system under test.

Each trial is also split with the daemon's record of its stop
(``status.safety.estop.last_stop_at_s``, ``last_stop_us``: the stop guard's when it made
the stop; CLOCK_MONOTONIC is one clock for every process): the way to the stop (the
datagram, the wake-up), the stop itself (latch, RPDOs, SYNC written), and the way from
there to the observer (the simulator's hub, which on the cart is the kernel's CAN stack,
and this process's parsing). ``to_bus`` ends at the hub's own timestamp of the last quick
stop (socketcand's frame time): when the simulated bus carried it to the drives.
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import can
import numpy as np

from daemon.client import ApiClient, ApiError, status_until
from daemon.realtime import request_fifo
from safety.pendant import PendantClient
from tools.lib.daemonproc import release_pendant

QUICK_STOP = 0x02
LOAD_S = 0.3          # CPU-bound load per trial, started just before the STOP
OBSERVER_PRIORITY = 90   # above the stop (80), the hub (78) and the cycle (75)


def _observer(status: dict[str, Any]) -> can.BusABC:
    ep = status["sim"]["can_endpoint"]
    bus = can.Bus(interface="socketcand", host=ep["host"], port=ep["port"],
                  channel=ep["channel"], tcp_tune=True)
    deadline = time.monotonic() + 5.0
    while bus.recv(0.5) is None:                 # forwarding starts ~50 ms after joining
        if time.monotonic() > deadline:
            raise SystemExit("the observer sees no traffic on the simulated bus")
    return bus


def _drain(bus: can.BusABC) -> None:
    while bus.recv(0) is not None:
        pass


def _wait_quick_stops(bus: can.BusABC, nodes: set[int], timeout: float
                      ) -> tuple[float, float, float] | None:
    """(monotonic time the last was received, the hub's wall-clock stamps of the first and
    the last: the hub stamps each frame as it parses it)."""
    seen: set[int] = set()
    first = last = 0.0
    deadline = time.monotonic() + timeout
    while seen != nodes:
        msg = bus.recv(max(0.0, deadline - time.monotonic()))
        if msg is None:
            return None
        node = msg.arbitration_id - 0x200
        if node in nodes and len(msg.data) >= 2 and msg.data[0] & 0x8F == QUICK_STOP \
                and msg.data[1] == 0:
            if not seen:
                first = msg.timestamp
            seen.add(node)
            last = msg.timestamp
    return time.monotonic(), first, last


@contextmanager
def _fifo(priority: int) -> Iterator[bool]:
    """This thread under SCHED_FIFO while the bench runs, as it was afterwards."""
    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        yield request_fifo(priority, "estop-observer")
    finally:
        os.sched_setscheduler(0, policy, param)


def _enable(client: ApiClient, key: bytes | None, attempts: int = 5) -> None:
    """ARM!, reset, enable; a fault latched under the previous trial's load is retried."""
    for attempt in range(attempts):
        try:
            release_pendant(client, key)
            client.call("reset")
            client.call("enable")
            return
        except ApiError:
            if attempt == attempts - 1:
                raise
            time.sleep(LOAD_S)                      # let the load thread finish first


def run_estop_bench(client: ApiClient, key: bytes | None, trials: int, load: bool
                    ) -> dict[str, float]:
    status = client.call("status")
    nodes = {a["node_id"] for a in status["axes"]}
    bus = _observer(status)
    pendant = PendantClient("127.0.0.1", status["safety"]["estop"]["port"], key)
    latencies, misses = [], 0
    parts: dict[str, list[float]] = {"to_daemon": [], "daemon": [], "written": [],
                                     "to_observer": [], "to_bus": [], "hub_wake": [],
                                     "hub_parse": []}
    tag = "load" if load else "idle"
    try:
        with _fifo(OBSERVER_PRIORITY) as realtime:
            for _ in range(trials):
                _enable(client, key)
                if load:
                    client.call("sim.load", {"seconds": LOAD_S})
                client.call("loop.reset_stats")          # a round trip: the load thread runs
                _drain(bus)
                wall_offset = time.time() - time.monotonic()
                t0 = time.monotonic()
                pendant.stop()
                seen = _wait_quick_stops(bus, nodes, 1.0)
                if seen is None:
                    misses += 1
                else:
                    t1, first, last = seen
                    latencies.append(t1 - t0)
                    parts["to_bus"].append(last - wall_offset - t0)
                    written = _split(_record_of_stop_after(client, t0), t0, t1, parts)
                    parts["hub_wake"].append(first - wall_offset - t0 - written)
                    parts["hub_parse"].append(last - first)
                if load:
                    time.sleep(LOAD_S)                   # the next trial starts unloaded
    finally:
        pendant.close()
        bus.shutdown()
    out: dict[str, float] = {f"estop_{tag}_trials": trials, f"estop_{tag}_missed": misses,
                             f"estop_{tag}_observer_realtime": int(realtime),
                             f"estop_{tag}_by_guard": int(_last_stop_by(client) == "stop guard"),
                             **_percentiles(f"estop_{tag}", latencies)}
    for name, values in parts.items():
        out.update(_percentiles(f"estop_{tag}_{name}", values))
    return out


def _last_stop_by(client: ApiClient) -> str | None:
    return client.call("status")["safety"]["estop"]["last_stop_by"]


def _record_of_stop_after(client: ApiClient, t0: float) -> dict[str, Any]:
    """status.safety.estop once it records a stop begun after ``t0``: the frames can reach
    the observer before the stop thread has written down its times."""
    def recorded(status: dict[str, Any]) -> bool:
        at = status["safety"]["estop"]["last_stop_at_s"]
        return at is not None and at >= t0
    status = status_until(client, recorded, timeout_s=5.0)
    if not recorded(status):
        raise RuntimeError("the daemon never recorded the stop the bus showed")
    return status["safety"]["estop"]


def _split(estop: dict[str, Any], t0: float, t1: float, parts: dict[str, list[float]]
           ) -> float:
    """One trial's parts from the daemon's record of the stop; returns ``written``."""
    began, took = estop["last_stop_at_s"], estop["last_stop_us"] * 1e-6
    parts["to_daemon"].append(began - t0)
    parts["daemon"].append(took)
    parts["written"].append(began + took - t0)
    parts["to_observer"].append(t1 - (began + took))
    return began + took - t0


def _percentiles(prefix: str, seconds: list[float]) -> dict[str, float]:
    arr = np.array(seconds) * 1e6 if seconds else np.array([np.nan])
    return {f"{prefix}_p50_us": float(np.percentile(arr, 50)),
            f"{prefix}_p99_us": float(np.percentile(arr, 99)),
            f"{prefix}_max_us": float(arr.max())}
