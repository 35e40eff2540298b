"""Aurora simulator, call by call (no pty): Combined API replies and CRCs, error codes,
frame numbering, out-of-volume flags, and the measurement model's error statistics.

Expected bytes come from shared/reference/ndi.md (CRC vectors §2, replies §1/§3, status §5);
replies are checked with the codec's parser, whose CRC is tested in test_ndi.py.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from hal.ndi import (
    FRAME_STEP,
    OKAY_REPLY,
    RESET_REPLY,
    encode_command,
    encode_error,
    parse_bx,
    parse_reply,
    parse_tx,
)
from hal.sim.aurora import SENSOR_HANDLE, AuroraDevice
from hal.sim.tracker_model import (
    PLANAR_CUBE,
    LissajousPose,
    MeasurementModel,
    quat_from_rotvec,
    rotation_error_deg,
)

INSIDE = ((10.0, -20.0, -200.0), (1.0, 0.0, 0.0, 0.0))
OUTSIDE = ((10.0, -20.0, -700.0), (1.0, 0.0, 0.0, 0.0))


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


class Pose:
    """Settable pose source."""

    def __init__(self, pose=INSIDE) -> None:
        self.pose = pose

    def __call__(self):
        return self.pose


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock()


@pytest.fixture
def source() -> Pose:
    return Pose()


@pytest.fixture
def dev(clock: FakeClock, source: Pose) -> AuroraDevice:
    return AuroraDevice(source, MeasurementModel(seed=1), clock=clock)


def send(dev: AuroraDevice, name: str, *args: str, crc: bool = True) -> bytes:
    return dev.command(encode_command(name, *args, crc=crc))


def text(reply: bytes) -> str:
    r = parse_reply(reply)      # verifies the CRC
    assert r.kind != "error", r
    return r.text


def tracking(dev: AuroraDevice) -> AuroraDevice:
    for cmd in (("INIT",), ("PINIT", "0A"), ("PENA", "0A", "D"), ("TSTART",)):
        assert send(dev, *cmd) == OKAY_REPLY, cmd
    return dev


# -- framing -----------------------------------------------------------------------------

def test_init_in_both_command_forms(dev: AuroraDevice) -> None:
    assert dev.command(b"INIT:E3A5\r") == b"OKAYA896\r"
    assert dev.command(b"INIT \r") == b"OKAYA896\r"


def test_bad_crc_unknown_command_and_malformed_input(dev: AuroraDevice) -> None:
    assert dev.command(b"INIT:0000\r") == encode_error(0x04) == b"ERROR046802\r"
    assert send(dev, "FOO", "12") == encode_error(0x01)
    assert dev.command(b"INIT\r") == encode_error(0x01)     # neither ':' nor ' '
    assert dev.command(b"\r") == encode_error(0x03)


def test_stream_of_bytes_split_anywhere(dev: AuroraDevice) -> None:
    assert dev.feed(b"IN") == []
    assert dev.feed(b"IT:E3A5\rVER:0") == [OKAY_REPLY]
    assert text(dev.feed(b"65EE\r")[0]).startswith("Aurora Control Firmware\n")
    assert dev.feed(b"X" * 2000) == [encode_error(0x02)]
    assert dev.feed(b"INIT:E3A5\r") == [OKAY_REPLY]       # the long junk was dropped


def test_lowercase_handle_is_crc_checked_as_sent(dev: AuroraDevice) -> None:
    send(dev, "INIT")
    assert dev.command(b"PINIT:0a0DEA\r") == OKAY_REPLY     # scikit-surgerynditracker's bytes
    assert dev.command(b"PENA:0aD6D07\r") == OKAY_REPLY


# -- commands ----------------------------------------------------------------------------

def test_reset_by_command_and_by_break(dev: AuroraDevice) -> None:
    tracking(dev)
    assert send(dev, "RESET") == RESET_REPLY == b"RESETBE6F\r"
    assert dev.mode == "reset" and dev.comm == "00000"
    assert send(dev, "PHSR", "00") == encode_error(0x10)    # needs INIT first
    send(dev, "INIT")
    assert dev.serial_break() == RESET_REPLY
    assert send(dev, "TSTART") == encode_error(0x10)
    assert send(dev, "RESET", "7") == encode_error(0x23)


def test_comm(dev: AuroraDevice) -> None:
    assert dev.command(b"COMM:500000048\r") == OKAY_REPLY    # ndicapi's 115200 8N1
    assert dev.comm == "50000"
    assert send(dev, "COMM", "A0000", crc=False) == OKAY_REPLY
    assert send(dev, "COMM", "90000") == encode_error(0x23)
    assert send(dev, "COMM", "5") == encode_error(0x07)


def test_ver_apirev_getinfo_echo(dev: AuroraDevice) -> None:
    ver = text(dev.command(b"VER:065EE\r"))
    assert ver.endswith("(C) Northern Digital Inc.\n")
    assert "\nFreeze Tag: AURORA Rev 011\n" in ver
    assert send(dev, "VER", "9") == encode_error(0x23)
    assert send(dev, "VER") == encode_error(0x07)
    assert text(send(dev, "APIREV")) == "D.002.007"
    assert send(dev, "GETINFO", "Features.Firmware.Version") == encode_error(0x01)
    assert dev.command(b"ECHO Testing!\r") == b"Testing!A81C\r"
    assert send(dev, "ECHO") == encode_error(0x03)


def test_beep_busy_while_beeping(dev: AuroraDevice, clock: FakeClock) -> None:
    assert send(dev, "BEEP", "2") == b"1D4C1\r"
    assert send(dev, "BEEP", "2") == b"01400\r"
    clock.t += 0.5
    assert send(dev, "BEEP", "1") == b"1D4C1\r"
    assert send(dev, "BEEP", "0") == encode_error(0x23)
    assert send(dev, "BEEP", "12") == encode_error(0x07)


def test_port_handle_sequence(dev: AuroraDevice) -> None:
    send(dev, "INIT")
    assert dev.command(b"PHSR:0020FF\r") == b"010A001C1B5\r"       # ndi.md §9.3
    assert send(dev, "PHSR", "01") == b"001414\r"
    assert send(dev, "PHSR", "02") == b"010A001C1B5\r"
    assert send(dev, "PHSR", "03") == b"001414\r"
    assert send(dev, "PENA", "0A", "D") == encode_error(0x0E)      # not initialised
    assert send(dev, "PINIT", "0B") == encode_error(0x08)
    assert send(dev, "PINIT", "0A") == OKAY_REPLY
    assert send(dev, "PINIT", "0A") == OKAY_REPLY                  # again, as scikit does
    assert send(dev, "PHSR", "02") == b"001414\r"
    assert send(dev, "PHSR", "03") == b"010A01F77F4\r"             # ndi.md §9.3
    assert send(dev, "PENA", "0A", "X") == encode_error(0x09)
    assert send(dev, "PENA", "0A") == encode_error(0x07)
    assert send(dev, "PENA", "0A", "D") == OKAY_REPLY
    assert text(send(dev, "PHSR", "04")) == "010A03F"
    assert text(send(dev, "PHSR", "00")) == "010A03F"
    assert send(dev, "PHSR", "07") == encode_error(0x23)
    assert send(dev, "PDIS", "0A") == OKAY_REPLY
    assert text(send(dev, "PHSR", "03")) == "010A01F"
    assert send(dev, "PHF", "0A") == OKAY_REPLY
    assert text(send(dev, "PHSR", "02")) == "010A001"


def test_phinf_fields_in_bit_order(dev: AuroraDevice) -> None:
    send(dev, "INIT")
    send(dev, "PINIT", "0A")
    basic = text(send(dev, "PHINF", "0A", "0001"))
    assert len(basic) == 33 and basic[8:20] == "NDI         " and basic.endswith("1F")
    full = text(send(dev, "PHINF", "0A", "0025"))     # basic + part number + location
    assert len(full) == 33 + 20 + 14 and full.startswith(basic)
    assert full[-6:] == "100100"                      # SCU, wired, port 01, channel 00
    assert send(dev, "PHINF", "0C", "0001") == encode_error(0x08)
    assert send(dev, "PHINF", "0A") == encode_error(0x07)


def test_tracking_mode_rules(dev: AuroraDevice) -> None:
    send(dev, "INIT")
    assert send(dev, "BX", "0801") == encode_error(0x0C)           # before TSTART
    assert send(dev, "TX", "0801") == encode_error(0x0C)
    assert send(dev, "TSTOP") == encode_error(0x0C)
    tracking(dev)
    assert send(dev, "TSTART") == encode_error(0x0C)
    assert send(dev, "PINIT", "0A") == encode_error(0x0C)
    assert send(dev, "BX", "0002") == encode_error(0x23)            # Polaris-only option
    assert send(dev, "TSTOP") == OKAY_REPLY
    assert dev.mode == "setup"
    assert send(dev, "BX", "0801") == encode_error(0x0C)


def test_bx_and_tx_report_the_same_frame(dev: AuroraDevice, clock: FakeClock) -> None:
    tracking(dev)
    bx = parse_bx(dev.command(b"BX:080100EC\r"))
    tx = parse_tx(dev.command(b"TX:0801C19B\r"))
    assert bx.system_status == tx.system_status == 0
    (b,), (t,) = bx.handles, tx.handles
    assert b.handle == t.handle == SENSOR_HANDLE
    assert b.valid and t.valid and not b.out_of_volume
    assert b.port_status == t.port_status == 0x3F
    assert b.frame_number == t.frame_number
    assert np.allclose(b.position_mm, t.position_mm, atol=0.006)   # TX: 0.01 mm fixed point
    assert np.allclose(b.quaternion, t.quaternion, atol=6e-5)
    assert parse_bx(send(dev, "BX", crc=True)).handles[0].valid     # option defaults to 0001
    assert parse_bx(dev.command(b"BX 0801\r")).frame_number == b.frame_number


def test_frame_numbers_follow_the_clock(dev: AuroraDevice, clock: FakeClock,
                                        source: Pose) -> None:
    tracking(dev)
    first = parse_bx(send(dev, "BX", "0801")).handles[0]
    same = parse_bx(send(dev, "BX", "0801")).handles[0]
    assert same == first                               # same frame: same measurement
    clock.t += 1 / 40
    second = parse_bx(send(dev, "BX", "0801")).handles[0]
    assert second.frame_number == first.frame_number + FRAME_STEP
    clock.t += 3 / 40
    assert parse_bx(send(dev, "BX", "0801")).frame_number == first.frame_number + 4 * FRAME_STEP
    assert dev.truth(second.frame_number) == INSIDE
    send(dev, "TSTOP")
    assert send(dev, "TSTART", "80") == OKAY_REPLY      # resets the frame counter
    assert parse_bx(send(dev, "BX", "0801")).frame_number == 0


def test_measured_pose_is_the_true_pose_within_the_model_error(dev: AuroraDevice) -> None:
    tracking(dev)
    h = parse_bx(send(dev, "BX", "0801")).handles[0]
    err = math.dist(h.position_mm, INSIDE[0])
    assert 0 < err < dev.model.error_bound_mm
    assert rotation_error_deg(h.quaternion, INSIDE[1]) < dev.model.error_bound_deg


def test_out_of_volume_and_missing_flags(dev: AuroraDevice, clock: FakeClock,
                                         source: Pose) -> None:
    tracking(dev)
    source.pose = OUTSIDE
    h = parse_bx(send(dev, "BX", "0801")).handles[0]
    assert h.valid and h.out_of_volume and h.port_status == 0x3F | 0x40
    m = parse_bx(send(dev, "BX", "0001")).handles[0]             # without 0x0800: MISSING
    assert m.status == "missing" and m.out_of_volume
    t = parse_tx(send(dev, "TX", "0001")).handles[0]
    assert t.status == "missing" and t.out_of_volume
    clock.t += 1 / 40
    source.pose = None                                             # sensor not seen at all
    m = parse_bx(send(dev, "BX", "0801")).handles[0]
    assert m.status == "missing" and not m.out_of_volume
    assert dev.truth(m.frame_number) is None


def test_initialised_but_not_enabled_handle_is_reported_disabled(dev: AuroraDevice) -> None:
    send(dev, "INIT")
    send(dev, "PINIT", "0A")
    send(dev, "TSTART")
    assert parse_bx(send(dev, "BX", "0801")).handles[0].status == "disabled"
    assert text(send(dev, "TX", "0801")) == "010ADISABLED\n0000"


def test_device_without_bx_rejects_it(clock: FakeClock, source: Pose) -> None:
    dev = tracking(AuroraDevice(source, clock=clock, bx_supported=False))
    assert send(dev, "BX", "0801") == encode_error(0x01)
    assert parse_tx(send(dev, "TX", "0801")).handles[0].valid


# -- measurement model -------------------------------------------------------------------

def _uniform_poses(n: int, seed: int) -> tuple[np.ndarray, list[np.ndarray]]:
    rng = np.random.default_rng(seed)
    lo, hi = np.array(PLANAR_CUBE.lo), np.array(PLANAR_CUBE.hi)
    return lo + (hi - lo) * rng.uniform(0, 1, (n, 3)), [
        quat_from_rotvec(rng.normal(0, 1, 3)) for _ in range(n)]


@pytest.mark.parametrize("seed", [0, 7])
def test_model_rms_errors_match_the_datasheet(seed: int) -> None:
    model = MeasurementModel(seed)
    positions, quats = _uniform_poses(4000, seed + 100)
    pos_err, rot_err = [], []
    for p, q in zip(positions, quats):
        m = model.measure(p, q)
        pos_err.append(math.dist(m.position_mm, p))
        rot_err.append(rotation_error_deg(m.quaternion, q))
        assert not m.out_of_volume
    rms_pos = math.sqrt(np.mean(np.square(pos_err)))
    rms_rot = math.sqrt(np.mean(np.square(rot_err)))
    assert 0.8 * 0.48 <= rms_pos <= 1.2 * 0.48
    assert 0.8 * 0.30 <= rms_rot <= 1.2 * 0.30
    assert max(pos_err) < model.error_bound_mm
    assert max(rot_err) < model.error_bound_deg


def test_model_distortion_is_static_and_smooth() -> None:
    model = MeasurementModel(3)
    p = np.array([20.0, 30.0, -300.0])
    a, ra = model.distortion(p)
    b, rb = model.distortion(p + [1.0, 0.0, 0.0])
    assert np.array_equal(a, model.distortion(p)[0])
    assert np.linalg.norm(a - b) < 0.02          # mm per mm: no jumps
    assert np.linalg.norm(ra - rb) < 1e-4


def test_model_is_deterministic_for_a_seed() -> None:
    def run(seed: int) -> list:
        model = MeasurementModel(seed)
        return [model.measure(*INSIDE) for _ in range(5)]

    assert run(4) == run(4)
    assert run(4) != run(5)
    assert len({m.position_mm for m in run(4)}) == 5             # fresh jitter each time


def test_model_flags_poses_outside_the_volume() -> None:
    model = MeasurementModel(0)
    assert model.measure(*OUTSIDE).out_of_volume
    assert not model.measure(*INSIDE).out_of_volume
    assert model.measure((0.0, 0.0, -20.0), INSIDE[1]).out_of_volume   # too close to the FG
    assert model.measure((260.0, 0.0, -300.0), INSIDE[1]).out_of_volume


def test_default_motion_stays_inside_the_volume(clock: FakeClock) -> None:
    motion = LissajousPose(PLANAR_CUBE.center, clock=clock)
    seen = []
    for _ in range(600):
        pos, q = motion()
        assert PLANAR_CUBE.contains(pos)
        assert abs(np.linalg.norm(q) - 1) < 1e-9
        seen.append(pos)
        clock.t += 0.1
    assert np.ptp(np.array(seen), axis=0).min() > 40           # it does move
    clock.t = 100.0
    again = LissajousPose(PLANAR_CUBE.center, clock=clock)
    assert again() == LissajousPose(PLANAR_CUBE.center, clock=clock)()
