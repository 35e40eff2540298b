"""Tests for the socketcand-subset CAN hub, driven through python-can's real client."""

from __future__ import annotations

import asyncio
import logging
import random
import socket
import threading
from collections.abc import Callable, Iterator

import can
import canopen
import pytest
from canopen import objectdictionary as cod

from hal.sim.hub import CanHub, HubThread, frame_bits

pytestmark = pytest.mark.timeout(60)

WAIT_S = 5.0


def wait_until(hub: CanHub, condition: Callable[[], bool], timeout: float = WAIT_S) -> bool:
    """Wait for ``condition``, re-checked whenever the hub sees a frame or a client change."""
    return hub.wait_until(condition, timeout)


class FakeClock:
    """Manually advanced monotonic clock so window expiry is deterministic."""

    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


class RawClient:
    """Bare TCP client for sending what python-can never would."""

    def __init__(self, port: int, rcvbuf: int | None = None) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        if rcvbuf is not None:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        self.sock.settimeout(WAIT_S)
        self.sock.connect(("127.0.0.1", port))
        self._buf = b""
        assert self.next_message() == "< hi >"

    def send(self, data: bytes) -> None:
        self.sock.sendall(data)

    def next_message(self) -> str:
        """Return the next complete ``< ... >`` message from the hub."""
        while b">" not in self._buf:
            chunk = self.sock.recv(65536)
            if not chunk:
                raise ConnectionError("hub closed the connection")
            self._buf += chunk
        end = self._buf.index(b">")
        msg, self._buf = self._buf[: end + 1], self._buf[end + 1 :]
        return msg.decode("ascii").strip()

    def command(self, line: str) -> str:
        self.send(line.encode("ascii"))
        return self.next_message()

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def make_bus(hub: CanHub) -> Iterator[Callable[..., can.BusABC]]:
    buses: list[can.BusABC] = []

    def factory(channel: str = "x", target: CanHub | None = None) -> can.BusABC:
        h = target or hub
        bus = can.Bus(
            interface="socketcand", host="127.0.0.1", port=h.port, channel=channel, tcp_tune=True
        )
        buses.append(bus)
        return bus

    yield factory
    for bus in buses:
        bus.shutdown()


def _msg(can_id: int, data: bytes, extended: bool) -> can.Message:
    return can.Message(arbitration_id=can_id, data=data, is_extended_id=extended)


def _assert_same(rx: can.Message | None, tx: can.Message) -> None:
    assert rx is not None, f"frame {tx} not received"
    assert rx.arbitration_id == tx.arbitration_id
    assert rx.is_extended_id == tx.is_extended_id
    assert bytes(rx.data) == bytes(tx.data)
    assert rx.dlc == len(tx.data)


FRAMES = [
    (0x181, b"", False),
    (0x7FF, bytes(range(1, 9)), False),
    (0x000, b"\x00" * 8, False),
    (0x1FFFFFFF, b"", True),
    (0x0012345, bytes([0xFF, 0x00, 0x10, 0x0A, 0xA0, 0x01, 0xFE, 0x7F]), True),
]


def test_frames_both_ways_and_channel_isolation(hub: CanHub, make_bus) -> None:
    a, b = make_bus("x"), make_bus("x")
    c, d = make_bus("y"), make_bus("y")
    assert hub.wait_for_forwarding("x", 2, WAIT_S)
    assert hub.wait_for_forwarding("y", 2, WAIT_S)

    for can_id, data, ext in FRAMES:
        tx = _msg(can_id, data, ext)
        a.send(tx)
        _assert_same(b.recv(WAIT_S), tx)
        reply = _msg(can_id ^ 1, data[::-1], ext)
        b.send(reply)
        # a's first frame is b's reply: proves a never got its own frame back.
        _assert_same(a.recv(WAIT_S), reply)

    # Every frame on "x" has been written to all its receivers (b got them all),
    # so if "y" leaked, c would see those before this marker.
    marker = _msg(0x555, b"\x55", False)
    d.send(marker)
    _assert_same(c.recv(WAIT_S), marker)
    assert hub.stats("x")["frames_total"] == 2 * len(FRAMES)
    assert hub.stats("y")["frames_total"] == 1


