"""`desectd --sim` records every cycle to MCAP (CONTRACT: status.telemetry, /control/cycle)."""

from __future__ import annotations

import json
from pathlib import Path

from mcap.reader import make_reader

from daemon.telemetry_schema import CYCLE_TOPIC, METADATA_NAME, MODELS_METADATA
from tests.e2e.conftest import arm, sim_config, start_daemon


def test_every_cycle_that_ran_is_recorded_with_poses_and_metadata(workdir) -> None:
    d = start_daemon(["--sim", "--config", str(sim_config(workdir))], workdir)
    try:
        tel = d.call("status")["telemetry"]
        assert Path(tel["recording"]).parent == Path(workdir) / "recordings"
        assert tel["live_url"].startswith("ws://127.0.0.1:")
        arm(d)
        d.call("reset")
        d.call("enable")
        d.call("move_to", {"pose": {"position": [2.0, 8.0, 1.0], "quaternion": [1, 0, 0, 0]},
                           "duration_s": 2.5})
        ran = d.call("status")["loop"]["cycles"]              # cycles the loop ran so far
    finally:
        assert d.stop() == 0
    with open(tel["recording"], "rb") as f:
        reader = make_reader(f)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        msgs = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=[CYCLE_TOPIC])]
    assert len(msgs) >= ran > 0                               # each of them is in the file
    assert [m["seq"] for m in msgs] == list(range(1, len(msgs) + 1))   # the recorder lost none
    assert all(b["cycle"] > a["cycle"] for a, b in zip(msgs, msgs[1:]))
    moving = [m for m in msgs if m["motion"] == "move_to"]
    assert moving and all(m["commanded"] is not None and m["state"] == "ENABLED" for m in moving)
    assert moving[-1]["commanded"]["position"] == [2.0, 8.0, 1.0]
    assert sum(m["measured"] is not None for m in msgs) > 0.9 * len(msgs)
    assert {m["state"] for m in msgs} >= {"ESTOP", "DISABLED", "ENABLED"}
    assert len(json.loads(meta[METADATA_NAME]["axes"])) == len(msgs[0]["position"]) == 7
    assert meta[METADATA_NAME]["twin_params_hash"]
    assert set(meta[MODELS_METADATA]) >= {"gru", "lstm", "fnn"}
