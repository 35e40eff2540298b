"""EMCY codes and error registers turn into operator-readable text."""

from __future__ import annotations

import struct
from collections.abc import Callable

import pytest

from hal.emcy import describe_emcy, describe_emcy_frame, describe_error_register, likely_cause


def test_heartbeat_loss_reads_like_the_canopen_log() -> None:
    assert describe_emcy(0x8130, 0x11) == (
        "0x8130 heartbeat/life guard error (communication); register 0x11: generic, communication"
    )


@pytest.mark.parametrize(
    ("code", "text"),
    [
        (0x8110, "CAN overrun (objects lost) (communication)"),
        (0x8120, "CAN in error passive mode (communication)"),
        (0x8140, "recovered from bus-off (communication)"),
        (0x8210, "PDO not processed due to length error (protocol error)"),
        (0x8220, "PDO length exceeded (protocol error)"),
        (0x8611, "following error (positioning controller)"),
        (0x2310, "continuous over-current (current, device output side)"),
        (0x3210, "DC-link over-voltage (voltage inside the device)"),
        (0x4310, "drive over-temperature (drive temperature)"),
    ],
)
def test_exact_codes(code: int, text: str) -> None:
    assert describe_emcy(code).startswith(f"0x{code:04X} {text};")


@pytest.mark.parametrize(
    ("code", "text"),
    [
        (0x0000, "0x0000 error reset / no error"),
        (0x1000, "0x1000 generic error"),
        (0xFF00, "0xFF00 manufacturer / device specific"),
    ],
)
def test_names_equal_to_their_class_are_not_repeated(code: int, text: str) -> None:
    assert describe_emcy(code) == f"{text}; register 0x00: no error"


@pytest.mark.parametrize(
    ("code", "text"),
    [
        (0x8199, "0x8199 unlisted code (communication)"),
        (0x2399, "0x2399 unlisted code (current, device output side)"),
        (0x2F00, "0x2F00 unlisted code (current)"),
        (0x3999, "0x3999 unlisted code (voltage)"),
        (0x4999, "0x4999 unlisted code (temperature)"),
        (0x5999, "0x5999 unlisted code (device hardware)"),
        (0x6999, "0x6999 unlisted code (device software)"),
        (0x7999, "0x7999 unlisted code (additional modules)"),
        (0x8E00, "0x8E00 unlisted code (monitoring)"),
        (0x9000, "0x9000 unlisted code (external error)"),
        (0xFF42, "0xFF42 unlisted code (manufacturer / device specific)"),
        (0x0042, "0x0042 unlisted code (error reset / no error)"),
        (0xA000, "0xA000 unknown error class"),
        (0xF842, "0xF842 unknown error class"),
    ],
)
def test_unlisted_codes_fall_back_to_sub_class_then_class(code: int, text: str) -> None:
    assert describe_emcy(code).split(";")[0] == text


def test_manufacturer_data_is_shown_only_when_not_all_zero() -> None:
    assert "data" not in describe_emcy(0xFF00, 0x80, bytes(5))
    assert describe_emcy(0xFF00, 0x80, b"\x01\x00\x00\x00\xab").endswith(
        "; register 0x80: manufacturer; data 01 00 00 00 ab"
    )


def test_raw_frame() -> None:
    payload = struct.pack("<HB5s", 0x8611, 0x21, b"\x00\x00\x00\x00\x07")
    assert describe_emcy_frame(payload) == (
        "0x8611 following error (positioning controller); register 0x21: generic, device profile"
        "; data 00 00 00 00 07"
    )
    with pytest.raises(ValueError, match="8 bytes"):
        describe_emcy_frame(payload[:7])


@pytest.mark.parametrize(
    ("register", "text"),
    [
        (0x00, "no error"),
        (0x01, "generic"),
        (0x11, "generic, communication"),
        (0x3F, "generic, current, voltage, temperature, communication, device profile"),
        (0x80, "manufacturer"),
        (0x41, "generic, reserved bit 6"),
    ],
)
def test_error_register_bits(register: int, text: str) -> None:
    assert describe_error_register(register) == text


@pytest.mark.parametrize(
    ("code", "cause"),
    [
        (0x8130, "the drive lost the master's heartbeat: check the daemon and the bus"),
        (0x8611, "following error: mechanical block or limits too tight"),
    ],
)
def test_likely_cause_exact(code: int, cause: str) -> None:
    assert likely_cause(code) == cause


def test_likely_cause_falls_back_and_never_is_empty() -> None:
    assert likely_cause(0x8199) == likely_cause(0x8150)  # both only "CAN communication"
    assert "cleared" in likely_cause(0x0000)
    assert "drive manual" in likely_cause(0xFF17)
    assert "temperature" in likely_cause(0x4999)
    assert likely_cause(0xA000) == "unknown code: look it up in the drive manual"
    for code in range(0, 0x10000, 0x0111):
        assert likely_cause(code)


@pytest.mark.parametrize("call", [lambda: describe_emcy(0x10000), lambda: likely_cause(-1)])
def test_out_of_range_code_is_rejected(call: Callable[[], str]) -> None:
    with pytest.raises(ValueError, match="EMCY code out of range"):
        call()


def test_out_of_range_register_is_rejected() -> None:
    with pytest.raises(ValueError, match="error register out of range"):
        describe_error_register(0x100)
    with pytest.raises(ValueError, match="error register out of range"):
        describe_emcy(0x8130, -1)
