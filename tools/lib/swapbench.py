"""Hot swaps under load: controller.activate while a controller drives the robot.

With a slow circle being tracked and a CPU-bound thread in the daemon (``sim.load``; or the
same load as a process beside it, or none), the active controller is swapped ``swaps`` times
through the API, in blocks of ``SWAPS_PER_BLOCK`` back to back. Each block of swaps is followed by a *control block* as long with no swap; the
cycle's counters are read at each block's ends. Why alternate: this VM misses deadlines by
itself (docs/bench.md) and how often drifts within minutes, so only blocks taken in turn
under the same load show what the swaps themselves cost. Why blocks, not one window per
swap: every counter read is a ``status`` call, which in sim mode also asks the simulator
for the twin's truth, and reading twice per swap was itself a load that missed cycles.
Reported: swaps done and how long each took, missed deadlines, overruns and late TPDOs in
both kinds of block, the swap blocks' excess over the control blocks' rate, fallbacks,
faults and whether the circle outlasted the blocks.
"""

from __future__ import annotations

import threading
import time
from functools import partial
from typing import Any, Callable

import numpy as np

from daemon.client import ApiClient, status_until
from daemon.cpuload import load_process
from tools.lib.daemonproc import ready_robot

COUNTERS = ("cycles", "missed_deadlines", "overruns", "tpdo_late_cycles")
SWAPS_PER_BLOCK = 10
SECONDS_PER_SWAP = 0.25            # the circle's period per swap: it outlasts the blocks
CIRCLE_START_WAIT_S = 30.0         # the daemon checks the circle's path before it starts it


def _loop(client: ApiClient) -> np.ndarray:
    loop = client.call("status")["loop"]
    return np.array([loop[k] for k in COUNTERS])


def _window(client: ApiClient, action: Callable[[], None]) -> np.ndarray:
    """The cycle's counters over ``action``: (cycles, missed, overruns, TPDO late)."""
    before = _loop(client)
    action()
    return _loop(client) - before


def _totals(prefix: str, windows: list[np.ndarray]) -> dict[str, int]:
    total = np.sum(windows, axis=0)
    out = {f"{prefix}_{k}": int(v) for k, v in zip(COUNTERS, total)}
    out[f"{prefix}_with_misses"] = sum(1 for w in windows if w[1] > 0)
    return out


LOADS = ("thread", "process", "none")


def run_swap_bench(client: ApiClient, key: bytes | None, swaps: int, load: str = "thread"
                   ) -> dict[str, Any]:
    """``load``: ``thread``, a CPU-bound thread in the daemon (``sim.load``: it shares the
    cycle's interpreter lock); ``process``, the same load as a process of its own beside
    the daemon (another program on the cart's PC: it only competes for a core); ``none``."""
    if swaps < 1:
        raise SystemExit("--swaps must be at least 1")
    if load not in LOADS:
        raise SystemExit(f"--load must be one of {', '.join(LOADS)}")
    ready_robot(client, key)
    names = [c["name"] for c in client.call("controller.list")
             if c["kind"] in ("jacobian", "mpc", "fnn", "lstm", "gru")]
    client.call("controller.activate", {"name": "jacobian"})
    client.call("move_to", {"pose": {"position": [0.0, 10.0, 0.0]}, "duration_s": 3.0})
    period = 4.0 + swaps * SECONDS_PER_SWAP
    tracker = threading.Thread(target=lambda: client_track(client.path, period), daemon=True)
    tracker.start()
    burner = None
    if load == "thread":
        client.call("sim.load", {"seconds": period})
    elif load == "process":
        burner = load_process(period)
    def running(status: dict[str, Any]) -> bool:
        motion = status["controller"]["motion"]
        return bool(motion and motion["running"])
    status = status_until(client, running, timeout_s=CIRCLE_START_WAIT_S)
    if not running(status):
        raise SystemExit("the circle did not start: " + str(status["faults"]))
    took: list[float] = []
    swapped: list[np.ndarray] = []
    control: list[np.ndarray] = []
    targets = [names[(i + 1) % len(names)] for i in range(swaps)]

    def swap_block(block: list[str]) -> None:
        for name in block:
            t0 = time.monotonic()
            client.call("controller.activate", {"name": name})
            took.append(time.monotonic() - t0)

    for first in range(0, swaps, SWAPS_PER_BLOCK):
        block = targets[first:first + SWAPS_PER_BLOCK]
        t0 = time.monotonic()
        swapped.append(_window(client, partial(swap_block, block)))
        control.append(_window(client, partial(time.sleep, time.monotonic() - t0)))
    still_driving = running(client.call("status"))
    tracker.join(period + 10.0)
    if burner is not None:
        burner.terminate()
        burner.wait(10.0)
    final = client.call("status")
    results: dict[str, Any] = {
        "swap_count": swaps, "swap_controllers": len(names),
        "swap_api_p50_ms": float(np.percentile(took, 50) * 1e3),
        "swap_api_max_ms": float(np.max(took) * 1e3),
        **_totals("swap_blocks", swapped), **_totals("control_blocks", control)}
    rate = results["control_blocks_missed_deadlines"] / max(results["control_blocks_cycles"], 1)
    results["swap_excess_missed_deadlines"] = round(
        results["swap_blocks_missed_deadlines"] - rate * results["swap_blocks_cycles"], 1)
    results.update({
        "swap_fallbacks": len(final["controller"]["fallbacks"]),
        "swap_faults": len(final["faults"]),
        "swap_fault_messages": [f["message"] for f in final["faults"]],
        "swap_motion_error": (final["controller"]["motion"] or {}).get("error"),
        "swap_under_load": int(load != "none"),
        "swap_load_in_process": int(load == "thread"),
        "swap_all_while_driving": int(still_driving),   # the circle outlasted the blocks
    })
    return results


def client_track(path: str, period: float) -> None:
    with ApiClient(path, timeout=period + 30.0) as c:
        c.call("track", {"trajectory": "circle", "size_mm": 3.0, "period_s": period},
               timeout=period + 30.0)
