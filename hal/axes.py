"""Master side of one CiA 402 drive: bring-up by SDO, PDO exchange, heartbeat and EMCY.

Bring-up runs at every start and trusts nothing the drive had before: NMT reset
communication, identity check, explicit PDO mapping read back, the drive's heartbeat
consumer (0x1016) watching the daemon, the abort-connection option (0x6007), error
behaviour (0x1029), quick-stop option (0x605A), soft limits (0x607D) and the operating
mode confirmed through 0x6061. Every value written is read back.

SDO traffic to a node is serialised by that node's lock and never issued from the CAN
notifier thread (canopen's SDO client is not thread-safe, and an SDO call inside a
callback blocks the thread that would deliver its answer).
"""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import canopen
import structlog
from canopen.emcy import EmcyError
from canopen.sdo import SdoVariable
from canopen.sdo.exceptions import SdoCommunicationError, SdoError

from daemon.config import AxisConfig, BusConfig, DriveConfig
from hal.cia402 import RPDO1, Cia402Driver
from hal.emcy import describe_emcy

log = structlog.get_logger(__name__)

EDS_PATH = Path(__file__).parent / "sim" / "drive.eds"
MODE_CODES = {"pp": 1, "csp": 8}
MODE_SUPPORT_BIT = {1: 0, 8: 7}      # 0x6502 bit per mode
NMT_RESET_COMMUNICATION, NMT_START = 0x82, 0x01
SDO_ATTEMPTS = 3


class BringUpError(RuntimeError):
    """A drive could not be configured; the message names the node and the object."""


@dataclass(frozen=True)
class EmcyRecord:
    code: int
    register: int
    text: str
    time: float              # wall clock, for humans
    monotonic: float         # for ordering against the cycle


@dataclass
class BringUpReport:
    node_id: int
    identity: dict[str, int] = field(default_factory=dict)
    supported_modes: int = 0
    mode: int = 0
    read_back: dict[str, int] = field(default_factory=dict)


def interpolation_period(period_s: float) -> tuple[int, int]:
    """0x60C2 as (value, exponent): value * 10**exponent seconds, value <= 255."""
    for exponent in (-3, -4, -5, -6):
        value = period_s * 10 ** (-exponent)
        if value <= 255 and abs(value - round(value)) < 1e-6:
            return int(round(value)), exponent
    raise ValueError(f"cycle period {period_s} s cannot be written to 0x60C2")