def test_canopen_sdo_round_trip(hub: CanHub) -> None:
    def make_od() -> cod.ObjectDictionary:
        od = cod.ObjectDictionary()
        number = cod.ODVariable("setpoint", 0x2000, 0)
        number.data_type = cod.UNSIGNED32
        number.default = 0
        od.add_object(number)
        text = cod.ODVariable("label", 0x2001, 0)
        text.data_type = cod.VISIBLE_STRING
        text.default = ""
        od.add_object(text)
        return od

    server_net, client_net = canopen.Network(), canopen.Network()
    kwargs = dict(interface="socketcand", host="127.0.0.1", port=hub.port, channel="co",
                  tcp_tune=True)
    server_net.connect(**kwargs)
    client_net.connect(**kwargs)
    try:
        local = canopen.LocalNode(5, make_od())
        server_net.add_node(local)
        remote = canopen.RemoteNode(5, make_od())
        client_net.add_node(remote)
        assert hub.wait_for_forwarding("co", 2, WAIT_S)

        remote.sdo[0x2000].raw = 0xDEADBEEF  # expedited download
        assert local.sdo[0x2000].raw == 0xDEADBEEF
        assert remote.sdo[0x2000].raw == 0xDEADBEEF  # expedited upload
        label = "continuum robot segment 3"  # > 4 bytes: segmented transfer
        remote.sdo[0x2001].raw = label
        assert local.sdo[0x2001].raw == label
        assert remote.sdo[0x2001].raw == label
    finally:
        client_net.disconnect()
        server_net.disconnect()


def test_frame_bits_formula() -> None:
    assert frame_bits(8) == 135  # classic worst-case figures
    assert frame_bits(0) == 55
    assert frame_bits(8, extended=True) == 160
    assert frame_bits(0, extended=True) == 80
    for n in range(9):
        assert frame_bits(n) == 47 + 8 * n + (34 + 8 * n - 1) // 4
        assert frame_bits(n, True) == 67 + 8 * n + (54 + 8 * n - 1) // 4
    with pytest.raises(ValueError):
        frame_bits(9)


def test_bus_load_accounting_and_window() -> None:
    clock = FakeClock()
    hub = CanHub(bitrate=500_000, clock=clock)
    hub.start_in_thread()
    buses = []
    try:
        for _ in range(2):
            buses.append(can.Bus(interface="socketcand", host="127.0.0.1", port=hub.port,
                                 channel="load", tcp_tune=True))
        tx = buses[0]
        plan = [(10, 8, False), (5, 0, False), (3, 8, True), (2, 0, True)]
        for count, n, ext in plan:
            for i in range(count):
                tx.send(_msg(0x100 + i, bytes(n), ext))
        total = sum(c for c, _, _ in plan)
        assert wait_until(hub, lambda: hub.stats("load")["frames_total"] == total)

        stats = hub.stats("load")
        expected_bits = sum(c * frame_bits(n, ext) for c, n, ext in plan)
        assert stats["bus_load"] == pytest.approx(expected_bits / 500_000)
        assert stats["frames_per_s"] == total
        assert stats["frames_dropped"] == 0
        assert stats["clients"] == 2
        assert hub.stats_all()["load"] == stats

        clock.now += 1.001  # everything falls out of the 1 s window
        stats = hub.stats("load")
        assert stats["frames_per_s"] == 0
        assert stats["bus_load"] == 0
        assert stats["frames_total"] == total
    finally:
        for bus in buses:
            bus.shutdown()
        hub.stop_in_thread()


def test_unknown_channel_reads_idle(hub: CanHub) -> None:
    assert hub.stats("nobody") == {
        "frames_total": 0, "frames_dropped": 0, "frames_per_s": 0, "bus_load": 0, "clients": 0,
    }
    assert "nobody" not in hub.stats_all()


def test_drop_probability(hub: CanHub, make_bus) -> None:
    a, b = make_bus("x"), make_bus("x")
    assert hub.wait_for_forwarding("x", 2, WAIT_S)

    hub.set_drop_probability("x", 1.0)
    for i in range(20):
        a.send(_msg(0x200 + i, b"\x01", False))
    assert wait_until(hub, lambda: hub.stats("x")["frames_total"] == 20)
    assert hub.stats("x")["frames_dropped"] == 20

    hub.set_drop_probability("x", 0.0)
    sent = [_msg(0x300 + i, bytes([i]), False) for i in range(50)]
    for tx in sent:
        a.send(tx)
    for tx in sent:  # first frame b sees is the first p=0 frame: all 20 were lost
        _assert_same(b.recv(WAIT_S), tx)
    assert hub.stats("x")["frames_dropped"] == 20
    assert hub.stats("x")["frames_total"] == 70


