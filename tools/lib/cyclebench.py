"""Cycle benchmark: period statistics of the running 250 Hz cycle, beside a bare-timer baseline.

The baseline runs the same hybrid sleep in this process before the daemon starts, so a
noisy machine (a VM whose vCPU stalls) shows up as such instead of as a daemon defect.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from daemon.client import ApiClient, ApiError
from daemon.cycle import _sleep_until
from daemon.procstat import process_cpu_s
from tools.lib.daemonproc import release_pendant


def timer_baseline(seconds: float, period_s: float) -> dict[str, float]:
    """Lateness of a bare hybrid-sleep loop at the cycle period: the machine's floor."""
    late = []
    t0 = time.monotonic() + period_s
    for k in range(int(seconds / period_s)):
        deadline = t0 + k * period_s
        _sleep_until(deadline)
        late.append(time.monotonic() - deadline)
    arr = np.array(late) * 1e6
    return {"timer_baseline_late_p50_us": float(np.percentile(arr, 50)),
            "timer_baseline_late_p99_us": float(np.percentile(arr, 99)),
            "timer_baseline_late_max_us": float(arr.max()),
            "timer_baseline_late_over_period": int((arr > period_s * 1e6).sum()),
            "timer_baseline_wakeups": int(arr.size)}


def _rss_mib(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def run_cycle_bench(client: ApiClient, seconds: float, key: bytes | None,
                    jog: bool = True) -> dict[str, Any]:
    """Reset, enable, keep the axes moving, and measure the cycle for ``seconds``."""
    status = client.call("status")
    pid = status["pid"]
    release_pendant(client, key)
    t0 = time.monotonic()
    client.call("reset")
    client.call("enable")
    enable_s = time.monotonic() - t0
    sim_info = client.call("sim.info") if "sim" in status else {}
    sim_pid = sim_info.get("pid")
    pids = {"daemon": pid, "sim": sim_pid, "bus": sim_info.get("bus_pid")}
    pids = {name: p for name, p in pids.items() if p}     # a real bus has no simulator
    client.call("loop.reset_stats")
    cpu0 = {name: process_cpu_s(p) for name, p in pids.items()}
    start = time.monotonic()
    rss_max = 0.0
    direction = 1
    bus_load = []
    while time.monotonic() - start < seconds:
        if jog:      # keep two sliders moving back and forth, as during teleoperation
            try:
                client.call("jog", {"axis": "prox_0", "counts": direction * 45056, "wait": True})
                client.call("jog", {"axis": "dist_45", "counts": direction * 45056, "wait": True})
            except ApiError:
                jog = False                  # a fault latched: keep measuring, report it
            direction = -direction
        else:
            client.call("status")
        rss_max = max(rss_max, _rss_mib(pid))
        if sim_pid:
            bus_load.append(client.call("sim.info")["bus"]["bus_load"])
    elapsed = time.monotonic() - start
    cpu1 = {name: process_cpu_s(p) for name, p in pids.items()}
    final = client.call("status")
    loop = final["loop"]
    result = {
        "cycle_seconds": elapsed,
        "cycle_rate_hz": loop["rate_hz"],
        "cycle_cycles": loop["cycles"],
        "cycle_overruns": loop["overruns"],
        "cycle_missed_deadlines": loop["missed_deadlines"],
        "cycle_period_p50_us": loop["period_p50_us"],
        "cycle_period_p99_us": loop["period_p99_us"],
        "cycle_period_max_us": loop["period_max_us"],
        "cycle_body_p99_us": loop["body_p99_us"],
        "cycle_faults": len(final["faults"]),
        "cycle_fault_messages": [f["message"] for f in final["faults"]],
        "bringup_s": status["bringup_s"],
        "enable_s": enable_s,
        "power_on_to_enabled_s": (status["bringup_s"] or 0.0) + enable_s,
        "daemon_rss_mib": rss_max,
        **{f"{name}_cpu_pct": 100.0 * (cpu1[name] - cpu0[name]) / elapsed for name in pids},
    }
    if bus_load:
        result["bus_load_pct_mean"] = 100.0 * float(np.mean(bus_load))
        result["bus_load_pct_max"] = 100.0 * float(np.max(bus_load))
    return result
