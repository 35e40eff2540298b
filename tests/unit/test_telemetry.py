"""The recorder (every cycle to MCAP, off the cycle) and the live Foxglove server."""

from __future__ import annotations

import asyncio
import json
import threading

import pytest
import websockets
from mcap.reader import make_reader

from controllers.kinematics import RobotGeometry
from daemon import telemetry
from daemon.live import LiveView
from daemon.telemetry import Recorder
from daemon.telemetry_schema import CYCLE_TOPIC, METADATA_NAME

AXES = 7


def _record(rec: Recorder, n: int, start: int = 0) -> None:
    for k in range(start, start + n):
        rec.record(k, "ENABLED", [0x1237] * AXES, [15] * AXES, [k] * AXES, [k + 1] * AXES)


def _messages(path) -> list[dict]:
    with open(path, "rb") as f:
        return [json.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=[CYCLE_TOPIC])]


def _expand(extras, t):
    return {"controller": extras, "motion": None, "commanded": None, "measured": None,
            "tracker_frame": None, "tracker_age": None}


def test_every_cycle_becomes_one_message_with_the_metadata(tmp_path) -> None:
    rec = Recorder(tmp_path / "r.mcap", {"axes": json.dumps(["a"] * AXES)}, _expand,
                   lambda: "jacobian")
    _record(rec, 600)
    rec.close()
    msgs = _messages(tmp_path / "r.mcap")
    assert [m["cycle"] for m in msgs] == list(range(600))
    assert [m["seq"] for m in msgs] == list(range(1, 601))
    assert msgs[10]["position"] == [10] * AXES and msgs[10]["target"] == [11] * AXES
    assert msgs[0]["controller"] == "jacobian" and msgs[0]["state"] == "ENABLED"
    assert rec.status()["recorded"] == 600 and rec.status()["dropped"] == 0
    with open(tmp_path / "r.mcap", "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    assert json.loads(meta[METADATA_NAME]["axes"]) == ["a"] * AXES


def test_a_full_backlog_drops_and_counts_instead_of_growing(tmp_path, monkeypatch) -> None:
    monkeypatch.setattr(telemetry, "MAX_BACKLOG", 50)
    gate, drained = threading.Event(), threading.Event()
    expanded, queued = [0], [0]

    def slow_expand(extras, t):            # the recorder thread is stuck until the gate opens
        gate.wait(10)
        expanded[0] += 1
        if expanded[0] == queued[0]:
            drained.set()                  # every queued row has been taken
        return _expand(extras, t)

    rec = Recorder(tmp_path / "r.mcap", {}, slow_expand, lambda: None)
    _record(rec, 200)
    queued[0] = 200 - rec.dropped
    gate.set()
    assert drained.wait(20)
    _record(rec, 10, start=200)
    rec.close()
    msgs = _messages(tmp_path / "r.mcap")
    assert rec.dropped > 0 and len(msgs) == 210 - rec.dropped
    seqs = [m["seq"] for m in msgs]
    assert seqs[-1] - seqs[0] + 1 > len(seqs)          # the loss shows as a gap in seq


def test_a_row_that_cannot_be_expanded_is_counted_and_the_rest_recorded(tmp_path) -> None:
    def expand(extras, t):
        if extras == "bad":
            raise ValueError("no pose")
        return _expand(extras, t)

    values = iter(["ok", "bad", "ok"])
    rec = Recorder(tmp_path / "r.mcap", {}, expand, lambda: next(values))
    _record(rec, 3)
    rec.close()
    assert [m["cycle"] for m in _messages(tmp_path / "r.mcap")] == [0, 2]
    assert rec.errors == 1


def test_prune_keeps_the_newest(tmp_path) -> None:
    import os
    for k in range(5):
        p = tmp_path / f"desectd-2026{k}.mcap"
        p.write_text("x")
        os.utime(p, (1000 + k, 1000 + k))
    gone = telemetry.prune(tmp_path, 2)
    assert sorted(p.name for p in gone) == [f"desectd-2026{k}.mcap" for k in range(3)]
    assert telemetry.prune(tmp_path, 0) == []


def test_the_live_server_advertises_its_channels_on_loopback() -> None:
    live = LiveView(0, 1, RobotGeometry(), [22528.0] * 4 + [100.0, 22528.0], list(range(6)))
    try:
        assert live.url.startswith("ws://127.0.0.1:")

        async def channels() -> set[str]:
            async with websockets.connect(live.url, subprotocols=["foxglove.sdk.v1"]) as ws:
                seen: set[str] = set()
                while len(seen) < 4:
                    msg = json.loads(await asyncio.wait_for(ws.recv(), 10))
                    if msg.get("op") == "advertise":
                        seen |= {c["topic"] for c in msg["channels"]}
                return seen

        pose = {"position": [1.0, 8.0, 0.0], "quaternion": [1.0, 0.0, 0.0, 0.0]}
        live.publish({"cycle": 1, "seq": 1, "t": 0.0, "state": "ENABLED",
                      "position": [0] * 7, "target": [0] * 7, "measured": pose,
                      "commanded": pose})
        assert asyncio.run(channels()) == {CYCLE_TOPIC, "/tip/measured", "/tip/commanded",
                                           "/robot/backbone"}
    finally:
        live.close()


def test_live_needs_the_recorder() -> None:
    from daemon.config import Config, TelemetryConfig, AxisConfig
    from daemon.telemetry_sources import CycleSources, start_telemetry
    cfg = Config(axes=(AxisConfig("a", 1, 1.0, -10, 10, 1.0, 1.0),),
                 telemetry=TelemetryConfig(record=False, live=True, live_port=0))
    with pytest.raises(ValueError, match="needs telemetry.record"):
        start_telemetry(cfg, CycleSources(lambda: None, lambda: None), {}, None)
