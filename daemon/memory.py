"""Handing the heap that start-up freed back to the system.

Start-up (bring-up, each model's validation on probe inputs, onnxruntime's graph
optimisation) frees tens of MiB that glibc keeps in its arenas, and a daemon that runs for
days would sit at that high-water mark. ``malloc_trim(0)`` returns the free pages (RSS 156
→ 149 MiB with the five models of models_onnx/, docs/bench.md). Called once, before the
daemon says it is ready: it holds the allocator's locks while it walks the arenas, so it is
not done while the robot can be moving.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import time

import structlog

log = structlog.get_logger(__name__)


def trim_heap() -> bool:
    """True when memory was handed back; False where the C library has no malloc_trim."""
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    try:
        trim = ctypes.CDLL(name).malloc_trim
    except (OSError, AttributeError):                # not glibc (musl, macOS)
        return False
    t0 = time.monotonic()
    released = bool(trim(0))
    log.info("memory.trimmed", released=released, ms=round((time.monotonic() - t0) * 1e3, 2))
    return released
