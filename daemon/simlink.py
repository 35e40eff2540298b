"""The daemon's link to the simulator in sim mode: start ``desect-sim``, forward ``sim.*``.

:class:`SimProcess` runs ``desect-sim`` as its own process and talks to its control socket.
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

    async def close(self) -> None: ...


class SimProcess:
    """``desect-sim`` as a child process; its ready line tells the CAN endpoint."""

    def __init__(self, proc: subprocess.Popen[bytes], ready: dict[str, Any]) -> None:
        self._proc = proc
        self.endpoint = {"can_endpoint": ready["can_endpoint"],
                         "tracker_port": ready.get("tracker_port")}
        self._control = ready["control_socket"]
        self._ids = itertools.count(1)

    @classmethod
    async def start(cls, config_path: str, timeout_s: float) -> SimProcess:
        cmd = [sys.executable, "-m", "hal.sim", "--config", config_path,
               "--orphan-exit-s", str(ORPHAN_EXIT_S)]
        proc, ready = await spawn_ready(cmd, "desect-sim", timeout_s)
        log.info("sim.process_ready", pid=proc.pid, **ready["can_endpoint"])
        return cls(proc, ready)

    async def _call(self, method: str, params: dict[str, Any] | None = None) -> Any:
        reader, writer = await asyncio.open_unix_connection(self._control)
        try:
            request: dict[str, Any] = {"jsonrpc": "2.0", "id": next(self._ids), "method": method}
            if params is not None:
                request["params"] = params
            writer.write(json.dumps(request).encode() + b"\n")
            await writer.drain()
            reply = json.loads(await reader.readline())
        finally:
            writer.close()
        if "error" in reply:
            raise RpcError(reply["error"]["code"], reply["error"]["message"])
        return reply["result"]

    async def fault(self, params: Any) -> dict[str, Any]:
        return await self._call("sim.fault", params)

    async def clear(self) -> dict[str, Any]:
        return await self._call("sim.clear")

    async def info(self) -> dict[str, Any]:
        return {**await self._call("sim.info"), "pid": self._proc.pid}

    async def close(self) -> None:
        await terminate(self._proc)
