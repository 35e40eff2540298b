"""A process's CPU time from /proc, for what its own clocks cannot see (a child, a daemon)."""

from __future__ import annotations

import os


def process_cpu_s(pid: int) -> float:
    """User + system CPU seconds of process ``pid`` so far; OSError when it is gone or there
    is no /proc. The command name (field 2) may hold spaces and parentheses, hence the split
    after its last ``)``."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
