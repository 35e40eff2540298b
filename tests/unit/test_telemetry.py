"""The recorder (every cycle to MCAP, off the cycle) and the live Foxglove server."""

from __future__ import annotations

import asyncio
import io
import json
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest
import websockets
from mcap.reader import make_reader

from controllers.kinematics import RobotGeometry
from daemon import mcap_writer, telemetry
from daemon.live import LiveView
from daemon.telemetry import Recorder
from daemon.telemetry_schema import CYCLE_TOPIC, METADATA_NAME
from tests.processes import gone_within
from tools.lib.recording import open_recording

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


class RowsSeen:
    """The live view's hook as a probe: the recorder thread calls it for each row it has
    encoded, in order, so row k+1 seen means the batch with row k went to a writer."""

    def __init__(self) -> None:
        self.last = -1
        self._changed = threading.Condition()

    def __call__(self, msg: dict) -> None:
        with self._changed:
            self.last = msg["cycle"]
            self._changed.notify_all()

    def wait(self, cycle: int) -> bool:
        with self._changed:
            return self._changed.wait_for(lambda: self.last >= cycle, 20)


def _record_sent(rec: Recorder, seen: RowsSeen, start: int, n: int) -> None:
    """Record cycles start..start+n-1 and return once they are down a writer's pipe (or
    counted as dropped): once they are seen, one more row, recorded then and seen, is in
    a later batch."""
    _record(rec, n, start)
    assert seen.wait(start + n - 1)
    _record(rec, 1, start + n)
    assert seen.wait(start + n)


def test_a_lost_writer_is_replaced_and_the_recording_goes_on_in_a_new_file(tmp_path) -> None:
    seen = RowsSeen()
    rec = Recorder(tmp_path / "r.mcap", {"axes": json.dumps(["a"] * AXES)}, _expand,
                   lambda: None, seen)
    rec.write_metadata("desectbot.models", {"gru": "abc"})
    _record_sent(rec, seen, 0, 100)
    first = rec.writer_pid
    os.kill(first, signal.SIGKILL)
    assert gone_within(first, 10)
    _record_sent(rec, seen, 101, 1)           # a batch that finds the pipe broken
    _record(rec, 98, start=103)
    rec.close()
    status = rec.status()
    assert status["writer_restarts"] == 1 and rec.writer_pid is None
    assert rec.path == telemetry.continued_path(tmp_path / "r.mcap", 1) != tmp_path / "r.mcap"
    msgs = _messages(rec.path)
    assert msgs and msgs[0]["cycle"] in (101, 102) and status["dropped"] >= 1
    assert [m["cycle"] for m in msgs] == list(range(msgs[0]["cycle"], 201))
    with open(rec.path, "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    assert meta[METADATA_NAME]["axes"] == json.dumps(["a"] * AXES)       # the first file's
    assert meta["desectbot.models"] == {"gru": "abc"}


def test_a_recorder_killed_outright_leaves_a_complete_file(tmp_path) -> None:
    """SIGKILL to the recording process: the writer sees its input end and finishes the
    file with everything that had been sent."""
    script = f"""
import json, os, signal, sys
from pathlib import Path
from tests.unit.test_telemetry import RowsSeen, Recorder, _expand, _record_sent
seen = RowsSeen()
rec = Recorder(Path({str(tmp_path / "k.mcap")!r}), {{}}, _expand, lambda: None, seen)
_record_sent(rec, seen, 0, 500)
print(rec.writer_pid, flush=True)
os.kill(os.getpid(), signal.SIGKILL)
"""
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          timeout=60, cwd=Path(__file__).resolve().parents[2])   # imports tests.
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    assert gone_within(int(proc.stdout), 20)
    recording = open_recording(tmp_path / "k.mcap")
    assert not recording.truncated
    assert [m["cycle"] for m in _messages(tmp_path / "k.mcap")][:500] == list(range(500))


def test_a_writer_that_cannot_open_its_file_is_a_clear_error(tmp_path) -> None:
    (tmp_path / "r.mcap").mkdir()
    with pytest.raises(telemetry.WriterLost, match="did not start"):
        Recorder(tmp_path / "r.mcap", {}, _expand, lambda: None)


def test_the_writer_leaves_out_a_frame_cut_short_and_refuses_an_unknown_kind(tmp_path,
                                                                           monkeypatch) -> None:
    monkeypatch.setattr(sys, "stdout", io.TextIOWrapper(io.BytesIO()))   # its ready line
    whole = mcap_writer.frame(mcap_writer.MESSAGE, b'{"cycle": 0}', 5)
    cut = mcap_writer.frame(mcap_writer.MESSAGE, b'{"cycle": 1}', 6)[:-3]
    assert mcap_writer.copy_frames(io.BytesIO(whole + cut), tmp_path / "a.mcap") == 1
    assert [m["cycle"] for m in _messages(tmp_path / "a.mcap")] == [0]
    with pytest.raises(ValueError, match="unknown frame kind 9"):
        mcap_writer.copy_frames(io.BytesIO(whole + mcap_writer.frame(9, b"x")), tmp_path / "b.mcap")
    assert [m["cycle"] for m in _messages(tmp_path / "b.mcap")] == [0]     # closed all the same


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
