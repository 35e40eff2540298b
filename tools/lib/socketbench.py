"""``tools/bench socket``: what giving up the interpreter lock around a socket call costs.

The cycle's path from a deadline to its TPDOs in miniature: a FIFO thread sends a SYNC-sized
frame to an echo process (another FIFO process, as the simulated drives are), which answers
with seven; a FIFO reader thread waits in ``select``, reads them and sets an event, which
the sender waits on. Round trips are timed with the plain socket and with
:class:`hal.bus.LockHoldingSocket` (its send and its read of data already there keep the
lock), with and without a CPU-bound Python thread in the process, in alternating blocks
(this VM's speed drifts within minutes). Without FIFO (not root) every thread runs at normal
priority and the numbers say less.
"""

from __future__ import annotations

import select
import socket
import subprocess
import sys
import threading
import time
from typing import Any

import numpy as np

from daemon.cpuload import burn_cpu
from daemon.realtime import request_fifo
from daemon.service import SWITCH_INTERVAL_S
from hal.bus import LockHoldingSocket

SYNC = b"< send 080 0 >"
ANSWERS = 7                      # the drives' TPDOs to one SYNC
BLOCK = 250                      # round trips per block
GAP_S = 0.003                    # between round trips: a cycle's idle part
WAIT_S = 0.05                    # a lost answer counts as this long a round trip
ECHO = f"""
import socket, sys
from daemon.realtime import request_fifo
request_fifo(77, "echo")
s = socket.create_connection(("127.0.0.1", int(sys.argv[1])))
s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
while data := s.recv(4096):
    s.sendall(data * {ANSWERS})
"""


class _Link:
    """The echo process and this process's reader thread on one TCP connection."""

    def __init__(self) -> None:
        server = socket.create_server(("127.0.0.1", 0))
        self.echo = subprocess.Popen([sys.executable, "-c", ECHO, str(server.getsockname()[1])])
        self.plain, _ = server.accept()
        server.close()
        self.plain.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.held = LockHoldingSocket(self.plain)
        self.use: Any = self.plain
        self.answered = threading.Event()
        self._closing = False
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        request_fifo(74, "socket-bench-reader")
        while not self._closing:
            sock = self.use
            if select.select([sock], [], [], 0.1)[0]:
                if not sock.recv(1024):
                    return
                self.answered.set()

    def round_trip(self) -> float:
        self.answered.clear()
        t0 = time.perf_counter()
        self.use.sendall(SYNC)
        self.answered.wait(WAIT_S)
        return time.perf_counter() - t0

    def close(self) -> None:
        self._closing = True
        self._reader.join(1.0)
        self.plain.close()
        self.echo.wait(5.0)


def run_socket_bench(blocks: int) -> dict[str, Any]:
    if blocks < 1:
        raise SystemExit("socket: --blocks must be at least 1")
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    results: dict[str, Any] = {"socket_blocks": blocks, "socket_round_trips_per_block": BLOCK}
    times: dict[str, list[float]] = {}
    link = _Link()
    burning = threading.Event()
    stop = threading.Event()

    def burn() -> None:               # in short bursts: it stops within 5 ms of its block
        while not stop.is_set():
            burning.wait()
            burn_cpu(0.005)

    burner = threading.Thread(target=burn, daemon=True)
    burner.start()
    results["socket_realtime"] = int(request_fifo(75, "socket-bench-sender"))
    try:
        for _ in range(blocks):
            for load in ("none", "thread"):
                (burning.set if load == "thread" else burning.clear)()
                for kind in ("plain", "held"):
                    link.use = link.plain if kind == "plain" else link.held
                    samples = times.setdefault(f"{kind}_{load}", [])
                    for _ in range(BLOCK):
                        samples.append(link.round_trip())
                        time.sleep(GAP_S)
    finally:
        stop.set()
        burning.set()                 # let the burner see the stop
        link.close()
    for key, samples in times.items():
        us = np.asarray(samples) * 1e6
        for q in (50, 90, 99):
            results[f"socket_{key}_p{q}_us"] = round(float(np.percentile(us, q)), 1)
        results[f"socket_{key}_max_us"] = round(float(us.max()), 1)
    return results
