"""NDI Combined API codec (hal.ndi): CRC, commands, ASCII replies, BX/TX/GX tracking replies.

Expected values come from the protocol note (shared/reference/ndi.md: CRC table §2, BX
worked examples §6, TX example §7, error codes §4) and from three real NDI Aurora serial
sessions recorded by IGSTK, vendored byte for byte in tests/data/aurora-recordings/ (a few
recorded replies and commands are also copied below as golden bytes next to the checks).

Recorded bytes: IGSTK test data, Copyright (c) 2002-2008 Insight Software Consortium,
BSD 3-clause (full text in aurora-recordings/README.md).
"""

from __future__ import annotations

import math
import os
import random
import re
import struct
from pathlib import Path

import pytest

from hal.ndi import (
    BX_START,
    OKAY_REPLY,
    RESET_REPLY,
    BxReply,
    HandlePose,
    NdiCommandError,
    NdiCrcError,
    NdiDeviceError,
    NdiReplyError,
    TxReply,
    crc16,
    crc_hex,
    describe_port_status,
    describe_system_status,
    disabled_pose,
    encode_bx,
    encode_command,
    encode_error,
    encode_gx,
    encode_reply,
    encode_tx,
    error_text,
    find_bx_frame,
    missing_pose,
    parse_bx,
    parse_command,
    parse_gx,
    parse_reply,
    parse_tx,
    valid_pose,
)


def crc_reference(data: bytes, crc: int = 0) -> int:
    """The 8-line bitwise CRC of ndi.md §2, independent of the module's table version."""
    for b in data:
        crc ^= b
        for _ in range(8):
            crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
    return crc


def f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


# ---------------------------------------------------------------------------------------------
# CRC

CRC_VECTORS = [  # ndi.md §2 table
    (b"OKAY", 0xA896), (b"RESET", 0xBE6F), (b"INIT:", 0xE3A5), (b"VER:0", 0x65EE),
    (b"TSTART:", 0x5423), (b"TSTOP:", 0x2C14), (b"COMM:00000", 0x0084),
    (b"COMM:50000", 0x0048), (b"ERROR13", 0x3A42), (b"ERROR01", 0x6BC2), (b"00", 0x1414),
    (b"GETINFO:Features.Firmware.Version", 0x0492), (b"123456789", 0xBB3D),
    (b"PHSR:00", 0x20FF), (b"PHSR:01", 0xE03E), (b"PHSR:02", 0xE17E), (b"PHSR:03", 0x21BF),
    (b"PINIT:0A", 0xD5EB), (b"PENA:0AD", 0xAD1E), (b"TX:0001", 0x031A), (b"TX:0801", 0xC19B),
    (b"BX:0801", 0x00EC), (b"BX:0001", 0xC26D), (b"WARNING", 0x7423),
    (b"D.001.004", 0x50D4), (b"Testing!", 0xA81C), (b"Info.Timeout.PINIT=5\n", 0x96A7),
]


@pytest.mark.parametrize(("data", "crc"), CRC_VECTORS, ids=[v[0].decode() for v in CRC_VECTORS])
def test_crc_vectors_from_ndi_md(data: bytes, crc: int) -> None:
    assert crc16(data) == crc
    assert crc_reference(data) == crc


def test_crc_matches_bitwise_reference_for_every_length_and_input_type() -> None:
    rng = random.Random(1)
    for n in range(0, 300):
        data = bytes(rng.randrange(256) for _ in range(n))
        want = crc_reference(data)
        assert crc16(data) == want
        assert crc16(bytearray(data)) == want
        assert crc16(memoryview(data)) == want
        cut = n // 3
        assert crc16(data[cut:], crc16(data[:cut])) == want      # running CRC


def test_crc_hex_is_four_uppercase_digits() -> None:
    assert crc_hex("TX:0001") == "031A" and crc_hex(b"00") == "1414"
    assert crc_hex(b"PHSR:00") == "20FF"


def test_crc_residue_is_zero_with_crc_appended_little_endian() -> None:
    # ndi.md §2: why ndicapi can check a BX frame with one CRC over everything but the tail
    for data in (b"", b"\x01", b"OKAY", bytes(range(200))):
        assert crc16(data + struct.pack("<H", crc16(data))) == 0


# ---------------------------------------------------------------------------------------------
# Commands

@pytest.mark.parametrize(("args", "raw"), [
    (("INIT",), b"INIT:E3A5\r"),
    (("VER", "0"), b"VER:065EE\r"),
    (("PHSR", "00"), b"PHSR:0020FF\r"),
    (("PINIT", "0A"), b"PINIT:0AD5EB\r"),
    (("PENA", "0A", "D"), b"PENA:0ADAD1E\r"),
    (("TSTART",), b"TSTART:5423\r"),
    (("TSTOP",), b"TSTOP:2C14\r"),
    (("TX", "0001"), b"TX:0001031A\r"),
    (("TX", "0801"), b"TX:0801C19B\r"),
    (("BX", "0801"), b"BX:080100EC\r"),
    (("COMM", "00000"), b"COMM:000000084\r"),
    (("COMM", "5", "0", "0", "0", "0"), b"COMM:500000048\r"),
    (("GETINFO", "Features.Firmware.Version"), b"GETINFO:Features.Firmware.Version0492\r"),
    (("GX",), b"GX:C60B\r"),                        # recorded Rev 005: GX without parameters
    (("PINIT", "0a"), b"PINIT:0a0DEA\r"),           # scikit-surgerynditracker's lowercase
    (("PENA", "0a", "D"), b"PENA:0aD6D07\r"),
])
def test_encode_command_crc_form(args: tuple[str, ...], raw: bytes) -> None:
    assert encode_command(*args) == raw
    cmd = parse_command(raw)
    assert (cmd.name, cmd.params, cmd.crc) == (args[0], "".join(args[1:]), True)


