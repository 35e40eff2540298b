"""Real-time scheduling for the few threads whose wake-up latency is a safety figure.

SCHED_FIFO lets a woken thread take a core at once instead of waiting for the time-sharing
scheduler; it needs CAP_SYS_NICE or an RLIMIT_RTPRIO (deploy/desectd.service sets
LimitRTPRIO=90). Where it is refused the thread runs on at normal priority and says so in
the log: a missing privilege must never stop the daemon from starting.
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor

import structlog

log = structlog.get_logger(__name__)


def request_fifo(priority: int, what: str) -> bool:
    """Put the calling thread under SCHED_FIFO at ``priority`` (1-99; 0 = leave it);
    True if it now runs so."""
    return _set_fifo(0, priority, what)


def request_fifo_for(thread: threading.Thread, priority: int, what: str) -> bool:
    """The same for another, running thread (one a library started, such as python-can's
    bus reader): Linux schedules threads one by one, by their kernel id."""
    if thread.native_id is None:
        return False
    return _set_fifo(thread.native_id, priority, what)


def request_fifo_for_readers(notifier: object, priority: int, what: str) -> bool:
    """FIFO for every reader thread of a python-can ``Notifier`` (4.x keeps them in
    ``_readers``); False when there is none, or one was refused."""
    readers = getattr(notifier, "_readers", [])
    threads = [r for r in readers if isinstance(r, threading.Thread)]
    return bool(threads) and all(request_fifo_for(t, priority, what) for t in threads)


def name_os_threads() -> list[str]:
    """Give every running Python thread of this process its name at the OS level too
    (``/proc/self/task/TID/comm``, 15 bytes), so ``top -H``, ``ps -L`` and ``/proc`` tell the
    cycle from the bus reader and the recorder. Python sets only its own name; python-can's
    reader is named ``Notifier for bus ...`` and so shows as ``Notifier for b``. The main
    thread keeps the process's name (``ps``, ``pidof``, systemd show that one). Returns the
    names set; a thread gone meanwhile or a refused write is skipped."""
    named = []
    for thread in threading.enumerate():
        if thread.native_id is None or thread is threading.main_thread():
            continue
        if _name_os_thread(thread.native_id, thread.name):
            named.append(thread.name[:15])
    return named


def name_this_os_thread() -> None:
    """The calling thread's name at the OS level: for threads started after
    :func:`name_os_threads` ran, such as a pool's, which start on demand."""
    _name_os_thread(threading.get_native_id(), threading.current_thread().name)


def named_worker_pool() -> ThreadPoolExecutor:
    """asyncio's default executor (``to_thread``) with threads ``worker_N`` that show so in
    ``top -H`` from their start; asyncio's own are ``asyncio_N`` to Python only."""
    return ThreadPoolExecutor(thread_name_prefix="worker", initializer=name_this_os_thread)


def _name_os_thread(native_id: int, name: str) -> bool:
    try:
        with open(f"/proc/self/task/{native_id}/comm", "w") as comm:
            comm.write(name[:15])
    except OSError:                    # a thread gone meanwhile, or no /proc
        return False
    return True


def _set_fifo(tid: int, priority: int, what: str) -> bool:
    if priority <= 0:
        return False
    try:
        os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
    except (PermissionError, OSError) as exc:
        log.info("realtime.unavailable", thread=what, priority=priority, reason=str(exc))
        return False
    log.info("realtime.fifo", thread=what, priority=priority)
    return True
