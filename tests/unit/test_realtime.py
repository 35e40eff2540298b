"""daemon.realtime: SCHED_FIFO for the calling thread where allowed, never a failed start."""

from __future__ import annotations

import os
import threading

import pytest

from daemon import realtime


def _in_thread(fn):
    """Run ``fn`` in a fresh thread (the policy is per thread) and return its result."""
    out: list = []
    t = threading.Thread(target=lambda: out.append(fn()))
    t.start()
    t.join(10)
    return out[0]


def test_zero_leaves_the_thread_as_it_is() -> None:
    def ask():
        return realtime.request_fifo(0, "test"), os.sched_getscheduler(0)
    assert _in_thread(ask) == (False, os.SCHED_OTHER)


def test_a_refused_request_runs_on_at_normal_priority(monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(*_args):
        raise PermissionError(1, "Operation not permitted")
    monkeypatch.setattr(realtime.os, "sched_setscheduler", refuse)
    assert _in_thread(lambda: realtime.request_fifo(80, "test")) is False


def test_a_granted_request_puts_only_the_calling_thread_under_fifo() -> None:
    def ask():
        granted = realtime.request_fifo(10, "test")
        return granted, os.sched_getscheduler(0)
    granted, policy = _in_thread(ask)
    assert policy == (os.SCHED_FIFO if granted else os.SCHED_OTHER)
    assert os.sched_getscheduler(0) == os.SCHED_OTHER          # this thread untouched


def test_another_running_thread_can_be_put_under_fifo_by_its_kernel_id() -> None:
    asked, done = threading.Event(), threading.Event()
    seen: list[int] = []

    def body() -> None:
        asked.wait(10)
        seen.append(os.sched_getscheduler(0))
        done.set()
    t = threading.Thread(target=body)
    t.start()
    try:
        granted = realtime.request_fifo_for(t, 10, "test")
    finally:
        asked.set()
        assert done.wait(10)
        t.join(10)
    assert seen == [os.SCHED_FIFO if granted else os.SCHED_OTHER]
    assert os.sched_getscheduler(0) == os.SCHED_OTHER          # the caller untouched


def test_every_python_thread_gets_its_name_at_the_os_level_too() -> None:
    ready, done = threading.Event(), threading.Event()
    thread = threading.Thread(target=lambda: (ready.set(), done.wait()), name="a-long-thread-name")
    thread.start()
    try:
        ready.wait()
        named = realtime.name_os_threads()
        with open(f"/proc/self/task/{thread.native_id}/comm") as comm:
            assert comm.read().strip() == "a-long-thread-n"          # the kernel keeps 15 bytes
        assert "a-long-thread-n" in named and "MainThread" not in named   # the process's name
        with open(f"/proc/self/task/{os.getpid()}/comm") as comm:
            assert comm.read().strip() != "MainThread"
    finally:
        done.set()
        thread.join()


def test_the_worker_pools_threads_are_named_at_the_os_level_as_they_start() -> None:
    def comm() -> str:
        with open(f"/proc/self/task/{threading.get_native_id()}/comm") as f:
            return f.read().strip()

    with realtime.named_worker_pool() as pool:
        assert pool.submit(comm).result(10) == "worker_0"