def test_encode_command_space_form_has_no_crc() -> None:
    assert encode_command("INIT", crc=False) == b"INIT \r"            # recorded Rev 005
    assert encode_command("COMM", "40000", crc=False) == b"COMM 40000\r"
    assert encode_command("PENA", "1", "D", crc=False) == b"PENA 1D\r"
    cmd = parse_command(b"TSTART \r")
    assert (cmd.name, cmd.params, cmd.crc) == ("TSTART", "", False)


def test_encode_command_rejects_bad_input() -> None:
    with pytest.raises(TypeError, match="fixed-width text"):
        encode_command("PINIT", 10)  # type: ignore[arg-type]
    with pytest.raises(NdiCommandError):
        encode_command("pinit", "0A")
    with pytest.raises(NdiCommandError):
        encode_command("ECHO", "a\rb")


def test_parse_command_rejects_bad_crc_and_garbage() -> None:
    with pytest.raises(NdiCrcError, match="received 0000, computed E3A5"):
        parse_command(b"INIT:0000\r")
    with pytest.raises(NdiCrcError):
        parse_command(b"PINIT:0BD5EB\r")                              # PINIT:0A's CRC
    with pytest.raises(NdiCommandError, match="not terminated by CR"):
        parse_command(b"INIT:E3A5")
    with pytest.raises(NdiCommandError, match="4-hex CRC"):
        parse_command(b"INIT:\r")
    with pytest.raises(NdiCommandError):
        parse_command(b"\x00\xffINIT:E3A5\r")


# ---------------------------------------------------------------------------------------------
# ASCII replies

VER_REV006 = (b"Aurora Control Firmware\nNDI S/N: A4-X0118\nCharacterization Date: 08-03-2005\n"
              b"Freeze Tag: AURORA Rev 006\nFreeze Date: 08/19/05\n(C) Northern Digital Inc.\n"
              b"6B25\r")                                                   # recorded


def test_okay_reset_and_data_replies() -> None:
    assert OKAY_REPLY == b"OKAYA896\r" == encode_reply("OKAY")
    assert RESET_REPLY == b"RESETBE6F\r" == encode_reply("RESET")
    assert parse_reply(b"OKAYA896\r").kind == "okay"
    reset = parse_reply(b"RESETBE6F\r")
    assert reset.kind == "reset" and "9600" in (reset.message or "")
    phsr = parse_reply(b"030A0010B0010C001C254\r")                    # recorded PHSR:00
    assert (phsr.kind, phsr.text) == ("data", "030A0010B0010C001")
    assert parse_reply(b"001414\r").text == "00"
    assert parse_reply(b"1D4C1\r").text == "1"                          # BEEP accepted
    ver = parse_reply(VER_REV006)
    assert ver.kind == "data" and ver.lines[3] == "Freeze Tag: AURORA Rev 006"
    assert len(ver.lines) == 6
    assert parse_reply(encode_reply("Info.Timeout.PINIT=5\n")).text == "Info.Timeout.PINIT=5\n"


@pytest.mark.parametrize(("code", "text"), [  # ndi.md §4
    (0x01, "invalid command"), (0x04, "bad CRC in command"), (0x08, "invalid port handle"),
    (0x09, "invalid mode / tracking priority"),
    (0x0C, "command invalid in current mode"), (0x0D, "no tool in port"),
    (0x0E, "port not initialised"), (0x0F, "port not enabled"),
    (0x10, "system not initialised"), (0x13, "failure to initialise tool in port (PINIT)"),
    (0x14, "invalid (position sensor) characterisation parameters"),
    (0x15, "INIT failed"), (0x23, "command parameter out of range"),
    (0x28, "too many tools enabled"), (0x2A, "heap full"), (0x2C, "port handle became unoccupied"),
    (0x2D, "all handles allocated"), (0x30, "port already has a handle"),
    (0x32, "invalid operation for this device"), (0x42, "device not present"),
])
def test_error_replies_decode_to_documented_text(code: int, text: str) -> None:
    raw = encode_error(code)
    r = parse_reply(raw)
    assert (r.kind, r.code, r.message, r.is_error) == ("error", code, text, True)
    assert error_text(code) == text
    with pytest.raises(NdiDeviceError) as exc:
        r.raise_for_error()
    assert exc.value.code == code and text in str(exc.value)


def test_recorded_error_reply_and_unknown_codes() -> None:
    assert encode_error(0x13) == b"ERROR133A42\r"                        # recorded PINIT fail
    assert encode_error(0x01) == b"ERROR016BC2\r"                        # ndi.md §9.3
    assert parse_reply(b"ERROR133A42\r").message == "failure to initialise tool in port (PINIT)"
    assert error_text(0x99) == "unknown error code 0x99"
    assert parse_reply(encode_error(0x99)).message == "unknown error code 0x99"
    assert parse_reply(b"OKAYA896\r").raise_for_error().kind == "okay"


def test_warning_replies() -> None:
    w = parse_reply(b"WARNING7423\r")                                    # as MITK accepts it
    assert (w.kind, w.code) == ("warning", None)
    w = parse_reply(encode_reply("WARNING03"))
    assert (w.kind, w.code) == ("warning", 0x03)


