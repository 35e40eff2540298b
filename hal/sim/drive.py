"""A simulated Elmo-like CiA 402 servo drive on canopen's LocalNode.

LocalNode gives the object dictionary, the SDO server, NMT state and the EMCY producer.
Everything a real drive does beyond that is here, because without it the simulator is
"too forgiving" (canopen.md §7.2): NMT gating and a boot-up after a remote reset, a 0x1016
heartbeat consumer acting per 0x6007/0x1029, EMCY with 0x1001/0x603F/0x1003 bookkeeping,
PDOs that follow the master's remapping, synchronous RPDOs latched and applied at SYNC
(controlword after the rest of the frame), TPDOs on SYNC, CSP and PP modes, software
limits, following-error fault and the quick-stop ramp.

Threading: CAN callbacks run in the network's notifier thread; :meth:`SimDrive.tick` runs in
the simulator's drive-clock thread. Both take the simulator's lock.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import canopen
from canopen.objectdictionary import ODVariable
from canopen.sdo import SdoAbortedError

from hal.cia402 import State
from hal.sim.motor import AxisMotor

EDS_PATH = Path(__file__).with_name("drive.eds")

NMT_INITIALISING, NMT_STOPPED, NMT_OPERATIONAL, NMT_PRE_OPERATIONAL = 0, 4, 5, 127

MODE_PP, MODE_CSP = 1, 8
_SW_BITS = {
    State.NOT_READY_TO_SWITCH_ON: 0x00, State.SWITCH_ON_DISABLED: 0x40,
    State.READY_TO_SWITCH_ON: 0x21, State.SWITCHED_ON: 0x23, State.OPERATION_ENABLED: 0x27,
    State.QUICK_STOP_ACTIVE: 0x07, State.FAULT_REACTION_ACTIVE: 0x0F, State.FAULT: 0x08,
}
_POWERED = (State.READY_TO_SWITCH_ON, State.SWITCHED_ON, State.OPERATION_ENABLED,
            State.QUICK_STOP_ACTIVE, State.FAULT_REACTION_ACTIVE)
EMCY_HEARTBEAT, EMCY_FOLLOWING_ERROR, EMCY_OVERCURRENT = 0x8130, 0x8611, 0x2310
_ERR_REG_BIT = {0x2: 0x02, 0x3: 0x04, 0x4: 0x08}   # code class → 0x1001 bit


def _error_register_bit(code: int) -> int:
    """0x1001 bit for an error code: 0x81xx/0x82xx communication, other 0x8xxx profile."""
    if code >> 8 in (0x81, 0x82):
        return 0x10
    if code >> 12 == 0x8:
        return 0x20
    if code >= 0xF000:
        return 0x80
    return _ERR_REG_BIT.get(code >> 12, 0)


@dataclass
class _PdoMap:
    cob_id: int
    trans_type: int
    entries: list[tuple[int, int, ODVariable]]   # (index, subindex, od variable)
    sync_count: int = 0
    last_sent: bytes | None = None               # transmission type 0 sends on change


class SimDrive:
    """One simulated drive; the :class:`~hal.sim.simulator.Simulator` owns and steps it."""

    def __init__(self, network: canopen.Network, node_id: int, motor: AxisMotor,
                 lock: threading.RLock, clock: Callable[[], float] = time.monotonic) -> None:
        self.node_id = node_id
        self.motor = motor
        self._lock = lock
        self._clock = clock
        self.node = canopen.LocalNode(node_id, str(EDS_PATH))
        network.add_node(self.node)
        self.network = network
        # Our own NMT and SDO gating replace canopen's direct subscriptions.
        network.unsubscribe(0, self.node.nmt.on_command)
        network.unsubscribe(self.node.sdo.rx_cobid, self.node.sdo.on_request)
        network.subscribe(0, self._on_nmt)
        network.subscribe(self.node.sdo.rx_cobid, self._on_sdo_request)
        network.subscribe(0x80, self._on_sync)
        self.node.add_read_callback(self._on_read)
        self.node.add_write_callback(self._on_write)
        self.silent = False
        self._rpdo_subscribed: set[int] = set()
        self._power_on()

    # ----------------------------------------------------------------------- lifecycle
    def _power_on(self) -> None:
        """Reset every object to its EDS default, like a drive after power-up."""
        self.node.data_store.clear()
        self.state = State.SWITCH_ON_DISABLED
        self.controlword = 0
        self.mode = 0                       # "no mode" until the master picks one
        self.target = int(round(self.motor.position))
        self.error_code = 0
        self.error_register = 0
        self.error_history: list[int] = []
        self.internal_limit = False
        self.following_error_since: float | None = None
        self.pp_ack = False
        self.pp_target: float | None = None
        self._pending_rpdo: dict[int, bytes] = {}
        self._master_beat: dict[int, float] = {}    # producer id → last heartbeat time
        self._consumer_tripped = False
        self._reset_communication()

    def _reset_communication(self) -> None:
        """Reload the communication area (0x1000-0x1FFF) from the EDS and boot again."""
        for index in [i for i in self.node.data_store if 0x1000 <= i < 0x2000]:
            del self.node.data_store[index]
        self._pdo_dirty = True
        self._rpdo_maps: dict[int, _PdoMap] = {}
        self._tpdo_maps: list[_PdoMap] = []
        self._consumers: dict[int, int] = {}
        self._master_beat.clear()
        self._consumer_tripped = False
        self.node.nmt.stop_heartbeat()
        self.node.nmt.send_command(0x82)          # → INITIALISING, sends the boot-up frame
        if not self.silent:
            self.node.nmt.send_command(0x80)      # → PRE-OPERATIONAL, heartbeat per 0x1017
        self._sync_subscriptions()

    @property
    def nmt_state(self) -> int:
        return self.node.nmt._state

    # ----------------------------------------------------------------------- CAN input
    def _on_nmt(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if self.silent or len(data) < 2:
            return
        cmd, target = data[0], data[1]
        if target not in (0, self.node_id):
            return
        with self._lock:
            if cmd == 0x81:                         # reset node
                self._power_on()
            elif cmd == 0x82:                       # reset communication
                self._reset_communication()
            elif cmd in (0x01, 0x02, 0x80):
                self.node.nmt.send_command(cmd)
                if cmd == 0x01:
                    self._refresh_pdo_maps()

    def _on_sdo_request(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if self.silent or self.nmt_state == NMT_STOPPED:
            return
        with self._lock:              # its write callbacks change what the drive clock steps
            self.node.sdo.on_request(can_id, data, timestamp)

    def _on_heartbeat(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if not self.silent:
            self._master_beat[can_id - 0x700] = self._clock()

    def _on_rpdo(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if self.silent or self.nmt_state != NMT_OPERATIONAL:
            return                                  # NMT gating: PDOs only when operational
        with self._lock:
            self._refresh_pdo_maps()
            pdo = self._rpdo_maps.get(can_id)
            if pdo is None:
                return
            if pdo.trans_type <= 240:
                self._pending_rpdo[can_id] = bytes(data)   # latched, applied at SYNC
            else:
                self._apply_rpdo(pdo, bytes(data))

    def _on_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if self.silent or self.nmt_state != NMT_OPERATIONAL:
            return
        with self._lock:
            self._refresh_pdo_maps()
            pending, self._pending_rpdo = self._pending_rpdo, {}
            frames = []
            for pdo in self._tpdo_maps:                 # sampled at SYNC, before new commands
                if pdo.trans_type == 0:                  # acyclic synchronous: on change
                    payload = self._encode_tpdo(pdo)
                    if payload != pdo.last_sent:
                        pdo.last_sent = payload
                        frames.append((pdo.cob_id, payload))
                    continue
                if pdo.trans_type > 240:
                    continue
                pdo.sync_count += 1
                if pdo.sync_count >= pdo.trans_type:
                    pdo.sync_count = 0
                    frames.append((pdo.cob_id, self._encode_tpdo(pdo)))
            for cob_id, payload in pending.items():
                pdo = self._rpdo_maps.get(cob_id)
                if pdo is not None:
                    self._apply_rpdo(pdo, payload)
        for cob_id, payload in frames:
            self.network.send_message(cob_id, payload)

    # ----------------------------------------------------------------------- PDO engine
    def _refresh_pdo_maps(self) -> None:
        """Rebuild the PDO tables from the OD after the master changed 0x14xx-0x1Bxx."""
        if not self._pdo_dirty:
            return
        self._pdo_dirty = False
        self._rpdo_maps = {}
        for k in range(4):
            pdo = self._read_pdo(0x1400 + k, 0x1600 + k)
            if pdo is not None:
                self._rpdo_maps[pdo.cob_id] = pdo
        self._tpdo_maps = [p for k in range(4)
                           if (p := self._read_pdo(0x1800 + k, 0x1A00 + k)) is not None]
        self._sync_subscriptions()

    def _sync_subscriptions(self) -> None:
        wanted = set(self._rpdo_maps) | {0x700 + pid for pid in self._consumers}
        for cob_id in self._rpdo_subscribed - wanted:
            self.network.unsubscribe(cob_id, self._handler(cob_id))
        for cob_id in wanted - self._rpdo_subscribed:
            self.network.subscribe(cob_id, self._handler(cob_id))
        self._rpdo_subscribed = wanted

    def _handler(self, cob_id: int) -> Callable[[int, bytearray, float], None]:
        return self._on_heartbeat if cob_id >= 0x700 else self._on_rpdo

    def _raw(self, index: int, sub: int) -> int:
        od = self._od(index, sub)
        return od.decode_raw(self.node.get_data(index, sub))

    def _od(self, index: int, sub: int) -> ODVariable:
        obj = self.node.object_dictionary[index]
        return obj if isinstance(obj, ODVariable) else obj[sub]

    def _read_pdo(self, comm: int, mapping: int) -> _PdoMap | None:
        cob = self._raw(comm, 1)
        if cob & 0x8000_0000:
            return None
        entries = []
        for sub in range(1, self._raw(mapping, 0) + 1):
            m = self._raw(mapping, sub)
            index, subindex = m >> 16, (m >> 8) & 0xFF
            entries.append((index, subindex, self._od(index, subindex)))
        return _PdoMap(cob & 0x7FF, self._raw(comm, 2), entries)

    def _apply_rpdo(self, pdo: _PdoMap, payload: bytes) -> None:
        """Store each mapped value; the controlword last, so its target is already in place."""
        offset, controlword = 0, None
        for index, sub, od in pdo.entries:
            size = len(od) // 8
            chunk = payload[offset:offset + size]
            offset += size
            if len(chunk) < size:
                self._emcy(0x8210, keep_state=True)   # PDO not processed: length error
                return
            if index == 0x6040:
                controlword = od.decode_raw(chunk)
            else:
                self._store(index, sub, od.decode_raw(chunk))
        if controlword is not None:
            self._apply_controlword(controlword)

    def _encode_tpdo(self, pdo: _PdoMap) -> bytes:
        return b"".join(od.encode_raw(self._live_value(i, s, od)) for i, s, od in pdo.entries)

    # ----------------------------------------------------------------------- OD hooks
    def _live_value(self, index: int, sub: int, od: ODVariable) -> int:
        live = self._on_read(index, sub, od)
        return live if live is not None else od.decode_raw(self.node.get_data(index, sub))

    def _on_read(self, index: int, subindex: int, od: ODVariable) -> int | None:
        if index == 0x6041:
            return self.statusword
        if index == 0x6061:
            return self.mode
        if index == 0x6064:
            return int(round(self.motor.position))
        if index == 0x606C:
            return int(round(self.motor.velocity))
        if index == 0x6077:
            return 0
        if index == 0x603F:
            return self.error_code
        if index == 0x1001:
            return self.error_register
        if index == 0x1003:
            if subindex == 0:
                return len(self.error_history)
            return self.error_history[subindex - 1] if subindex <= len(self.error_history) else 0
        if index == 0x6040:
            return self.controlword
        if index == 0x6060:
            return self.mode
        if index == 0x607A:
            return self.target
        return None

    def _on_write(self, index: int, subindex: int, od: ODVariable, data: bytes) -> None:
        value = od.decode_raw(data)
        if 0x1400 <= index < 0x1C00:
            self._pdo_dirty = True
        elif index == 0x1016 and subindex > 0:
            self._set_consumer(subindex, value)
        elif index == 0x1003 and subindex == 0:
            if value != 0:
                raise SdoAbortedError(0x06090030)
            self.error_history.clear()
        elif index == 0x6040:
            self._apply_controlword(value)
        elif index == 0x6060:
            self._set_mode(value)
        elif index == 0x607A:
            self._set_target(value)

    def _store(self, index: int, sub: int, value: int) -> None:
        """A value that arrived by PDO: same effect as an SDO write, without the SDO checks."""
        if index == 0x607A:
            self._set_target(value)
        od = self._od(index, sub)
        self.node.data_store.setdefault(index, {})[sub] = od.encode_raw(value)

    def _set_consumer(self, sub: int, value: int) -> None:
        producer, period_ms = (value >> 16) & 0x7F, value & 0xFFFF
        self._consumers = {p: t for p, t in self._consumers.items() if p != producer}
        if producer and period_ms:
            self._consumers[producer] = period_ms
        self._master_beat.clear()
        self._consumer_tripped = False
        self._sync_subscriptions()

    def _set_mode(self, mode: int) -> None:
        supported = self._raw(0x6502, 0)
        bit = {MODE_PP: 0, MODE_CSP: 7}.get(mode)      # the modes this simulation implements
        if bit is None or not supported >> bit & 1:
            raise SdoAbortedError(0x06090030)     # value range of parameter exceeded
        self.mode = mode
        self.target = int(round(self.motor.position))

    def _set_target(self, value: int) -> None:
        lo, hi = self._raw(0x607D, 1), self._raw(0x607D, 2)
        clipped = max(lo, min(hi, value)) if lo < hi else value
        self.internal_limit = clipped != value
        self.target = clipped

    # ----------------------------------------------------------------------- CiA 402
    @property
    def statusword(self) -> int:
        sw = _SW_BITS[self.state] | 0x0200                        # remote
        if self.state in _POWERED:
            sw |= 0x0010                                          # voltage enabled
        if abs(self.target - self.motor.position) < 1.0 and self.motor.at_rest:
            sw |= 0x0400                                          # target reached
        if self.internal_limit:
            sw |= 0x0800
        if self.state is State.OPERATION_ENABLED:
            if self.mode == MODE_CSP:
                sw |= 0x1000                                      # following the command
            elif self.mode == MODE_PP and self.pp_ack:
                sw |= 0x1000
        if self.following_error_since is not None:
            sw |= 0x2000
        return sw

    def _apply_controlword(self, cw: int) -> None:
        rising = cw & ~self.controlword
        self.controlword = cw
        st = self.state
        if st is State.FAULT:
            if rising & 0x80 and not self._fault_active():
                self.state = State.SWITCH_ON_DISABLED           # 15
                self.following_error_since = None
                self.error_code = 0
                self.error_register = 0
                self.node.emcy.reset()
            return
        if st is State.FAULT_REACTION_ACTIVE or cw & 0x80:
            return
        shutdown = cw & 0x87 == 0x06
        switch_on = cw & 0x8F == 0x07
        enable = cw & 0x8F == 0x0F
        disable_voltage = cw & 0x82 == 0x00
        quick_stop = cw & 0x86 == 0x02
        if st is State.SWITCH_ON_DISABLED and shutdown:
            self.state = State.READY_TO_SWITCH_ON               # 2
        elif st is State.READY_TO_SWITCH_ON:
            if switch_on:
                self.state = State.SWITCHED_ON                  # 3
            elif enable:
                self._enter_operation()                         # 3 + 4
            elif disable_voltage or quick_stop:
                self.state = State.SWITCH_ON_DISABLED           # 7
        elif st is State.SWITCHED_ON:
            if enable:
                self._enter_operation()                         # 4
            elif shutdown:
                self.state = State.READY_TO_SWITCH_ON           # 6
            elif disable_voltage or quick_stop:
                self.state = State.SWITCH_ON_DISABLED           # 10
        elif st is State.OPERATION_ENABLED:
            if switch_on:
                self.state = State.SWITCHED_ON                  # 5
            elif shutdown:
                self.state = State.READY_TO_SWITCH_ON           # 8
            elif disable_voltage:
                self.state = State.SWITCH_ON_DISABLED           # 9
            elif quick_stop:
                self.state = State.QUICK_STOP_ACTIVE            # 11
            elif self.mode == MODE_PP:
                self._pp_handshake(cw, rising)
        elif st is State.QUICK_STOP_ACTIVE:
            if disable_voltage:
                self.state = State.SWITCH_ON_DISABLED           # 12
            elif enable and self._raw(0x605A, 0) >= 5:
                self._enter_operation()                         # 16
        if self.state not in (State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE):
            self.motor.coast_to_rest()

    def _enter_operation(self) -> None:
        """Operation Enabled: in CSP the drive follows 0x607A from now on (a bumpless master
        sends the measured position), in PP it waits for the next set-point."""
        self.state = State.OPERATION_ENABLED
        if self.mode == MODE_PP:
            self.pp_target = None
        self.following_error_since = None

    def _pp_handshake(self, cw: int, rising: int) -> None:
        if rising & 0x10:
            relative = bool(cw & 0x40)
            base = self.pp_target if relative and self.pp_target is not None else 0.0
            self.pp_target = float(self.target) + (base if relative else 0.0)
            self.pp_ack = True
        elif not cw & 0x10:
            self.pp_ack = False

    def _fault_active(self) -> bool:
        """A heartbeat fault stays until a new heartbeat arrives (like an EPOS4)."""
        return self._consumer_tripped and not self._consumer_alive()

    # ----------------------------------------------------------------------- faults
    def _emcy(self, code: int, keep_state: bool = False) -> None:
        self.error_code = code
        self.error_register |= 0x01 | _error_register_bit(code)
        self.error_history.insert(0, code)
        del self.error_history[8:]
        if self.nmt_state != NMT_STOPPED and not self.silent:
            self.node.emcy.send(code, self.error_register)
        if not keep_state:
            self.state = State.FAULT_REACTION_ACTIVE

    def inject_fault(self, code: int = EMCY_OVERCURRENT) -> None:
        with self._lock:
            self._emcy(code)

    def _consumer_alive(self) -> bool:
        now = self._clock()
        for producer, period_ms in self._consumers.items():
            last = self._master_beat.get(producer)
            if last is not None and now - last > period_ms / 1000.0:
                return False
        return True

    def _check_consumer(self) -> None:
        """0x1016: once a producer has been heard, its silence triggers 0x6007 and 0x1029."""
        if self._consumer_tripped or self._consumer_alive():
            return
        self._consumer_tripped = True
        self.error_register |= 0x10
        option = self._raw(0x6007, 0)
        comm_behaviour = self._raw(0x1029, 1)
        if option == 1:
            self._emcy(EMCY_HEARTBEAT)
        else:
            self._emcy(EMCY_HEARTBEAT, keep_state=True)
            if self.state is State.OPERATION_ENABLED:
                if option == 2:
                    self.state = State.SWITCH_ON_DISABLED
                    self.motor.coast_to_rest()
                elif option == 3:
                    self.state = State.QUICK_STOP_ACTIVE
        if comm_behaviour == 0 and self.nmt_state == NMT_OPERATIONAL:
            self.node.nmt.send_command(0x80)
        elif comm_behaviour == 2:
            self.node.nmt.send_command(0x02)

    # ----------------------------------------------------------------------- drive clock
    def tick(self, dt: float) -> None:
        """Advance the drive's own control loop by ``dt``; runs with or without SYNC."""
        if self._consumers:
            self._check_consumer()
        if self._consumer_tripped and self._consumer_alive() and self.state is not State.FAULT:
            self._consumer_tripped = False
        st = self.state
        if st is State.OPERATION_ENABLED:
            self._follow(dt)
        elif st is State.QUICK_STOP_ACTIVE:
            self.motor.decelerate(self._raw(0x6085, 0), dt)
            if self.motor.at_rest and self._raw(0x605A, 0) in (1, 2):
                self.state = State.SWITCH_ON_DISABLED           # 12, automatic
        elif st is State.FAULT_REACTION_ACTIVE:
            self.motor.decelerate(self._raw(0x6085, 0), dt)
            if self.motor.at_rest:
                self.state = State.FAULT                        # 14
                self.motor.coast_to_rest()

    def _follow(self, dt: float) -> None:
        if self.mode == MODE_CSP:
            self.motor.track(self.target, dt)
        elif self.mode == MODE_PP and self.pp_target is not None:
            self.motor.track(self.pp_target, dt, v_limit=self._raw(0x6081, 0) or None,
                             a_limit=self._raw(0x6083, 0) or None)
        else:
            self.motor.decelerate(self.motor.max_acceleration, dt)
        self._check_following_error()

    def _check_following_error(self) -> None:
        """CSP only: in PP the profile generator is the motor model, so there is no lag."""
        window = self._raw(0x6065, 0)
        if self.mode != MODE_CSP or window == 0 or abs(self.target - self.motor.position) <= window:
            self.following_error_since = None
            return
        now = self._clock()
        if self.following_error_since is None:
            self.following_error_since = now
        elif now - self.following_error_since > self._raw(0x6066, 0) / 1000.0:
            self._emcy(EMCY_FOLLOWING_ERROR)

    def set_silent(self, silent: bool) -> None:
        """Fault injection: the node is cut off the bus (sends and hears nothing)."""
        with self._lock:
            if not silent and self._consumers:
                # What the silence already did: a real drive's consumer timeout ran out in it
                # (the clock thread may not have looked yet, and then tripped after the reset).
                self._check_consumer()
            self.silent = silent
            if silent:
                self.node.nmt.stop_heartbeat()
            elif self.nmt_state != NMT_INITIALISING:
                self.node.nmt.start_heartbeat(self._raw(0x1017, 0))
