"""The daemon's link to the simulator in sim mode: start ``desect-sim``, forward ``sim.*``.

:class:`SimProcess` runs ``desect-sim`` as its own process and talks to its control socket
over one connection kept open: ``status`` asks it for the twin's truth on every call, and a
connection per request cost both processes an accept, a task and a close each time.
"""

from __future__ import annotations

import asyncio
import itertools
import json
import subprocess
import sys
from typing import Any, Protocol

import structlog

from daemon.api import RpcError
from daemon.childproc import spawn_ready, terminate

log = structlog.get_logger(__name__)

# After the daemon dies the simulator lingers this long, so the drives can be seen to stop
# by themselves (SIGKILL test), then exits instead of leaking.
ORPHAN_EXIT_S = 10.0


class SimLink(Protocol):
    endpoint: dict[str, Any]

    async def fault(self, params: Any) -> dict[str, Any]: ...

    async def clear(self) -> dict[str, Any]: ...

    async def info(self) -> dict[str, Any]: ...

    async def truth(self) -> dict[str, Any]: ...

    async def close(self) -> None: ...


class SimProcess:
    """``desect-sim`` as a child process; its ready line tells the CAN endpoint."""

    def __init__(self, proc: subprocess.Popen[bytes], ready: dict[str, Any]) -> None:
        self._proc = proc
        self.endpoint = {"can_endpoint": ready["can_endpoint"],
                         "tracker_port": ready.get("tracker_port")}
        self._control = ready["control_socket"]
        self._ids = itertools.count(1)
        self._stream: tuple[asyncio.StreamReader, asyncio.StreamWriter] | None = None
        self._lock = asyncio.Lock()             # one request on the connection at a time

    @classmethod
    async def start(cls, config_path: str, timeout_s: float) -> SimProcess:
        cmd = [sys.executable, "-m", "hal.sim", "--config", config_path,
               "--orphan-exit-s", str(ORPHAN_EXIT_S)]
        proc, ready = await spawn_ready(cmd, "desect-sim", timeout_s)
        log.info("sim.process_ready", pid=proc.pid, **ready["can_endpoint"])
        return cls(proc, ready)

    async def _call(self, method: str, params: dict[str, Any] | None = None) -> Any:
        request: dict[str, Any] = {"jsonrpc": "2.0", "id": next(self._ids), "method": method}
        if params is not None:
            request["params"] = params
        async with self._lock:
            if self._stream is None:
                self._stream = await asyncio.open_unix_connection(self._control)
            reader, writer = self._stream
            try:
                writer.write(json.dumps(request).encode() + b"\n")
                await writer.drain()
                line = await reader.readline()
                if not line:
                    raise ConnectionError("the simulator closed its control socket")
                reply: dict[str, Any] = json.loads(line)
                if reply.get("id") != request["id"]:
                    raise ConnectionError(f"the simulator answered request {reply.get('id')} "
                                          f"to request {request['id']}")
            except BaseException:
                # failed, or cancelled by a caller's timeout mid-request: what is left on the
                # connection is unknown, so the next request opens a fresh one
                writer.close()
                self._stream = None
                raise
        if "error" in reply:
            raise RpcError(reply["error"]["code"], reply["error"]["message"])
        return reply["result"]

    async def fault(self, params: Any) -> dict[str, Any]:
        return await self._call("sim.fault", params)

    async def clear(self) -> dict[str, Any]:
        return await self._call("sim.clear")

    async def info(self) -> dict[str, Any]:
        return {**await self._call("sim.info"), "pid": self._proc.pid}

    async def truth(self) -> dict[str, Any]:
        """The twin's true tip pose only (``sim.truth``): light enough for every ``status``."""
        return await self._call("sim.truth")

    async def close(self) -> None:
        if self._stream is not None:
            self._stream[1].close()
            self._stream = None
        await terminate(self._proc)