@pytest.mark.parametrize(("raw", "exc", "match"), [
    (b"OKAYA897\r", NdiCrcError, "received A897, computed A896"),
    (b"OKAZA896\r", NdiCrcError, "CRC mismatch"),
    (b"KAYA896\r", NdiCrcError, "CRC mismatch"),                 # lost first byte
    (b"xxOKAYA896\r", NdiCrcError, "CRC mismatch"),              # garbage prefix
    (b"OKAYA896", NdiReplyError, "no CR"),                       # truncated
    (b"OKAYA8", NdiReplyError, "no CR"),
    (b"A8\r", NdiReplyError, "truncated reply"),
    (b"OKAYA8\r", NdiReplyError, "not 4 hex"),
    (b"OKAYzz96\r", NdiReplyError, "not 4 hex"),
    (b"OK\rAYA896\r", NdiReplyError, "CR inside"),
    (b"OKAYA896\rgarbage\r", NdiReplyError, "not 4 hex|CR inside"),
    (b"ERROR1" + b"%04X\r" % crc16(b"ERROR1"), NdiReplyError, "malformed ERROR"),
    (b"\xff\xfe" + b"%04X\r" % crc16(b"\xff\xfe"), NdiReplyError, "non-ASCII"),
    (BX_START + b"\x03\x00", NdiReplyError, "binary BX frame"),
])
def test_bad_replies_raise_clear_errors(raw: bytes, exc: type[Exception], match: str) -> None:
    with pytest.raises(exc, match=match):
        parse_reply(raw)


def test_every_single_byte_corruption_of_a_reply_is_caught() -> None:
    raw = encode_tx(POSES_3)
    for i in range(len(raw)):
        bad = bytearray(raw)
        bad[i] ^= 0x04
        with pytest.raises((NdiCrcError, NdiReplyError)):
            parse_reply(bytes(bad))


# ---------------------------------------------------------------------------------------------
# BX binary frames

BX_EXAMPLE_VALID = bytes.fromhex(  # ndi.md §6 worked example
    "c4a52d003043010a010000803f0000000000000000000000000000204100 00a4c1004016c3cdcccc3d"
    "3f000000d20400000000edb0".replace(" ", ""))
BX_EXAMPLE_MISSING_DISABLED = bytes.fromhex(
    "c4a50f0028e3020a027f000000d30400000b040000914e")

POSES_3 = [
    valid_pose(0x0A, (0.8157, -0.0068, 0.5783, 0.0), (-49.31, 57.13, -159.05), 0.0, 0x3F, 0x18),
    valid_pose(0x0B, (0.7041, 0.7100, -0.0058, 0.0), (51.35, 8.74, -245.57), 0.0123, 0x3F, 0x18),
    valid_pose(0x0C, (0.5, 0.5, -0.5, 0.5), (-120.0, 33.25, -400.5), 0.9, 0x7F, 0x18),
]


def test_bx_worked_examples_of_ndi_md_byte_exact() -> None:
    r = parse_bx(BX_EXAMPLE_VALID)
    assert r == BxReply((valid_pose(0x0A, (1, 0, 0, 0), (10.0, -20.5, -150.25), f32(0.1), 0x3F,
                                    1234),), 0)
    assert len(BX_EXAMPLE_VALID) == 53 and r.frame_number == 1234
    assert encode_bx([valid_pose(0x0A, (1, 0, 0, 0), (10.0, -20.5, -150.25), 0.1, 0x3F, 1234)]
                     ) == BX_EXAMPLE_VALID
    r = parse_bx(BX_EXAMPLE_MISSING_DISABLED)
    assert r.handles == (missing_pose(0x0A, 0x7F, 1235), disabled_pose(0x0B))
    assert r.handles[0].out_of_volume and not r.handles[0].partially_out_of_volume
    assert encode_bx(r.handles, r.system_status) == BX_EXAMPLE_MISSING_DISABLED


def test_bx_per_handle_sizes() -> None:
    assert len(encode_bx([])) == 8 + 3
    assert len(encode_bx([POSES_3[0]])) == 8 + 1 + 42 + 2
    assert len(encode_bx([missing_pose(0x0A)])) == 8 + 1 + 10 + 2
    assert len(encode_bx([disabled_pose(0x0A)])) == 8 + 1 + 2 + 2
    assert len(encode_bx(POSES_3)) == 8 + 129                           # 3 valid: L = 0x81


def _f32_pose(p: HandlePose) -> HandlePose:
    if not p.valid:
        return p
    assert p.quaternion and p.position_mm and p.rms_mm is not None
    return valid_pose(p.handle, [f32(v) for v in p.quaternion], [f32(v) for v in p.position_mm],
                      f32(p.rms_mm), p.port_status, p.frame_number)


MIXED = [
    POSES_3[0],
    missing_pose(0x0B, 0x3F, 0x20),                              # missing, in volume
    disabled_pose(0x0C),
    missing_pose(0x0D, 0x7F, 0x20),                              # 0x0001: out of volume = MISSING
    valid_pose(0x0E, (0, 1, 0, 0), (260.0, -240.0, -580.0), 1.5, 0x7F, 0x20),   # 0x0801, OOV
    valid_pose(0x0F, (0, 0, 0, 1), (249.0, 0.0, -60.0), 0.2, 0xBF, 0x20),      # partially OOV
]


