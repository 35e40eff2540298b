"""NDI Combined API codec (NDI Aurora electromagnetic tracker): CRC, commands, replies, BX/TX/GX.

Pure functions and frozen dataclasses; no serial I/O, no threads, no clocks. The driver and
the simulator are built on top of this module, so every parser here has an encoder that is
its exact inverse (``encode_*(parse_*(x)) == x`` byte for byte, and
``parse_*(encode_*(v)) == v`` for values the wire format can hold).

Wire formats (docs: ``shared/reference/ndi.md`` §1, §2, §5-§7; real Aurora recordings in
``shared/reference/aurora-recordings/``):

* CRC-16/ARC: poly 0x8005 reflected (0xA001), init 0, no final xor. ``crc16(b"OKAY") == 0xA896``.
* Command: ``NAME:params`` + CRC16(everything before it) as 4 uppercase hex + CR, or the
  no-CRC form ``NAME params`` + CR (``INIT \\r``, ``COMM 40000\\r``).
* ASCII reply: body + CRC16(body) as 4 uppercase hex + CR. The body may hold LF record
  separators (they are covered by the CRC); CR never occurs inside a body.
  ``OKAY``, ``RESET`` (sent unasked after a serial break / power-up; the device is then
  at 9600 8N1 with every handle dropped), ``ERRORxx``, ``WARNING`` / ``WARNINGxx``, or data.
* BX binary reply: ``C4 A5`` | length L (u16 LE) | header CRC (u16 LE over bytes 0..3) | body
  of L bytes | body CRC (u16 LE). Body = handle count N, per handle: id, status (0x01 valid
  -> 8 x float32 q0 qx qy qz tx ty tz err + u32 port status + u32 frame; 0x02 missing -> u32
  port status + u32 frame; 0x04 disabled -> nothing), then u16 system status.
* TX text reply: ``NN`` then per handle ``hh`` + (51-char transform | ``MISSING``) + 8-hex port
  status + 8-hex frame + LF, or ``hh`` + ``DISABLED`` + LF; then 4-hex system status.
* GX (legacy, Aurora Rev 005): three port lines (transform / ``MISSING`` / ``DISABLED``) + LF,
  then ``SSP3P2P1`` (system status, port 3, 2, 1 status as 2 hex each) + LF.

Port status bits that matter for tracking: 0x40 out of volume, 0x80 partially out of volume
(``HandlePose.out_of_volume`` / ``partially_out_of_volume``). With reply option 0x0801 an
out-of-volume sensor is still reported with its transform and bit 0x40 set; with 0x0001 it is
reported MISSING.
"""

from __future__ import annotations

import math
import re
import struct
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

__all__ = [
    "BX_START", "FRAME_STEP", "OKAY_REPLY", "RESET_REPLY", "QUATERNION_TOLERANCE",
    "PORT_OCCUPIED", "PORT_SWITCH_1", "PORT_SWITCH_2", "PORT_SWITCH_3", "PORT_INITIALIZED",
    "PORT_ENABLED", "PORT_OUT_OF_VOLUME", "PORT_PARTIALLY_OUT_OF_VOLUME", "PORT_BROKEN_SENSOR",
    "PORT_PROCESSING_EXCEPTION",
    "SYS_COMM_SYNC_ERROR", "SYS_COMM_CRC_ERROR", "SYS_RECOVERABLE_EXCEPTION",
    "SYS_HARDWARE_FAILURE", "SYS_HARDWARE_CHANGE", "SYS_PORT_OCCUPIED", "SYS_PORT_UNOCCUPIED",
    "NdiError", "NdiCrcError", "NdiReplyError", "NdiCommandError", "NdiDeviceError",
    "HandlePose", "BxReply", "TxReply", "Reply", "Command",
    "crc16", "crc_hex", "error_text", "describe_port_status", "describe_system_status",
    "encode_command", "parse_command", "encode_reply", "encode_error", "parse_reply",
    "valid_pose", "missing_pose", "disabled_pose",
    "encode_bx", "parse_bx", "find_bx_frame",
    "encode_tx", "parse_tx", "encode_gx", "parse_gx",
]

# ---------------------------------------------------------------------------------------------
# Errors


class NdiError(Exception):
    """Base class of everything this module raises about NDI data."""


class NdiCrcError(NdiError, ValueError):
    """A reply, frame or command whose CRC does not match its content."""


class NdiReplyError(NdiError, ValueError):
    """A reply or BX frame that is truncated, malformed or garbage (CRC aside)."""


class NdiCommandError(NdiError, ValueError):
    """A host command that is malformed (simulator side: what the device would reject)."""


class NdiDeviceError(NdiError):
    """The device answered ``ERRORxx``; ``code`` is the number, ``message`` its meaning."""

    def __init__(self, code: int, message: str, reply: str | None = None) -> None:
        super().__init__(f"NDI device error 0x{code:02X}: {message}")
        self.code = code
        self.message = message
        self.reply = reply


# ---------------------------------------------------------------------------------------------
# CRC-16 (CRC-16/ARC as NDI uses it)


def _make_table8() -> list[int]:
    table = []
    for i in range(256):
        c = i
        for _ in range(8):
            c = (c >> 1) ^ 0xA001 if c & 1 else c >> 1
        table.append(c)
    return table


_T8 = _make_table8()
# Two bytes at a time: for a 16-bit register, after xoring a little-endian 16-bit word into
# the CRC, the result of 16 shifts depends only on that xor, so one lookup per word.
_T8_HI = [a >> 8 for a in _T8]
_T8_LO = [a & 0xFF for a in _T8]
_T16 = [_T8_HI[lo] ^ _T8[hi ^ _T8_LO[lo]] for hi in range(256) for lo in range(256)]
del _T8_HI, _T8_LO


