"""Pendant datagrams: codec, verification, replay protection, the persisted counter."""

from __future__ import annotations

import os
import random
import struct
from pathlib import Path

import pytest

from safety.pendant import (ARM, AUTH_LEN, BEAT, STOP, CounterStore, Kind, Reject, Verifier,
                            load_key, sign)

KEY = bytes(range(32))
OTHER_KEY = bytes(range(1, 33))


def test_stop_needs_no_key_and_any_length() -> None:
    v = Verifier(None)
    for data in (b"STOP", b"STOP" + os.urandom(40), b"STOP\x00"):
        assert v.check(data).kind is Kind.STOP


def test_valid_beat_and_arm_are_accepted_with_increasing_counters() -> None:
    v = Verifier(KEY)
    assert v.check(sign(BEAT, 5, KEY)).kind is Kind.BEAT
    assert v.check(sign(ARM, 6, KEY)).kind is Kind.ARM
    assert v.last_counter == 6


@pytest.mark.parametrize("counter", [6, 5, 0])
def test_replayed_or_older_counter_is_rejected(counter: int) -> None:
    v = Verifier(KEY, last_counter=6)
    verdict = v.check(sign(BEAT, counter, KEY))
    assert verdict.kind is Kind.REJECTED and verdict.reason is Reject.REPLAYED
    assert v.last_counter == 6


def test_forged_mac_is_rejected_and_changes_nothing() -> None:
    v = Verifier(KEY, last_counter=1)
    good = sign(ARM, 10, KEY)
    for i in range(AUTH_LEN):
        bad = bytearray(good)
        bad[i] ^= 0x01
        verdict = v.check(bytes(bad))
        assert verdict.kind is Kind.REJECTED, i
    assert v.check(sign(ARM, 10, OTHER_KEY)).reason is Reject.FORGED
    assert v.last_counter == 1
    assert v.check(good).kind is Kind.ARM                 # the genuine one still works


@pytest.mark.parametrize("length", [0, 1, 4, 12, 43, 45, 100])
def test_wrong_length_is_short(length: int) -> None:
    data = (sign(BEAT, 3, KEY) * 3)[:length]
    if data[:4] == STOP:
        pytest.fail("test data must not start with STOP")
    assert Verifier(KEY).check(data).reason is Reject.SHORT


def test_unknown_type_and_missing_key() -> None:
    body = b"NOPE" + struct.pack(">Q", 9)
    assert Verifier(KEY).check(body + bytes(32)).reason is Reject.UNKNOWN
    assert Verifier(None).check(sign(BEAT, 9, KEY)).reason is Reject.NO_KEY


def test_sign_refuses_stop() -> None:
    with pytest.raises(ValueError):
        sign(STOP, 1, KEY)


def test_fuzz_100k_datagrams_accepts_no_forgery_or_replay() -> None:
    """Random bytes, truncations and single-bit mutations of valid datagrams."""
    rng = random.Random(1234)
    v = Verifier(KEY)
    valid = [sign(BEAT if i % 2 else ARM, 1000 + i, KEY) for i in range(200)]
    accepted_counters: list[int] = []
    for i in range(100_000):
        r = rng.random()
        if r < 0.4:
            data = rng.randbytes(rng.choice([44, rng.randrange(0, 90)]))
            if data[:4] == STOP:
                continue
        elif r < 0.8:
            data = bytearray(rng.choice(valid))
            data[rng.randrange(AUTH_LEN)] ^= 1 << rng.randrange(8)
            data = bytes(data)
        else:
            data = rng.choice(valid)                      # replays once the first one passed
        verdict = v.check(data)
        if verdict.kind in (Kind.BEAT, Kind.ARM):
            assert data in valid
            accepted_counters.append(verdict.counter)
    # Only genuine datagrams, each counter at most once, strictly increasing.
    assert accepted_counters == sorted(set(accepted_counters))
    assert all(c in range(1000, 1200) for c in accepted_counters)


def test_counter_store_round_trip_and_atomic_replace(tmp_path: Path) -> None:
    store = CounterStore(tmp_path / "state" / "estop-counter")
    assert store.load() == 0
    store.store(41)
    store.store(42)
    assert CounterStore(store.path).load() == 42          # what a restarted daemon reads
    assert sorted(p.name for p in store.path.parent.iterdir()) == ["estop-counter"]


def test_corrupt_counter_file_is_a_clear_error(tmp_path: Path) -> None:
    p = tmp_path / "estop-counter"
    p.write_text("garbage")
    with pytest.raises(ValueError, match="corrupt"):
        CounterStore(p).load()


def test_replay_across_restart_is_rejected(tmp_path: Path) -> None:
    store = CounterStore(tmp_path / "c")
    v = Verifier(KEY, store.load())
    recorded = sign(ARM, 77, KEY)
    assert v.check(recorded).kind is Kind.ARM
    store.store(v.last_counter)
    restarted = Verifier(KEY, store.load())
    assert restarted.check(recorded).reason is Reject.REPLAYED


def test_load_key(tmp_path: Path) -> None:
    p = tmp_path / "k"
    p.write_text("# comment\n" + KEY.hex() + "\n")
    assert load_key(p) == KEY
    for bad, msg in (("zz" * 32, "hexadecimal"), ("ab" * 31, "31 bytes"), ("", "found 0"),
                     (KEY.hex() + "\n" + KEY.hex(), "found 2")):
        p.write_text(bad)
        with pytest.raises(ValueError, match=msg):
            load_key(p)
    with pytest.raises(ValueError, match="cannot read"):
        load_key(tmp_path / "absent")


def test_the_sim_key_loads() -> None:
    assert len(load_key(Path(__file__).parents[2] / "config" / "estop-sim.key")) == 32