@pytest.mark.parametrize("system_status", [0x0000, 0x0030, 0x00C0, 0xFFFF])
def test_bx_round_trip_valid_missing_disabled_out_of_volume(system_status: int) -> None:
    frame = encode_bx(MIXED, system_status)
    r = parse_bx(frame)
    assert r.system_status == system_status
    assert r.handles == tuple(_f32_pose(p) for p in MIXED)
    assert [h.status for h in r.handles] == ["valid", "missing", "disabled", "missing", "valid",
                                             "valid"]
    assert [(h.out_of_volume, h.partially_out_of_volume) for h in r.handles] == [
        (False, False), (False, False), (False, False), (True, False), (True, False),
        (False, True)]
    assert r.handle(0x0E) is r.handles[4] and r.handle(0x42) is None
    assert encode_bx(r.handles, r.system_status) == frame              # exact inverse


def test_bx_accepts_bytearray_and_memoryview_without_holding_the_buffer() -> None:
    buf = bytearray(encode_bx(POSES_3))
    assert parse_bx(buf) == parse_bx(memoryview(buf)) == parse_bx(bytes(buf))
    buf[0] ^= 1
    with pytest.raises(NdiReplyError):
        parse_bx(buf)
    del buf[:5]                      # no BufferError: nothing kept an export of the bytearray


def test_bx_every_single_byte_corruption_is_detected() -> None:
    frame = encode_bx(POSES_3, 0x0040)
    for i in range(len(frame)):
        for flip in (0x01, 0x80, 0xFF):
            bad = bytearray(frame)
            bad[i] ^= flip
            with pytest.raises((NdiCrcError, NdiReplyError)):
                parse_bx(bytes(bad))
            # and the stream scanner skips the damaged frame and finds the next good one
            got, used = find_bx_frame(bytes(bad) + frame)
            assert got == frame and used == 2 * len(frame)


def test_bx_header_and_body_corruption_name_the_failing_crc() -> None:
    frame = encode_bx(POSES_3)
    bad = bytearray(frame)
    bad[2] ^= 0x01                                                       # length field
    with pytest.raises(NdiCrcError, match="header CRC"):
        parse_bx(bytes(bad))
    bad = bytearray(frame)
    bad[40] ^= 0x10                                                      # a float
    with pytest.raises(NdiCrcError, match="body CRC"):
        parse_bx(bytes(bad))
    bad = bytearray(frame)
    bad[-1] ^= 0x10                                                      # the body CRC itself
    with pytest.raises(NdiCrcError, match="body CRC"):
        parse_bx(bytes(bad))
    with pytest.raises(NdiReplyError, match="not a BX frame"):
        parse_bx(b"\xa5\xc4" + frame[2:])                                # byte order swapped


def test_bx_truncation_and_trailing_bytes() -> None:
    frame = encode_bx(POSES_3)
    for k in range(len(frame)):
        with pytest.raises(NdiReplyError, match="truncated|not a BX frame"):
            parse_bx(frame[:k])
    with pytest.raises(NdiReplyError, match="trailing"):
        parse_bx(frame + b"\x00")


def _bx_with_body(body: bytes) -> bytes:
    """A frame with correct CRCs around an arbitrary body (to reach the structure checks)."""
    head = BX_START + struct.pack("<H", len(body))
    return head + struct.pack("<H", crc16(head)) + body + struct.pack("<H", crc16(body))


def test_bx_structure_errors_behind_valid_crcs() -> None:
    with pytest.raises(NdiReplyError, match="unknown handle status 0x03"):
        parse_bx(_bx_with_body(b"\x01\x0a\x03\x00\x00"))
    with pytest.raises(NdiReplyError, match="ends inside"):
        parse_bx(_bx_with_body(b"\x02\x0a\x04\x00\x00"))                  # 2 claimed, 1 there
    with pytest.raises(NdiReplyError, match="ends inside the transform"):
        parse_bx(_bx_with_body(b"\x01\x0a\x01" + bytes(20) + b"\x00\x00"))
    with pytest.raises(NdiReplyError, match="unexplained bytes"):       # e.g. option 0x0008
        parse_bx(_bx_with_body(b"\x01\x0a\x04" + bytes(7) + b"\x00\x00"))
    with pytest.raises(NdiReplyError, match="too short"):
        parse_bx(_bx_with_body(b"\x00\x00"))


def test_bx_rejects_non_unit_quaternion_and_non_finite_values() -> None:
    def raw_valid(q: tuple[float, ...], t: tuple[float, ...]) -> bytes:
        return _bx_with_body(struct.pack("<BBB8fIIH", 1, 0x0A, 1, *q, *t, 0.1, 0x3F, 8, 0))

    assert parse_bx(raw_valid((1, 0, 0, 0), (1, 2, 3))).handles[0].valid
    for q in [(0.5, 0, 0, 0), (0, 0, 0, 0), (1.01, 0, 0, 0), (math.nan, 0, 0, 1)]:
        with pytest.raises(NdiReplyError, match="not unit length"):
            parse_bx(raw_valid(q, (1, 2, 3)))
    assert parse_bx(raw_valid((0.5, 0, 0, 0), (1, 2, 3)), quaternion_tolerance=None).handles
    for t in [(math.nan, 0, 0), (0, math.inf, 0), (0, 0, -math.inf)]:
        with pytest.raises(NdiReplyError, match="non-finite"):
            parse_bx(raw_valid((1, 0, 0, 0), t))


