"""The simulated drive as a canopen master sees it on the bus.

Each test starts a :class:`~hal.sim.simulator.Simulator` on its own python-can ``virtual``
channel and talks to it through a second ``canopen.Network`` with ``RemoteNode``s. What is
checked is what LocalNode alone does not do (canopen.md §1.3, §7.2): Elmo-like unsafe
defaults, boot-up after a remote reset, NMT gating, PDO remapping, SYNC-latched RPDOs and
TPDOs on SYNC, the CiA 402 state machine, CSP, soft limits, the 0x1016 heartbeat consumer,
EMCY bookkeeping, the following-error fault and fault injection.

No sleeps: frames are awaited on conditions, SYNC cycles are sent by the test itself, and
behaviour that runs on the simulator's own clock is polled with a deadline.
"""

from __future__ import annotations

import dataclasses
import math
import struct
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import canopen
import pytest
from canopen.sdo import SdoAbortedError, SdoCommunicationError, SdoVariable

from daemon.config import load_config
from hal.cia402 import State, decode
from hal.sim.drive import EDS_PATH
from hal.sim.simulator import BusTransport, Simulator

pytestmark = pytest.mark.timeout(30)

REPO = Path(__file__).resolve().parents[2]
SIM_TOML = REPO / "config" / "sim.toml"
MASTER_ID = 127
WAIT_S = 3.0

S = State
NMT_BOOT, NMT_STOPPED, NMT_OPERATIONAL, NMT_PREOP = 0, 4, 5, 127
# 0x6502 bit per mode of operation (canopen.md §3.3)
MODE_SUPPORT_BIT = {1: 0, 2: 1, 3: 2, 4: 3, 6: 5, 7: 6, 8: 7, 9: 8, 10: 9}


def wait_for(pred: Callable[[], Any], timeout: float = WAIT_S, what: str = "condition") -> Any:
    """Poll ``pred`` until it returns something truthy; fail after ``timeout``."""
    pause = threading.Event()
    deadline = time.monotonic() + timeout
    while True:
        value = pred()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        pause.wait(0.002)


def t_min(d: float, v: float, a: float) -> float:
    d = abs(d)
    return d / v + v / a if d >= v * v / a else 2.0 * math.sqrt(d / a)


