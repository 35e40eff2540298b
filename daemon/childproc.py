"""Child processes that say they are ready with one JSON line on an inherited pipe.

The simulator (for the daemon) and the simulated bus (for the simulator) start so: the
parent passes ``--ready-fd N``, the child writes its endpoints there once it serves them.
"""

from __future__ import annotations

import asyncio
import json
import os
import subprocess
import sys
from typing import IO, Any


async def spawn_ready(cmd: list[str], what: str, timeout_s: float,
                      stdin: int | IO[Any] | None = subprocess.DEVNULL,
                      ) -> tuple[subprocess.Popen[bytes], dict[str, Any]]:
    """Start ``cmd --ready-fd N`` in a session of its own (a signal to the parent's process
    group must not end it before the parent has used it to stop what it runs); returns the
    process and its ready line, or raises RuntimeError naming ``what``."""
    read_fd, write_fd = os.pipe()
    proc = subprocess.Popen([*cmd, "--ready-fd", str(write_fd)], pass_fds=(write_fd,),
                            stdin=stdin, start_new_session=True)
    os.close(write_fd)
    try:
        line = await asyncio.wait_for(asyncio.to_thread(_read_line, read_fd), timeout_s)
    except (asyncio.TimeoutError, OSError):
        proc.kill()
        proc.wait()
        raise RuntimeError(f"{what} gave no ready line within {timeout_s} s") from None
    if not line:
        raise RuntimeError(f"{what} exited with {proc.wait()} before it was ready")
    return proc, json.loads(line)


async def terminate(proc: subprocess.Popen[bytes], timeout_s: float = 5.0) -> None:
    """SIGTERM, wait (off the loop), then SIGKILL if it did not go."""
    if proc.poll() is None:
        proc.terminate()
        try:
            await asyncio.to_thread(proc.wait, timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def announce_ready(ready: dict[str, Any], fd: int | None) -> None:
    """The child's side: the ready line on ``fd``, or on stdout without one."""
    line = json.dumps(ready) + "\n"
    if fd is None:
        sys.stdout.write(line)
        sys.stdout.flush()
        return
    with os.fdopen(fd, "w") as f:
        f.write(line)


def _read_line(fd: int) -> str:
    with os.fdopen(fd, "r") as f:
        return f.readline()