class DriveAxis:
    """One drive on the bus as the daemon sees it."""

    def __init__(self, network: canopen.Network, axis: AxisConfig, drives: DriveConfig,
                 bus: BusConfig, cycle_period_s: float) -> None:
        self.cfg = axis
        self.drives = drives
        self.bus = bus
        self.cycle_period_s = cycle_period_s
        self.node_id = axis.node_id
        self.node = canopen.RemoteNode(axis.node_id, str(EDS_PATH))
        self.node.sdo.RESPONSE_TIMEOUT = bus.sdo_timeout_s
        network.add_node(self.node)
        self._network = network
        self._sdo_lock = threading.Lock()
        self.driver = Cia402Driver()
        # Written by the notifier thread; plain attribute stores are atomic under the GIL.
        self.statusword = 0
        self.position = 0           # counts from the calibrated zero (raw - zero_offset)
        self.zero_offset = 0        # the drive's raw position at the calibrated zero
        self.tpdo_count = 0
        self.last_heartbeat: float | None = None
        self.nmt_state: int | None = None
        self.booted = threading.Event()
        self.last_emcy: EmcyRecord | None = None
        self.on_tpdo: Callable[[DriveAxis], None] | None = None
        self.mode = 0
        self.node.nmt.add_heartbeat_callback(self._heartbeat)
        self.node.emcy.add_callback(self._emcy)

    # ----------------------------------------------------------------------- callbacks
    def _heartbeat(self, state: int) -> None:
        self.last_heartbeat = time.monotonic()
        self.nmt_state = state
        if state == 0:
            self.booted.set()

    def _emcy(self, err: EmcyError) -> None:
        record = EmcyRecord(err.code, err.register, describe_emcy(err.code, err.register, err.data),
                            time.time(), time.monotonic())
        self.last_emcy = record

    def _tpdo(self, pdo: Any) -> None:
        # Decoded from the mapped bytes: canopen's ``Variable.raw`` getter formats a debug
        # message on every read, 14 per cycle here (~5 % of the daemon's CPU on a slow host).
        sw, pos = self._sw_var, self._pos_var
        self.statusword = sw.od.decode_raw(sw.data)
        self.position = pos.od.decode_raw(pos.data) - self.zero_offset
        self.tpdo_count += 1
        if self.on_tpdo is not None:
            self.on_tpdo(self)

    # ----------------------------------------------------------------------- SDO
    def _write(self, index: int, sub: int, value: int, report: BringUpReport, name: str) -> None:
        """Write then read back; a mismatch is a BringUpError naming the object."""
        try:
            var = self._var(index, sub)
            self._retrying(lambda: setattr(var, "raw", value))
            back = self._retrying(lambda: var.raw)
        except SdoError as exc:
            raise BringUpError(f"node {self.node_id} ({self.cfg.name}): writing {name} "
                               f"0x{index:04X}:{sub} = {value} failed: {exc}") from exc
        if back != value:
            raise BringUpError(f"node {self.node_id} ({self.cfg.name}): {name} 0x{index:04X}:{sub} "
                               f"reads back {back}, wrote {value}")
        report.read_back[name] = back

    def _retrying(self, action: Callable[[], Any]) -> Any:
        """An SDO transfer, repeated after a timeout: one lost frame must not fail bring-up."""
        for attempt in range(SDO_ATTEMPTS):
            try:
                return action()
            except SdoCommunicationError:
                if attempt == SDO_ATTEMPTS - 1:
                    raise
                log.warning("axis.sdo_retry", node=self.node_id, attempt=attempt + 1)
        raise AssertionError("unreachable")

    def _var(self, index: int, sub: int) -> SdoVariable:
        obj = self.node.sdo[index]
        return obj if isinstance(obj, SdoVariable) else obj[sub]

    def _read(self, index: int, sub: int = 0) -> int:
        var = self._var(index, sub)
        return int(self._retrying(lambda: var.raw))

    # ----------------------------------------------------------------------- bring-up
    def configure(self) -> BringUpReport:
        """Configure the drive in PRE-OPERATIONAL; blocking, call from a worker thread."""
        with self._sdo_lock:
            try:
                return self._configure()
            except SdoError as exc:
                raise BringUpError(f"node {self.node_id} ({self.cfg.name}): {exc}") from exc

    def _configure(self) -> BringUpReport:
        report = BringUpReport(self.node_id)
        ident = {"vendor_id": self._read(0x1018, 1), "product_code": self._read(0x1018, 2),
                 "revision": self._read(0x1018, 3), "serial": self._read(0x1018, 4)}
        report.identity = ident
        if ident["vendor_id"] != self.drives.vendor_id:
            raise BringUpError(f"node {self.node_id} ({self.cfg.name}): vendor 0x{ident['vendor_id']:X}"
                               f" is not the configured 0x{self.drives.vendor_id:X}: wrong drive?")
        if self.drives.product_code >= 0 and ident["product_code"] != self.drives.product_code:
            raise BringUpError(f"node {self.node_id} ({self.cfg.name}): product code "
                               f"0x{ident['product_code']:X} is not the configured "
                               f"0x{self.drives.product_code:X}")
        self._map_pdos(report)
        a, c, d = self.cfg, self.cfg.counts_per_unit, self.drives
        master, bus = self.bus.master_node_id, self.bus
        self._write(0x1017, 0, bus.node_heartbeat_ms, report, "producer_heartbeat")
        self._write(0x1016, 1, (master << 16) | bus.consumer_heartbeat_ms, report,
                    "consumer_heartbeat")
        self._write(0x6007, 0, d.abort_connection_option, report, "abort_connection_option")
        self._write(0x1029, 1, d.comm_error_behaviour, report, "comm_error_behaviour")
        self._write(0x605A, 0, d.quick_stop_option, report, "quick_stop_option")
        self._write(0x6085, 0, int(d.quick_stop_decel * c), report, "quick_stop_deceleration")
        self._write_soft_limits(self.zero_offset, report)
        self._write(0x6065, 0, int(d.following_error_window * c), report, "following_error_window")
        self._write(0x6066, 0, d.following_error_timeout_ms, report, "following_error_timeout")
        self._write(0x6081, 0, int(a.max_velocity * c), report, "profile_velocity")
        self._write(0x6083, 0, int(a.max_acceleration * c), report, "profile_acceleration")
        self._write(0x6084, 0, int(a.max_acceleration * c), report, "profile_deceleration")
        value, exponent = interpolation_period(self.cycle_period_s)
        self._write(0x60C2, 1, value, report, "interpolation_period")
        self._write(0x60C2, 2, exponent, report, "interpolation_exponent")
        self._select_mode(report)
        self.position = self._read(0x6064) - self.zero_offset
        self.statusword = self._read(0x6041)
        return report

    def _write_soft_limits(self, zero_offset: int, report: BringUpReport) -> None:
        """0x607D in the drive's raw counts: the configured limits are from the calibrated zero."""
        self._write(0x607D, 1, self.cfg.min_counts + zero_offset, report, "soft_limit_min")
        self._write(0x607D, 2, self.cfg.max_counts + zero_offset, report, "soft_limit_max")

    def write_soft_limits(self, zero_offset: int) -> None:
        """Before a new zero takes effect (robot disabled): the drive's own limits move with it."""
        with self._sdo_lock:
            self._write_soft_limits(zero_offset, BringUpReport(self.node_id))

    def raw_position(self) -> int:
        return self.position + self.zero_offset

    def _select_mode(self, report: BringUpReport) -> None:
        supported = self._read(0x6502)
        report.supported_modes = supported
        mode = MODE_CODES[self.drives.mode]
        if not supported >> MODE_SUPPORT_BIT[mode] & 1:
            if mode == MODE_CODES["csp"] and supported & 1:
                log.warning("axis.csp_unsupported_fallback_pp", node=self.node_id,
                            supported=f"0x{supported:X}")
                mode = MODE_CODES["pp"]
            else:
                raise BringUpError(f"node {self.node_id} ({self.cfg.name}): mode {self.drives.mode}"
                                   f" not supported (0x6502 = 0x{supported:X})")
        self._retrying(lambda: setattr(self.node.sdo[0x6060], "raw", mode))
        shown = self._read(0x6061)
        if shown != mode:
            raise BringUpError(f"node {self.node_id} ({self.cfg.name}): mode display 0x6061 = "
                               f"{shown}, wanted {mode}")
        self.mode = report.mode = mode

    def _map_pdos(self, report: BringUpReport) -> None:
        """RPDO1 = controlword + target, TPDO1 = statusword + position, all others off."""
        rpdo, tpdo = self.node.rpdo, self.node.tpdo
        self._retrying(rpdo.read)
        self._retrying(tpdo.read)
        for pdos, cob_base, (first, second) in (
                (rpdo, 0x200, (0x6040, 0x607A)), (tpdo, 0x180, (0x6041, 0x6064))):
            for num, pdo in pdos.map.items():
                pdo.clear()
                if num == 1:
                    pdo.add_variable(first)
                    pdo.add_variable(second)
                    pdo.cob_id = cob_base + self.node_id
                    pdo.trans_type = 1          # synchronous, every SYNC
                    pdo.enabled = True
                else:
                    pdo.enabled = False
            self._retrying(pdos.save)
        self._verify_pdos(report)
        self._sw_var, self._pos_var = tpdo[1].map[0], tpdo[1].map[1]
        self.rpdo1_cob = rpdo[1].cob_id
        tpdo[1].add_callback(self._tpdo)

    def _verify_pdos(self, report: BringUpReport) -> None:
        want = {0x1400: (0x200, [0x60400010, 0x607A0020]), 0x1800: (0x180, [0x60410010, 0x60640020])}
        for comm, (cob_base, entries) in want.items():
            mapping = comm + 0x200
            cob = self._read(comm, 1)
            got = [self._read(mapping, s) for s in range(1, self._read(mapping, 0) + 1)]
            if cob != cob_base + self.node_id or got != entries or self._read(comm, 2) != 1:
                raise BringUpError(f"node {self.node_id} ({self.cfg.name}): PDO 0x{comm:04X} reads "
                                   f"back COB-ID 0x{cob:X}, mapping {[hex(g) for g in got]}")
            for k in range(1, 4):
                if not self._read(comm + k, 1) & 0x8000_0000:
                    raise BringUpError(f"node {self.node_id}: PDO 0x{comm + k:04X} still enabled")
        report.read_back["pdo_mapping"] = 1

    # ----------------------------------------------------------------------- cycle
    def send(self, controlword: int, target: int) -> None:
        """RPDO1 for the next SYNC: controlword (U16) + target (I32), the mapping that
        bring-up wrote and read back. Packed directly: this runs 7 times a cycle and on
        the e-stop path, where canopen's per-variable encoding costs ~30 us a frame."""
        self._network.send_message(self.rpdo1_cob,
                                   RPDO1.pack(controlword, target + self.zero_offset))

    def read_fault_info(self) -> dict[str, int]:
        """0x1001 and 0x603F after a fault; blocking SDO, never from the notifier thread."""
        with self._sdo_lock:
            return {"error_register": self._read(0x1001), "error_code": self._read(0x603F)}

    def heartbeat_age(self, now: float) -> float | None:
        return None if self.last_heartbeat is None else now - self.last_heartbeat