class Frames:
    """Raw frames received on one COB-ID, with arrival times; waits are condition waits."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self.items: list[tuple[float, bytes]] = []

    def __call__(self, can_id: int, data: bytearray, timestamp: float) -> None:
        with self._cond:
            self.items.append((time.monotonic(), bytes(data)))
            self._cond.notify_all()

    def __len__(self) -> int:
        with self._cond:
            return len(self.items)

    def data(self) -> list[bytes]:
        with self._cond:
            return [d for _, d in self.items]

    def wait(self, pred: Callable[[list[tuple[float, bytes]]], Any], timeout: float = WAIT_S,
             what: str = "frame") -> list[tuple[float, bytes]]:
        with self._cond:
            if not self._cond.wait_for(lambda: pred(self.items), timeout):
                raise AssertionError(f"timed out waiting for {what}; got {self.items[-5:]}")
            return list(self.items)

    def wait_count(self, n: int, timeout: float = WAIT_S) -> list[tuple[float, bytes]]:
        return self.wait(lambda items: len(items) >= n, timeout, f"{n} frames")

    def wait_data(self, data: bytes, after: int = 0, timeout: float = WAIT_S) -> float:
        """Arrival time of the first frame equal to ``data`` at position >= ``after``."""
        items = self.wait(lambda items: any(d == data for _, d in items[after:]), timeout,
                          f"frame {data.hex()}")
        return next(t for t, d in items[after:] if d == data)

    def quiet_for(self, seconds: float) -> bool:
        """True when no new frame arrives within ``seconds`` (an absence check)."""
        with self._cond:
            n = len(self.items)
            return not self._cond.wait_for(lambda: len(self.items) > n, seconds)

    def emcy_codes(self) -> list[int]:
        return [struct.unpack_from("<H", d)[0] for d in self.data()]


class Bench:
    def __init__(self, sim: Simulator, net: canopen.Network) -> None:
        self.sim = sim
        self.net = net
        self._nodes: dict[int, canopen.RemoteNode] = {}

    # ------------------------------------------------------------------ SDO
    def node(self, nid: int) -> canopen.RemoteNode:
        if nid not in self._nodes:
            node = canopen.RemoteNode(nid, str(EDS_PATH))
            self.net.add_node(node)
            self._nodes[nid] = node
        return self._nodes[nid]

    def _var(self, nid: int, index: int, sub: int) -> Any:
        obj = self.node(nid).sdo[index]
        return obj[sub] if sub or not isinstance(obj, SdoVariable) else obj

    def read(self, nid: int, index: int, sub: int = 0) -> int:
        return self._var(nid, index, sub).raw

    def write(self, nid: int, index: int, value: int, sub: int = 0) -> None:
        self._var(nid, index, sub).raw = value

    def sw(self, nid: int) -> int:
        return self.read(nid, 0x6041)

    def state(self, nid: int) -> State:
        return decode(self.sw(nid))

    def cw(self, nid: int, value: int) -> State:
        self.write(nid, 0x6040, value)
        return self.state(nid)

    def enable_by_sdo(self, nid: int) -> None:
        assert self.cw(nid, 0x06) is S.READY_TO_SWITCH_ON
        assert self.cw(nid, 0x07) is S.SWITCHED_ON
        assert self.cw(nid, 0x0F) is S.OPERATION_ENABLED

    def wait_state(self, nid: int, state: State, timeout: float = WAIT_S) -> None:
        wait_for(lambda: self.state(nid) is state, timeout, f"node {nid} in {state.name}")

    def expect_no_sdo_answer(self, nid: int) -> None:
        node = self.node(nid)
        node.sdo.RESPONSE_TIMEOUT = 0.05
        try:
            with pytest.raises(SdoCommunicationError):
                node.sdo[0x1000].raw
        finally:
            node.sdo.RESPONSE_TIMEOUT = 0.3

    # ------------------------------------------------------------------ frames
    def frames(self, cob_id: int) -> Frames:
        f = Frames()
        self.net.subscribe(cob_id, f)
        return f

    def nmt(self, nid: int, state: str) -> None:
        self.node(nid).nmt.state = state

    def master_heartbeat(self) -> None:
        self.net.send_message(0x700 + MASTER_ID, [NMT_OPERATIONAL])

    # ------------------------------------------------------------------ PDO
    def map_pdos(self, nid: int, rpdo_trans: int = 1, tpdo_trans: int = 1) -> Frames:
        """RPDO1 = controlword + target, TPDO1 = statusword + position, via canopen's PDO
        API (SDO writes to 0x1400/0x1600/0x1800/0x1A00). Returns the TPDO1 capture."""
        node = self.node(nid)
        node.rpdo.read()
        node.tpdo.read()
        node.rpdo[1].clear()
        node.rpdo[1].add_variable(0x6040)
        node.rpdo[1].add_variable(0x607A)
        node.rpdo[1].trans_type = rpdo_trans
        node.rpdo[1].enabled = True
        node.tpdo[1].clear()
        node.tpdo[1].add_variable(0x6041)
        node.tpdo[1].add_variable(0x6064)
        node.tpdo[1].trans_type = tpdo_trans
        node.tpdo[1].enabled = True
        node.rpdo.save()
        node.tpdo.save()
        return self.frames(0x180 + nid)

    def rpdo(self, nid: int, cw: int, target: int = 0) -> None:
        self.net.send_message(0x200 + nid, struct.pack("<Hi", cw, target))

    def sync(self, tpdo: Frames | None = None) -> tuple[int, int] | None:
        """One SYNC; with ``tpdo``, wait for the TPDO it triggers and return (sw, position)."""
        n = len(tpdo) if tpdo is not None else 0
        self.net.sync.transmit()
        if tpdo is None:
            return None
        _, data = tpdo.wait_count(n + 1)[n]
        return struct.unpack("<Hi", data)

    def round_trip(self, nid: int) -> None:
        """An SDO exchange: every frame sent before it has been handled by the simulator
        (one notifier thread, in order) and its answers have been dispatched here."""
        self.read(nid, 0x1000)


@pytest.fixture
def bench() -> Iterator[Bench]:
    channel = f"test-sim-{uuid.uuid4().hex}"
    cfg = load_config(SIM_TOML)
    cfg = dataclasses.replace(cfg, bus=dataclasses.replace(cfg.bus, interface="virtual",
                                                           channel=channel))
    sim = Simulator(cfg, BusTransport({"interface": "virtual", "channel": channel}))
    # Short notifier cycles and shutdown timeouts keep set-up and tear-down fast.
    sim.network.NOTIFIER_CYCLE = 0.02
    sim.network.NOTIFIER_SHUTDOWN_TIMEOUT = 0.1
    net = canopen.Network()
    net.NOTIFIER_CYCLE = 0.02
    net.NOTIFIER_SHUTDOWN_TIMEOUT = 0.1
    sim.start()
    try:
        net.connect(interface="virtual", channel=channel)
        try:
            yield Bench(sim, net)
        finally:
            net.disconnect()
    finally:
        sim.stop()


# ============================================================================ defaults
def test_unconfigured_elmo_defaults(bench: Bench) -> None:
    assert sorted(bench.sim.drives) == [1, 2, 3, 4, 5, 6, 7]
    for nid in (1, 4, 7):
        assert bench.read(nid, 0x6007) == 0               # no action on connection loss
        assert bench.read(nid, 0x1016, 1) == 0            # no heartbeat consumer
        assert bench.read(nid, 0x1029, 1) == 1            # no state change on comm error
        assert bench.read(nid, 0x1018, 1) == 0x9A         # Elmo vendor id
        assert bench.read(nid, 0x1000) == 0x00020192      # servo drive, profile 402
        assert bench.read(nid, 0x1017) == 0               # no heartbeat until configured
        assert bench.read(nid, 0x6061) == 0               # no mode selected
        assert bench.read(nid, 0x1001) == 0 and bench.read(nid, 0x603F) == 0
        assert bench.state(nid) is S.SWITCH_ON_DISABLED
        # Elmo-like PDO defaults, not the CiA 402 predefined set
        assert bench.read(nid, 0x1600, 1) == 0x60400010
        assert bench.read(nid, 0x1A00, 1) == 0x60410010
        assert bench.read(nid, 0x1800, 2) == 0


# ============================================================================ NMT
def test_broadcast_reset_communication_boots_every_drive(bench: Bench) -> None:
    bench.write(1, 0x1017, 10)
    bench.write(1, 0x1016, (MASTER_ID << 16) | 100, sub=1)
    bench.write(1, 0x6007, 3)                             # application area
    boots = {nid: bench.frames(0x700 + nid) for nid in range(1, 8)}
    boots[1].wait_data(bytes([NMT_PREOP]))                # heartbeat running
    marks = {nid: len(f) for nid, f in boots.items()}
    bench.net.nmt.send_command(0x82)
    for nid, frames in boots.items():
        frames.wait_data(b"\x00", after=marks[nid])
    # communication area back to the EDS, application area kept, still answering SDO
    assert bench.read(1, 0x1017) == 0
    assert bench.read(1, 0x1016, 1) == 0
    assert bench.read(1, 0x6007) == 3
    n = len(boots[1])
    assert boots[1].quiet_for(0.05), "heartbeat still produced after 0x1017 was reset"
    # reset node also resets the application area
    bench.node(1).nmt.send_command(0x81)
    boots[1].wait_data(b"\x00", after=n)
    assert bench.read(1, 0x6007) == 0
    bench.round_trip(7)                                   # the command reached every drive
    for nid in range(2, 8):                               # addressed to node 1 only
        assert boots[nid].data().count(b"\x00") == 1, nid


def test_sdo_in_preop_no_sdo_in_stopped(bench: Bench) -> None:
    hb = bench.frames(0x702)
    bench.write(2, 0x1017, 10)
    hb.wait_data(bytes([NMT_PREOP]))
    assert bench.read(2, 0x1018, 1) == 0x9A               # SDO in PRE-OPERATIONAL
    n = len(hb)
    bench.nmt(2, "STOPPED")
    hb.wait_data(bytes([NMT_STOPPED]), after=n)
    bench.expect_no_sdo_answer(2)
    assert bench.read(3, 0x1018, 1) == 0x9A               # only node 2 is stopped
    n = len(hb)
    bench.nmt(2, "OPERATIONAL")
    hb.wait_data(bytes([NMT_OPERATIONAL]), after=n)
    assert bench.read(2, 0x1018, 1) == 0x9A


def test_rpdo_ignored_until_operational_and_in_stopped(bench: Bench) -> None:
    tpdo = bench.map_pdos(1)
    bench.rpdo(1, 0x06)                                   # PRE-OPERATIONAL: ignored
    bench.sync()
    bench.round_trip(1)
    assert bench.state(1) is S.SWITCH_ON_DISABLED
    assert len(tpdo) == 0, "TPDO sent in PRE-OPERATIONAL"
    bench.nmt(1, "OPERATIONAL")
    bench.rpdo(1, 0x06)
    bench.sync(tpdo)
    assert bench.state(1) is S.READY_TO_SWITCH_ON
    bench.nmt(1, "STOPPED")
    bench.rpdo(1, 0x07)                                   # STOPPED: ignored too
    bench.sync()
    bench.nmt(1, "OPERATIONAL")
    assert bench.state(1) is S.READY_TO_SWITCH_ON
    sw, _ = bench.sync(tpdo)                              # nothing was latched in STOPPED
    assert decode(sw) is S.READY_TO_SWITCH_ON
    assert bench.state(1) is S.READY_TO_SWITCH_ON


# ============================================================================ PDO
def test_remapped_tpdo_on_every_sync_with_statusword_and_position(bench: Bench) -> None:
    tpdo = bench.map_pdos(3)
    bench.nmt(3, "OPERATIONAL")
    bench.round_trip(3)
    assert len(tpdo) == 0, "a synchronous TPDO without SYNC"
    for k in range(5):
        sw, pos = bench.sync(tpdo)
        assert decode(sw) is S.SWITCH_ON_DISABLED and sw & 0x0200
        assert pos == 0
    bench.round_trip(3)
    assert len(tpdo) == 5                                 # exactly one per SYNC
    assert all(len(d) == 6 for d in tpdo.data())
    # the mapping reads back as written
    assert bench.read(3, 0x1A00, 0) == 2
    assert bench.read(3, 0x1A00, 1) == 0x60410010 and bench.read(3, 0x1A00, 2) == 0x60640020
    assert bench.read(3, 0x1600, 2) == 0x607A0020


def test_tpdo_transmission_type_n_is_every_nth_sync(bench: Bench) -> None:
    tpdo = bench.map_pdos(2, tpdo_trans=3)
    bench.nmt(2, "OPERATIONAL")
    for _ in range(9):
        bench.sync()
        bench.round_trip(2)
    assert len(tpdo) == 3


def test_sync_rpdo_is_latched_until_the_next_sync(bench: Bench) -> None:
    tpdo = bench.map_pdos(4)
    bench.nmt(4, "OPERATIONAL")
    bench.rpdo(4, 0x06)
    assert bench.state(4) is S.SWITCH_ON_DISABLED         # latched, not applied yet
    sw, _ = bench.sync(tpdo)
    # the TPDO of this SYNC was sampled before the latched command took effect ...
    assert decode(sw) is S.SWITCH_ON_DISABLED
    assert bench.state(4) is S.READY_TO_SWITCH_ON         # ... which it did at the SYNC
    sw, _ = bench.sync(tpdo)
    assert decode(sw) is S.READY_TO_SWITCH_ON             # answered in the next TPDO
    # one buffer per RPDO: the latest frame before a SYNC wins, earlier ones are not applied
    bench.rpdo(4, 0x00)                                   # would disable (7) ...
    bench.rpdo(4, 0x07)                                   # ... but this one replaces it
    bench.sync(tpdo)
    assert bench.state(4) is S.SWITCHED_ON


def test_rpdo_cob_id_change_is_followed_and_the_old_id_dropped(bench: Bench) -> None:
    nid = 3
    tpdo = bench.map_pdos(nid)
    node = bench.node(nid)
    node.rpdo[1].cob_id = 0x2E0 + nid
    node.rpdo[1].save()
    assert bench.read(nid, 0x1400, 1) & 0x7FF == 0x2E0 + nid
    bench.nmt(nid, "OPERATIONAL")
    bench.net.send_message(0x200 + nid, struct.pack("<Hi", 0x06, 0))    # the old COB-ID
    bench.sync(tpdo)
    assert bench.state(nid) is S.SWITCH_ON_DISABLED
    bench.net.send_message(0x2E0 + nid, struct.pack("<Hi", 0x06, 0))    # the new one
    bench.sync(tpdo)
    assert bench.state(nid) is S.READY_TO_SWITCH_ON


def test_disabled_tpdo_is_not_sent(bench: Bench) -> None:
    nid = 2
    tpdo = bench.map_pdos(nid)
    bench.nmt(nid, "OPERATIONAL")
    bench.sync(tpdo)
    node = bench.node(nid)
    node.tpdo[1].enabled = False
    node.tpdo[1].save()
    assert bench.read(nid, 0x1800, 1) & 0x8000_0000
    n = len(tpdo)
    bench.sync()
    bench.round_trip(nid)
    assert len(tpdo) == n


def test_event_driven_rpdo_applies_at_once(bench: Bench) -> None:
    bench.map_pdos(5, rpdo_trans=255)
    bench.nmt(5, "OPERATIONAL")
    bench.rpdo(5, 0x06)
    assert bench.state(5) is S.READY_TO_SWITCH_ON


def test_short_rpdo_is_not_processed_and_reported(bench: Bench) -> None:
    emcy = bench.frames(0x85)
    tpdo = bench.map_pdos(5)
    bench.nmt(5, "OPERATIONAL")
    bench.net.send_message(0x205, b"\x06\x00")            # 2 of 6 bytes
    bench.sync(tpdo)
    emcy.wait(lambda items: items, what="EMCY 0x8210")
    assert emcy.emcy_codes()[0] == 0x8210
    assert bench.state(5) is S.SWITCH_ON_DISABLED         # controlword not applied


def test_rpdo_target_is_applied_before_the_controlword(bench: Bench) -> None:
    """PP: the new set-point bit in the same frame as the target latches *that* target."""
    nid = 6
    bench.write(nid, 0x6060, 1)
    assert bench.read(nid, 0x6061) == 1
    bench.write(nid, 0x6081, 200_000)                     # profile velocity
    bench.write(nid, 0x6083, 2_000_000)                   # profile acceleration
    tpdo = bench.map_pdos(nid)
    bench.nmt(nid, "OPERATIONAL")
    for cw in (0x06, 0x07, 0x0F):
        bench.rpdo(nid, cw, 0)
        bench.sync(tpdo)
    assert bench.state(nid) is S.OPERATION_ENABLED
    bench.rpdo(nid, 0x3F, 5_000)                          # enable | new set-point | immediate
    sw, _ = bench.sync(tpdo)
    assert not sw & 0x1000                                # sampled before the command
    sw, _ = bench.sync(tpdo)
    assert sw & 0x1000, "set-point not acknowledged in the next TPDO"
    wait_for(lambda: bench.read(nid, 0x6064) == 5_000 and bench.read(nid, 0x6041) & 0x0400,
             what="PP move to the frame's target, at rest there")
    bench.rpdo(nid, 0x0F, 5_000)                          # lower bit 4 -> ack drops
    bench.sync(tpdo)
    sw, pos = bench.sync(tpdo)
    assert not sw & 0x1000 and pos == 5_000 and sw & 0x0400


def test_enable_with_target_in_the_same_frame_does_not_jump(bench: Bench) -> None:
    nid = 7
    bench.write(nid, 0x6060, 8)
    tpdo = bench.map_pdos(nid)
    bench.nmt(nid, "OPERATIONAL")
    for cw in (0x06, 0x07):
        bench.rpdo(nid, cw, 0)
        bench.sync(tpdo)
    assert bench.state(nid) is S.SWITCHED_ON
    bench.write(nid, 0x607A, 60_000)                      # a stale target left in the OD
    bench.rpdo(nid, 0x0F, 0)                              # enable, holding position 0
    bench.sync(tpdo)
    assert bench.state(nid) is S.OPERATION_ENABLED
    assert bench.read(nid, 0x607A) == 0
    motor = bench.sim.drives[nid].motor
    watch_until = time.monotonic() + 0.1
    while time.monotonic() < watch_until:                 # monitor: it must stay put
        sw, pos = bench.sync(tpdo)
        assert pos == 0 and motor.velocity == 0.0, "jumped towards the stale target"
        threading.Event().wait(0.002)
    bench.rpdo(nid, 0x0F, 1_000)                          # it can move: the check is not vacuous
    bench.sync(tpdo)
    wait_for(lambda: bench.read(nid, 0x6064) == 1_000, what="move to 1000")


# ============================================================================ CiA 402
STATE_STEPS = [
    (0x07, S.SWITCH_ON_DISABLED),      # switch on from SOD: not a transition
    (0x0F, S.SWITCH_ON_DISABLED),
    (0x06, S.READY_TO_SWITCH_ON),      # 2
    (0x07, S.SWITCHED_ON),             # 3
    (0x0F, S.OPERATION_ENABLED),       # 4
    (0x07, S.SWITCHED_ON),             # 5
    (0x0F, S.OPERATION_ENABLED),       # 4
    (0x06, S.READY_TO_SWITCH_ON),      # 8
    (0x0F, S.OPERATION_ENABLED),       # 3 + 4
    (0x00, S.SWITCH_ON_DISABLED),      # 9
    (0x06, S.READY_TO_SWITCH_ON),
    (0x00, S.SWITCH_ON_DISABLED),      # 7
    (0x06, S.READY_TO_SWITCH_ON),
    (0x02, S.SWITCH_ON_DISABLED),      # 7 (quick stop)
    (0x06, S.READY_TO_SWITCH_ON),
    (0x07, S.SWITCHED_ON),
    (0x06, S.READY_TO_SWITCH_ON),      # 6
    (0x07, S.SWITCHED_ON),
    (0x00, S.SWITCH_ON_DISABLED),      # 10
    (0x06, S.READY_TO_SWITCH_ON),
    (0x07, S.SWITCHED_ON),
    (0x02, S.SWITCH_ON_DISABLED),      # 10 (quick stop)
]


def test_state_machine_follows_controlwords(bench: Bench) -> None:
    nid = 6
    for k, (cw, want) in enumerate(STATE_STEPS):
        bench.write(nid, 0x6040, cw)
        sw = bench.sw(nid)
        assert decode(sw) is want, f"step {k}: cw 0x{cw:02X} gave {decode(sw)}"
        assert sw & 0x0200                                # remote
        powered = want not in (S.SWITCH_ON_DISABLED, S.NOT_READY_TO_SWITCH_ON, S.FAULT)
        assert bool(sw & 0x0010) == powered               # voltage enabled
        assert bench.read(nid, 0x6040) == cw


def test_quick_stop_ramps_down_then_switch_on_disabled(bench: Bench) -> None:
    nid = 1
    decel = bench.read(nid, 0x6085)                       # quick stop deceleration
    assert decel == 1_000_000
    assert bench.read(nid, 0x605A) == 2
    bench.write(nid, 0x6065, 0)                           # following-error check off: a big step
    bench.write(nid, 0x6060, 8)
    bench.enable_by_sdo(nid)
    bench.write(nid, 0x607A, 2_000_000)
    wait_for(lambda: bench.read(nid, 0x606C) > 200_000, what="speed")
    t0 = time.monotonic()
    assert bench.cw(nid, 0x02) is S.QUICK_STOP_ACTIVE     # 11
    v0 = bench.read(nid, 0x606C)
    assert v0 > 100_000, "stopped at once instead of ramping"
    sw = bench.sw(nid)
    assert not sw & 0x0020                                # bit 5 low = quick stop active
    bench.wait_state(nid, S.SWITCH_ON_DISABLED)           # 12, automatic with 0x605A = 2
    elapsed = time.monotonic() - t0
    assert elapsed >= 0.5 * v0 / decel, (elapsed, v0 / decel)   # a ramp, not a stop
    assert bench.read(nid, 0x606C) == 0
    stopped_at = bench.read(nid, 0x6064)
    assert 0 < stopped_at < 2_000_000
    assert bench.read(nid, 0x6064) == stopped_at


def test_fault_reset_needs_a_rising_edge(bench: Bench) -> None:
    nid = 3
    emcy = bench.frames(0x83)
    assert bench.cw(nid, 0x80) is S.SWITCH_ON_DISABLED    # bit 7 high before the fault
    bench.sim.inject("drive_fault", {"node": nid})
    bench.wait_state(nid, S.FAULT)
    assert bench.cw(nid, 0x80) is S.FAULT                 # level, no edge
    assert bench.cw(nid, 0x0F) is S.FAULT                 # no other command leaves FAULT
    assert bench.cw(nid, 0x00) is S.FAULT
    n = len(emcy)
    assert bench.cw(nid, 0x80) is S.SWITCH_ON_DISABLED    # 15 on the edge
    emcy.wait_data(bytes(8), after=n)                     # "error reset" EMCY
    assert bench.read(nid, 0x603F) == 0 and bench.read(nid, 0x1001) == 0
    assert bench.cw(nid, 0x06) is S.READY_TO_SWITCH_ON    # usable again


# ============================================================================ modes
def test_csp_position_follows_the_target_within_motor_limits(bench: Bench) -> None:
    nid = 1
    bench.write(nid, 0x6060, 8)
    assert bench.read(nid, 0x6061) == 8
    bench.write(nid, 0x6065, 100_000)                     # the step below fits in the window
    motor = bench.sim.drives[nid].motor
    vmax, amax = motor.max_velocity, motor.max_acceleration
    tpdo = bench.map_pdos(nid)
    bench.nmt(nid, "OPERATIONAL")
    for cw in (0x06, 0x07, 0x0F):
        bench.rpdo(nid, cw, 0)
        bench.sync(tpdo)
    target = 45_056                                       # 2 mm on this axis
    bench.rpdo(nid, 0x0F, target)
    t0 = time.monotonic()
    bench.sync(tpdo)
    samples: list[tuple[float, int]] = []
    speeds: list[float] = []
    deadline = t0 + 5.0
    while time.monotonic() < deadline:
        bench.rpdo(nid, 0x0F, target)
        sw, pos = bench.sync(tpdo)
        samples.append((time.monotonic(), pos))
        speeds.append(abs(motor.velocity))
        assert decode(sw) is S.OPERATION_ENABLED and not sw & 0x2000
        if pos == target and motor.velocity == 0.0:
            break
        threading.Event().wait(0.001)
    else:
        raise AssertionError(f"never reached {target}: {samples[-3:]}")
    # Overshoot is not asserted here: the motor model's own landing (test_motor.py) decides
    # it, and whether it shows depends on the drive clock's tick lengths.
    assert max(speeds) <= vmax * (1 + 1e-9)
    assert all(p >= 0 for _, p in samples)                # never away from the target
    took = samples[-1][0] - t0
    # No faster on average than the motor's top speed (the exact profile duration is checked
    # in test_motor.py; here the drive clock's tick length varies with the machine's load).
    assert took >= 0.9 * target / vmax, (took, target / vmax)
    assert took < 10 * t_min(target, vmax, amax)
    for _ in range(3):                                    # and it holds there
        sw, pos = bench.sync(tpdo)
        assert pos == target and sw & 0x0400 and sw & 0x1000


def test_unsupported_modes_are_aborted_and_mode_unchanged(bench: Bench) -> None:
    nid = 2
    supported = bench.read(nid, 0x6502)
    assert supported & (1 << 7), "CSP must be supported by the simulated drive"
    bench.write(nid, 0x6060, 8)
    assert bench.read(nid, 0x6061) == 8
    rejected = [m for m, bit in MODE_SUPPORT_BIT.items() if not supported >> bit & 1]
    rejected += [-1, 5, 11]
    assert 9 in rejected and 10 in rejected
    for mode in rejected:
        with pytest.raises(SdoAbortedError):
            bench.write(nid, 0x6060, mode)
        assert bench.read(nid, 0x6061) == 8, f"mode {mode} changed the display"
    for mode in (m for m, bit in MODE_SUPPORT_BIT.items() if supported >> bit & 1):
        bench.write(nid, 0x6060, mode)
        assert bench.read(nid, 0x6061) == mode
    bench.write(nid, 0x6060, 8)
    assert bench.read(nid, 0x6061) == 8


def settled_at(bench: Bench, nid: int, position: int) -> bool:
    return bench.read(nid, 0x6064) == position and bench.read(nid, 0x606C) == 0


def test_software_limits_clip_the_target_and_set_bit_11(bench: Bench) -> None:
    nid = 5
    bench.write(nid, 0x607D, -1_000, sub=1)
    bench.write(nid, 0x607D, 1_000, sub=2)
    bench.write(nid, 0x6060, 8)
    bench.enable_by_sdo(nid)
    assert not bench.sw(nid) & 0x0800
    bench.write(nid, 0x607A, 5_000)
    assert bench.read(nid, 0x607A) == 1_000
    assert bench.sw(nid) & 0x0800
    wait_for(lambda: settled_at(bench, nid, 1_000), what="move to the limit")
    assert bench.sw(nid) & 0x0800
    bench.write(nid, 0x607A, 500)
    assert bench.read(nid, 0x607A) == 500 and not bench.sw(nid) & 0x0800
    bench.write(nid, 0x607A, -7_000)
    assert bench.read(nid, 0x607A) == -1_000 and bench.sw(nid) & 0x0800
    wait_for(lambda: settled_at(bench, nid, -1_000), what="move to the lower limit")
    assert [bench.read(nid, 0x6064) for _ in range(3)] == [-1_000] * 3
    bench.write(nid, 0x607D, 10_000, sub=2)          # a new limit counts from the next target
    bench.write(nid, 0x607A, 5_000)
    assert bench.read(nid, 0x607A) == 5_000 and not bench.sw(nid) & 0x0800


def test_software_limits_apply_to_rpdo_targets(bench: Bench) -> None:
    nid = 4
    bench.write(nid, 0x607D, -100, sub=1)
    bench.write(nid, 0x607D, 100, sub=2)
    bench.write(nid, 0x6060, 8)
    tpdo = bench.map_pdos(nid)
    bench.nmt(nid, "OPERATIONAL")
    bench.rpdo(nid, 0x06, 250)
    bench.sync(tpdo)
    assert bench.read(nid, 0x607A) == 100
    sw, _ = bench.sync(tpdo)
    assert sw & 0x0800


# ============================================================================ heartbeat
def arm_consumer(bench: Bench, nid: int, option: int) -> tuple[Frames, Frames]:
    hb, emcy = bench.frames(0x700 + nid), bench.frames(0x80 + nid)
    bench.write(nid, 0x1017, 10)
    bench.write(nid, 0x1016, (MASTER_ID << 16) | 100, sub=1)
    bench.write(nid, 0x6007, option)
    bench.write(nid, 0x1029, 0, sub=1)
    assert bench.read(nid, 0x1016, 1) == 0x007F0064
    n = len(hb)
    bench.nmt(nid, "OPERATIONAL")
    hb.wait_data(bytes([NMT_OPERATIONAL]), after=n)
    return hb, emcy


def test_heartbeat_loss_quick_stops_and_goes_pre_operational(bench: Bench) -> None:
    nid = 1
    hb, emcy = arm_consumer(bench, nid, option=3)
    bench.write(nid, 0x6065, 0)                           # following-error check off: a big step
    bench.write(nid, 0x6060, 8)
    bench.master_heartbeat()
    bench.enable_by_sdo(nid)
    bench.write(nid, 0x607A, 3_000_000)

    last_beat = 0.0

    def beating_and_fast() -> bool:
        nonlocal last_beat
        last_beat = time.monotonic()
        bench.master_heartbeat()
        return bench.read(nid, 0x606C) > 150_000
    wait_for(beating_and_fast, what="speed while the master beats")
    assert not emcy.data(), "consumer tripped while the master was beating"
    assert bench.state(nid) is S.OPERATION_ENABLED
    n_hb = len(hb)
    items = emcy.wait(lambda items: items, what="EMCY 0x8130")
    t_emcy, frame = items[0]
    code, register = struct.unpack_from("<HB", frame)
    assert code == 0x8130 and register & 0x10
    assert t_emcy - last_beat >= 0.1, "tripped before the 100 ms consumer time"
    assert bench.state(nid) is S.QUICK_STOP_ACTIVE        # 0x6007 = 3
    hb.wait_data(bytes([NMT_PREOP]), after=n_hb)          # 0x1029:1 = 0 -> PRE-OPERATIONAL
    assert bench.read(nid, 0x1001) & 0x10
    assert bench.read(nid, 0x603F) == 0x8130
    bench.wait_state(nid, S.SWITCH_ON_DISABLED)           # the ramp ends (0x605A = 2)
    assert bench.read(nid, 0x606C) == 0


def test_heartbeat_loss_with_option_1_faults(bench: Bench) -> None:
    nid = 2
    hb, emcy = arm_consumer(bench, nid, option=1)
    bench.master_heartbeat()
    bench.enable_by_sdo(nid)
    bench.master_heartbeat()
    items = emcy.wait(lambda items: items, what="EMCY 0x8130")
    assert struct.unpack_from("<H", items[0][1])[0] == 0x8130
    bench.wait_state(nid, S.FAULT)
    assert bench.read(nid, 0x1001) & 0x10
    assert bench.read(nid, 0x603F) == 0x8130
    assert bench.read(nid, 0x1003, 1) == 0x8130
    # a reset is refused while the master is still silent ...
    assert bench.cw(nid, 0x00) is S.FAULT
    assert bench.cw(nid, 0x80) is S.FAULT
    # ... and accepted once it is heard again
    bench.master_heartbeat()
    bench.write(nid, 0x6040, 0x00)
    bench.master_heartbeat()
    assert bench.cw(nid, 0x80) is S.SWITCH_ON_DISABLED


@pytest.mark.parametrize("option,behaviour,state,nmt", [
    (0, 1, S.OPERATION_ENABLED, NMT_OPERATIONAL),     # Elmo defaults: report, keep running
    (2, 2, S.SWITCH_ON_DISABLED, NMT_STOPPED),        # disable voltage, NMT stopped
])
def test_heartbeat_loss_other_reactions(bench: Bench, option: int, behaviour: int, state: State,
                                        nmt: int) -> None:
    nid = 6
    hb, emcy = arm_consumer(bench, nid, option=option)
    bench.write(nid, 0x1029, behaviour, sub=1)
    bench.master_heartbeat()
    bench.enable_by_sdo(nid)
    items = emcy.wait(lambda items: items, what="EMCY 0x8130")
    assert struct.unpack_from("<H", items[0][1])[0] == 0x8130
    n = len(hb)
    hb.wait_data(bytes([nmt]), after=n)
    k = hb.data().index(bytes([nmt]), n)
    hb.wait_count(k + 2)
    assert hb.data()[k + 1] == bytes([nmt])               # and it stays in that NMT state
    if nmt == NMT_STOPPED:
        bench.nmt(nid, "PRE-OPERATIONAL")                 # SDO is not served in STOPPED
    assert bench.state(nid) is state
    assert bench.read(nid, 0x1001) & 0x10


def test_consumer_is_off_by_default(bench: Bench) -> None:
    """Elmo default 0x1016:1 = 0: a drive the daemon never configured keeps running."""
    nid = 3
    emcy = bench.frames(0x83)
    bench.nmt(nid, "OPERATIONAL")
    bench.master_heartbeat()
    bench.enable_by_sdo(nid)
    assert emcy.quiet_for(0.2)
    assert bench.state(nid) is S.OPERATION_ENABLED


# ============================================================================ EMCY / faults
def test_injected_fault_emcy_bookkeeping(bench: Bench) -> None:
    nid = 5
    emcy = bench.frames(0x85)
    record = bench.sim.inject("drive_fault", {"node": nid})
    assert record["kind"] == "drive_fault" and bench.sim.faults == [record]
    _, frame = emcy.wait_count(1)[0]
    assert len(frame) == 8
    code, register = struct.unpack_from("<HB", frame)
    assert code == 0x2310                                 # default: continuous over-current
    assert register == bench.read(nid, 0x1001)
    assert register & 0x01 and register & 0x02            # generic + current
    assert bench.read(nid, 0x603F) == 0x2310
    assert bench.read(nid, 0x1003, 0) == 1
    assert bench.read(nid, 0x1003, 1) == 0x2310
    bench.wait_state(nid, S.FAULT)                        # via FAULT REACTION ACTIVE
    bench.sim.inject("drive_fault", {"node": nid, "code": 0x4310})
    _, frame = emcy.wait_count(2)[1]
    assert struct.unpack_from("<H", frame)[0] == 0x4310
    assert bench.read(nid, 0x603F) == 0x4310
    assert bench.read(nid, 0x1001) & 0x08                 # temperature
    assert bench.read(nid, 0x1003, 0) == 2
    assert bench.read(nid, 0x1003, 1) == 0x4310           # newest first
    assert bench.read(nid, 0x1003, 2) == 0x2310
    with pytest.raises(SdoAbortedError):
        bench.write(nid, 0x1003, 1)                       # only 0 may be written
    bench.write(nid, 0x1003, 0)
    assert bench.read(nid, 0x1003, 0) == 0
    assert bench.read(nid, 0x1003, 1) == 0
    assert bench.read(nid, 0x603F) == 0x4310              # clearing history is not a reset


def provoke_following_error(bench: Bench, nid: int, timeout_ms: int) -> tuple[float, Frames]:
    emcy = bench.frames(0x80 + nid)
    bench.write(nid, 0x6066, timeout_ms)
    window = bench.read(nid, 0x6065)
    assert window > 0
    bench.write(nid, 0x6060, 8)
    bench.enable_by_sdo(nid)
    with bench.sim.lock:
        bench.sim.drives[nid].motor.max_velocity = 0.0    # blocked motor
    t0 = time.monotonic()
    bench.write(nid, 0x607A, window + 5_000)
    return t0, emcy


def test_following_error_faults_after_the_timeout(bench: Bench) -> None:
    nid = 2
    t0, emcy = provoke_following_error(bench, nid, timeout_ms=40)
    wait_for(lambda: bench.sw(nid) & 0x2000, what="statusword bit 13")
    items = emcy.wait(lambda items: items, what="EMCY 0x8611")
    t_emcy, frame = items[0]
    assert struct.unpack_from("<H", frame)[0] == 0x8611
    assert t_emcy - t0 >= 0.04, "faulted before 0x6066 elapsed"
    bench.wait_state(nid, S.FAULT)
    assert bench.read(nid, 0x603F) == 0x8611
    assert bench.read(nid, 0x1001) & 0x01
    assert bench.read(nid, 0x1003, 1) == 0x8611
    assert bench.read(nid, 0x6064) == 0


def test_fault_reset_after_a_following_error_clears_bit_13(bench: Bench) -> None:
    nid = 5
    _, emcy = provoke_following_error(bench, nid, timeout_ms=20)
    emcy.wait(lambda items: items, what="EMCY 0x8611")
    bench.wait_state(nid, S.FAULT)
    with bench.sim.lock:
        bench.sim.drives[nid].motor.max_velocity = 1e6
    bench.write(nid, 0x6040, 0x00)
    assert bench.cw(nid, 0x80) is S.SWITCH_ON_DISABLED
    sw = bench.sw(nid)
    assert not sw & 0x2000, f"statusword 0x{sw:04X} still reports a following error"


def test_following_error_window_respected(bench: Bench) -> None:
    nid = 3
    emcy = bench.frames(0x83)
    window = bench.read(nid, 0x6065)
    bench.write(nid, 0x6066, 20)
    bench.write(nid, 0x6060, 8)
    bench.enable_by_sdo(nid)
    with bench.sim.lock:
        bench.sim.drives[nid].motor.max_velocity = 0.0
    bench.write(nid, 0x607A, window)                      # at the window: no error
    assert emcy.quiet_for(0.1)
    assert bench.state(nid) is S.OPERATION_ENABLED and not bench.sw(nid) & 0x2000


def test_following_error_is_not_reported_as_a_communication_error(bench: Bench) -> None:
    """0x1001 bit 4 means communication error (CiA 301); 0x8611 is a motion/device error
    (0x86xx positioning controller), so it must not set bit 4."""
    nid = 4
    _, emcy = provoke_following_error(bench, nid, timeout_ms=20)
    items = emcy.wait(lambda items: items, what="EMCY 0x8611")
    register = items[0][1][2]
    assert register & 0x01
    assert not register & 0x10, f"error register 0x{register:02X} flags a communication error"
    assert not bench.read(nid, 0x1001) & 0x10


def test_sdo_writes_are_serialised_with_the_drive_clock(bench: Bench) -> None:
    """The drive clock steps the drives under ``Simulator.lock`` (and so do NMT, RPDO and
    SYNC handling); an SDO write must not change a drive's state while someone holds it."""
    nid = 7
    drive = bench.sim.drives[nid]
    node = bench.node(nid)
    node.sdo.RESPONSE_TIMEOUT = 0.05
    with bench.sim.lock:
        try:
            node.sdo[0x6040].raw = 0x06
        except SdoCommunicationError:
            pass                                          # the handler waits for the lock
        changed_under_lock = drive.state is not S.SWITCH_ON_DISABLED
    wait_for(lambda: drive.state is S.READY_TO_SWITCH_ON, what="the write once released")
    assert not changed_under_lock, "an SDO write changed the drive while the lock was held"