def crc16(data: bytes | bytearray | memoryview, crc: int = 0) -> int:
    """CRC-16 of ``data`` as NDI computes it (CRC-16/ARC; ``crc16(b"123456789") == 0xBB3D``).

    ``crc`` continues a running CRC (``crc16(b, crc16(a)) == crc16(a + b)``).
    """
    n = len(data)
    t16 = _T16
    for w in struct.unpack_from(f"<{n >> 1}H", data):
        crc = t16[crc ^ w]
    if n & 1:
        crc = (crc >> 8) ^ _T8[(crc ^ data[n - 1]) & 0xFF]
    return crc


def crc_hex(data: bytes | str) -> str:
    """The CRC as NDI writes it in ASCII: 4 uppercase hex digits."""
    if isinstance(data, str):
        data = data.encode("ascii")
    return f"{crc16(data):04X}"


# ---------------------------------------------------------------------------------------------
# Status bits and error codes

# A fresh device frame advances the frame number by this much (recorded Aurora sessions,
# shared/reference/ndi.md §8): a larger step means frames the host never saw.
FRAME_STEP = 8

PORT_OCCUPIED = 0x0001
PORT_SWITCH_1 = 0x0002
PORT_SWITCH_2 = 0x0004
PORT_SWITCH_3 = 0x0008
PORT_INITIALIZED = 0x0010
PORT_ENABLED = 0x0020
PORT_OUT_OF_VOLUME = 0x0040
PORT_PARTIALLY_OUT_OF_VOLUME = 0x0080
PORT_BROKEN_SENSOR = 0x0100
PORT_PROCESSING_EXCEPTION = 0x1000

_PORT_BITS = (
    (PORT_OCCUPIED, "occupied"), (PORT_SWITCH_1, "switch 1 / GPIO 1"),
    (PORT_SWITCH_2, "switch 2 / GPIO 2"), (PORT_SWITCH_3, "switch 3 / GPIO 3"),
    (PORT_INITIALIZED, "initialised"), (PORT_ENABLED, "enabled"),
    (PORT_OUT_OF_VOLUME, "out of volume"),
    (PORT_PARTIALLY_OUT_OF_VOLUME, "partially out of volume"),
    (PORT_BROKEN_SENSOR, "sensor coil broken"),
    (PORT_PROCESSING_EXCEPTION, "processing exception"),
)

SYS_COMM_SYNC_ERROR = 0x0001
SYS_COMM_CRC_ERROR = 0x0004
SYS_RECOVERABLE_EXCEPTION = 0x0008
SYS_HARDWARE_FAILURE = 0x0010
SYS_HARDWARE_CHANGE = 0x0020
SYS_PORT_OCCUPIED = 0x0040
SYS_PORT_UNOCCUPIED = 0x0080

_SYS_BITS = (
    (SYS_COMM_SYNC_ERROR, "communication sync error"),
    (0x0002, "too much external infrared (Polaris)"),
    (SYS_COMM_CRC_ERROR, "CRC error"),
    (SYS_RECOVERABLE_EXCEPTION, "recoverable processing exception"),
    (SYS_HARDWARE_FAILURE, "hardware failure"),
    (SYS_HARDWARE_CHANGE, "hardware change (Aurora: field generator disconnected)"),
    (SYS_PORT_OCCUPIED, "a port handle became occupied"),
    (SYS_PORT_UNOCCUPIED, "a port handle became unoccupied"),
)


def _describe_bits(value: int, bits: Sequence[tuple[int, str]]) -> list[str]:
    out = [text for mask, text in bits if value & mask]
    rest = value & ~sum(mask for mask, _ in bits)
    if rest:
        out.append(f"other bits 0x{rest:X}")
    return out


def describe_port_status(port_status: int) -> list[str]:
    """Names of the set port-status bits (ndi.md §5)."""
    return _describe_bits(port_status, _PORT_BITS)


def describe_system_status(system_status: int) -> list[str]:
    """Names of the set system-status bits (ndi.md §5)."""
    return _describe_bits(system_status, _SYS_BITS)


# Device error codes (ndi.md §4; codes that ndi.md lists only as a range are spelled out as in
# the NDI API guide / ndicapi.h).
_ERRORS: dict[int, str] = {
    0x01: "invalid command",
    0x02: "command too long",
    0x03: "command too short",
    0x04: "bad CRC in command",
    0x05: "timeout on command execution",
    0x06: "new COMM parameters failed",
    0x07: "wrong number of parameters",
    0x08: "invalid port handle",
    0x09: "invalid mode / tracking priority",
    0x0A: "invalid LED",
    0x0B: "invalid LED state",
    0x0C: "command invalid in current mode",
    0x0D: "no tool in port",
    0x0E: "port not initialised",
    0x0F: "port not enabled",
    0x10: "system not initialised",
    0x11: "TSTOP failed (failure to stop tracking)",
    0x12: "TSTART failed (failure to start tracking)",
    0x13: "failure to initialise tool in port (PINIT)",
    0x14: "invalid (position sensor) characterisation parameters",
    0x15: "INIT failed",
    0x16: "failure to start diagnostic mode",
    0x17: "failure to stop diagnostic mode",
    0x19: "failure to read firmware version",
    0x1A: "internal device error",
    0x1D: "failure to search for SROM IDs",
    0x1E: "failure to read SROM data",
    0x1F: "SROM write failure",
    0x20: "failure to select SROM",
    0x21: "failure to perform tool current test",
    0x23: "command parameter out of range",
    0x24: "no parameters for this volume",
    0x25: "failure to determine supported features",
    0x28: "too many tools enabled",
    0x2A: "heap full",
    0x2B: "port handle not allocated",
    0x2C: "port handle became unoccupied",
    0x2D: "all handles allocated",
    0x2E: "incompatible firmware versions",
    0x2F: "invalid port description",
    0x30: "port already has a handle",
    0x32: "invalid operation for this device",
    0x33: "feature not available",
    0x34: "user parameter does not exist",
    0x35: "invalid user parameter value type",
    0x36: "user parameter value out of range",
    0x37: "user parameter array index out of range",
    0x38: "user parameter size incorrect",
    0x39: "permission denied (read-only)",
    0x3B: "file not found",
    0x3C: "file write error",
    0x3D: "file read error",
    0x42: "device not present",
    0xF1: "too much environmental infrared (Polaris)",
    0xF4: "flash erase failure",
    0xF5: "flash write failure",
    0xF6: "flash read failure",
}