def test_partial_drop_is_seeded_and_shared_by_receivers(hub: CanHub, make_bus) -> None:
    a, b, c = make_bus("p"), make_bus("p"), make_bus("p")
    assert hub.wait_for_forwarding("p", 3, WAIT_S)
    hub.set_drop_probability("p", 0.5, seed=1234)
    n = 200
    for i in range(n):
        a.send(_msg(0x400, i.to_bytes(2, "big"), False))
    assert wait_until(hub, lambda: hub.stats("p")["frames_total"] == n)
    hub.set_drop_probability("p", 0.0)
    marker = _msg(0x7FE, b"", False)
    a.send(marker)

    def collect(bus: can.BusABC) -> list[bytes]:
        got = []
        while (rx := bus.recv(WAIT_S)) is not None and rx.arbitration_id != marker.arbitration_id:
            got.append(bytes(rx.data))
        assert rx is not None, "marker not received"
        return got

    got_b, got_c = collect(b), collect(c)
    assert got_b == got_c  # a lost frame is lost for every receiver
    dropped = hub.stats("p")["frames_dropped"]
    assert dropped == n - len(got_b)
    assert 0 < dropped < n
    rng = random.Random(1234)
    assert dropped == sum(rng.random() < 0.5 for _ in range(n))


@pytest.mark.parametrize("p", [-0.1, 1.1, float("nan")])
def test_drop_probability_rejects_out_of_range(hub: CanHub, p: float) -> None:
    with pytest.raises(ValueError):
        hub.set_drop_probability("x", p)


def test_garbage_gets_errors_and_bus_keeps_working(hub: CanHub, make_bus) -> None:
    a, b = make_bus("x"), make_bus("x")
    raw = RawClient(hub.port)
    try:
        assert raw.command("< blah >") == "< error unknown command >"
        assert raw.command("< echo >") == "< echo >"
        assert raw.command("< send 123 1 1 >").startswith("< error")  # no channel open
        assert raw.command("< rawmode >").startswith("< error")  # no channel open

        raw.send(random.Random(42).randbytes(400))
        raw.send(b"\n< echo >")  # resynchronises on the next well-formed command
        errors = 0
        while (msg := raw.next_message()) != "< echo >":
            assert msg.startswith("< error"), msg
            errors += 1
        assert errors >= 1

        assert raw.command("< open >").startswith("< error")
        assert raw.command("< open x y >").startswith("< error")
        assert raw.command("< open x >") == "< ok >"
        assert raw.command("< open x >").startswith("< error")  # already open
        for bad in [
            "< send zzz 1 00 >",
            "< send 800 0 >",  # standard id out of range
            "< send 20000000 0 >",  # extended id out of range
            "< send 12345 0 >",  # neither 3 nor 8 digits
            "< send 123 9 1 2 3 4 5 6 7 8 9 >",
            "< send 123 2 1 >",
            "< send 123 2 01 >",  # canonical digits, too few bytes for the dlc
            "< send 123 1 01 02 >",  # and too many
            "< send 123 1 100 >",
            "< send 123 1 -1 >",
            "< send 0x1 0 >",
            "< send 123 >",
            "< rawmode now >",
            "<>",
            "garbage < echo >",
        ]:
            reply = raw.command(bad)
            assert reply.startswith("< error"), (bad, reply)
        assert raw.next_message() == "< echo >"  # the command after "garbage" still ran
        raw.send(b"< \xff\xfe >")
        assert raw.next_message().startswith("< error")
        raw.send(b"<" + b"a" * 5000)
        assert raw.next_message() == "< error command too long >"

        assert hub.wait_for_forwarding("x", 2, WAIT_S)
        raw.send(b"< send 123 2 a b >")  # the misbehaving client may still talk
        for bus in (a, b):
            _assert_same(bus.recv(WAIT_S), _msg(0x123, b"\x0a\x0b", False))
        tx = _msg(0x18FF50E5, b"\x01\x02", True)
        b.send(tx)
        _assert_same(a.recv(WAIT_S), tx)
    finally:
        raw.close()


def test_frames_sent_during_forward_delay_are_held_for_the_newcomer() -> None:
    hub = CanHub(forward_delay=0.3)
    hub.start_in_thread()
    try:
        late = RawClient(hub.port)
        assert late.command("< open x >") == "< ok >"
        assert late.command("< rawmode >") == "< ok >"
        sender = RawClient(hub.port)
        assert sender.command("< open x >") == "< ok >"
        sender.send(b"< send 123 1 ab >")
        assert wait_until(hub, lambda: hub.stats("x")["frames_total"] == 1)
        assert hub.forwarding_clients("x") == 0          # still inside the handshake guard
        assert hub.wait_for_forwarding("x", 1, WAIT_S)
        # The frame sent during the delay arrives once forwarding starts, not lost.
        frame = late.command("< echo >")
        assert frame.startswith("< frame 123 ") and frame.endswith(" AB >"), frame
        late.close()
        sender.close()
        assert wait_until(hub, lambda: hub.stats("x")["clients"] == 0)
    finally:
        hub.stop_in_thread()


