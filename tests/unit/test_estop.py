"""The UDP pendant listener and the latch, with a recording stand-in for the drives."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from pathlib import Path

import pytest

from safety.estop import EstopLatch, PendantListener, StopPath
from safety.pendant import BEAT, CounterStore, PendantClient, Verifier, sign

KEY = bytes(range(32))


class Drives:
    """Counts stop sends and lets a test wait for the next one."""

    def __init__(self) -> None:
        self.stops = 0
        self.changed = threading.Condition()

    def send_stop(self) -> None:
        with self.changed:
            self.stops += 1
            self.changed.notify_all()

    def wait_stops(self, n: int, timeout: float = 5.0) -> bool:
        with self.changed:
            return self.changed.wait_for(lambda: self.stops >= n, timeout)


def wait_stat(listener: PendantListener, key: str, n: int, timeout: float = 5.0) -> bool:
    return listener.wait_for(lambda: listener.stats[key] >= n, timeout)


@pytest.fixture
def rig(tmp_path: Path) -> Iterator[tuple[PendantListener, Drives, EstopLatch, PendantClient]]:
    drives = Drives()
    latch = EstopLatch(keyed=True)
    store = CounterStore(tmp_path / "counter")
    listener = PendantListener("127.0.0.1", 0, Verifier(KEY, store.load()), store,
                               StopPath(latch, drives.send_stop, threading.Lock()))
    listener.start()
    client = PendantClient("127.0.0.1", listener.port, KEY)
    yield listener, drives, latch, client
    client.close()
    listener.close()


def test_latch_is_set_at_boot_and_needs_arm_when_keyed() -> None:
    latch = EstopLatch(keyed=True)
    assert latch.tripped and not latch.may_release()
    latch.arm()
    assert latch.may_release()
    latch.trip("again")                                   # a stop after the ARM! voids it
    assert not latch.may_release()
    assert EstopLatch(keyed=False).may_release()


def test_stop_datagram_stops_the_drives(rig) -> None:
    listener, drives, latch, client = rig
    latch.release()
    client.stop()
    assert drives.wait_stops(1)
    assert latch.tripped and latch.reason == "pendant STOP"


def test_stop_goes_through_while_the_send_lock_is_held(tmp_path: Path) -> None:
    """A cycle stuck mid-send holds the send lock: the stop path goes on after 2 ms (and
    gives up sending again after 50 ms more)."""
    drives = Drives()
    lock = threading.Lock()
    path = StopPath(EstopLatch(keyed=False), drives.send_stop, lock)
    lock.acquire()
    try:
        path.stop("test")
        assert drives.stops == 1
    finally:
        lock.release()


def test_arm_releases_only_after_the_stop(rig) -> None:
    listener, drives, latch, client = rig
    client.arm()
    assert wait_stat(listener, "arm", 1)
    assert latch.armed
    client.stop()
    assert drives.wait_stops(1)
    assert not latch.armed                                # ARM! must come after the stop
    client.arm()
    assert wait_stat(listener, "arm", 2)
    assert latch.armed


def test_forged_short_and_replayed_change_nothing_but_counters(rig) -> None:
    listener, drives, latch, client = rig
    client.beat()
    assert wait_stat(listener, "beat", 1)
    replay = sign(BEAT, listener.status()["last_counter"], KEY)
    forged = bytearray(sign(BEAT, 2**62, KEY))
    forged[-1] ^= 0xFF
    raw = client._sock
    for data in (replay, bytes(forged), b"BEA", b"x" * 44):
        raw.sendto(data, ("127.0.0.1", listener.port))
    assert wait_stat(listener, "rejected_short", 1)
    assert wait_stat(listener, "rejected_unknown", 1)
    assert wait_stat(listener, "rejected_forged", 1)
    assert wait_stat(listener, "rejected_replayed", 1)
    assert drives.stops == 0 and not latch.armed and listener.stats["beat"] == 1


def test_pendant_heartbeat_loss_stops(tmp_path: Path) -> None:
    drives = Drives()
    latch = EstopLatch(keyed=True)
    store = CounterStore(tmp_path / "c")
    listener = PendantListener("127.0.0.1", 0, Verifier(KEY), store,
                               StopPath(latch, drives.send_stop, threading.Lock()),
                               heartbeat_timeout_s=0.1)
    listener.start()
    client = PendantClient("127.0.0.1", listener.port, KEY)
    try:
        assert drives.wait_stops(1)                       # no BEAT since start: stop
        client.beat()
        assert wait_stat(listener, "beat", 1)
        assert drives.wait_stops(2)                       # and again once BEATs stop
        assert listener.stats["heartbeat_lost"] == 2
        assert "heartbeat lost" in latch.reason
    finally:
        client.close()
        listener.close()


def test_counter_is_persisted_before_acting(rig, tmp_path: Path) -> None:
    listener, drives, latch, client = rig
    counter = client.arm()
    assert wait_stat(listener, "arm", 1)
    assert CounterStore(tmp_path / "counter").load() == counter


def test_a_stop_guard_stop_is_latched_once_and_copied_only_when_its_bus_refused() -> None:
    from safety.estop import GUARD_STOP_REASON
    from safety.stopguard import GuardStop
    drives = Drives()
    latch = EstopLatch(keyed=False)
    latch.release()
    path = StopPath(latch, drives.send_stop, threading.Lock())
    path.after_guard(GuardStop(1, 12.5, 0.0002, sent=True))
    assert latch.tripped and latch.reason == GUARD_STOP_REASON and drives.stops == 0
    assert (path.last_stop_at, path.last_stop_s, path.last_stop_by) == (12.5, 0.0002, "stop guard")
    assert not latch.trip_for_guard(1, "seen by the cycle too")       # once per guard stop
    assert latch.trips == 1
    path.after_guard(GuardStop(2, 13.0, 0.001, sent=False))            # its bus refused
    assert drives.stops == 1 and latch.trips == 2


def test_a_stop_that_overtook_a_cycle_mid_send_goes_again_once_it_lets_go() -> None:
    """The cycle's frames, written after the stop's, would leave the last word to them."""
    drives = Drives()
    lock = threading.Lock()
    lock.acquire()                                        # a cycle in the middle of its send

    def send_stop() -> None:
        drives.send_stop()
        if drives.stops == 1:
            threading.Thread(target=lock.release).start()  # ... which then finishes
    StopPath(EstopLatch(keyed=False), send_stop, lock, overtake_wait_s=10.0).stop("test")
    assert drives.stops == 2 and not lock.locked()


def test_a_listener_that_never_started_closes_cleanly(tmp_path: Path) -> None:
    """A daemon whose start failed before the listener ran still shuts down."""
    store = CounterStore(tmp_path / "counter")
    listener = PendantListener("127.0.0.1", 0, Verifier(KEY, 0), store,
                               StopPath(EstopLatch(keyed=True), Drives().send_stop,
                                        threading.Lock()))
    listener.close()