def error_text(code: int) -> str:
    """Meaning of device error ``code`` (the ``xx`` of ``ERRORxx``)."""
    return _ERRORS.get(code, f"unknown error code 0x{code:02X}")


# ---------------------------------------------------------------------------------------------
# Commands (host -> device)

_NAME_RE = re.compile(r"[A-Z0-9]+\Z")
_CMD_RE = re.compile(rb"([A-Za-z0-9]+)([: ])(.*)\r\Z", re.DOTALL)
_HEX4 = re.compile(rb"[0-9A-Fa-f]{4}\Z")


@dataclass(frozen=True)
class Command:
    """A parsed host command: ``name`` (as sent), ``params`` (text), ``crc`` (colon form)."""

    name: str
    params: str
    crc: bool


def encode_command(name: str, *args: str, crc: bool = True) -> bytes:
    """``NAME:params`` + CRC + CR (``crc=True``, what ndicapi sends) or ``NAME params`` + CR.

    ``args`` are the fixed-width parameter fields as text, concatenated without delimiters:
    ``encode_command("PENA", "0A", "D") == b"PENA:0ADAD1E\\r"``,
    ``encode_command("TX", "0801") == b"TX:0801C19B\\r"``,
    ``encode_command("INIT", crc=False) == b"INIT \\r"``.
    """
    if not _NAME_RE.match(name):
        raise NdiCommandError(f"command name {name!r} must be uppercase letters/digits")
    for a in args:
        if not isinstance(a, str):
            raise TypeError(f"NDI command parameters are fixed-width text, got {a!r}; "
                            "format numbers yourself, e.g. f'{handle:02X}'")
    params = "".join(args)
    if "\r" in params or "\n" in params or not params.isascii():
        raise NdiCommandError(f"command parameters must be ASCII without CR/LF: {params!r}")
    if crc:
        head = f"{name}:{params}".encode("ascii")
        return head + f"{crc16(head):04X}\r".encode("ascii")
    return f"{name} {params}\r".encode("ascii")


def parse_command(raw: bytes) -> Command:
    """Inverse of :func:`encode_command` (simulator side). Verifies the CRC of the colon form
    on the raw bytes (lowercase hex parameters are legal and CRC'd as sent)."""
    m = _CMD_RE.match(bytes(raw))
    if m is None:
        if not raw.endswith(b"\r"):
            raise NdiCommandError(f"command not terminated by CR: {bytes(raw)[:40]!r}")
        raise NdiCommandError(f"not an NDI command: {bytes(raw)[:40]!r}")
    name, sep, rest = m.group(1), m.group(2), m.group(3)
    if b"\r" in rest or not rest.isascii():
        raise NdiCommandError(f"garbage in command parameters: {bytes(raw)[:40]!r}")
    if sep == b" ":
        return Command(name.decode(), rest.decode(), False)
    if len(rest) < 4 or not _HEX4.match(rest[-4:]):
        raise NdiCommandError(f"colon-form command without 4-hex CRC: {bytes(raw)[:40]!r}")
    head = raw[:len(name) + 1 + len(rest) - 4]
    got, want = int(rest[-4:], 16), crc16(head)
    if got != want:
        raise NdiCrcError(f"command CRC mismatch in {bytes(raw)[:40]!r}: "
                          f"received {got:04X}, computed {want:04X}")
    return Command(name.decode(), rest[:-4].decode(), True)


# ---------------------------------------------------------------------------------------------
# ASCII replies (device -> host)


@dataclass(frozen=True)
class Reply:
    """A CRC-checked ASCII reply. ``kind``: ``okay`` | ``reset`` | ``error`` | ``warning`` |
    ``data``; ``text`` is the body without CRC and CR; ``code``/``message`` for errors
    (``message`` also for warnings)."""

    kind: str
    text: str
    code: int | None = None
    message: str | None = None

    @property
    def is_error(self) -> bool:
        return self.kind == "error"

    @property
    def lines(self) -> list[str]:
        """The LF-separated records of the body (a trailing LF adds no empty record)."""
        t = self.text[:-1] if self.text.endswith("\n") else self.text
        return t.split("\n")

    def raise_for_error(self) -> Reply:
        """Raise :class:`NdiDeviceError` for an ``ERRORxx`` reply, else return self."""
        if self.kind == "error":
            raise NdiDeviceError(self.code or 0, self.message or "", self.text)
        return self


OKAY_REPLY = b"OKAYA896\r"
RESET_REPLY = b"RESETBE6F\r"
BX_START = b"\xc4\xa5"


def encode_reply(text: str | bytes) -> bytes:
    """Body + CRC (4 uppercase hex) + CR: ``encode_reply("OKAY") == b"OKAYA896\\r"``."""
    body = text.encode("ascii") if isinstance(text, str) else bytes(text)
    if b"\r" in body:
        raise ValueError("a reply body cannot contain CR")
    return body + f"{crc16(body):04X}\r".encode("ascii")


