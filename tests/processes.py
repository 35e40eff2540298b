"""Waiting for a process to end without polling: a pidfd turns readable when it does."""

from __future__ import annotations

import os
import select


def exit_event(pid: int) -> int | None:
    """A pidfd that turns readable when ``pid`` ends, also for a process that is not our child
    (a zombie counts as ended); None when it is gone already."""
    try:
        return os.pidfd_open(pid)
    except ProcessLookupError:
        return None


def ended(event: int | None, timeout_s: float) -> bool:
    return event is None or bool(select.select([event], [], [], timeout_s)[0])


def gone_within(pid: int, timeout_s: float) -> bool:
    event = exit_event(pid)
    try:
        return ended(event, timeout_s)
    finally:
        if event is not None:
            os.close(event)
