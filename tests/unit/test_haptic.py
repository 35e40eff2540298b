"""The haptic master HAL: the sample and the force limit, the scripted master, recording and
replay, the UDP master end to end on loopback, the Sigma.7 against a fake SDK, the factory.

Time is a fake clock wherever a backend takes one; the UDP tests wait on the master's
datagram counter (a condition with a deadline), never on sleeps.
"""

from __future__ import annotations

import ctypes
import json
import math
import os
import socket
import struct
import subprocess
import sys
import types
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hal.haptic import (
    Buttons, Clutch, Gripper, HapticRecorder, HapticSample, HapticUnavailable, Hold,
    OperatorInput, Presence, Reach, RecordingMaster, ReplayMaster, ScriptedMaster, Sigma7Master,
    UdpHapticMaster, UdpHapticSender, load_recording, make_master, open_master,
)
from hal.haptic.base import slerp, unit_quaternion
from hal.haptic.scripted import min_jerk, parse_script
from hal.haptic.udp import (
    FORCE_SIZE, STATE_MAGIC, STATE_SIZE, DatagramError, decode_force, decode_state,
    encode_force, encode_state,
)

WAIT_S = 5.0                     # deadline for anything that crosses a socket
ROOT = Path(__file__).resolve().parents[2]


class FakeClock:
    def __init__(self, t: float = 100.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t

    def advance(self, dt: float) -> float:
        self.t += dt
        return self.t


def quat_z(deg: float) -> np.ndarray:
    a = math.radians(deg) / 2
    return np.array([math.cos(a), 0.0, 0.0, math.sin(a)])


def same_rotation(q1: Any, q2: Any, tol: float = 1e-9) -> bool:
    return abs(abs(float(np.dot(unit_quaternion(q1), unit_quaternion(q2)))) - 1.0) < tol


# --------------------------------------------------------------------------------------------
# The sample and the force limit (every backend goes through HapticMaster.set_force)
# --------------------------------------------------------------------------------------------

def test_sample_copies_freezes_and_refuses_non_finite() -> None:
    p = np.array([1.0, 2.0, 3.0])
    s = HapticSample(1.0, p, [1, 0, 0, 0], 0.5, 3, True, False, True)
    p[0] = 99.0
    assert s.position[0] == 1.0
    with pytest.raises(ValueError):
        s.position[0] = 5.0
    np.testing.assert_allclose(s.matrix, np.eye(3))
    for bad in ([np.nan, 0, 0], [0, 0]):
        with pytest.raises(ValueError):
            HapticSample(1.0, bad, [1, 0, 0, 0], 0.5, 0, True, False, True)
    inv = HapticSample.invalid(2.0, "stale")
    assert not inv.valid and inv.reason == "stale" and not inv.operator_present
    assert inv.position.tolist() == [0.0, 0.0, 0.0]


def test_force_is_clamped_by_norm_keeping_its_direction() -> None:
    m = ScriptedMaster(max_force_n=5.0, max_gripper_force_n=2.0, clock=FakeClock()).open()
    sent = m.set_force([30.0, 40.0, 0.0], gripper_force_n=-7.0)
    np.testing.assert_allclose(sent, [3.0, 4.0, 0.0])
    rec = m.forces.last
    assert rec is not None
    np.testing.assert_allclose(rec.force, [3.0, 4.0, 0.0])
    assert rec.gripper_force == -2.0
    small = m.set_force([1.0, -2.0, 0.5], 0.3)
    np.testing.assert_allclose(small, [1.0, -2.0, 0.5])
    assert m.forces.last.gripper_force == 0.3          # type: ignore[union-attr]
    assert m.counts["forces_clamped"] == 2


@pytest.mark.parametrize("force, grip", [([np.nan, 0, 0], 0.0), ([0, np.inf, 0], 0.0),
                                         ([1, 1, 1], math.nan), ([1, 1, 1], "x")])
def test_non_finite_force_sends_zero(force: list[float], grip: Any) -> None:
    m = ScriptedMaster(clock=FakeClock()).open()
    m.set_force([1.0, 1.0, 1.0])
    sent = m.set_force(force, grip)
    assert sent.tolist() == [0.0, 0.0, 0.0]
    assert m.forces.last.force.tolist() == [0.0, 0.0, 0.0]      # type: ignore[union-attr]
    assert m.forces.last.gripper_force == 0.0                   # type: ignore[union-attr]
    assert m.counts["forces_rejected"] == 1


def test_wrong_force_shape_sends_zero_then_raises() -> None:
    m = ScriptedMaster(clock=FakeClock()).open()
    m.set_force([2.0, 0.0, 0.0])
    with pytest.raises(ValueError):
        m.set_force([1.0, 2.0])
    assert m.forces.last.force.tolist() == [0.0, 0.0, 0.0]      # type: ignore[union-attr]


def test_close_sends_zero_force_first_and_read_after_close_is_invalid() -> None:
    clock = FakeClock()
    with ScriptedMaster(clock=clock) as m:
        m.set_force([1.0, 2.0, 3.0])
        assert m.read().valid and m.last_sample_time == clock.t
    assert m.forces.last.force.tolist() == [0.0, 0.0, 0.0]      # type: ignore[union-attr]
    assert m.forces.total == 2
    s = m.read()
    assert not s.valid and s.reason == "closed"
    with pytest.raises(RuntimeError):
        m.open()


def test_max_force_must_be_positive_and_finite() -> None:
    for bad in (0.0, -1.0, math.inf, math.nan):
        with pytest.raises(ValueError):
            ScriptedMaster(max_force_n=bad)


# --------------------------------------------------------------------------------------------
# Scripted master
# --------------------------------------------------------------------------------------------

def test_slerp_endpoints_midpoint_and_shorter_arc() -> None:
    a, b = quat_z(0.0), quat_z(120.0)
    assert same_rotation(slerp(a, b, 0.0), a) and same_rotation(slerp(a, b, 1.0), b)
    assert same_rotation(slerp(a, b, 0.5), quat_z(60.0))
    assert same_rotation(slerp(a, -b, 0.5), quat_z(60.0))       # -b is the same rotation
    assert slerp(a, b, 0.3)[0] >= 0.0


def test_min_jerk_profile() -> None:
    assert min_jerk(0.0) == 0.0 and min_jerk(1.0) == 1.0
    assert min_jerk(-1.0) == 0.0 and min_jerk(2.0) == 1.0
    assert min_jerk(0.5) == pytest.approx(0.5)
    assert min_jerk(0.25) == pytest.approx(10 / 64 - 15 / 256 + 6 / 1024)
    h = 1e-6                                          # zero velocity at both ends
    assert min_jerk(h) / h == pytest.approx(0.0, abs=1e-6)
    assert (1.0 - min_jerk(1.0 - h)) / h == pytest.approx(0.0, abs=1e-6)


def test_reach_endpoints_and_timing_follow_the_clock() -> None:
    clock = FakeClock(50.0)
    target = np.array([10.0, -20.0, 5.0])
    m = ScriptedMaster([Hold(1.0), Reach(2.0, position=target), Hold(1.0)],
                       start_position=(1.0, 1.0, 1.0), clock=clock).open()
    start = np.array([1.0, 1.0, 1.0])
    assert m.duration_s == 4.0
    s = m.read()
    np.testing.assert_allclose(s.position, start)
    assert s.t == 50.0
    clock.advance(1.0)                                  # the reach starts: still at the start
    np.testing.assert_allclose(m.read().position, start)
    clock.advance(0.5)                                  # a quarter of the reach
    np.testing.assert_allclose(m.read().position, start + min_jerk(0.25) * (target - start))
    clock.advance(0.5)                                  # half-way in time = half-way in space
    np.testing.assert_allclose(m.read().position, (start + target) / 2)
    clock.advance(1.0)                                  # the end of the reach
    np.testing.assert_allclose(m.read().position, target)
    assert not m.finished
    clock.advance(5.0)                                  # after the script: holds
    np.testing.assert_allclose(m.read().position, target)
    assert m.finished
    # evaluated against time, not against the number of reads
    np.testing.assert_allclose(m.at(2.0).position, (start + target) / 2)


def test_reach_rotation_and_relative_position() -> None:
    q = quat_z(90.0)
    m = ScriptedMaster([Reach(1.0, rotation=q), Reach(1.0, position=(0, 0, 5), relative=True),
                        Reach(1.0, position=(0, 0, 5), relative=True)],
                       start_position=(1.0, 2.0, 3.0))
    assert same_rotation(m.at(0.0).rotation, [1, 0, 0, 0])
    assert same_rotation(m.at(0.5).rotation, quat_z(45.0))
    assert same_rotation(m.at(1.0).rotation, q)
    np.testing.assert_allclose(m.at(1.0).position, [1.0, 2.0, 3.0])
    np.testing.assert_allclose(m.at(3.0).position, [1.0, 2.0, 13.0])
    assert same_rotation(m.at(3.0).rotation, q)


def test_clutch_presence_gripper_and_buttons_segments() -> None:
    m = ScriptedMaster([Hold(1.0), Clutch(True), Hold(0.5), Clutch(False), Presence(False),
                        Hold(1.0), Presence(True), Buttons(0b101), Gripper(0.0, duration_s=1.0)],
                       start_gripper=1.0)
    assert not m.at(0.99).clutch and m.at(1.0).clutch and m.at(1.49).clutch
    assert not m.at(1.5).clutch
    assert m.at(1.49).operator_present and not m.at(1.5).operator_present
    assert not m.at(2.49).operator_present and m.at(2.5).operator_present
    assert m.at(2.49).buttons == 0 and m.at(2.5).buttons == 0b101
    assert m.at(2.5).gripper == 1.0
    assert m.at(3.0).gripper == pytest.approx(0.5)
    assert m.at(3.5).gripper == 0.0 and m.at(100.0).gripper == 0.0


def test_script_from_dicts_and_its_errors() -> None:
    script = parse_script([{"op": "reach", "position": [1, 2, 3], "duration_s": 1},
                           {"op": "clutch", "pressed": True}, {"op": "hold", "duration_s": 2},
                           {"op": "presence", "present": False}])
    assert script == [Reach(1.0, position=(1.0, 2.0, 3.0)), Clutch(True), Hold(2.0),
                      Presence(False)]
    for bad, words in (([{"op": "jump"}], "unknown op"),
                       ([{"op": "hold", "duration_s": 1, "speed": 2}], "unknown keys"),
                       ([{"op": "hold"}], "hold"), ([{"op": "hold", "duration_s": -1}], ">= 0"),
                       ([{"op": "reach", "duration_s": 1}], "position"),
                       ([{"op": "gripper", "opening": 2}], "[0, 1]"), ([42], "expected")):
        with pytest.raises(ValueError) as e:
            ScriptedMaster(bad)                          # type: ignore[arg-type]
        assert words in str(e.value), (bad, str(e.value))


def test_tremor_is_seeded_band_limited_and_about_its_rms() -> None:
    a = ScriptedMaster(tremor_mm=0.1, seed=7)
    b = ScriptedMaster(tremor_mm=0.1, seed=7)
    c = ScriptedMaster(tremor_mm=0.1, seed=8)
    ts = np.arange(0.0, 10.0, 0.002)
    xa = np.array([a.at(t).position for t in ts])
    np.testing.assert_array_equal(xa, np.array([b.at(t).position for t in ts]))
    assert not np.allclose(xa[:100], np.array([c.at(t).position for t in ts[:100]]))
    rms = np.sqrt(np.mean(xa ** 2, axis=0))
    assert np.all((rms > 0.05) & (rms < 0.15)), rms
    spec = np.abs(np.fft.rfft(xa[:, 0])) ** 2
    freqs = np.fft.rfftfreq(len(ts), 0.002)
    in_band = spec[(freqs >= 7.5) & (freqs <= 12.5)].sum()
    assert in_band / spec.sum() > 0.95
    gone = ScriptedMaster([Presence(False)], tremor_mm=0.1, seed=7)
    assert gone.at(1.0).position.tolist() == [0.0, 0.0, 0.0]     # no hand, no tremor


def test_operator_hook_closes_the_loop_and_fields_it_leaves_follow_the_script() -> None:
    clock = FakeClock(0.0)
    goal = np.array([10.0, 0.0, 0.0])
    seen: list[tuple[float, np.ndarray]] = []

    def surgeon(t: float, previous: HapticSample) -> OperatorInput:
        seen.append((t, previous.position.copy()))
        return OperatorInput(position=previous.position + 0.5 * (goal - previous.position))

    m = ScriptedMaster([Hold(1.0), Clutch(True)], operator=surgeon, clock=clock).open()
    xs = []
    for _ in range(4):
        s = m.read()
        xs.append(s.position[0])
        clock.advance(0.5)
    assert xs == [5.0, 7.5, 8.75, 9.375]                 # halves the distance every read
    assert [t for t, _ in seen] == [0.0, 0.5, 1.0, 1.5]
    assert seen[1][1][0] == 5.0                          # it sees what the master returned
    assert not m.at(0.5).clutch and m.read().clutch      # the clutch still follows the script

    def leaves(t: float, previous: HapticSample) -> OperatorInput | None:
        return OperatorInput(operator_present=False) if t >= 1.0 else None

    m2 = ScriptedMaster(operator=leaves, clock=clock).open()
    assert m2.read().operator_present
    clock.advance(1.0)
    assert not m2.read().operator_present


# --------------------------------------------------------------------------------------------
# Recording and replay
# --------------------------------------------------------------------------------------------

DT = 2.0 ** -6                   # exact in binary: recorded and replayed times compare exactly


def _record_scripted(path: Path, clock: FakeClock, n: int = 50,
                     dt: float = DT) -> list[HapticSample]:
    m = ScriptedMaster([Reach(0.2, position=(5, 5, 5), rotation=quat_z(30)), Clutch(True),
                        Hold(0.1), Presence(False), Gripper(0.2)], tremor_mm=0.05, seed=3,
                       clock=clock)
    samples = []
    with RecordingMaster(m, path) as rec:
        for i in range(n):
            samples.append(rec.read())
            if i == 10:
                rec.set_force([9.0, 0.0, 0.0])             # clamped to 5 N, recorded as sent
            clock.advance(dt)
    return samples


def test_replay_reproduces_a_recording(tmp_path: Path) -> None:
    path = tmp_path / "session.jsonl"
    clock = FakeClock(10.0)
    samples = _record_scripted(path, clock)
    rec = load_recording(path)
    assert len(rec) == 50 and rec.header["source"] == "scripted"
    assert rec.force.shape == (2, 3)
    np.testing.assert_allclose(rec.force[0], [5.0, 0.0, 0.0])     # the clamped force
    np.testing.assert_allclose(rec.force[1], [0.0, 0.0, 0.0])     # close() zeroed it

    rclock = FakeClock(500.0)
    r = ReplayMaster(path, clock=rclock).open()
    for i, orig in enumerate(samples):
        s = r.read()
        assert s.t == rclock.t
        np.testing.assert_array_equal(s.position, orig.position)   # exact: full precision
        np.testing.assert_array_equal(s.rotation, orig.rotation)
        assert (s.gripper, s.buttons, s.operator_present, s.clutch, s.valid) == (
            orig.gripper, orig.buttons, orig.operator_present, orig.clutch, orig.valid), i
        rclock.advance(DT / 2)                              # between two recorded samples:
        np.testing.assert_array_equal(r.read().position, orig.position)   # the current one
        rclock.advance(DT / 2)
    rclock.advance(0.02)
    end = r.read()
    assert not end.valid and end.reason == "ended" and r.finished
    r.set_force([1.0, 0.0, 0.0])
    assert r.forces.total == 1


def test_replay_loops_and_speeds_up(tmp_path: Path) -> None:
    path = tmp_path / "s.jsonl.gz"                          # gzip, by the suffix
    samples = _record_scripted(path, FakeClock(0.0), n=10, dt=0.125)
    clock = FakeClock(0.0)
    r = ReplayMaster(path, loop=True, clock=clock).open()
    clock.advance(1.25 + 0.3)                               # one period (10 x 0.125 s) + 2.4 rows
    np.testing.assert_array_equal(r.read().position, samples[2].position)
    assert not r.finished
    fast = ReplayMaster(path, speed=2.0, clock=clock).open()
    clock.advance(0.35)                                     # 0.7 s of recording: row 5
    np.testing.assert_array_equal(fast.read().position, samples[5].position)


def test_recorder_is_atomic(tmp_path: Path) -> None:
    path = tmp_path / "out.jsonl"
    path.write_text("old recording\n")
    s = HapticSample(1.0, [1, 2, 3], [1, 0, 0, 0], 0.5, 1, True, False, True)
    rec = HapticRecorder(path, source="test")
    rec.record(s)
    rec.record(HapticSample.invalid(1.5, "stale"))
    assert path.read_text() == "old recording\n"           # untouched until close()
    parts = list(tmp_path.glob(".out.jsonl.*.part"))
    assert len(parts) == 1
    rec.close()
    assert not list(tmp_path.glob(".*.part"))
    loaded = load_recording(path)
    assert loaded.t.tolist() == [0.0, 0.5] and loaded.valid.tolist() == [True, False]
    assert loaded.reason == [None, "stale"]

    aborted = HapticRecorder(path, source="test")
    aborted.record(s)
    aborted.abort()
    assert not list(tmp_path.glob(".*.part"))
    assert len(load_recording(path)) == 2                   # the previous file survives

    with pytest.raises(ZeroDivisionError):
        with HapticRecorder(tmp_path / "crash.jsonl") as r2:
            r2.record(s)
            raise ZeroDivisionError
    assert len(load_recording(tmp_path / "crash.jsonl")) == 1    # complete up to the crash


@pytest.mark.parametrize("line, words", [
    ('{"t": 0, "p": [0, 0], "q": [1, 0, 0, 0], "g": 0, "b": 0, "op": true, "cl": false, '
     '"v": true}', "p must be"),
    ('{"t": 0, "p": [0, 0, 0], "q": [0, 0, 0, 0], "g": 0, "b": 0, "op": true, "cl": false, '
     '"v": true}', "non-zero"),
    ('{"t": 0, "p": [0, 0, 0], "q": [1, 0, 0, 0], "g": 3, "b": 0, "op": true, "cl": false, '
     '"v": true}', "outside"),
    ('{"t": 0, "p": [0, 0, 0], "q": [1, 0, 0, 0], "g": 0, "b": 0, "op": 1, "cl": false, '
     '"v": true}', "true or false"),
    ("nonsense", "not JSON"),
])
def test_bad_recording_lines_are_reported_with_their_line(tmp_path: Path, line: str,
                                                         words: str) -> None:
    path = tmp_path / "bad.jsonl"
    path.write_text(json.dumps({"format": "desectbot.haptic", "version": 1}) + "\n" + line + "\n")
    with pytest.raises(ValueError, match=r"bad\.jsonl:2") as e:
        load_recording(path)
    assert words in str(e.value)
    path.write_text('{"format": "other"}\n')
    with pytest.raises(ValueError, match="not a desectbot.haptic"):
        load_recording(path)


# --------------------------------------------------------------------------------------------
# UDP: the codec, then the daemon side and the sender end to end on loopback
# --------------------------------------------------------------------------------------------

def _state(seq: int, x: float = 1.0) -> bytes:
    s = HapticSample(0.0, [x, 2.0, 3.0], quat_z(20), 0.25, 0b11, True, True, True)
    return encode_state(seq, 12.5, s)


def test_state_and_force_codecs_round_trip_and_reject() -> None:
    data = _state(7)
    assert len(data) == STATE_SIZE == 92 and data[:4] == STATE_MAGIC
    d = decode_state(data)
    assert (d.seq, d.sender_time, d.position, d.gripper, d.buttons) == (7, 12.5, (1.0, 2.0, 3.0),
                                                                        0.25, 3)
    assert d.valid and d.operator_present and d.clutch and same_rotation(d.rotation, quat_z(20))
    f = decode_force(encode_force(9, 7, [1.0, -2.0, 0.5], 0.25))
    assert (f.seq, f.ack, f.force, f.gripper_force) == (9, 7, (1.0, -2.0, 0.5), 0.25)
    assert len(encode_force(1, 1, [0, 0, 0], 0)) == FORCE_SIZE == 56

    def reason(b: bytes) -> str:
        with pytest.raises(DatagramError) as e:
            decode_state(b)
        return e.value.reason

    assert reason(data[:-1]) == "length" and reason(b"") == "length"
    assert reason(b"XXXX" + data[4:]) == "magic"
    assert reason(data[:4] + b"\x02" + data[5:]) == "version"
    assert reason(data[:5] + b"\x01" + data[6:]) == "flags"
    assert reason(data[:6] + b"\x00\x80" + data[8:]) == "flags"
    nan_x = data[:24] + struct.pack(">d", math.nan) + data[32:]
    assert reason(nan_x) == "non_finite"
    bad_q = data[:48] + struct.pack(">d", 2.0) + data[56:]
    assert reason(bad_q) == "range"
    bad_g = data[:80] + struct.pack(">d", 1.5) + data[88:]
    assert reason(bad_g) == "range"


@pytest.fixture
def loopback() -> Any:
    clock = FakeClock(1000.0)
    master = UdpHapticMaster(host="127.0.0.1", port=0, stale_after_s=0.05, clock=clock).open()
    remote = ScriptedMaster([Reach(1.0, position=(10.0, 20.0, 30.0))], start_gripper=0.5,
                            max_force_n=3.0, clock=clock).open()
    sender = UdpHapticSender(remote, *master.address[:2], force_timeout_s=0.1, clock=clock)
    yield master, remote, sender, clock
    sender.close(close_master=True)
    master.close()


def test_udp_sample_arrives_and_goes_stale(loopback: Any) -> None:
    master, remote, sender, clock = loopback
    first = master.read()
    assert not first.valid and first.reason == "no_data"
    clock.advance(1.0)                                   # the remote is at its target
    sent = sender.step()
    assert master.wait_datagrams(1, WAIT_S)
    s = master.read()
    assert s.valid and s.t == clock.t and master.last_sample_time == clock.t
    np.testing.assert_allclose(s.position, sent.position)
    np.testing.assert_allclose(s.position, [10.0, 20.0, 30.0])
    assert s.gripper == 0.5 and s.operator_present and not s.clutch
    assert master.datagrams["accepted"] == 1
    clock.advance(0.049)
    assert master.read().valid
    clock.advance(0.002)                                 # older than stale_after_s
    stale = master.read()
    assert not stale.valid and stale.reason == "stale"


def test_udp_drops_garbage_short_and_old_datagrams_without_changing_the_sample(
        loopback: Any) -> None:
    master, remote, sender, clock = loopback
    sender.step()
    assert master.wait_datagrams(1, WAIT_S)
    good = master.read()
    newest = master.last_state.seq
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        cases = [
            (bytes(range(92)), "magic"),                  # garbage of the right length
            (b"\x00" * 7, "length"),                      # short
            (_state(newest + 1)[:-3], "length"),
            (_state(newest + 1)[:4] + b"\x09" + _state(newest + 1)[5:], "version"),
            (_state(newest), "sequence"),                 # a replay of the newest
            (_state(newest - 1), "sequence"),             # an older one
            (_state(newest + 5)[:24] + struct.pack(">d", math.inf)
             + _state(newest + 5)[32:], "non_finite"),
        ]
        for i, (data, _) in enumerate(cases, start=2):
            raw.sendto(data, master.address)
            assert master.wait_datagrams(i, WAIT_S)
    finally:
        raw.close()
    expected: dict[str, int] = {}
    for _, r in cases:
        expected[r] = expected.get(r, 0) + 1
    assert {k: v for k, v in master.datagrams.items() if k != "accepted"} == expected
    assert master.datagrams["accepted"] == 1
    after = master.read()
    assert after is good                                 # not even a new object
    assert master.last_state.seq == newest
    sender.step()                                        # the genuine sender goes on
    assert master.wait_datagrams(len(cases) + 2, WAIT_S)
    assert master.datagrams["accepted"] == 2


def test_udp_force_round_trip_is_clamped_twice_and_times_out(loopback: Any) -> None:
    master, remote, sender, clock = loopback
    assert master.set_force([1.0, 0.0, 0.0]).tolist() == [1.0, 0.0, 0.0]
    assert master.counts["forces_no_peer"] == 1          # nobody to send it to yet
    sender.step()
    assert master.wait_datagrams(1, WAIT_S)
    master.set_force([0.0, 4.0, 0.0], gripper_force_n=0.5)       # under the daemon's 5 N
    assert sender.poll_forces(WAIT_S) == 1
    np.testing.assert_allclose(remote.forces.last.force, [0.0, 3.0, 0.0])   # remote's 3 N
    assert remote.forces.last.gripper_force == 0.5
    assert sender.rtt_s is not None and sender.rtt_s >= 0.0
    master.set_force([100.0, 0.0, 0.0])                  # clamped to 5 N by the daemon side
    assert sender.poll_forces(WAIT_S) == 1
    np.testing.assert_allclose(remote.forces.last.force, [3.0, 0.0, 0.0])
    clock.advance(0.2)                                   # the daemon went quiet
    sender.poll_forces(0.0)
    assert remote.forces.last.force.tolist() == [0.0, 0.0, 0.0]
    assert sender.counts["force_timeouts"] == 1
    master.close()                                       # close() sends zero force first
    assert sender.poll_forces(WAIT_S) == 1
    assert sender.counts["forces"] == 3


def test_udp_sender_thread_forwards_continuously() -> None:
    master = UdpHapticMaster(port=0).open()
    remote = ScriptedMaster([Reach(0.05, position=(1.0, 0.0, 0.0))])
    sender = UdpHapticSender(remote, *master.address[:2], rate_hz=500.0).start()
    try:
        assert master.wait_datagrams(20, WAIT_S)
        assert master.read().valid and master.datagrams["accepted"] >= 20
        assert set(master.datagrams) == {"accepted"}
    finally:
        sender.close(close_master=True)
        master.close()
    assert remote.forces.last.force.tolist() == [0.0, 0.0, 0.0]   # type: ignore[union-attr]


def test_udp_sender_host_filter_drops_other_peers() -> None:
    master = UdpHapticMaster(port=0, sender_host="127.0.0.2").open()
    try:
        sender = UdpHapticSender(ScriptedMaster(), *master.address[:2])
        sender.step()
        assert master.wait_datagrams(1, WAIT_S)
        assert master.datagrams["peer"] == 1 and not master.read().valid
        sender.close(close_master=True)
    finally:
        master.close()


def test_tool_forwards_a_scripted_master_and_records(tmp_path: Path) -> None:
    script = tmp_path / "script.json"
    script.write_text(json.dumps([{"op": "reach", "position": [3, 0, 0], "duration_s": 0.1}]))
    master = UdpHapticMaster(port=0).open()
    rec = tmp_path / "sent.jsonl"
    proc = subprocess.Popen(
        [sys.executable, str(ROOT / "tools" / "haptic-udp"), "--to",
         f"127.0.0.1:{master.address[1]}", "--kind", "scripted", "--script", str(script),
         "--rate", "200", "--record", str(rec), "--duration", "30", "--status-every", "0"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT,
        env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        assert master.wait_datagrams(10, 60.0), "no datagrams from tools/haptic-udp"
        master.set_force([1.0, 0.0, 0.0])
        assert master.read().valid
    finally:
        proc.terminate()                                 # SIGTERM: stops with zero force
        out, _ = proc.communicate(timeout=30)
        master.close()
    assert proc.returncode == 0, out
    assert "stopped" in out
    loaded = load_recording(rec)
    assert len(loaded) >= 10 and loaded.header["source"] == "scripted"
    assert loaded.force.shape[0] >= 1 and loaded.force[-1].tolist() == [0.0, 0.0, 0.0]


# --------------------------------------------------------------------------------------------
# Sigma.7 against a fake forcedimension_core
# --------------------------------------------------------------------------------------------

class FakeSigma:
    """Just enough of forcedimension_core's dhd/drd for the backend, recording every call."""

    def __init__(self, *, device: int = 0, initialised: bool = True) -> None:
        self.device = device
        self.initialised = initialised
        self.calls: list[tuple[Any, ...]] = []
        self.position_m = [0.01, -0.02, 0.03]
        self.matrix = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]   # 90 deg about z
        self.angle_deg = 15.0
        self.mask = 0b01
        self.read_rc = 0

    def modules(self) -> dict[str, types.ModuleType]:
        fake = self
        dhd = types.ModuleType("forcedimension_core.dhd")
        drd = types.ModuleType("forcedimension_core.drd")
        pkg = types.ModuleType("forcedimension_core")

        def rec(name: str, rc: Any = 0) -> Any:
            def fn(*args: Any) -> Any:
                fake.calls.append((name, *args))
                return rc() if callable(rc) else rc
            return fn

        drd.open = rec("drd.open", lambda: fake.device)
        drd.openID = rec("drd.openID", lambda: fake.device)
        drd.isInitialized = rec("drd.isInitialized", lambda: fake.initialised)

        def auto_init(dev: int) -> int:
            fake.calls.append(("drd.autoInit", dev))
            fake.initialised = True
            return 0

        drd.autoInit = auto_init
        for n in ("start", "stop", "close", "regulatePos", "regulateRot", "regulateGrip",
                  "setForceAndTorqueAndGripperForce"):
            setattr(drd, n, rec(f"drd.{n}"))

        def get_pose(p: list[float], o: list[float], r: list[list[float]], dev: int) -> int:
            p[:] = fake.position_m
            for i in range(3):
                r[i][:] = fake.matrix[i]
            return fake.read_rc

        drd.getPositionAndOrientation = get_pose

        def get_angle(out: ctypes.c_double, dev: int) -> int:
            out.value = fake.angle_deg
            return 0

        dhd.getGripperAngleDeg = get_angle
        dhd.getButtonMask = lambda dev: fake.mask
        dhd.errorGetLastStr = lambda: "fake: no device"
        dhd.getSystemName = lambda dev: "sigma.7"
        dhd.getSerialNumber = lambda dev: 1234
        dhd.setGravityCompensation = rec("dhd.setGravityCompensation")
        dhd.expert = types.SimpleNamespace(setMaxForce=rec("dhd.expert.setMaxForce"),
                                           setMaxGripperForce=rec("dhd.expert.setMaxGripperForce"))
        pkg.dhd, pkg.drd = dhd, drd
        return {"forcedimension_core": pkg, "forcedimension_core.dhd": dhd,
                "forcedimension_core.drd": drd}

    def names(self) -> list[str]:
        return [c[0] for c in self.calls]


def _install(monkeypatch: pytest.MonkeyPatch, fake: FakeSigma) -> None:
    for k, v in fake.modules().items():
        monkeypatch.setitem(sys.modules, k, v)


def test_sigma7_reads_converts_units_and_renders_clamped_force(
        monkeypatch: pytest.MonkeyPatch) -> None:
    fake = FakeSigma()
    _install(monkeypatch, fake)
    clock = FakeClock(7.0)
    m = Sigma7Master(max_force_n=4.0, gripper_range_deg=(0.0, 30.0), clock=clock).open()
    assert fake.names()[:2] == ["drd.open", "drd.isInitialized"]
    assert "drd.autoInit" not in fake.names()
    assert ("drd.regulatePos", False, 0) in fake.calls and ("drd.start", 0) in fake.calls
    assert ("dhd.setGravityCompensation", True, 0) in fake.calls
    assert ("dhd.expert.setMaxForce", 4.0, 0) in fake.calls
    assert m.device_info == {"system_name": "sigma.7", "serial": 1234}

    s = m.read()
    assert s.valid and s.t == 7.0
    np.testing.assert_allclose(s.position, [10.0, -20.0, 30.0])     # m -> mm
    assert same_rotation(s.rotation, quat_z(90.0))
    assert s.gripper == pytest.approx(0.5)
    assert s.buttons == 1 and s.operator_present and not s.clutch
    fake.mask, fake.angle_deg = 0b10, -45.0                          # left hand: |angle|
    s = m.read()
    assert not s.operator_present and s.clutch and s.gripper == 1.0

    fake.calls.clear()
    m.set_force([0.0, 0.0, 8.0], gripper_force_n=0.5)
    assert fake.calls == [("drd.setForceAndTorqueAndGripperForce", (0.0, 0.0, 4.0),
                           (0.0, 0.0, 0.0), 0.5, 0)]
    fake.read_rc = -1
    bad = m.read()
    assert not bad.valid and bad.reason == "device_error" and m.counts["read_errors"] == 1
    fake.calls.clear()
    m.close()
    assert fake.names() == ["drd.setForceAndTorqueAndGripperForce", "drd.stop", "drd.close"]
    assert fake.calls[0][1] == (0.0, 0.0, 0.0)


def test_sigma7_refuses_an_uninitialised_device_unless_auto_init(
        monkeypatch: pytest.MonkeyPatch) -> None:
    fake = FakeSigma(initialised=False)
    _install(monkeypatch, fake)
    with pytest.raises(HapticUnavailable, match="auto_init=True"):
        Sigma7Master().open()
    assert fake.names()[-1] == "drd.close"                  # released again
    fake.calls.clear()
    m = Sigma7Master(auto_init=True, device_index=2).open()
    assert fake.names()[:3] == ["drd.openID", "drd.isInitialized", "drd.autoInit"]
    assert fake.calls[0] == ("drd.openID", 2)
    m.close()


def test_sigma7_no_device_found(monkeypatch: pytest.MonkeyPatch) -> None:
    _install(monkeypatch, FakeSigma(device=-1))
    with pytest.raises(HapticUnavailable, match="no Force Dimension device found.*fake: no dev"):
        Sigma7Master().open()


def test_sigma7_without_the_sdk_says_what_to_install(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "forcedimension_core", None)    # import raises ImportError
    m = Sigma7Master()                                   # constructing needs no SDK
    with pytest.raises(HapticUnavailable) as e:
        m.open()
    msg = str(e.value)
    assert "pip install forcedimension-core" in msg and "Force Dimension SDK" in msg
    assert "scripted" in msg and not m.is_open
    with pytest.raises(HapticUnavailable, match="pip install forcedimension-core"):
        open_master("sigma7")


# --------------------------------------------------------------------------------------------
# Factory
# --------------------------------------------------------------------------------------------

def test_factory_opens_each_kind_and_explains_mistakes(tmp_path: Path) -> None:
    m = open_master("scripted", script=[{"op": "hold", "duration_s": 1}], tremor_mm=0.1)
    assert isinstance(m, ScriptedMaster) and m.is_open and m.read().valid
    m.close()
    path = tmp_path / "r.jsonl"
    _record_scripted(path, FakeClock(), n=3)
    r = open_master("replay", path=str(path), loop=True)
    assert isinstance(r, ReplayMaster) and r.read().valid
    r.close()
    u = open_master("udp", port=0, stale_after_s=0.1)
    assert isinstance(u, UdpHapticMaster) and u.read().reason == "no_data"
    u.close()
    assert isinstance(make_master("sigma7"), Sigma7Master)          # not opened: no SDK needed
    with pytest.raises(ValueError, match="unknown haptic master kind 'omega'.*sigma7"):
        open_master("omega")
    with pytest.raises(ValueError, match="stale_after.*options: .*stale_after_s"):
        open_master("udp", stale_after=0.1)
    with pytest.raises(ValueError, match="scripted.*tremor_mm"):
        open_master("scripted", tremor_mm=-1.0)
    with pytest.raises(ValueError, match="missing.jsonl: cannot read"):
        open_master("replay", path=str(tmp_path / "missing.jsonl"))