def encode_error(code: int) -> bytes:
    """``ERRORxx`` reply: ``encode_error(0x13) == b"ERROR133A42\\r"``."""
    if not 0 <= code <= 0xFF:
        raise ValueError(f"error code out of range: {code}")
    return encode_reply(f"ERROR{code:02X}")


def _preview(raw: bytes | bytearray | memoryview) -> str:
    b = bytes(raw)
    return repr(b if len(b) <= 48 else b[:40] + b"..." + b[-6:])


def parse_reply(raw: bytes | bytearray | memoryview) -> Reply:
    """Parse one complete ASCII reply (body + 4 hex CRC + CR) and verify its CRC.

    Raises :class:`NdiReplyError` on truncation (no CR, shorter than CRC + CR), a CR inside
    the body, a non-hex CRC field, non-ASCII content, a binary BX frame or a malformed
    ``ERROR`` reply, and :class:`NdiCrcError` when the CRC does not match. ``ERRORxx`` is
    returned as ``kind="error"`` (use :meth:`Reply.raise_for_error`), not raised.
    """
    raw = bytes(raw)
    if raw.startswith(BX_START):
        raise NdiReplyError(f"binary BX frame where an ASCII reply was expected "
                            f"(use parse_bx): {_preview(raw)}")
    if not raw.endswith(b"\r"):
        raise NdiReplyError(f"truncated reply: no CR terminator: {_preview(raw)}")
    if len(raw) < 5:
        raise NdiReplyError(f"truncated reply: {len(raw)} bytes, need body + 4-hex CRC + CR: "
                            f"{_preview(raw)}")
    body, crc_field = raw[:-5], raw[-5:-1]
    if b"\r" in body:
        raise NdiReplyError(f"garbage: CR inside reply body (two replies run together?): "
                            f"{_preview(raw)}")
    if not _HEX4.match(crc_field):
        raise NdiReplyError(f"garbage or truncated reply: CRC field {crc_field!r} is not 4 hex "
                            f"digits: {_preview(raw)}")
    got, want = int(crc_field, 16), crc16(body)
    if got != want:
        raise NdiCrcError(f"reply CRC mismatch: received {got:04X}, computed {want:04X} "
                          f"over {len(body)} body bytes: {_preview(raw)}")
    if not body.isascii():
        raise NdiReplyError(f"garbage: non-ASCII bytes in reply body: {_preview(raw)}")
    text = body.decode("ascii")
    if text == "OKAY":
        return Reply("okay", text)
    if text == "RESET":
        return Reply("reset", text, message="device reset: 9600 baud 8N1, handles dropped")
    if text.startswith("ERROR"):
        code_s = text[5:]
        if len(code_s) != 2 or not _is_hex(code_s):
            raise NdiReplyError(f"malformed ERROR reply (want ERROR + 2 hex digits): {text!r}")
        code = int(code_s, 16)
        return Reply("error", text, code, error_text(code))
    if text.startswith("WARNING"):
        code_s = text[7:]
        code = int(code_s, 16) if len(code_s) == 2 and _is_hex(code_s) else None
        return Reply("warning", text, code, f"device warning {code_s}".rstrip())
    return Reply("data", text)


_HEXCHARS = frozenset("0123456789ABCDEFabcdef")


def _is_hex(s: str) -> bool:
    return bool(s) and all(c in _HEXCHARS for c in s)


def _text_of(reply: str | bytes | bytearray | memoryview | Reply) -> str:
    """Body text from a body string, a Reply or a raw reply (CRC checked, ERRORxx raised)."""
    if isinstance(reply, str):
        return reply
    if not isinstance(reply, Reply):
        reply = parse_reply(reply)
    return reply.raise_for_error().text


# ---------------------------------------------------------------------------------------------
# Tracking data types

_STATUSES = ("valid", "missing", "disabled", "unoccupied")


@dataclass(frozen=True)
class HandlePose:
    """One handle's entry of a BX/TX/GX reply.

    ``status``: ``valid`` | ``missing`` | ``disabled`` (``unoccupied`` only in TX/GX text).
    ``quaternion`` is (q0, qx, qy, qz), scalar first; ``position_mm`` (x, y, z) in mm;
    ``rms_mm`` the device's fit-error indicator - all three ``None`` unless valid.
    ``port_status`` and ``frame_number`` are 0 for disabled/unoccupied handles in BX and TX
    (not transmitted; the encoders ignore them), and ``frame_number`` is 0 in GX replies (no
    frame numbers there). The two volume flags are bits 0x40 / 0x80 of ``port_status``; build
    poses with :func:`valid_pose` / :func:`missing_pose` / :func:`disabled_pose` to keep them
    consistent (the encoders check).
    """

    handle: int
    status: str
    quaternion: tuple[float, float, float, float] | None
    position_mm: tuple[float, float, float] | None
    rms_mm: float | None
    port_status: int
    out_of_volume: bool
    partially_out_of_volume: bool
    frame_number: int

    @property
    def valid(self) -> bool:
        return self.status == "valid"


def valid_pose(handle: int, quaternion: Sequence[float], position_mm: Sequence[float],
               rms_mm: float = 0.0, port_status: int = 0x3F, frame_number: int = 0) -> HandlePose:
    """A valid handle (the volume flags follow from ``port_status``)."""
    q = tuple(float(v) for v in quaternion)
    p = tuple(float(v) for v in position_mm)
    if len(q) != 4 or len(p) != 3:
        raise ValueError("quaternion needs 4 values (q0 qx qy qz), position 3 (x y z)")
    return HandlePose(handle, "valid", q, p, float(rms_mm), port_status,  # type: ignore[arg-type]
                      bool(port_status & PORT_OUT_OF_VOLUME),
                      bool(port_status & PORT_PARTIALLY_OUT_OF_VOLUME), frame_number)


