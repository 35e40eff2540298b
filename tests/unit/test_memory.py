"""daemon.memory: the heap start-up freed goes back to the system."""

from __future__ import annotations

import ctypes.util
import os

import pytest

from daemon import memory


def _rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def _has_malloc_trim() -> bool:
    name = ctypes.util.find_library("c")
    return name is not None and hasattr(ctypes.CDLL(name), "malloc_trim")


@pytest.mark.skipif(not _has_malloc_trim() or not os.path.exists("/proc/self/statm"),
                    reason="needs glibc's malloc_trim and /proc (Linux with glibc)")
def test_freed_heap_below_live_blocks_is_handed_back() -> None:
    # 100 KiB blocks come from the heap (under glibc's mmap threshold); a live block after
    # each keeps free() itself from shrinking the heap: only a trim returns the pages
    blocks = [(bytearray(100 * 1024), bytearray(64)) for _ in range(640)]
    for block in blocks:
        block[0][::4096] = b"\x01" * len(block[0][::4096])        # touch every page
    keep = [small for _, small in blocks]
    del blocks
    before = _rss_bytes()
    assert memory.trim_heap() is True
    assert before - _rss_bytes() > 32 * 1024 * 1024, (before, _rss_bytes())
    assert len(keep) == 640


def test_without_a_c_library_it_does_nothing(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(memory.ctypes.util, "find_library", lambda name: None)
    assert memory.trim_heap() is False
