"""The stop guard process against a real socketcand hub: STOP to the bus, the rest passed on,
the daemon's end seen, the send lock obeyed."""

from __future__ import annotations

import socket
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

from hal.sim.hub import CanHub
from safety.guardlink import GuardLink, GuardMessage
from safety.pendant import BEAT, sign
from safety.stopguard import GuardShared, GuardSpec

CHANNEL = "guard"
NODES = [1, 2, 3, 4, 5, 6, 7]
TARGETS = [10, -20, 30, -40, 50, -60, 123456]


class Bench:
    """A hub, an observer on it, and a guard on a bound pendant socket."""

    def __init__(self, tmp_path: Path) -> None:
        self.hub = CanHub()
        self.thread = self.hub.start_in_thread()
        self.observer = can.Bus(interface="socketcand", host="127.0.0.1", port=self.hub.port,
                                channel=CHANNEL, tcp_tune=True)
        assert self.hub.wait_for_forwarding(CHANNEL, 1, 5.0)
        self.udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.udp.bind(("127.0.0.1", 0))
        self.shared = GuardShared.create(tmp_path, len(NODES))
        self.shared.write_targets(TARGETS)
        self.spec = GuardSpec(bus={"interface": "socketcand", "host": "127.0.0.1",
                                   "port": self.hub.port, "channel": CHANNEL},
                              cob_ids=[0x200 + n for n in NODES], controlword=0x02,
                              shared=str(self.shared.path), overtake_wait_s=10.0)
        self.link = GuardLink.spawn(self.spec, self.udp, self.shared)
        self.pendant = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def send(self, data: bytes) -> None:
        self.pendant.sendto(data, self.udp.getsockname())

    def next_message(self) -> GuardMessage:
        message = self.link.receive(5.0)
        assert message is not None, "the guard passed nothing on"
        return message

    def frames(self, count: int) -> list[can.Message]:
        got = []
        while len(got) < count:
            msg = self.observer.recv(5.0)
            assert msg is not None, f"saw {len(got)} of {count} frames"
            got.append(msg)
        return got

    def close(self) -> None:
        if self.link.alive:
            self.link.close()
        self.shared.close()
        self.pendant.close()
        self.udp.close()
        self.observer.shutdown()
        self.hub.stop_in_thread()


@pytest.fixture
def bench(tmp_path: Path) -> Iterator[Bench]:
    b = Bench(tmp_path)
    try:
        yield b
    finally:
        b.close()


def _assert_quick_stops(frames: list[can.Message]) -> None:
    assert [f.arbitration_id for f in frames] == [0x200 + n for n in NODES] + [0x080]
    for frame, target in zip(frames, TARGETS):
        assert frame.data[:2] == b"\x02\x00"
        assert int.from_bytes(frame.data[2:6], "little", signed=True) == target
    assert len(frames[-1].data) == 0


def test_stop_goes_to_the_bus_then_to_the_daemon(bench: Bench) -> None:
    bench.send(b"STOP and anything after it")
    _assert_quick_stops(bench.frames(len(NODES) + 1))
    message = bench.next_message()
    assert message.datagram == b"STOP and anything after it"
    assert message.stop is not None and message.stop.number == 1 and message.stop.sent
    assert bench.shared.stops() == 1
    assert bench.hub.forwarding_clients(CHANNEL) == 1      # the guard receives nothing


def test_everything_else_is_passed_on_untouched_and_sends_nothing(bench: Bench) -> None:
    beat = sign(BEAT, 7, bytes(32))
    for data in (beat, b"garbage", b"ST0P"):
        bench.send(data)
        assert bench.next_message() == GuardMessage(data)
    bench.send(b"STOP")                                     # the first frames seen are these
    _assert_quick_stops(bench.frames(len(NODES) + 1))
    assert bench.shared.stops() == 1


def test_a_held_send_lock_delays_the_stop_and_it_goes_again_once_released(
        bench: Bench) -> None:
    """A cycle stuck mid-send: the stop goes after 2 ms, and again once the cycle's frames
    are out, so that the last word on the bus is the stop's."""
    cycle_side = GuardShared.open(bench.shared.path, len(NODES))   # another open: flock bites
    try:
        assert cycle_side.lock(5.0)
        bench.send(b"STOP")
        _assert_quick_stops(bench.frames(len(NODES) + 1))
    finally:
        cycle_side.unlock()
    try:
        _assert_quick_stops(bench.frames(len(NODES) + 1))
        assert bench.next_message().stop is not None
    finally:
        cycle_side.close()


def test_the_daemon_vanishing_stops_the_drives_and_ends_the_guard(bench: Bench) -> None:
    bench.link._sock.close()                    # what a killed daemon leaves: the link's end
    _assert_quick_stops(bench.frames(len(NODES) + 1))
    assert bench.link.proc.wait(5.0) == 0
    assert not bench.shared.path.exists()       # the guard removed what the daemon could not


def test_goodbye_ends_the_guard_without_a_stop(bench: Bench) -> None:
    path = bench.shared.path
    bench.link.close()
    assert bench.link.proc.returncode == 0 and not path.exists()
    assert bench.hub.stats(CHANNEL)["frames_total"] == 0


def test_a_guard_that_cannot_reach_the_bus_fails_to_start_clearly(tmp_path: Path) -> None:
    free = socket.socket()
    free.bind(("127.0.0.1", 0))
    port = free.getsockname()[1]
    free.close()                                 # nothing listens there now
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    udp.bind(("127.0.0.1", 0))
    shared = GuardShared.create(tmp_path, 1)
    spec = GuardSpec(bus={"interface": "socketcand", "host": "127.0.0.1", "port": port,
                          "channel": CHANNEL}, cob_ids=[0x201], controlword=2,
                     shared=str(shared.path))
    try:
        with pytest.raises(RuntimeError, match="the stop guard did not start"):
            GuardLink.spawn(spec, udp, shared)
    finally:
        udp.close()
        shared.close(remove=True)
