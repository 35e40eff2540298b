"""tools/lib/recording, tools/plot-session and tools/recording-to-dataset on small MCAP files.

Fixtures are written here with ``mcap.writer.Writer`` (and once with the foxglove SDK, the
recorder's writer), JSON messages on ``/control/cycle`` exactly as daemon/telemetry_schema.py
describes. The main session: 20 s at 250 Hz, DISABLED for the first second, the tracker lost
for 0.6 s at 12 s, the tip outside the dome for 0.6 s at 15 s, cycles 2495..2505 lost (around
10 s), and the axes in an order other than KINEMATIC_AXES (rotation/translation swapped, the
forceps last) so the converter's mapping is checked.
"""

from __future__ import annotations

import io
import json
import math
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from controllers.base import ControlContext
from controllers.dataset import load
from controllers.kinematics import KINEMATIC_AXES
from controllers.learned_io import HISTORY, STEP_FEATURES, nominal_counts, training_windows
from daemon.config import load_config
from daemon.telemetry_schema import (CYCLE_SCHEMA, CYCLE_TOPIC, METADATA_NAME, MODELS_METADATA,
                                     SCHEMA_NAME)
from tools.lib.recording import (Gap, RecordingError, iter_cycles, load_cycles, lost_cycles,
                                 open_recording)
from tools.lib.toolenv import ROOT

HZ = 250
N = 20 * HZ
T0 = 1000.0
LOG0 = 1_700_000_000_000_000_000
AXES = ("prox_0", "prox_90", "dist_45", "dist_135", "translation", "rotation", "forceps")
CPU = {"prox_0": 22528.0, "prox_90": 22528.0, "dist_45": 22528.0, "dist_135": 22528.0,
       "rotation": 125.156, "translation": 22528.0, "forceps": 22528.0}
LOST = range(2495, 2506)
DISABLED = range(0, 250)
DROPOUT = range(3000, 3150)          # tracker invalid, 12.0 .. 12.6 s
OUTSIDE = range(3750, 3900)          # tip above the dome, 15.0 .. 15.6 s
META = {"axes": json.dumps(AXES), "counts_per_unit": json.dumps(CPU), "cycle_hz": str(HZ),
        "dome_radius_mm": "30", "dome_height_mm": "45", "config_sha256": "c" * 64,
        "calibration_sha256": "d" * 64, "twin_params_hash": "ab12",
        "started": "2025-01-01T12:00:00+00:00", "code_version": "v1-test"}


def targets(k: int) -> list[int]:
    t = k / HZ
    return [int(round(800 * (i + 1) * math.sin(0.4 * t + i))) for i in range(len(AXES))]


def tip(k: int) -> list[float]:
    t = k / HZ
    y = 60.0 if k in OUTSIDE else 20.0 + 5.0 * math.sin(0.3 * t)
    return [3.0 * math.sin(0.5 * t), y, 3.0 * math.cos(0.5 * t)]


def quaternion(k: int) -> list[float]:
    a = 0.2 * math.sin(0.2 * k / HZ)
    return [math.cos(a / 2), math.sin(a / 2), 0.0, 0.0]


def cycle_message(k: int) -> dict[str, Any]:
    measured = None if k in DROPOUT else {"position": tip(k), "quaternion": quaternion(k)}
    enabled = k not in DISABLED
    return {
        "cycle": k, "seq": k + 1, "t": T0 + k / HZ, "state": "ENABLED" if enabled else "DISABLED",
        "controller": "jacobian" if enabled else None,
        "motion": "track" if k >= 500 else None,
        "position": [v - 5 for v in targets(k)], "target": targets(k),
        "statusword": [0x1237 if enabled else 0x0233] * len(AXES),
        "controlword": [0x000F if enabled else 0x0006] * len(AXES),
        "commanded": ({"position": [p + 0.5 for p in tip(k)], "quaternion": quaternion(k)}
                      if k >= 500 else None),
        "measured": measured,
        "tracker_frame": None if measured is None else 100 + k // 6,
        "tracker_age": None if measured is None else (k % 6) * 0.004,
    }


