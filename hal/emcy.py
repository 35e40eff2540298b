"""Readable text for CANopen emergency (EMCY) messages.

The drives report faults as bare numbers (EMCY code, error register 0x1001, and the same
code in 0x603F). Operators and logs need words and a first hint, so this module maps the
CiA 301 and CiA 402 codes the project can meet to text. Lookup goes from the exact code
to its sub-class (high byte) and then to its class (high nibble), so an unlisted code
still says which kind of problem it is.
"""

from __future__ import annotations

import struct

_EMCY_FRAME = struct.Struct("<HB5s")

# Exact codes: CiA 301 communication codes and the CiA 402 drive codes relevant to servo drives.
_CODES: dict[int, str] = {
    0x0000: "error reset / no error",
    0x1000: "generic error",
    0x2310: "continuous over-current",
    0x2320: "short circuit or earth leakage",
    0x2330: "earth leakage",
    0x2340: "short circuit",
    0x3110: "mains over-voltage",
    0x3120: "mains under-voltage",
    0x3210: "DC-link over-voltage",
    0x3220: "DC-link under-voltage",
    0x4110: "ambient temperature too high",
    0x4210: "device over-temperature",
    0x4310: "drive over-temperature",
    0x6010: "software reset by watchdog",
    0x6310: "loss of parameters",
    0x6320: "parameter error",
    0x7110: "brake chopper",
    0x7121: "motor blocked",
    0x7122: "motor error or commutation malfunction",
    0x7305: "incremental sensor 1 fault",
    0x7320: "position sensor fault",
    0x8110: "CAN overrun (objects lost)",
    0x8120: "CAN in error passive mode",
    0x8130: "heartbeat/life guard error",
    0x8140: "recovered from bus-off",
    0x8150: "CAN-ID collision",
    0x8210: "PDO not processed due to length error",
    0x8220: "PDO length exceeded",
    0x8240: "unexpected SYNC data length",
    0x8250: "RPDO timeout",
    0x8311: "excess torque",
    0x8611: "following error",
    0x8612: "reference limit",
    0xFF00: "manufacturer / device specific",
}

# Sub-classes by high byte.
_GROUPS: dict[int, str] = {
    0x00: "error reset / no error",
    0x10: "generic error",
    0x21: "current, device input side",
    0x22: "current inside the device",
    0x23: "current, device output side",
    0x31: "mains voltage",
    0x32: "voltage inside the device",
    0x33: "output voltage",
    0x41: "ambient temperature",
    0x42: "device temperature",
    0x43: "drive temperature",
    0x44: "supply temperature",
    0x51: "device supply",
    0x52: "control circuit",
    0x54: "power section",
    0x55: "data storage",
    0x61: "internal software",
    0x62: "user software",
    0x63: "data set",
    0x71: "power",
    0x72: "measurement circuit",
    0x73: "sensor",
    0x81: "communication",
    0x82: "protocol error",
    0x83: "torque",
    0x84: "velocity controller",
    0x85: "position controller",
    0x86: "positioning controller",
    0x87: "sync controller",
    0xF0: "additional functions",
    0xFF: "manufacturer / device specific",
}

# Classes by high nibble.
_CLASSES: dict[int, str] = {
    0x0: "error reset / no error",
    0x1: "generic error",
    0x2: "current",
    0x3: "voltage",
    0x4: "temperature",
    0x5: "device hardware",
    0x6: "device software",
    0x7: "additional modules",
    0x8: "monitoring",
    0x9: "external error",
}

_REGISTER_BITS: dict[int, str] = {
    0: "generic",
    1: "current",
    2: "voltage",
    3: "temperature",
    4: "communication",
    5: "device profile",
    7: "manufacturer",
}