def test_ascii_error_reply_to_bx_keeps_the_device_code() -> None:
    # ndicapi reports this as "bad CRC" (ndi.md §9.4); here the device's code survives
    with pytest.raises(NdiDeviceError) as exc:
        parse_bx(encode_error(0x0C))
    assert exc.value.code == 0x0C and "current mode" in exc.value.message


# --- stream resynchronisation


def _drain(stream: bytes, chunk_sizes: list[int]) -> tuple[list[bytes], bytearray]:
    """Feed ``stream`` in chunks like serial reads; collect the frames as a driver would."""
    frames, buf, pos, k = [], bytearray(), 0, 0
    while pos < len(stream):
        n = chunk_sizes[k % len(chunk_sizes)]
        k += 1
        buf += stream[pos:pos + n]
        pos += n
        while True:
            frame, used = find_bx_frame(buf)
            assert used <= len(buf)
            del buf[:used]
            if frame is None:
                break
            frames.append(frame)
    return frames, buf


def test_find_bx_frame_on_a_clean_stream_in_odd_chunks() -> None:
    frames = [encode_bx(MIXED[: 1 + k % 6], k) for k in range(40)]
    for sizes in ([1], [7], [53, 1, 200], [10_000]):
        got, rest = _drain(b"".join(frames), sizes)
        assert got == frames and rest == b""


def test_find_bx_frame_skips_garbage_prefix_suffix_and_corrupt_frames() -> None:
    rng = random.Random(7)
    good = [encode_bx(POSES_3[: 1 + k % 3], k) for k in range(60)]
    pieces: list[bytes] = []
    expected: list[bytes] = []
    for k, frame in enumerate(good):
        kind = k % 6
        if kind == 0:                                       # random garbage with fake starts
            pieces.append(bytes(rng.randrange(256) for _ in range(rng.randrange(1, 40))))
            pieces.append(BX_START + b"\x05")
        elif kind == 1:                                     # corrupted copy of a frame
            bad = bytearray(frame)
            bad[rng.randrange(len(bad))] ^= 1 << rng.randrange(8)
            pieces.append(bytes(bad))
        elif kind == 2:                                     # truncated frame (reply cut off)
            pieces.append(frame[: rng.randrange(1, len(frame) - 1)])
        elif kind == 3:                                     # an ASCII reply in between
            pieces.append(encode_error(0x0C))
        pieces.append(frame)
        expected.append(frame)
    pieces.append(b"\x00garbage suffix \xc4")
    stream = b"".join(pieces)
    for sizes in ([1], [3, 17], [64], [len(stream)]):
        got, rest = _drain(stream, sizes)
        assert [parse_bx(f) for f in got] == [parse_bx(f) for f in expected]
        assert got == expected
        assert rest == b"\xc4"            # a trailing C4 may be the start of the next frame


def test_find_bx_frame_waits_for_a_partial_frame_and_reports_skipped_bytes() -> None:
    frame = encode_bx(POSES_3)
    junk = b"\x01\x02\x03"
    assert find_bx_frame(b"") == (None, 0)
    assert find_bx_frame(junk) == (None, 3)
    assert find_bx_frame(junk + frame[:4]) == (None, 3)                 # header incomplete
    assert find_bx_frame(junk + frame[:60]) == (None, 3)                # body incomplete
    got, used = find_bx_frame(junk + frame + frame[:10])
    assert got == frame and used == len(junk) + len(frame)
    assert used - len(got) == len(junk)                                  # skipped bytes
    buf = bytearray(junk + frame)
    find_bx_frame(buf)
    assert buf == junk + frame                                           # not modified


def test_find_bx_frame_does_not_stall_on_a_false_header() -> None:
    # a header with a valid CRC but an absurd length must not make the scanner wait for it
    head = BX_START + struct.pack("<H", 60_000)
    fake = head + struct.pack("<H", crc16(head))
    frame = encode_bx(POSES_3)
    assert find_bx_frame(fake + frame) == (frame, len(fake) + len(frame))
    # a plausible false header is resolved once its claimed length has arrived
    head = BX_START + struct.pack("<H", 20)
    fake = head + struct.pack("<H", crc16(head))
    assert find_bx_frame(fake + frame) == (frame, len(fake) + len(frame))


# ---------------------------------------------------------------------------------------------
# TX text replies

TX_EXAMPLE = (b"010A+10000+00000+00000+00000+001000-002050-015025+010000000003F000004D2\n"
              b"0000104F\r")                                                 # ndi.md §7
TX_REC_VALID = (b"020A+08157-00068+05783+00000-004931+005713-015905+000000000003F00000018\n"
                b"0B+07041+07100-00058+00000+005135+000874-024557+000000000003F00000018\n"
                b"0000DF96\r")                                              # recorded
TX_REC_MISSING = b"020AMISSING0000003F00000000\n0BMISSING0000003F00000000\n0000E5D8\r"
TX_REC_OOV = (b"030AMISSING0000007F000001DB\n0BMISSING0000007F000001DB\n"
              b"0CMISSING0000007F000001DB\n00303922\r")                     # recorded 09_28
TX_REC_DISABLED = b"010ADISABLED\n0000B1B4\r"                              # recorded


def test_tx_example_of_ndi_md() -> None:
    p = valid_pose(0x0A, (1, 0, 0, 0), (10.0, -20.5, -150.25), 0.1, 0x3F, 1234)
    assert encode_tx([p]) == TX_EXAMPLE
    assert parse_tx(TX_EXAMPLE) == TxReply((p,), 0)