def bring_up(network: canopen.Network, axes: list[DriveAxis], boot_timeout_s: float = 3.0,
             attempts: int = 3) -> list[BringUpReport]:
    """Reset, configure (in parallel, one worker per node) and start every drive.

    NMT reset communication goes again to a node whose boot-up did not come (a lost frame
    must not fail the start); after ``attempts`` the missing node is named.
    """
    for axis in axes:
        axis.booted.clear()
    network.nmt.send_command(NMT_RESET_COMMUNICATION)
    for attempt in range(1, attempts + 1):
        deadline = time.monotonic() + boot_timeout_s / attempts
        missing = [a for a in axes if not a.booted.wait(max(0.0, deadline - time.monotonic()))]
        if not missing:
            break
        if attempt == attempts:
            a = missing[0]
            raise BringUpError(f"node {a.node_id} ({a.cfg.name}) sent no boot-up within "
                               f"{boot_timeout_s} s of NMT reset communication: powered? wired?")
        for a in missing:
            log.warning("axis.no_bootup_retry", node=a.node_id, attempt=attempt)
            a.node.nmt.send_command(NMT_RESET_COMMUNICATION)
    with ThreadPoolExecutor(max_workers=len(axes), thread_name_prefix="bringup") as pool:
        reports = list(pool.map(lambda a: a.configure(), axes))
    network.nmt.send_command(NMT_START)
    return reports