def test_node_silent_and_clear(bench: Bench) -> None:
    hb = bench.frames(0x702)
    bench.write(2, 0x1017, 10)
    hb.wait_count(2)
    bench.sim.inject("node_silent", {"node": 2})
    bench.expect_no_sdo_answer(2)
    assert bench.read(3, 0x1018, 1) == 0x9A               # the others still answer
    boot = len(hb)
    bench.node(2).nmt.send_command(0x82)                  # not even NMT is heard
    assert hb.quiet_for(0.1), "a silent node kept sending heartbeats"
    assert len(hb) == boot
    bench.sim.clear()
    assert bench.sim.faults == []
    assert bench.read(2, 0x1018, 1) == 0x9A
    n = len(hb)
    hb.wait_count(n + 2)                                  # heartbeat resumes


def test_frame_loss_stops_all_traffic_and_zero_restores(bench: Bench) -> None:
    nid = 4
    tpdo = bench.map_pdos(nid)
    bench.nmt(nid, "OPERATIONAL")
    bench.sync(tpdo)
    bench.sim.inject("frame_loss", {"probability": 1.0})
    bench.expect_no_sdo_answer(nid)
    n = len(tpdo)
    bench.sync()
    assert tpdo.quiet_for(0.05) and len(tpdo) == n
    assert bench.sim.info()["frames_dropped"] > 0
    bench.sim.inject("frame_loss", {"probability": 0})
    assert bench.read(nid, 0x1018, 1) == 0x9A
    bench.sync(tpdo)
    bench.sim.inject("frame_loss", {"probability": 1})
    bench.expect_no_sdo_answer(nid)
    bench.sim.clear()
    assert bench.read(nid, 0x1018, 1) == 0x9A