def test_tx_recorded_replies_decode_to_the_documented_values() -> None:
    r = parse_tx(TX_REC_VALID)
    a, b = r.handles
    assert (a.handle, a.status, a.quaternion) == (0x0A, "valid", (0.8157, -0.0068, 0.5783, 0.0))
    assert a.position_mm == (-49.31, 57.13, -159.05) and a.rms_mm == 0.0
    assert (a.port_status, a.frame_number, a.out_of_volume) == (0x3F, 0x18, False)
    assert b.position_mm == (51.35, 8.74, -245.57) and r.system_status == 0
    r = parse_tx(TX_REC_MISSING)
    assert [h.status for h in r.handles] == ["missing", "missing"]
    assert all(h.quaternion is None and h.position_mm is None for h in r.handles)
    r = parse_tx(TX_REC_OOV)
    assert all(h.out_of_volume and h.port_status == 0x7F for h in r.handles)
    assert r.system_status == 0x0030 and r.frame_number == 0x1DB
    assert describe_system_status(r.system_status) == [
        "hardware failure", "hardware change (Aurora: field generator disconnected)"]
    assert "out of volume" in describe_port_status(0x7F)
    r = parse_tx(TX_REC_DISABLED)
    assert r.handles == (disabled_pose(0x0A),) and r.frame_number is None
    for raw in (TX_REC_VALID, TX_REC_MISSING, TX_REC_OOV, TX_REC_DISABLED):
        r = parse_tx(raw)
        assert encode_tx(r.handles, r.system_status) == raw                 # byte exact


def test_tx_accepts_body_text_reply_or_raw_bytes() -> None:
    raw = encode_tx(POSES_3, 0x80)
    body = parse_reply(raw)
    assert parse_tx(raw) == parse_tx(body) == parse_tx(body.text)
    with pytest.raises(NdiCrcError):
        parse_tx(raw[:10] + bytes([raw[10] ^ 1]) + raw[11:])
    with pytest.raises(NdiDeviceError) as exc:
        parse_tx(encode_error(0x0C))
    assert exc.value.code == 0x0C


def _tx_pose(p: HandlePose) -> HandlePose:
    """What the 4/2-decimal text format can carry of ``p``."""
    if not p.valid:
        return p
    assert p.quaternion and p.position_mm and p.rms_mm is not None
    return valid_pose(p.handle, [round(v, 4) for v in p.quaternion],
                      [round(v, 2) for v in p.position_mm], min(round(p.rms_mm, 4), 9.9999),
                      p.port_status, p.frame_number)


@pytest.mark.parametrize("system_status", [0x0000, 0x0030, 0xFFFF])
def test_tx_round_trip_valid_missing_disabled_out_of_volume(system_status: int) -> None:
    poses = MIXED + [HandlePose(0x10, "unoccupied", None, None, None, 0, False, False, 0)]
    raw = encode_tx(poses, system_status)
    r = parse_tx(raw)
    assert r == TxReply(tuple(_tx_pose(p) for p in poses), system_status)
    assert encode_tx(r.handles, r.system_status) == raw


def test_tx_fixed_point_rounding_sign_and_saturation() -> None:
    p = valid_pose(0x0A, (math.sqrt(0.5), -math.sqrt(0.5), 0.0, -0.0),
                   (-0.004, 9999.99, -1234.567), 12.5, 0x3F, 0xFFFFFFFF)
    body = parse_reply(encode_tx([p])).text
    assert body == ("010A+07071-07071+00000-00000-000000+999999-123457+99999"
                    "0000003FFFFFFFFF\n0000")
    r = parse_tx(body)
    h = r.handles[0]
    assert h.rms_mm == 9.9999                                            # saturated like GX
    assert math.copysign(1, h.quaternion[3]) == -1                       # "-00000" kept
    assert encode_tx(r.handles) == encode_tx([p])
    with pytest.raises(ValueError, match="does not fit"):
        encode_tx([valid_pose(0x0A, (1, 0, 0, 0), (10_000.0, 0, 0))])
    with pytest.raises(ValueError, match="finite"):
        encode_tx([valid_pose(0x0A, (1, 0, 0, 0), (math.nan, 0, 0))])


@pytest.mark.parametrize("body", [
    "",
    "0",
    "010ADISABLED0000",                                     # LF missing
    "010ADISABLED\n",                                       # system status missing
    "010ADISABLED\n00001",                                  # trailing character
    "020ADISABLED\n0000",                                   # fewer handles than announced
    "010AMISSING0000003F0000000\n0000",                     # frame number one digit short
    "010A+1000+00000+00000+00000+001000-002050-015025+010000000003F000004D2\n0000",
    "010A 10000+00000+00000+00000+001000-002050-015025+010000000003F000004D2\n0000",
    "010A+10000+00000+00000+00000+001000-002050-015025+01000000X003F000004D2\n0000",
    "010AMISSING0000003F00000000\n0x00",
])
def test_tx_malformed_bodies_raise(body: str) -> None:
    with pytest.raises(NdiReplyError):
        parse_tx(body)


def test_tx_rejects_non_unit_quaternion() -> None:
    body = "010A+05000+00000+00000+00000+001000-002050-015025+010000000003F000004D2\n0000"
    with pytest.raises(NdiReplyError, match="not unit length"):
        parse_tx(body)
    assert parse_tx(body, quaternion_tolerance=None).handles[0].quaternion[0] == 0.5


# ---------------------------------------------------------------------------------------------
# GX (legacy) replies, Aurora Rev 005