def write_recording(out: Path | io.BytesIO, cycles: Any = None, *,
                    metadata: dict[str, str] | None = META, finish: bool = True,
                    message: Callable[[int], dict[str, Any]] = cycle_message,
                    schema_name: str = SCHEMA_NAME, message_encoding: str = "json",
                    chunk_size: int = 64 * 1024, use_chunking: bool = True,
                    offsets: list[int] | None = None) -> None:
    """A recording as the daemon's recorder writes it; ``offsets`` gets the stream position
    after each message (meaningful unchunked)."""
    fh = open(out, "wb") if isinstance(out, Path) else out
    w = Writer(fh, chunk_size=chunk_size, compression=CompressionType.ZSTD,
               use_chunking=use_chunking)
    w.start(profile="", library="test")
    if metadata is not None:
        w.add_metadata(METADATA_NAME, metadata)
    schema = w.register_schema(schema_name, "jsonschema", json.dumps(CYCLE_SCHEMA).encode())
    channel = w.register_channel(CYCLE_TOPIC, message_encoding, schema)
    for k in (range(N) if cycles is None else cycles):
        log = LOG0 + k * 4_000_000
        w.add_message(channel, log, json.dumps(message(k)).encode(), log)
        if offsets is not None:
            offsets.append(fh.tell())
    if finish:
        w.finish()
    if isinstance(out, Path):
        fh.close()


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("rec") / "session.mcap"
    write_recording(path, [k for k in range(N) if k not in LOST])
    return path


def run_tool(name: str, *args: Any) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, str(ROOT / "tools" / name), *map(str, args)],
                          capture_output=True, text=True, timeout=120)


# --- reader ---------------------------------------------------------------------------------

def test_metadata_is_decoded_and_a_closed_file_is_complete(session: Path) -> None:
    rec = open_recording(session)
    assert rec.axes == list(AXES)
    assert rec.metadata["counts_per_unit"] == CPU
    assert rec.metadata["cycle_hz"] == 250.0 and rec.metadata["dome_height_mm"] == 45.0
    assert "models" not in rec.metadata and rec.metadata["twin_params_hash"] == "ab12"
    assert rec.messages == N - len(LOST)
    assert not rec.truncated and rec.end_reason == ""


def test_cycles_load_into_arrays_with_nan_where_null(session: Path) -> None:
    c = load_cycles(session)
    n = N - len(LOST)
    assert len(c) == n and c.axes == list(AXES)
    assert c.position.shape == (n, 7) and c.target.shape == (n, 7)
    assert c.commanded_position.shape == (n, 3) and c.measured_quaternion.shape == (n, 4)
    k = 4000
    row = int(np.nonzero(c.cycle == k)[0][0])
    assert c.target[row].tolist() == targets(k)
    assert c.position[row].tolist() == [v - 5 for v in targets(k)]
    assert c.measured_position[row] == pytest.approx(tip(k))
    assert c.tracker_frame[row] == 100 + k // 6 and c.t_rel[row] == pytest.approx(k / HZ)
    assert c.log_time_ns[row] == LOG0 + k * 4_000_000
    assert c.statusword[row].tolist() == [0x1237] * 7
    assert c.axis("rotation") == 5
    dropout = np.isin(c.cycle, DROPOUT)
    assert np.isnan(c.measured_position[dropout]).all()
    assert np.isnan(c.tracker_frame[dropout]).all() and np.isnan(c.tracker_age[dropout]).all()
    assert not np.isnan(c.measured_position[~dropout]).any()
    assert np.isnan(c.commanded_position[c.cycle < 500]).all()
    assert set(c.state[c.cycle < 250]) == {"DISABLED"} and c.controller[0] is None
    assert c.motion[-1] == "track"
    with pytest.raises(RecordingError, match="no axis"):
        c.axis("gripper")


def test_time_window_is_relative_to_the_first_cycle(session: Path) -> None:
    c = load_cycles(session, t_from=2.0, t_to=3.0)
    assert c.cycle[0] == 500 and c.cycle[-1] == 750
    assert c.t_rel[0] == pytest.approx(2.0)


