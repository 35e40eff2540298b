"""Key press → jog request → its reply, through the real ``tools/jog`` Application.

The robot is made ready (ARM!, reset, enable); the Application runs in a thread of this
process with a pipe input and a real VT100 output rendering into /dev/null (120 × 40), so
the screen's redraws cost what they cost in a terminal; its workers talk to the daemon over
two connections as in ``tools/jog``. Each press writes an arrow key's bytes to the pipe
(right, left, right, ...: the selected axis, prox_0, goes ±step and stays near its start);
the command connection is wrapped to time the moment the ``jog`` request is handed to the
socket and the moment its reply has been read. The next press follows once the reply is in
the UI and the axis is at rest again (checked on this process's own connection); the UI's
status poll (10 Hz) runs throughout. A fault on the way (this VM) is counted, reset and the
run goes on. Keys: docs/bench.md.
"""

from __future__ import annotations

import os
import threading
import time
from typing import Any

import numpy as np
from prompt_toolkit.data_structures import Size
from prompt_toolkit.input import create_pipe_input
from prompt_toolkit.output.vt100 import Vt100_Output

from daemon.client import ApiClient
from tools.lib.daemonproc import ready_robot
from tools.lib.jog.model import JogModel
from tools.lib.jog.tui import JogUI

RIGHT, LEFT = b"\x1b[C", b"\x1b[D"
TARGET_MS = 50.0
MISS_S = 5.0


class TimedClient:
    """An ApiClient that notes when each ``jog`` request went out and its reply came in."""

    def __init__(self, client: ApiClient) -> None:
        self._client = client
        self.path = client.path
        self.jogs: list[tuple[float, float, bool]] = []      # (sent, replied, ok)
        self._cond = threading.Condition()

    def call(self, method: str, params: Any = None, timeout: float | None = None) -> Any:
        if method != "jog":
            return self._client.call(method, params, timeout)
        sent = time.perf_counter()
        ok = False
        try:
            result = self._client.call(method, params, timeout)
            ok = True
            return result
        finally:
            replied = time.perf_counter()
            with self._cond:
                self.jogs.append((sent, replied, ok))
                self._cond.notify_all()

    def wait_jogs(self, n: int, timeout: float) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: len(self.jogs) >= n, timeout)

    def close(self) -> None:
        self._client.close()


def _wait(predicate: Any, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    pause = threading.Event()
    while not predicate():
        if time.monotonic() > deadline:
            raise SystemExit(f"jog bench: timed out waiting for {what}")
        pause.wait(0.01)


def _at_rest(client: ApiClient, name: str, goal: int | None) -> bool:
    axis = next(a for a in client.call("status")["axes"] if a["name"] == name)
    return goal is None or (axis["target_counts"] == goal
                            and abs(axis["position_counts"] - goal) <= 2)


def _stats(prefix: str, values_ms: list[float]) -> dict[str, float]:
    if not values_ms:
        return {}
    arr = np.asarray(values_ms)
    return {f"{prefix}_p50_ms": float(np.percentile(arr, 50)),
            f"{prefix}_p99_ms": float(np.percentile(arr, 99)),
            f"{prefix}_max_ms": float(arr.max())}


def run_jog_bench(client: ApiClient, key: bytes | None, presses: int, step: int = 500
                  ) -> dict[str, Any]:
    ready_robot(client, key)
    timed = TimedClient(ApiClient(client.path))
    status_client = ApiClient(client.path)
    devnull = open(os.devnull, "w")
    to_request: list[float] = []
    to_reply: list[float] = []
    round_trip: list[float] = []
    missed = failed = faults = 0
    try:
        with create_pipe_input() as inp:
            output = Vt100_Output(devnull, lambda: Size(rows=40, columns=120), term="xterm")
            ui = JogUI(timed, status_client, model=JogModel(step=step, jog_range=20 * step),
                       input=inp, output=output)
            ui.start_in_thread()
            try:
                m = ui.model
                _wait(lambda: m.state == "ENABLED" and m.axes
                      and all(a.goal is not None for a in m.axes), 30.0, "ENABLED in the UI")
                for i in range(presses):
                    n = len(timed.jogs)
                    t0 = time.perf_counter()
                    inp.send_bytes(RIGHT if i % 2 == 0 else LEFT)
                    if not timed.wait_jogs(n + 1, MISS_S):
                        missed += 1
                        why = ui.message
                        _wait(lambda: ui.jogs_in_flight == 0, 30.0, "a late jog")
                        if m.state != "ENABLED":      # a fault (this VM stalls): again
                            faults += 1
                            last = (client.call("status")["faults"] or [{}])[-1]
                            print(f"press {i}: state {m.state}: {last.get('message', why)}; "
                                  "reset, enable")
                            ready_robot(client, key)
                            _wait(lambda: m.state == "ENABLED" and m.axes
                                  and all(a.goal is not None for a in m.axes), 30.0,
                                  "ENABLED again")
                        elif missed > 10:
                            raise SystemExit(f"jog bench: presses without a jog: {why}")
                        continue
                    sent, replied, ok = timed.jogs[n]
                    failed += not ok
                    to_request.append((sent - t0) * 1e3)
                    to_reply.append((replied - t0) * 1e3)
                    round_trip.append((replied - sent) * 1e3)
                    # the UI has taken the reply (goal known) and the axis is at rest before
                    # the next press: a reversal mid-move can fault the daemon (docs/bench.md)
                    _wait(lambda: ui.jogs_in_flight == 0, 10.0, "the reply in the UI")
                    if ok:
                        _wait(lambda: _at_rest(client, m.axes[0].name, m.axes[0].goal), 10.0,
                              "the axis at rest")
            finally:
                ui.exit()
    finally:
        timed.close()
        status_client.close()
        devnull.close()
    return {"jog_presses": presses, "jog_missed": missed, "jog_failed": failed,
            "jog_faults": faults,
            "jog_step_counts": step,
            **_stats("jog_press_to_request", to_request),
            **_stats("jog_press_to_reply", to_reply),
            **_stats("jog_request_to_reply", round_trip),
            "jog_press_to_request_over_target": int(sum(v > TARGET_MS for v in to_request)),
            "jog_target_ms": TARGET_MS}
