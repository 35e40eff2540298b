"""tools/bench socket: every round trip of every block is answered and timed, with the plain
socket and the lock-holding one, with and without the CPU-bound thread."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from tools.lib.socketbench import WAIT_S
from tools.lib.toolenv import ROOT


def test_each_kind_and_load_is_timed_and_answered(tmp_path: Path) -> None:
    out = tmp_path / "socket.json"
    done = subprocess.run([sys.executable, str(ROOT / "tools" / "bench"), "socket",
                           "--blocks", "1", "--json", str(out)],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    r = json.loads(out.read_text())
    assert r["socket_blocks"] == 1 and r["commit"]
    for kind in ("plain", "held"):
        for load in ("none", "thread"):
            p50, p99, top = (r[f"socket_{kind}_{load}_{q}_us"] for q in ("p50", "p99", "max"))
            assert 0 < p50 <= p99 <= top < WAIT_S * 1e6        # every answer came: none waited out


def test_no_blocks_is_a_usage_error() -> None:
    done = subprocess.run([sys.executable, str(ROOT / "tools" / "bench"), "socket",
                           "--blocks", "0"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert done.returncode != 0 and "--blocks" in done.stderr
