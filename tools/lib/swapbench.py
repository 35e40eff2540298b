"""Hot swaps under load: controller.activate while a controller drives the robot.

With a slow circle being tracked and a CPU-bound thread in the daemon (``sim.load``), the
active controller is swapped ``swaps`` times through the API. Reported: swaps done and how
long each took, the cycle's missed deadlines and overruns during the swap phase, and the
same over an equally long phase without swaps right before it (this VM misses deadlines by
itself, docs/bench.md, so the comparison is what shows the swaps' own cost), limit
violations and faults.
"""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np

from daemon.client import ApiClient
from tools.lib.daemonproc import ready_robot


def _loop(client: ApiClient) -> tuple[int, int, int, int]:
    loop = client.call("status")["loop"]
    return loop["cycles"], loop["missed_deadlines"], loop["overruns"], loop["tpdo_late_cycles"]


def run_swap_bench(client: ApiClient, key: bytes | None, swaps: int, load: bool = True
                   ) -> dict[str, Any]:
    ready_robot(client, key)
    names = [c["name"] for c in client.call("controller.list")
             if c["kind"] in ("jacobian", "mpc", "fnn", "lstm", "gru")]
    client.call("controller.activate", {"name": "jacobian"})
    client.call("move_to", {"pose": {"position": [0.0, 10.0, 0.0]}, "duration_s": 3.0})
    period = 4.0 + swaps * 0.25                 # long enough for both phases
    tracker = threading.Thread(target=lambda: client_track(client.path, period), daemon=True)
    tracker.start()
    if load:
        client.call("sim.load", {"seconds": period})
    for _ in range(1000):
        motion = client.call("status")["controller"]["motion"]
        if motion and motion["running"]:
            break
    else:
        raise SystemExit("the circle did not start: " + str(client.call("status")["faults"]))
    phase_s = swaps * 0.1
    c0 = _loop(client)
    t_end = time.monotonic() + phase_s
    while time.monotonic() < t_end:            # the same phase length, no swaps
        client.call("status")
    c1 = _loop(client)
    took = []
    for i in range(swaps):
        t0 = time.monotonic()
        client.call("controller.activate", {"name": names[(i + 1) % len(names)]})
        took.append(time.monotonic() - t0)
    c2 = _loop(client)
    status = client.call("status")
    tracker.join(period + 10.0)
    final = client.call("status")
    return {
        "swap_count": swaps, "swap_controllers": len(names),
        "swap_api_p50_ms": float(np.percentile(took, 50) * 1e3),
        "swap_api_max_ms": float(np.max(took) * 1e3),
        "swap_phase_cycles": c2[0] - c1[0],
        "swap_phase_missed_deadlines": c2[1] - c1[1],
        "swap_phase_overruns": c2[2] - c1[2],
        "swap_phase_tpdo_late_cycles": c2[3] - c1[3],
        "baseline_phase_cycles": c1[0] - c0[0],
        "baseline_phase_missed_deadlines": c1[1] - c0[1],
        "baseline_phase_overruns": c1[2] - c0[2],
        "baseline_phase_tpdo_late_cycles": c1[3] - c0[3],
        "swap_fallbacks": len(status["controller"]["fallbacks"]),
        "swap_faults": len(final["faults"]),
        "swap_fault_messages": [f["message"] for f in final["faults"]],
        "swap_motion_error": (final["controller"]["motion"] or {}).get("error"),
        "swap_under_load": int(load),
    }


def client_track(path: str, period: float) -> None:
    with ApiClient(path, timeout=period + 30.0) as c:
        c.call("track", {"trajectory": "circle", "size_mm": 3.0, "period_s": period},
               timeout=period + 30.0)
