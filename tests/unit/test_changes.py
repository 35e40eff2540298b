"""ChangeSignal: a signal from any thread wakes every waiter in the loop; a waiter that
polls also sees a predicate that turned true without a signal, one that does not poll sees
it only at the next signal (and so never takes the loop's thread from the cycle meanwhile)."""

from __future__ import annotations

import asyncio
import threading

from daemon.changes import ChangeSignal


def _flip_in_thread(flag: threading.Event, changes: ChangeSignal | None) -> threading.Thread:
    def flip() -> None:
        flag.set()
        if changes is not None:
            changes.signal()
    thread = threading.Thread(target=flip)
    thread.start()
    return thread


def test_a_signal_from_another_thread_wakes_every_waiter() -> None:
    async def main() -> list[bool]:
        changes = ChangeSignal(asyncio.get_running_loop())
        flag = threading.Event()
        checked = 0
        all_checked = asyncio.Event()

        def flipped() -> bool:
            nonlocal checked
            checked += 1
            if checked == 3:
                all_checked.set()
            return flag.is_set()
        waiters = [asyncio.create_task(changes.wait(flipped, 30.0)) for _ in range(3)]
        await all_checked.wait()                    # all three have looked and now wait
        _flip_in_thread(flag, changes).join()
        return list(await asyncio.gather(*waiters))
    assert asyncio.run(main()) == [True, True, True]


def test_without_a_signal_only_a_polling_waiter_sees_the_change_before_its_timeout() -> None:
    async def main() -> tuple[bool, float, int, bool]:
        loop = asyncio.get_running_loop()
        changes = ChangeSignal(loop)
        flag = threading.Event()
        checks = 0

        first_check = asyncio.Event()

        def flipped() -> bool:
            nonlocal checks
            checks += 1
            first_check.set()
            return flag.is_set()
        t0 = loop.time()
        quiet = asyncio.create_task(changes.wait(flipped, 0.3))            # no poll
        await first_check.wait()                    # it has looked once and now waits
        _flip_in_thread(flag, None).join()          # true now, but nobody signalled
        polled = await changes.wait(flag.is_set, 30.0, poll_s=0.01)
        seen = await quiet
        return seen, loop.time() - t0, checks, polled
    seen, took, checks, polled = asyncio.run(main())
    assert polled is True
    # the quiet waiter slept through: one check at its start, the next only at its deadline
    assert seen is True and checks == 2 and took >= 0.3


def test_a_predicate_already_true_returns_at_once_and_a_timeout_says_false() -> None:
    async def main() -> tuple[bool, bool]:
        changes = ChangeSignal(asyncio.get_running_loop())
        return (await changes.wait(lambda: True, 0.0),
                await changes.wait(lambda: False, 0.05, poll_s=0.01))
    assert asyncio.run(main()) == (True, False)