def test_disconnected_client_is_removed(hub: CanHub, make_bus) -> None:
    a, b = make_bus("x"), make_bus("x")
    assert hub.wait_for_forwarding("x", 2, WAIT_S)
    assert hub.stats("x")["clients"] == 2
    b.shutdown()
    assert wait_until(hub, lambda: hub.stats("x")["clients"] == 1)
    assert hub.forwarding_clients("x") == 1
    a.send(_msg(0x1, b"", False))  # sending with nobody listening is fine
    assert wait_until(hub, lambda: hub.stats("x")["frames_total"] == 1)


def test_slow_client_is_disconnected_without_stalling_others(
    caplog: pytest.LogCaptureFixture,
) -> None:
    caplog.set_level(logging.WARNING, logger="hal.sim.hub")
    hub = CanHub(max_client_buffer=64 * 1024)
    hub.start_in_thread()
    try:
        slow = RawClient(hub.port, rcvbuf=4096)  # never reads after the handshake
        assert slow.command("< open s >") == "< ok >"
        assert slow.command("< rawmode >") == "< ok >"
        good = RawClient(hub.port)
        assert good.command("< open s >") == "< ok >"
        assert good.command("< rawmode >") == "< ok >"
        assert hub.wait_for_forwarding("s", 2, WAIT_S)

        received = [0]
        stop_reading = threading.Event()

        def drain() -> None:  # counts frame terminators; fast enough to keep up
            good.sock.settimeout(0.2)
            while not stop_reading.is_set():
                try:
                    received[0] += good.sock.recv(1 << 20).count(b">")
                except TimeoutError:
                    continue

        reader = threading.Thread(target=drain, daemon=True)
        reader.start()
        blaster = RawClient(hub.port)
        assert blaster.command("< open s >") == "< ok >"
        burst, sent = 10_000, 0
        # Kernel socket buffers absorb a few MB before the hub's own buffer grows.
        while hub.stats("s")["clients"] == 3 and sent < 100 * burst:
            blaster.send(b"< send 123 8 1 2 3 4 5 6 7 8 >" * burst)
            sent += burst
            wait_until(hub, lambda: hub.stats("s")["frames_total"] == sent)
        assert hub.stats("s")["clients"] == 2, "slow client was never disconnected"
        assert hub.forwarding_clients("s") == 1
        assert "slow reader" in caplog.text
        assert wait_until(hub, lambda: received[0] == sent, timeout=30), (received[0], sent)
        stop_reading.set()
        reader.join(WAIT_S)
        for client in (slow, good, blaster):
            client.close()
    finally:
        hub.stop_in_thread()


def test_loopback_only_and_lifecycle_errors() -> None:
    for host in ("0.0.0.0", "localhost", "192.168.1.10"):
        with pytest.raises(ValueError):
            asyncio.run(CanHub(host=host).start())
        with pytest.raises(ValueError):
            CanHub(host=host).start_in_thread()
    with pytest.raises(RuntimeError):
        _ = CanHub().port
    with pytest.raises(ValueError):
        CanHub(bitrate=0)


def test_async_api() -> None:
    async def scenario() -> None:
        hub = CanHub()
        await hub.start()
        reader, writer = await asyncio.open_connection("127.0.0.1", hub.port)
        assert await reader.readexactly(6) == b"< hi >"
        writer.write(b"< open v >")
        assert await reader.readexactly(6) == b"< ok >"
        assert hub.stats("v")["clients"] == 1
        await hub.stop()  # drops the connection
        try:
            assert await reader.read() == b""
        except ConnectionResetError:
            pass  # abort() may reset instead of FIN; either way it is gone
        writer.close()

    asyncio.run(scenario())


def test_stop_leaves_no_threads_or_listener() -> None:
    before = set(threading.enumerate())
    hub = CanHub()
    runner = HubThread(hub)
    with runner:
        port = runner.port
        bus = can.Bus(interface="socketcand", host="127.0.0.1", port=port, channel="x",
                      tcp_tune=True)
        assert hub.wait_for_forwarding("x", 1, WAIT_S)
        assert set(threading.enumerate()) - before  # the hub thread
    # Stopped with a client still connected: the hub must drop it, not hang.
    bus.shutdown()
    assert set(threading.enumerate()) == before
    assert hub.stats("x")["clients"] == 0
    with pytest.raises(ConnectionRefusedError):
        socket.create_connection(("127.0.0.1", port), timeout=WAIT_S).close()