INVALID_FAULTS = [
    ("drive_fault", {"node": 99}, "node must be one of"),
    ("drive_fault", {}, "node must be one of"),
    ("drive_fault", {"node": True}, "node must be one of"),
    ("drive_fault", {"node": "1"}, "node must be one of"),
    ("drive_fault", {"node": 1, "code": 0x10000}, "code must be"),
    ("drive_fault", {"node": 1, "code": 0x0FFF}, "code must be"),
    ("drive_fault", {"node": 1, "code": "0x2310"}, "code must be"),
    ("node_silent", {"node": 0}, "node must be one of"),
    ("frame_loss", {"probability": 1.5}, "probability"),
    ("frame_loss", {"probability": -0.1}, "probability"),
    ("frame_loss", {"probability": True}, "probability"),
    ("frame_loss", {"probability": "1"}, "probability"),
    ("frame_loss", {}, "probability"),
    ("bogus", {}, "unknown fault kind 'bogus'"),
]


def test_invalid_fault_parameters_raise_value_error(bench: Bench) -> None:
    for kind, params, fragment in INVALID_FAULTS:
        with pytest.raises(ValueError) as info:
            bench.sim.inject(kind, params)
        assert fragment in str(info.value), (kind, params, str(info.value))
    assert bench.sim.faults == []
    assert "1, 2, 3, 4, 5, 6, 7" in str(pytest.raises(ValueError, bench.sim.inject,
                                                      "node_silent", {"node": 8}).value)
    # nothing was changed by the rejected calls
    assert bench.state(1) is S.SWITCH_ON_DISABLED and bench.read(1, 0x1003, 0) == 0
    assert bench.read(1, 0x1018, 1) == 0x9A