def missing_pose(handle: int, port_status: int = 0x3F, frame_number: int = 0) -> HandlePose:
    """A missing handle (no transform; port status and frame number still reported)."""
    return HandlePose(handle, "missing", None, None, None, port_status,
                      bool(port_status & PORT_OUT_OF_VOLUME),
                      bool(port_status & PORT_PARTIALLY_OUT_OF_VOLUME), frame_number)


def disabled_pose(handle: int) -> HandlePose:
    """A disabled handle (only its id and status are transmitted)."""
    return HandlePose(handle, "disabled", None, None, None, 0, False, False, 0)


class _Tracking:
    handles: tuple[HandlePose, ...]
    system_status: int

    def handle(self, handle: int) -> HandlePose | None:
        """The entry for port handle ``handle``, or None."""
        for h in self.handles:
            if h.handle == handle:
                return h
        return None

    @property
    def frame_number(self) -> int | None:
        """Highest frame number among valid/missing handles (None if there are none)."""
        nums = [h.frame_number for h in self.handles if h.status in ("valid", "missing")]
        return max(nums) if nums else None


@dataclass(frozen=True)
class BxReply(_Tracking):
    """Parsed BX frame: handles in device order and the 16-bit system status."""

    handles: tuple[HandlePose, ...]
    system_status: int


@dataclass(frozen=True)
class TxReply(_Tracking):
    """Parsed TX (or GX) text reply: handles in device order and the system status."""

    handles: tuple[HandlePose, ...]
    system_status: int


def _check_pose(h: HandlePose, where: str) -> None:
    """Encoder-side consistency checks shared by BX/TX/GX."""
    if h.status not in _STATUSES:
        raise ValueError(f"{where}: unknown handle status {h.status!r}")
    if not 0 <= h.handle <= 0xFF:
        raise ValueError(f"{where}: handle {h.handle} does not fit one byte")
    if h.status == "valid" and (h.quaternion is None or h.position_mm is None or h.rms_mm is None
                                or len(h.quaternion) != 4 or len(h.position_mm) != 3):
        raise ValueError(f"{where}: valid handle 0x{h.handle:02X} needs quaternion (4), "
                         "position_mm (3) and rms_mm")
    if not 0 <= h.port_status <= 0xFFFFFFFF or not 0 <= h.frame_number <= 0xFFFFFFFF:
        raise ValueError(f"{where}: port status / frame number of 0x{h.handle:02X} "
                         "must fit 32 bits")
    if (h.out_of_volume != bool(h.port_status & PORT_OUT_OF_VOLUME)
            or h.partially_out_of_volume
            != bool(h.port_status & PORT_PARTIALLY_OUT_OF_VOLUME)):
        raise ValueError(f"{where}: volume flags of 0x{h.handle:02X} disagree with port "
                         f"status 0x{h.port_status:08X} (bits 0x40/0x80); build poses "
                         "with valid_pose()/missing_pose()")


def _quat_ok(q0: float, qx: float, qy: float, qz: float, tol: float) -> bool:
    n2 = q0 * q0 + qx * qx + qy * qy + qz * qz
    return abs(n2 - 1.0) <= tol    # False for NaN


# ---------------------------------------------------------------------------------------------
# BX binary frames

_BX_HEAD = struct.Struct("<2sHH")          # start, reply length, header CRC
_BX_U16 = struct.Struct("<H")
_BX_HS = struct.Struct("<BB")              # handle, handle status
_BX_VALID = struct.Struct("<8fII")         # q0 qx qy qz tx ty tz err, port status, frame
_BX_MISSING = struct.Struct("<II")         # port status, frame
_BX_VALID_FULL = struct.Struct("<BB8fII")  # encoder
_BX_MISSING_FULL = struct.Struct("<BBII")

_HANDLE_VALID, _HANDLE_MISSING, _HANDLE_DISABLED = 0x01, 0x02, 0x04
# Accepted |q|^2 - 1 of a valid transform; float32 (BX) and 4-decimal (TX) rounding stay far below.
QUATERNION_TOLERANCE = 1e-3


def encode_bx(handles: Iterable[HandlePose], system_status: int = 0) -> bytes:
    """The BX binary frame (reply option 0x0001/0x0801) for ``handles`` - what
    ``parse_bx`` reads back, and what ndicapi's ``ndiGetBX*`` accept. Floats are sent as
    float32 (values round to float32 precision); disabled handles send id + status only."""
    parts = [b""]
    n = 0
    for h in handles:
        _check_pose(h, "encode_bx")
        n += 1
        if h.status == "valid":
            q, p = h.quaternion, h.position_mm
            parts.append(_BX_VALID_FULL.pack(h.handle, _HANDLE_VALID, *q, *p,  # type: ignore[misc]
                                             h.rms_mm, h.port_status, h.frame_number))
        elif h.status == "missing":
            parts.append(_BX_MISSING_FULL.pack(h.handle, _HANDLE_MISSING, h.port_status,
                                               h.frame_number))
        elif h.status == "disabled":
            parts.append(_BX_HS.pack(h.handle, _HANDLE_DISABLED))
        else:
            raise ValueError(f"encode_bx: BX has no {h.status!r} handle status")
    if n > 0xFF:
        raise ValueError(f"encode_bx: {n} handles do not fit the 1-byte count")
    if not 0 <= system_status <= 0xFFFF:
        raise ValueError(f"encode_bx: system status {system_status:#x} must fit 16 bits")
    parts[0] = bytes((n,))
    parts.append(_BX_U16.pack(system_status))
    body = b"".join(parts)
    head = BX_START + _BX_U16.pack(len(body))
    return head + _BX_U16.pack(crc16(head)) + body + _BX_U16.pack(crc16(body))