_CAUSES: dict[int, str] = {
    0x8110: "CAN frames were lost: the bus or the drive is overloaded, lower the cycle rate",
    0x8120: "the drive sees many CAN errors: check wiring, termination and bit rate",
    0x8130: "the drive lost the master's heartbeat: check the daemon and the bus",
    0x8140: "the drive went bus-off and came back: check wiring, termination and bit rate",
    0x8210: "a received PDO is shorter than its mapping: master and drive PDO maps differ",
    0x8220: "a received PDO is longer than its mapping: master and drive PDO maps differ",
    0x8250: "the drive stopped receiving an expected RPDO: check the daemon's cycle",
    0x8611: "following error: mechanical block or limits too tight",
    0x8612: "the target hit a reference limit: check the software position limits",
    0x2310: "motor overloaded or blocked: check the load and the current limits",
    0x2320: "short circuit or earth leakage at the motor output: check the motor wiring",
    0x3210: "braking energy raised the DC link: lower the deceleration or add a brake resistor",
    0x3220: "the power supply sagged or is off: check the motor supply",
    0x4310: "the drive is too hot: check cooling and the duty cycle",
    0x6320: "the drive rejected a parameter: check what the daemon writes at boot",
    0x7121: "the motor cannot turn: check for a mechanical block or a closed brake",
}

_GROUP_CAUSES: dict[int, str] = {
    0x00: "the drive cleared its errors",
    0x81: "CAN communication problem: check wiring, termination and bit rate",
    0x82: "CANopen protocol problem: check the PDO mappings and the SYNC setup",
    0xFF: "manufacturer-specific code: look it up in the drive manual",
}

_CLASS_CAUSES: dict[int, str] = {
    0x1: "generic fault: read 0x1001 and 0x603F, then the drive manual",
    0x2: "current fault: check the motor, its wiring and the current limits",
    0x3: "voltage fault: check the power supply",
    0x4: "temperature fault: check cooling and the duty cycle",
    0x5: "drive hardware fault: power-cycle, replace the drive if it returns",
    0x6: "drive software or parameter fault: check the drive configuration",
    0x7: "motor, sensor or encoder fault: check them and their wiring",
    0x8: "control monitoring fault: check limits, gains and the mechanics",
    0x9: "external error: check the drive's external inputs",
}

_UNKNOWN_CAUSE = "unknown code: look it up in the drive manual"


def _check_code(code: int) -> None:
    if not 0 <= code <= 0xFFFF:
        raise ValueError(f"EMCY code out of range: {code!r}")


def _category(code: int) -> str | None:
    """Most specific class name of a code, or None outside the CiA classes."""
    return _GROUPS.get(code >> 8) or _CLASSES.get(code >> 12)


def describe_error_register(reg: int) -> str:
    """Names of the bits set in an error register (0x1001), e.g. "generic, communication"."""
    if not 0 <= reg <= 0xFF:
        raise ValueError(f"error register out of range: {reg!r}")
    if reg == 0:
        return "no error"
    return ", ".join(
        _REGISTER_BITS.get(bit, f"reserved bit {bit}") for bit in range(8) if reg & (1 << bit)
    )


def describe_emcy(code: int, register: int = 0, data: bytes = b"") -> str:
    """One line for an EMCY: code, name, class, error register and, if not all zero, data.

    Example: "0x8130 heartbeat/life guard error (communication); register 0x11: generic,
    communication".
    """
    _check_code(code)
    category = _category(code)
    name = _CODES.get(code)
    if name is None:
        text = f"unlisted code ({category})" if category else "unknown error class"
    elif category and category != name:
        text = f"{name} ({category})"
    else:
        text = name
    line = f"0x{code:04X} {text}; register 0x{register:02X}: {describe_error_register(register)}"
    if any(data):
        line += f"; data {data.hex(' ')}"
    return line


def describe_emcy_frame(payload: bytes) -> str:
    """Describe a raw 8-byte EMCY payload (code U16 LE, register U8, 5 manufacturer bytes)."""
    if len(payload) != _EMCY_FRAME.size:
        raise ValueError(f"EMCY payload must be {_EMCY_FRAME.size} bytes, got {len(payload)}")
    code, register, data = _EMCY_FRAME.unpack(payload)
    return describe_emcy(code, register, data)


def likely_cause(code: int) -> str:
    """Short operator hint for an EMCY code, from the exact code down to its class."""
    _check_code(code)
    return (
        _CAUSES.get(code)
        or _GROUP_CAUSES.get(code >> 8)
        or _CLASS_CAUSES.get(code >> 12)
        or _UNKNOWN_CAUSE
    )