def test_iter_cycles_gives_the_messages_in_order(session: Path) -> None:
    first = [(log, m) for _, (log, m) in zip(range(3), iter_cycles(session))]
    assert [m["cycle"] for _, m in first] == [0, 1, 2]
    assert first[1][0] == LOG0 + 4_000_000 and first[1][1] == cycle_message(1)


def test_lost_cycles_are_the_gaps_of_the_counter(session: Path) -> None:
    assert load_cycles(session).lost() == [Gap(after=2495, missing=len(LOST))]   # seq = k + 1
    assert load_cycles(session).skipped() == [Gap(after=2494, missing=len(LOST))]
    assert lost_cycles(np.array([5, 6, 9, 10, 12])) == [Gap(6, 2), Gap(10, 1)]
    assert lost_cycles(np.array([5, 6, 7])) == [] and lost_cycles(np.array([3])) == []
    assert lost_cycles(np.array([8, 9, 2, 3])) == []          # a restart is not a loss


def test_unclosed_file_gives_every_message_before_the_cut(tmp_path: Path) -> None:
    buf = io.BytesIO()
    offsets: list[int] = []
    write_recording(buf, range(300), finish=False, use_chunking=False, offsets=offsets)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(buf.getvalue()[:offsets[199] + 10])     # inside message 200
    rec = open_recording(cut)
    assert rec.truncated and "stops inside a record" in rec.end_reason
    assert rec.messages == 200
    assert load_cycles(cut).cycle.tolist() == list(range(200))
    # a crash that leaves zeroed blocks after the data (delayed allocation)
    zeros = tmp_path / "zeros.mcap"
    zeros.write_bytes(buf.getvalue()[:offsets[99]] + bytes(4096))
    assert load_cycles(zeros).cycle.tolist() == list(range(100))
    assert open_recording(zeros).truncated