def parse_bx(frame: bytes | bytearray | memoryview, *,
             quaternion_tolerance: float | None = QUATERNION_TOLERANCE) -> BxReply:
    """Parse one complete BX frame (exactly L + 8 bytes) and verify both CRCs.

    Raises :class:`NdiCrcError` on a header or body CRC mismatch, :class:`NdiReplyError` on a
    wrong start sequence, truncation, trailing bytes, an unknown handle status, a body that
    does not add up (other reply options than 0x0001/0x0801) or a valid transform that is not
    finite or whose quaternion is not unit length (``|q|^2`` off 1 by more than
    ``quaternion_tolerance``; ``None`` skips that check). An ASCII ``ERRORxx`` reply given
    here raises :class:`NdiDeviceError` with the device's code.
    """
    if type(frame) is not bytes:
        frame = bytes(frame)          # no buffer exports held on the caller's bytearray
    n = len(frame)
    if n < 8:
        raise NdiReplyError(f"truncated BX frame: {n} bytes, a frame has at least 8")
    start, length, hcrc = _BX_HEAD.unpack_from(frame, 0)
    if start != BX_START:
        if frame.startswith(b"ERROR") and frame.endswith(b"\r"):
            parse_reply(frame).raise_for_error()
        raise NdiReplyError(f"not a BX frame: starts with {frame[:2].hex(' ')}, "
                            f"want c4 a5: {_preview(frame)}")
    want = crc16(frame[:4])
    if hcrc != want:
        raise NdiCrcError(f"BX header CRC mismatch: received {hcrc:04X}, computed {want:04X} "
                          f"(reply length field {length})")
    total = length + 8
    if n < total:
        raise NdiReplyError(f"truncated BX frame: {n} of {total} bytes (reply length {length})")
    if n > total:
        raise NdiReplyError(f"BX frame has {n - total} trailing bytes after its "
                            f"{total}-byte frame")
    (bcrc,) = _BX_U16.unpack_from(frame, total - 2)
    want = crc16(frame[6:total - 2])
    if bcrc != want:
        raise NdiCrcError(f"BX body CRC mismatch: received {bcrc:04X}, computed {want:04X} "
                          f"over {length} body bytes")
    if length < 3:
        raise NdiReplyError(f"BX body too short: {length} bytes (count + system status = 3)")
    count = frame[6]
    off = 7                     # offsets into the frame; the body is frame[6:6 + length]
    end = 6 + length - 2        # where the system status starts
    poses = []
    tol = quaternion_tolerance
    valid_s, missing_s = _BX_VALID.unpack_from, _BX_MISSING.unpack_from
    for i in range(count):
        if off + 2 > end:
            raise NdiReplyError(f"BX body ends inside handle {i + 1} of {count}")
        handle, hstatus = frame[off], frame[off + 1]
        off += 2
        if hstatus == _HANDLE_VALID:
            if off + 40 > end:
                raise NdiReplyError(f"BX body ends inside the transform of handle 0x{handle:02X}")
            q0, qx, qy, qz, tx, ty, tz, err, ps, fn = valid_s(frame, off)
            off += 40
            s = tx + ty + tz + err
            if s - s != 0.0:
                raise NdiReplyError(f"BX handle 0x{handle:02X}: non-finite position/error "
                                    f"({tx}, {ty}, {tz}, {err})")
            if tol is not None and not _quat_ok(q0, qx, qy, qz, tol):
                raise NdiReplyError(f"BX handle 0x{handle:02X}: quaternion ({q0}, {qx}, {qy}, "
                                    f"{qz}) is not unit length")
            poses.append(HandlePose(handle, "valid", (q0, qx, qy, qz), (tx, ty, tz), err, ps,
                                    bool(ps & 0x40), bool(ps & 0x80), fn))
        elif hstatus == _HANDLE_MISSING:
            if off + 8 > end:
                raise NdiReplyError(f"BX body ends inside missing handle 0x{handle:02X}")
            ps, fn = missing_s(frame, off)
            off += 8
            poses.append(HandlePose(handle, "missing", None, None, None, ps,
                                    bool(ps & 0x40), bool(ps & 0x80), fn))
        elif hstatus == _HANDLE_DISABLED:
            poses.append(HandlePose(handle, "disabled", None, None, None, 0, False, False, 0))
        else:
            raise NdiReplyError(f"BX handle 0x{handle:02X}: unknown handle status "
                                f"0x{hstatus:02X} (want 01 valid, 02 missing, 04 disabled)")
    if off != end:
        raise NdiReplyError(f"BX body has {end - off} unexplained bytes after {count} handles "
                            "(reply option other than 0x0001/0x0801?)")
    (system_status,) = _BX_U16.unpack_from(frame, end)
    return BxReply(tuple(poses), system_status)


