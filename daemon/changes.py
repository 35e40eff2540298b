"""Change signals from the daemon's threads to the waiters in its event loop.

The cycle, the runner and the pendant change state in their own threads; the API's waits
(``enable``, ``move_to``, ``controller.activate`` ...) and the status push sleep in the
event loop until something changed. One future per change, resolved and replaced when a
signal comes, wakes every waiter at once; a waiter checks its predicate and awaits the
present future with no step between, so a change can never fall between the two.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable


class ChangeSignal:
    """``signal`` from any thread; ``next`` and ``wait`` in the loop it was made in."""

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop
        self._future: asyncio.Future[None] = loop.create_future()

    def signal(self) -> None:
        """Thread-safe: every present waiter wakes (a closed loop has none)."""
        if not self._loop.is_closed():
            self._loop.call_soon_threadsafe(self._broadcast)

    def _broadcast(self) -> None:
        done, self._future = self._future, self._loop.create_future()
        done.set_result(None)

    async def next(self, timeout: float) -> None:
        """Return at the next signal, or after ``timeout`` seconds."""
        try:
            await asyncio.wait_for(asyncio.shield(self._future), timeout)
        except asyncio.TimeoutError:
            pass

    async def wait(self, predicate: Callable[[], bool], timeout: float,
                   poll_s: float | None = None) -> bool:
        """Until ``predicate()`` holds (True) or ``timeout`` passed (False). It is re-checked
        at every signal, and every ``poll_s`` too unless that is None: a predicate that can
        turn true without a signal (an axis come to rest) needs the poll; one that only turns
        true together with a signal (a state change, a motion's end) does not, and a waiter
        that does not poll leaves the loop's thread asleep while it waits, instead of
        taking the interpreter lock from the cycle every poll."""
        deadline = time.monotonic() + timeout
        while not predicate():
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            await self.next(left if poll_s is None else min(left, poll_s))
        return True
