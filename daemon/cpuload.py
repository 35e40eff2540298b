"""A CPU-bound Python load for benchmarks: in a daemon thread (``sim.load``) it holds the
interpreter lock against the cycle; in a process of its own it only competes for a core."""

from __future__ import annotations

import subprocess
import sys
import time


def burn_cpu(seconds: float) -> None:
    """Pure-Python arithmetic for ``seconds`` (it never sleeps or waits on I/O)."""
    end = time.monotonic() + seconds
    x = 0
    while time.monotonic() < end:
        for i in range(1000):
            x += i * i


def load_process(seconds: float) -> subprocess.Popen[bytes]:
    """``python -m daemon.cpuload SECONDS``, returned once it says it burns."""
    proc = subprocess.Popen([sys.executable, "-m", "daemon.cpuload", str(seconds)],
                            stdout=subprocess.PIPE)
    assert proc.stdout is not None
    if proc.stdout.readline().strip() != b"burning":
        proc.kill()
        raise RuntimeError(f"the CPU load process did not start (exit code {proc.wait()})")
    return proc


if __name__ == "__main__":           # python -m daemon.cpuload SECONDS: says "burning", burns
    print("burning", flush=True)
    burn_cpu(float(sys.argv[1]))