def find_bx_frame(buffer: bytes | bytearray | memoryview, *, max_length: int = 4096
                  ) -> tuple[bytes | None, int]:
    """Find the first complete, CRC-valid BX frame in a byte stream.

    Returns ``(frame, consumed)``: ``frame`` is the frame's bytes (give it to
    :func:`parse_bx`) or None, and ``consumed`` is how many bytes at the start of ``buffer``
    the caller should drop (``del buffer[:consumed]``: skipped garbage plus the frame). With
    ``frame is None`` the bytes after ``consumed`` are kept because they may be the start of
    a frame still arriving. ``consumed - len(frame)`` bytes were skipped. ``buffer`` itself
    is not modified.

    Resynchronisation: a candidate needs ``C4 A5``, a header CRC that matches, a reply length
    of 3..``max_length`` and, once complete, a matching body CRC; otherwise the scan moves on
    by one byte, so a corrupted frame is skipped and the next good one is found. Everything
    that is not a BX frame is skipped - including an ASCII ``ERRORxx``/``RESET`` reply, so a
    driver should look at a reply's first bytes (``BX_START``) before calling this.
    """
    buf = buffer if isinstance(buffer, (bytes, bytearray)) else bytes(buffer)
    n = len(buf)
    i = 0
    head_s = _BX_HEAD.unpack_from
    u16_s = _BX_U16.unpack_from
    while True:
        i = buf.find(BX_START, i)
        if i < 0:
            # no start sequence: drop all but a trailing C4 that may be half of one
            return None, (n - 1 if n and buf[-1] == 0xC4 else n)
        if i + 6 > n:
            return None, i
        _, length, hcrc = head_s(buf, i)
        if hcrc != crc16(buf[i:i + 4]) or not 3 <= length <= max_length:
            i += 1
            continue
        end = i + length + 8
        if end > n:
            return None, i
        frame = bytes(buf[i:end])
        if u16_s(frame, length + 6)[0] != crc16(frame[6:-2]):
            i += 1
            continue
        return frame, end


# ---------------------------------------------------------------------------------------------
# TX / GX text replies

_Q_SCALE, _T_SCALE = 10000, 100
_TX_VALID = re.compile(
    r"([0-9A-Fa-f]{2})([+-][0-9]{5})([+-][0-9]{5})([+-][0-9]{5})([+-][0-9]{5})"
    r"([+-][0-9]{6})([+-][0-9]{6})([+-][0-9]{6})([+-][0-9]{5})([0-9A-Fa-f]{8})([0-9A-Fa-f]{8})\n")
_TX_MISSING = re.compile(r"([0-9A-Fa-f]{2})MISSING([0-9A-Fa-f]{8})([0-9A-Fa-f]{8})\n")
_TX_NODATA = re.compile(r"([0-9A-Fa-f]{2})(DISABLED|UNOCCUPIED)\n")
_GX_VALID = re.compile(
    r"([+-][0-9]{5})([+-][0-9]{5})([+-][0-9]{5})([+-][0-9]{5})"
    r"([+-][0-9]{6})([+-][0-9]{6})([+-][0-9]{6})([+-][0-9]{5})\n")
_GX_OTHER = re.compile(r"(MISSING|DISABLED|UNOCCUPIED)\n")
_GX_STATUS = re.compile(r"([0-9A-Fa-f]{2})([0-9A-Fa-f]{2})([0-9A-Fa-f]{2})([0-9A-Fa-f]{2})\n\Z")
_HEX2 = re.compile(r"[0-9A-Fa-f]{2}")
_HEX4S = re.compile(r"[0-9A-Fa-f]{4}\Z")


def _fixed(s: str, scale: int) -> float:
    v = int(s) / scale
    return -0.0 if v == 0 and s[0] == "-" else v


def _fmt(v: float, digits: int, scale: int, what: str, saturate: bool = False) -> str:
    if not math.isfinite(v):
        raise ValueError(f"{what} must be finite, got {v}")
    m = round(abs(v) * scale)
    limit = 10 ** digits - 1
    if m > limit:
        if not saturate:
            raise ValueError(f"{what} {v} does not fit {digits} digits at 1/{scale}")
        m = limit
    sign = "-" if (v < 0 or (v == 0 and math.copysign(1.0, v) < 0)) else "+"
    return f"{sign}{m:0{digits}d}"


def _transform_text(h: HandlePose, where: str) -> str:
    q, p = h.quaternion, h.position_mm
    assert q is not None and p is not None and h.rms_mm is not None
    return ("".join(_fmt(v, 5, _Q_SCALE, f"{where}: quaternion component") for v in q)
            + "".join(_fmt(v, 6, _T_SCALE, f"{where}: position (mm)") for v in p)
            + _fmt(h.rms_mm, 5, _Q_SCALE, f"{where}: error", saturate=True))


def _pose_from_fields(handle: int, g: Sequence[str], ps: int, fn: int, tol: float | None,
                      where: str) -> HandlePose:
    q = (_fixed(g[0], _Q_SCALE), _fixed(g[1], _Q_SCALE), _fixed(g[2], _Q_SCALE),
         _fixed(g[3], _Q_SCALE))
    if tol is not None and not _quat_ok(*q, tol):
        raise NdiReplyError(f"{where}: quaternion {q} of handle 0x{handle:02X} "
                            "is not unit length")
    pos = (_fixed(g[4], _T_SCALE), _fixed(g[5], _T_SCALE), _fixed(g[6], _T_SCALE))
    return HandlePose(handle, "valid", q, pos, _fixed(g[7], _Q_SCALE), ps,
                      bool(ps & 0x40), bool(ps & 0x80), fn)


def encode_tx(handles: Iterable[HandlePose], system_status: int = 0) -> bytes:
    """The complete TX reply (body + CRC + CR) for reply option 0x0001/0x0801, fixed-point
    fields as the device writes them (quaternion and error 4 decimals, position 2 decimals,
    sign always present; the error saturates at +99999 like the device's)."""
    handles = list(handles)
    if len(handles) > 0xFF:
        raise ValueError(f"encode_tx: {len(handles)} handles do not fit the 2-hex count")
    if not 0 <= system_status <= 0xFFFF:
        raise ValueError(f"encode_tx: system status {system_status:#x} must fit 16 bits")
    out = [f"{len(handles):02X}"]
    for h in handles:
        _check_pose(h, "encode_tx")
        if h.status == "valid":
            out.append(f"{h.handle:02X}{_transform_text(h, 'encode_tx')}"
                       f"{h.port_status:08X}{h.frame_number:08X}\n")
        elif h.status == "missing":
            out.append(f"{h.handle:02X}MISSING{h.port_status:08X}{h.frame_number:08X}\n")
        else:
            out.append(f"{h.handle:02X}{h.status.upper()}\n")
    out.append(f"{system_status:04X}")
    return encode_reply("".join(out))