def test_a_silence_longer_than_the_consumer_time_has_tripped_it_when_it_ends() -> None:
    """A real drive's consumer timeout runs out during the silence. The simulated one looked
    only on its clock's next tick, which could come after the silence ended, and then it
    tripped once the daemon's reset had already passed (pre-operational, no TPDO)."""
    from hal.sim.drive import SimDrive
    from hal.sim.motor import AxisMotor
    now = [100.0]
    network = canopen.Network()
    network.connect(interface="virtual", channel=f"silence-{uuid.uuid4()}")
    try:
        drive = SimDrive(network, 3, AxisMotor(1e5, 1e6), threading.RLock(), clock=lambda: now[0])
        drive.node.set_data(0x1016, 1, ((MASTER_ID << 16) | 400).to_bytes(4, "little"))
        drive.node.set_data(0x1029, 1, b"\x00")           # a comm error: pre-operational
        drive._on_nmt(0, bytearray([0x01, 3]), 0.0)       # NMT start: operational
        drive._on_heartbeat(0x700 + MASTER_ID, bytearray([5]), 0.0)
        drive.set_silent(True)
        now[0] += 0.5                                     # no tick in between
        drive.set_silent(False)
        assert drive.error_code == 0x8130 and drive.nmt_state == NMT_PREOP
        drive._on_heartbeat(0x700 + MASTER_ID, bytearray([5]), 0.0)
        drive.tick(0.001)                                 # beating again: alive, not tripped
        assert not drive._consumer_tripped
    finally:
        network.disconnect()