GX_REC = [
    b"MISSING\nDISABLED\nDISABLED\n0000003F\n8087\r",
    b"+07238-00176-06896+00000-013657+007508-028175+39137\nDISABLED\nDISABLED\n0000003F\n2B67\r",
    b"+07562-04780-04466+00000-017294-001457-037265+99999\nDISABLED\nDISABLED\n0000003F\nC2E8\r",
]  # recorded (the file has no CR; the CRC covers the body up to and including the last LF)


def test_gx_recorded_replies() -> None:
    r = parse_gx(GX_REC[0])
    assert [h.status for h in r.handles] == ["missing", "disabled", "disabled"]
    assert [h.port_status for h in r.handles] == [0x3F, 0, 0] and r.system_status == 0
    r = parse_gx(GX_REC[1])
    h = r.handles[0]
    assert (h.handle, h.quaternion) == (1, (0.7238, -0.0176, -0.6896, 0.0))
    assert (h.position_mm, h.rms_mm) == ((-136.57, 75.08, -281.75), 3.9137)
    assert parse_gx(GX_REC[2]).handles[0].rms_mm == 9.9999                # saturated
    for raw in GX_REC:
        r = parse_gx(raw)
        assert encode_gx(r.handles, r.system_status) == raw


def test_gx_status_line_order_is_system_port3_port2_port1() -> None:
    ports = [missing_pose(1, 0x3F), disabled_pose(2), valid_pose(3, (1, 0, 0, 0), (0, 0, -100),
                                                                 0.5, 0x7F)]
    raw = encode_gx(ports, 0x20)
    assert parse_reply(raw).lines[-1] == "207F003F"
    assert parse_gx(raw).handles == tuple(ports) and parse_gx(raw).system_status == 0x20


# ---------------------------------------------------------------------------------------------
# Encoder input checks (the simulator must not send what a host would reject)


def test_encoders_reject_inconsistent_or_unencodable_poses() -> None:
    inconsistent = HandlePose(0x0A, "missing", None, None, None, 0x3F, True, False, 1)
    for enc in (encode_bx, encode_tx):
        with pytest.raises(ValueError, match="volume flags"):
            enc([inconsistent])
        with pytest.raises(ValueError, match="needs quaternion"):
            enc([HandlePose(0x0A, "valid", None, (0, 0, 0), 0.0, 0x3F, False, False, 1)])
        with pytest.raises(ValueError, match="status"):
            enc([HandlePose(0x0A, "lost", None, None, None, 0, False, False, 0)])
        with pytest.raises(ValueError, match="one byte"):
            enc([missing_pose(0x100)])
        with pytest.raises(ValueError, match="16 bits"):
            enc([], 0x10000)
    with pytest.raises(ValueError, match="no 'unoccupied'"):
        encode_bx([HandlePose(0x0A, "unoccupied", None, None, None, 0, False, False, 0)])
    with pytest.raises(ValueError, match="three ports"):
        encode_gx([missing_pose(1)])


# ---------------------------------------------------------------------------------------------
# The three recorded Aurora sessions, complete

REC_NAMES = ("aurora_stream_multichan_11_11_2005.txt", "aurora_stream_09_28_2005.txt",
             "aurora_stream_03_30_2005_1.txt")


# Vendored (BSD 3-clause, tests/data/aurora-recordings/README.md); another copy by env var.
REC_DIR = Path(os.environ.get("DESECT_NDI_RECORDINGS")
               or Path(__file__).resolve().parents[1] / "data" / "aurora-recordings")


_LAYOUT_A = re.compile(r"^\d+\.\d+  :    \(INFO\) (\d+)\. (command|receive)\[(\d+)\] (.*)$")
_RECORD_B = re.compile(r"^(?:\d\d:\d\d:\d\d)?([<>]) ?(.*)$")


def load_layout_a(path: Path) -> list[tuple[str, bytes]]:
    """(direction, raw bytes) of a numbered command/receive log; checks each stated length."""
    out = []
    for line in path.read_text(encoding="ascii").splitlines():
        m = _LAYOUT_A.match(line)
        if m is None:
            continue
        raw = re.sub(r"\\x([0-9A-Fa-f]{2})", lambda x: chr(int(x.group(1), 16)),
                     m.group(4)).encode("latin-1")
        assert len(raw) == int(m.group(3)), line
        out.append((">" if m.group(2) == "command" else "<", raw))
    return out


def load_layout_b(path: Path) -> list[tuple[str, bytes]]:
    """(direction, raw bytes) of the ``>``/``<`` transcript; the CR the mail copy lost is
    put back, continuation lines are joined with the LF they stood for."""
    text = path.read_text(encoding="ascii")
    text = re.sub(r"^<div[^>]*>", "", text).replace("</div>", "")
    recs: list[list] = []
    cur: list | None = None
    for line in text.split("\n"):
        m = _RECORD_B.match(line)
        if m is not None:
            if cur:
                recs.append(cur)
            cur = [m.group(1), [m.group(2)]]
        elif line == "":
            if cur:
                recs.append(cur)
            cur = None
        else:
            assert cur is not None, line
            cur[1].append(line)
    if cur:
        recs.append(cur)
    return [(d, "\n".join(lines).encode("ascii") + b"\r") for d, lines in recs]


def load(name: str) -> list[tuple[str, bytes]]:
    path = REC_DIR / name
    return load_layout_b(path) if name.endswith("_1.txt") else load_layout_a(path)