def parse_tx(text: str | bytes | bytearray | memoryview | Reply, *,
             quaternion_tolerance: float | None = QUATERNION_TOLERANCE) -> TxReply:
    """Parse a TX reply (option 0x0001/0x0801): a body string (CRC already stripped), a
    :class:`Reply`, or the raw bytes with CRC + CR (then the CRC is verified and an
    ``ERRORxx`` reply raises :class:`NdiDeviceError`). Raises :class:`NdiReplyError` on any
    deviation from the fixed-width layout or a non-unit quaternion."""
    body = _text_of(text)
    if len(body) < 6 or not _HEX2.match(body):
        raise NdiReplyError(f"TX reply too short or no 2-hex handle count: {body[:40]!r}")
    count = int(body[:2], 16)
    pos = 2
    poses = []
    tol = quaternion_tolerance
    for i in range(count):
        m = _TX_VALID.match(body, pos)
        if m is not None:
            g = m.groups()
            poses.append(_pose_from_fields(int(g[0], 16), g[1:9], int(g[9], 16), int(g[10], 16),
                                           tol, "TX"))
        elif (m := _TX_MISSING.match(body, pos)) is not None:
            ps = int(m.group(2), 16)
            poses.append(HandlePose(int(m.group(1), 16), "missing", None, None, None, ps,
                                    bool(ps & 0x40), bool(ps & 0x80), int(m.group(3), 16)))
        elif (m := _TX_NODATA.match(body, pos)) is not None:
            poses.append(HandlePose(int(m.group(1), 16), m.group(2).lower(), None, None, None,
                                    0, False, False, 0))
        else:
            raise NdiReplyError(f"TX reply: handle {i + 1} of {count} at offset {pos} is not "
                                f"transform/MISSING/DISABLED + LF: {body[pos:pos + 60]!r}")
        pos = m.end()
    rest = body[pos:]
    if not _HEX4S.match(rest):
        raise NdiReplyError(f"TX reply: want 4-hex system status after {count} handles, "
                            f"got {rest[:40]!r}")
    return TxReply(tuple(poses), int(rest, 16))


def encode_gx(ports: Sequence[HandlePose], system_status: int = 0) -> bytes:
    """Legacy GX reply (option 0x0001) for exactly three ports (1, 2, 3 in that order):
    transform / MISSING / DISABLED lines, then system status and port 3, 2, 1 status as 2 hex
    each (ndicapi ``ndiGetGXPortStatus``). The handle ids are not transmitted."""
    if len(ports) != 3:
        raise ValueError("encode_gx: GX reports exactly three ports")
    if not 0 <= system_status <= 0xFF:
        raise ValueError("encode_gx: GX system status is 2 hex digits")
    out = []
    for h in ports:
        _check_pose(h, "encode_gx")
        if not 0 <= h.port_status <= 0xFF:
            raise ValueError("encode_gx: GX port status is 2 hex digits")
        out.append((_transform_text(h, "encode_gx") if h.status == "valid"
                    else h.status.upper()) + "\n")
    out.append(f"{system_status:02X}{ports[2].port_status:02X}{ports[1].port_status:02X}"
               f"{ports[0].port_status:02X}\n")
    return encode_reply("".join(out))


def parse_gx(text: str | bytes | bytearray | memoryview | Reply, *,
             quaternion_tolerance: float | None = QUATERNION_TOLERANCE) -> TxReply:
    """Parse a legacy GX reply (option 0x0001, as in the Aurora Rev 005 recording). Returns a
    :class:`TxReply` whose handles are the ports 1, 2, 3 (``handle`` = port number,
    ``frame_number`` 0). Unlike TX/BX, GX reports a port status for every port, so
    DISABLED/UNOCCUPIED ports keep theirs."""
    body = _text_of(text)
    pos = 0
    entries: list[tuple[str, Sequence[str] | None]] = []
    for port in range(1, 4):
        m = _GX_VALID.match(body, pos)
        if m is not None:
            entries.append(("valid", m.groups()))
        elif (m := _GX_OTHER.match(body, pos)) is not None:
            entries.append((m.group(1).lower(), None))
        else:
            raise NdiReplyError(f"GX reply: port {port} at offset {pos} is not "
                                f"transform/MISSING/DISABLED + LF: {body[pos:pos + 60]!r}")
        pos = m.end()
    m = _GX_STATUS.match(body, pos)
    if m is None:
        raise NdiReplyError(f"GX reply: want 8-hex status line + LF, got {body[pos:pos + 40]!r}")
    system_status = int(m.group(1), 16)
    port_status = (int(m.group(4), 16), int(m.group(3), 16), int(m.group(2), 16))
    poses = []
    for port, ((status, fields), ps) in enumerate(zip(entries, port_status), start=1):
        if status == "valid":
            assert fields is not None
            poses.append(_pose_from_fields(port, fields, ps, 0, quaternion_tolerance, "GX"))
        elif status == "missing":
            poses.append(HandlePose(port, "missing", None, None, None, ps, bool(ps & 0x40),
                                    bool(ps & 0x80), 0))
        else:
            poses.append(HandlePose(port, status, None, None, None, ps, bool(ps & 0x40),
                                    bool(ps & 0x80), 0))
    return TxReply(tuple(poses), system_status)