def test_file_cut_inside_a_chunk_keeps_the_complete_chunks(tmp_path: Path) -> None:
    whole = tmp_path / "whole.mcap"
    write_recording(whole, range(1000), chunk_size=16 * 1024)
    with open(whole, "rb") as fh:
        chunks = sorted(make_reader(fh).get_summary().chunk_indexes,
                        key=lambda c: c.chunk_start_offset)
    assert len(chunks) > 3
    kept, cut_in = chunks[1], chunks[2]
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(whole.read_bytes()[:cut_in.chunk_start_offset + cut_in.chunk_length // 2])
    expected = (kept.message_end_time - LOG0) // 4_000_000 + 1
    c = load_cycles(cut)
    assert c.recording.truncated and c.cycle.tolist() == list(range(expected))


def test_foxglove_sdk_recording_read_closed_and_unclosed(tmp_path: Path) -> None:
    import foxglove                       # a dependency of the daemon: never skipped
    from foxglove.mcap import MCAPWriteOptions

    ctx = foxglove.Context()
    path = tmp_path / "fox.mcap"
    early, crashed = tmp_path / "early.mcap", tmp_path / "crashed.mcap"
    writer = foxglove.open_mcap(path, context=ctx,
                                writer_options=MCAPWriteOptions(chunk_size=64 * 1024))
    writer.write_metadata(METADATA_NAME, META)
    channel = foxglove.Channel(CYCLE_TOPIC, schema=CYCLE_SCHEMA, context=ctx)
    for k in range(400):
        channel.log(cycle_message(k), log_time=LOG0 + k * 4_000_000)
        if k == 5:
            shutil.copy(path, early)             # killed inside the first chunk
        if k == 100:                             # the daemon's, once the controllers load
            writer.write_metadata(MODELS_METADATA, {"gru": "e" * 64})
    writer.flush()                               # the chunks so far are finished
    for k in range(400, 450):
        channel.log(cycle_message(k), log_time=LOG0 + k * 4_000_000)
    shutil.copy(path, crashed)                   # killed with a chunk being filled
    for k in range(450, 500):
        channel.log(cycle_message(k), log_time=LOG0 + k * 4_000_000)
    writer.close()
    assert load_cycles(path).cycle.tolist() == list(range(500))
    assert not open_recording(path).truncated
    rec = open_recording(crashed)
    assert rec.truncated and "never finished its last chunk" in rec.end_reason
    assert rec.axes == list(AXES)
    assert rec.metadata["models"] == {"gru": "e" * 64} and rec.metadata["cycle_hz"] == 250.0
    assert load_cycles(rec).cycle.tolist() == list(range(400))
    with pytest.raises(RecordingError, match="before it finished its first chunk"):
        open_recording(early)


def test_not_an_mcap_file_is_a_clear_error(tmp_path: Path) -> None:
    text = tmp_path / "notes.mcap"
    text.write_text("this is not a recording\n" * 10)
    with pytest.raises(RecordingError, match="not an MCAP file"):
        open_recording(text)
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(RecordingError, match="not an MCAP file"):
        open_recording(empty)
    with pytest.raises(RecordingError, match="cannot open"):
        open_recording(tmp_path / "missing.mcap")


@pytest.mark.parametrize("kwargs", [{"schema_name": "foxglove.Log"},
                                    {"message_encoding": "protobuf"}])
def test_wrong_schema_is_a_clear_error(tmp_path: Path, kwargs: dict[str, str]) -> None:
    path = tmp_path / "other.mcap"
    write_recording(path, range(10), **kwargs)
    with pytest.raises(RecordingError, match=f"expected \\('json', '{SCHEMA_NAME}'"):
        open_recording(path)


def test_no_cycle_channel_or_bad_messages_are_clear_errors(tmp_path: Path) -> None:
    other = tmp_path / "other.mcap"
    with open(other, "wb") as fh:
        w = Writer(fh)
        w.start()
        schema = w.register_schema("x", "jsonschema", b"{}")
        ch = w.register_channel("/something/else", "json", schema)
        w.add_message(ch, 1, b"{}", 1)
        w.finish()
    with pytest.raises(RecordingError, match="no /control/cycle channel"):
        open_recording(other)
    bad = tmp_path / "bad.mcap"
    write_recording(bad, range(5), message=lambda k: {"cycle": k, "t": k / HZ})
    with pytest.raises(RecordingError, match="lacks the fields"):
        load_cycles(bad)
    meta = tmp_path / "meta.mcap"
    write_recording(meta, range(5), metadata={**META, "axes": "[not json"})
    with pytest.raises(RecordingError, match="'axes'"):
        open_recording(meta)


# --- tools/plot-session -------------------------------------------------------------------

def test_plot_session_writes_a_png(session: Path, tmp_path: Path) -> None:
    out = tmp_path / "plots" / "session.png"
    res = run_tool("plot-session", session, "--out", out, "--from", 1, "--to", 16)
    assert res.returncode == 0, res.stderr
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 20_000
    assert "3740 cycles" in res.stdout            # 1.0 .. 16.0 s: 3751, less the 11 lost


def test_plot_session_help_truncated_and_errors(tmp_path: Path) -> None:
    assert run_tool("plot-session", "--help").returncode == 0
    cut = tmp_path / "cut.mcap"
    buf = io.BytesIO()
    offsets: list[int] = []
    write_recording(buf, range(600), finish=False, use_chunking=False, offsets=offsets)
    cut.write_bytes(buf.getvalue()[:offsets[-1] - 3])
    res = run_tool("plot-session", cut, "--out", tmp_path / "cut.png")
    assert res.returncode == 0, res.stderr
    assert "truncated" in res.stdout and (tmp_path / "cut.png").exists()
    junk = tmp_path / "junk.mcap"
    junk.write_text("hello")
    res = run_tool("plot-session", junk, "--out", tmp_path / "junk.png")
    assert res.returncode == 1 and "not an MCAP file" in res.stderr
    assert not (tmp_path / "junk.png").exists()


# --- tools/recording-to-dataset -----------------------------------------------------------

def test_recording_converts_to_a_training_dataset(session: Path, tmp_path: Path) -> None:
    out = tmp_path / "ds.npz"
    res = run_tool("recording-to-dataset", session, "--out", out, "--rate", 5)
    assert res.returncode == 0, res.stderr
    ds = load(out)
    a, meta = ds.arrays, ds.meta
    assert len(ds) == 100 and meta["samples"] == 100 and meta["rate_hz"] == 5.0
    assert meta["seed"] is None and meta["twin_params_hash"] == "ab12" and meta["source"] == "sim"
    assert meta["axes"] == list(KINEMATIC_AXES)
    assert meta["counts_per_unit"] == [CPU[n] for n in KINEMATIC_AXES]
    assert meta["source_recording"] == str(session) and len(meta["source_recording_sha256"]) == 64
    assert meta["recording_code_version"] == "v1-test" and meta["code_version"]
    assert meta["lost_cycles"] == len(LOST) and not meta["recording_truncated"]
    assert a["t_s"][:3] == pytest.approx([0.0, 0.2, 0.4])
    cols = [AXES.index(n) for n in KINEMATIC_AXES]            # mapped by name, not position
    k = 5 * HZ                                                  # the row at 5.0 s
    assert a["commanded_counts"][25].tolist() == [targets(k)[i] for i in cols]
    assert a["measured_counts"][25].tolist() == [targets(k)[i] - 5 for i in cols]
    assert a["tracker_position"][25] == pytest.approx(tip(k))
    assert np.isnan(a["true_position"]).all() and np.isnan(a["true_quaternion"]).all()
    rows = np.arange(100)
    assert not a["tracker_valid"][60:63].any() and a["tracker_valid"][63]     # 12.0 .. 12.4 s
    assert not a["in_dome"][75:78].any() and a["in_dome"][78]                 # 15.0 .. 15.4 s
    unusable = set(rows[~a["usable"]].tolist())
    assert unusable == {0, 1, 2, 3, 4, 50, 60, 61, 62, 75, 76, 77}           # 50: lost cycles
    assert meta["usable"] == 88 and meta["stale"] == 1 and meta["not_enabled"] == 5
    assert meta["outside_dome"] == 3 and meta["tracker_invalid"] == 3

    ctx = ControlContext.from_config(load_config(ROOT / "config" / "sim.toml"))
    p, R = ds.poses()
    nominal = nominal_counts(p, R, ctx.geometry, ctx.counts_per_unit, ctx.joint_limits)
    X, Y, target_rows = training_windows(ds.pose_features(), nominal, a["commanded_counts"],
                                         a["usable"])
    assert X.shape[1:] == (HISTORY, STEP_FEATURES) and len(X) > 40
    for k in target_rows:
        assert a["usable"][k - HISTORY:k + 1].all()
    assert Y[0].tolist() == a["commanded_counts"][target_rows[0]].tolist()


def test_converter_needs_the_metadata_and_a_recording(tmp_path: Path) -> None:
    assert run_tool("recording-to-dataset", "--help").returncode == 0
    bare = tmp_path / "bare.mcap"
    write_recording(bare, range(500), metadata=None)
    res = run_tool("recording-to-dataset", bare, "--out", tmp_path / "bare.npz")
    assert res.returncode == 1 and "metadata lacks" in res.stderr
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"\x89MCAP0\r\n" + b"\xff" * 40)     # magic, then garbage
    res = run_tool("recording-to-dataset", junk, "--out", tmp_path / "junk.npz")
    assert res.returncode == 1 and "recording-to-dataset:" in res.stderr
    assert not (tmp_path / "junk.npz").exists()


def test_converter_window_and_default_output(session: Path, tmp_path: Path) -> None:
    rec = tmp_path / "copy.mcap"
    shutil.copy(session, rec)
    res = run_tool("recording-to-dataset", rec, "--rate", 10, "--from", 2, "--to", 4)
    assert res.returncode == 0, res.stderr
    ds = load(tmp_path / "copy.npz")
    assert len(ds) == 21 and ds.meta["from_s"] == pytest.approx(2.0)
    assert ds.arrays["t_s"][[0, -1]] == pytest.approx([2.0, 4.0])
