"""The daemon's socketcand bus: corked frames leave in one write; the hub answers likewise."""

from __future__ import annotations

import dataclasses
import socket
import threading

import can
import pytest

from daemon.config import load_config
from hal.bus import CorkingSocketcandBus, LockHoldingSocket, corked, open_bus
from hal.sim.hub import CanHub

pytestmark = pytest.mark.timeout(60)

WAIT_S = 5.0


def _bus_config(hub: CanHub, interface: str = "socketcand"):
    bus = load_config("config/sim.toml").bus
    return dataclasses.replace(bus, interface=interface, channel="x", port=hub.port)


def test_corked_frames_wait_for_the_end_and_other_threads_do_not(hub: CanHub) -> None:
    sender = open_bus(_bus_config(hub))
    receiver = can.Bus(interface="socketcand", host="127.0.0.1", port=hub.port, channel="x",
                       tcp_tune=True)
    try:
        assert isinstance(sender, CorkingSocketcandBus)
        assert hub.wait_for_forwarding("x", 2, WAIT_S)
        with corked(sender):
            for k in range(3):
                sender.send(can.Message(arbitration_id=0x201 + k, data=[k], is_extended_id=False))
            stop = threading.Thread(target=sender.send, args=(
                can.Message(arbitration_id=0x081, data=[0x80], is_extended_id=False),))
            stop.start()                            # an e-stop's frame: not held by the cork
            stop.join()
            first = receiver.recv(WAIT_S)
            assert first is not None and first.arbitration_id == 0x081
        got = [receiver.recv(WAIT_S) for _ in range(3)]
        assert [m.arbitration_id for m in got if m is not None] == [0x201, 0x202, 0x203]
        assert [bytes(m.data) for m in got if m is not None] == [b"\x00", b"\x01", b"\x02"]
    finally:
        sender.shutdown()
        receiver.shutdown()


def test_a_second_thread_corks_on_its_own_inside_anothers_cork(hub: CanHub) -> None:
    """The stop path corks its quick stops while a hung cycle may be inside its own cork."""
    sender = open_bus(_bus_config(hub))
    receiver = can.Bus(interface="socketcand", host="127.0.0.1", port=hub.port, channel="x",
                       tcp_tune=True)

    def stop_frames() -> None:
        with corked(sender):
            for k in range(7):
                sender.send(can.Message(arbitration_id=0x201 + k, data=[0x02, 0],
                                        is_extended_id=False))
            sender.send(can.Message(arbitration_id=0x080, data=[], is_extended_id=False))

    try:
        assert hub.wait_for_forwarding("x", 2, WAIT_S)
        with corked(sender):
            sender.send(can.Message(arbitration_id=0x301, data=[0x0F], is_extended_id=False))
            stop = threading.Thread(target=stop_frames)
            stop.start()
            stop.join()
            got = [receiver.recv(WAIT_S) for _ in range(8)]     # the stop's, at once
            assert [m.arbitration_id for m in got if m is not None] == [
                *range(0x201, 0x208), 0x080]
        last = receiver.recv(WAIT_S)
        assert last is not None and last.arbitration_id == 0x301     # the first cork's, after
    finally:
        sender.shutdown()
        receiver.shutdown()


def test_corked_is_a_no_op_on_other_buses() -> None:
    bus = can.Bus(interface="virtual", channel="cork-test")
    listener = can.Bus(interface="virtual", channel="cork-test")
    try:
        with corked(bus):
            bus.send(can.Message(arbitration_id=0x123, data=[1], is_extended_id=False))
            msg = listener.recv(WAIT_S)             # went at once
        assert msg is not None and msg.arbitration_id == 0x123
    finally:
        bus.shutdown()
        listener.shutdown()


def test_frames_one_read_of_a_client_brings_reach_a_receiver_in_one_write(hub: CanHub) -> None:
    """The seven TPDOs that answer a SYNC, sent in one write: one write to each receiver, in
    order, so the reader wakes once for them."""
    receiver = socket.create_connection(("127.0.0.1", hub.port), timeout=WAIT_S)
    sender = socket.create_connection(("127.0.0.1", hub.port), timeout=WAIT_S)
    try:
        for sock, rawmode in ((receiver, True), (sender, False)):
            assert sock.recv(64) == b"< hi >"
            sock.sendall(b"< open x >")
            assert sock.recv(64) == b"< ok >"
            if rawmode:
                sock.sendall(b"< rawmode >")
                assert sock.recv(64) == b"< ok >"
        assert hub.wait_for_forwarding("x", 1, WAIT_S)
        (client,) = [c for c in hub._clients if c.forwarding]
        writes: list[bytes] = []
        write = client.writer.write
        client.writer.write = lambda data: (writes.append(data), write(data))  # type: ignore
        sender.sendall(b"".join(f"< send {0x181 + k:03X} 1 {k:02X} >".encode()
                                for k in range(7)))
        data = b""
        while data.count(b">") < 7:
            data += receiver.recv(65536)
        assert len(writes) == 1 and writes[0] == data
        assert data.count(b"< frame 18") == 7, data
        assert [data.find(f"< frame 18{k + 1} ".encode()) for k in range(7)] == sorted(
            data.find(f"< frame 18{k + 1} ".encode()) for k in range(7))
    finally:
        receiver.close()
        sender.close()

def test_the_lock_holding_socket_sends_whole_what_the_socket_cannot_take_at_once() -> None:
    a, b = socket.socketpair()
    a.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4096)
    data = bytes(range(256)) * 4096                  # 1 MiB: far more than one send takes
    got = bytearray()

    def read_all() -> None:
        while chunk := b.recv(65536):
            got.extend(chunk)

    reader = threading.Thread(target=read_all)
    reader.start()
    LockHoldingSocket(a).sendall(data)
    a.close()
    reader.join(WAIT_S)
    assert bytes(got) == data
    b.close()


def test_the_lock_holding_socket_reads_what_is_there_waits_for_more_and_sees_the_end() -> None:
    a, b = socket.socketpair()
    sock = LockHoldingSocket(b)
    a.sendall(b"< frame >")
    assert sock.recv(1024) == b"< frame >"                  # there already: read at once
    later = threading.Thread(target=a.sendall, args=(b"< next >",))
    later.start()
    assert sock.recv(1024) == b"< next >"                   # nothing there: waits, as a socket
    later.join()
    a.close()
    assert sock.recv(1024) == b""                           # the peer closed
    assert sock.fileno() == b.fileno() and sock.getsockname() == b.getsockname()
    b.close()


def test_an_error_on_the_lock_holding_socket_is_the_plain_sockets() -> None:
    a, b = socket.socketpair()
    b.close()
    with pytest.raises(BrokenPipeError):
        LockHoldingSocket(a).sendall(b"x" * 100)
    a.close()