# Messages per file: (commands, replies) - the README's counts (114, 181, 946 + 146 commands).
REC_COUNTS = {REC_NAMES[0]: (56, 58), REC_NAMES[1]: (90, 91), REC_NAMES[2]: (1092, 1094)}
REC_RESETS = {REC_NAMES[0]: 2, REC_NAMES[1]: 1, REC_NAMES[2]: 2}     # unasked RESETBE6F


def _in_aurora_volume(p: tuple[float, float, float]) -> bool:
    """Generous envelope of the Aurora planar field generator volumes (cube / dome:
    about +-250..480 mm in x, y and 50..660 mm in front of the generator, z negative)."""
    x, y, z = p
    return abs(x) <= 500 and abs(y) <= 500 and -700 <= z <= -20


@pytest.mark.parametrize("name", REC_NAMES)
def test_recorded_replies_all_verify_and_commands_reencode(name: str) -> None:
    msgs = load(name)
    commands = [raw for d, raw in msgs if d == ">"]
    replies = [raw for d, raw in msgs if d == "<"]
    assert (len(commands), len(replies)) == REC_COUNTS[name]
    for raw in replies:
        parse_reply(raw)                     # every recorded CRC verifies (raises otherwise)
    for raw in commands:
        cmd = parse_command(raw)             # colon forms: CRC verified on the raw bytes
        assert encode_command(cmd.name, cmd.params, crc=cmd.crc) == raw
    kinds = [parse_reply(r).kind for r in replies]
    assert kinds.count("reset") == REC_RESETS[name]


@pytest.mark.parametrize("name", REC_NAMES[:2])
def test_recorded_tx_sessions(name: str) -> None:
    """Every TX reply parses, re-encodes byte for byte, and has sane poses and frames."""
    msgs = load(name)
    runs: list[list[TxReply]] = []
    pending_tx = False
    n_tx = n_valid = 0
    for d, raw in msgs:
        if d == ">":
            cmd = parse_command(raw)
            pending_tx = cmd.name == "TX"
            if cmd.name == "TSTART":
                runs.append([])
            continue
        if not pending_tx:
            continue
        pending_tx = False
        r = parse_tx(raw)
        n_tx += 1
        assert encode_tx(r.handles, r.system_status) == raw
        runs[-1].append(r)
        for h in r.handles:
            assert h.status in ("valid", "missing", "disabled")
            if h.valid:
                n_valid += 1
                assert h.quaternion is not None and h.position_mm is not None
                assert abs(math.hypot(*h.quaternion) - 1) < 5e-4
                assert h.quaternion[3] == 0.0            # 5DOF sensors: no roll, qz = 0
                assert _in_aurora_volume(h.position_mm), h
                assert 0 <= (h.rms_mm or 0) < 10
                assert h.port_status == 0x3F and not h.out_of_volume
            elif h.status == "missing":
                assert h.port_status in (0x3F, 0x7F)
                assert h.out_of_volume == (h.port_status == 0x7F)
    assert n_tx == 10 + (1 if name == REC_NAMES[0] else 0)
    assert n_valid == (18 if name == REC_NAMES[0] else 0)
    for run in runs:
        frames = [r.frame_number for r in run if r.frame_number is not None]
        for r in run:                                    # one frame number per reply
            assert len({h.frame_number for h in r.handles if h.status != "disabled"}) <= 1
        steps = [b - a for a, b in zip(frames, frames[1:])]
        assert all(s > 0 and s % 8 == 0 for s in steps), steps    # ndi.md §8: steps of 8


def test_recorded_tx_details() -> None:
    msgs = load(REC_NAMES[0])
    replies = [raw for d, raw in msgs if d == "<"]
    assert TX_REC_VALID in replies and TX_REC_MISSING in replies and TX_REC_DISABLED in replies
    assert b"ERROR133A42\r" in replies and VER_REV006 in replies
    assert TX_REC_OOV in [raw for d, raw in load(REC_NAMES[1]) if d == "<"]


def test_recorded_gx_session() -> None:
    """The Rev 005 transcript: every GX reply parses, re-encodes exactly, poses are sane."""
    msgs = load(REC_NAMES[2])
    n_gx = n_valid = 0
    pending = False
    for d, raw in msgs:
        if d == ">":
            pending = parse_command(raw).name == "GX"
            continue
        if not pending:
            continue
        pending = False
        r = parse_gx(raw)
        n_gx += 1
        assert encode_gx(r.handles, r.system_status) == raw
        assert [h.status for h in r.handles[1:]] == ["disabled", "disabled"]
        assert r.system_status == 0 and r.handles[0].port_status == 0x3F
        h = r.handles[0]
        if h.valid:
            n_valid += 1
            assert h.quaternion is not None and h.position_mm is not None
            assert abs(math.hypot(*h.quaternion) - 1) < 5e-4
            assert _in_aurora_volume(h.position_mm), h
            assert 0 <= (h.rms_mm or 0) <= 9.9999
    assert n_gx == 1070
    assert n_valid > 800
    for raw in GX_REC:
        assert raw in [r for d, r in msgs if d == "<"]


# ---------------------------------------------------------------------------------------------
# Benchmark helper (numbers are reported by tools/bench; here only that it runs and is exact)


def test_ndibench_runs() -> None:
    from tools.lib.ndibench import HANDLES, build_stream, bx_parse_rate

    stream = build_stream(5)
    got, rest = _drain(stream, [100])
    assert len(got) == 5 and rest == b""
    assert all(len(parse_bx(f).handles) == HANDLES for f in got)
    res = bx_parse_rate(0.01)
    assert res["ndi_bx_handles"] == 3 and res["ndi_bx_frames_per_s"] > 0
