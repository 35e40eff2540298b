"""move_to, track, move_counts and controller.* through the API of `desectd --sim`."""

from __future__ import annotations

import math
import threading
import time

import pytest

from daemon.client import ApiClient, ApiError

HOME_Q = [1.0, 0.0, 0.0, 0.0]


def _goals(d) -> list[int]:
    return [a["target_counts"] for a in d.call("status")["axes"]]


def test_move_to_reaches_the_target_and_reports_how_well(enabled) -> None:
    r = enabled.call("move_to", {"pose": {"position": [2.0, 8.0, 1.0], "quaternion": HOME_Q},
                                 "duration_s": 2.5})
    assert r["controller"] == "jacobian" and r["model_error_mm"] < 0.05
    assert r["tracker_error_mm"] is not None and r["tracker_error_mm"] < 3.0    # open loop
    status = enabled.call("status")
    assert status["state"] == "ENABLED" and status["controller"]["motion"]["running"] is False
    true_p = status["sim"]["true_tip_pose"]["position"]
    assert abs(true_p[1] - 8.0) < 3.0


@pytest.mark.parametrize("params, code, text", [
    ({"pose": {"position": [0, 8]}, "duration_s": 2}, -32602, "position"),
    ({"pose": {"position": [0, 8, 0], "quaternion": [0, 0, 0, 0]}, "duration_s": 2}, -32602, "zero"),
    ({"pose": {"position": [0, 8, 0]}, "duration_s": -1}, -32602, "duration_s"),
    ({"pose": {"position": [0, 8, 0], "extra": 1}, "duration_s": 2}, -32602, "unknown"),
    ({"pose": {"position": [0, -8, 0]}, "duration_s": 5}, -32002, "dome"),
    ({"pose": {"position": [2, 8, 1]}, "duration_s": 0.2}, -32002, "velocity"),
])
def test_bad_or_unsafe_move_to_is_refused_and_nothing_moves(enabled, params, code, text) -> None:
    before = _goals(enabled)
    with pytest.raises(ApiError) as err:
        enabled.call("move_to", params)
    assert err.value.code == code and text in err.value.message
    assert _goals(enabled) == before


def test_track_a_builtin_and_a_point_list(enabled) -> None:
    enabled.call("move_to", {"pose": {"position": [0.0, 10.0, 0.0]}, "duration_s": 3.0})
    r = enabled.call("track", {"trajectory": "square", "size_mm": 4.0, "period_s": 6.0})
    assert r["model_error_mm"] < 0.05
    r = enabled.call("track", {"points": [[1.0, 10.0, 1.0], [0.0, 11.0, 0.0]], "times": [1.5, 3.0]})
    assert r["target"]["position"] == pytest.approx([0.0, 11.0, 0.0])


def test_move_counts_and_its_limits(enabled) -> None:
    r = enabled.call("move_counts", {"counts": {"translation": 100000, "prox_0": 20000},
                                     "duration_s": 1.5})
    assert r["target_counts"][0] == 20000 and r["target_counts"][5] == 100000
    with pytest.raises(ApiError, match="soft limit"):
        enabled.call("move_counts", {"counts": {"prox_0": 10**7}, "duration_s": 5})
    with pytest.raises(ApiError, match="unknown kinematic axis"):
        enabled.call("move_counts", {"counts": {"forceps": 1}, "duration_s": 5})


def test_controllers_list_activate_and_a_corrupt_model(enabled, workdir) -> None:
    names = {c["name"]: c for c in enabled.call("controller.list")}
    assert {"jacobian", "jacobian_cl", "mpc"} <= set(names) and names["jacobian"]["active"]
    assert enabled.call("controller.activate", {"name": "mpc"})["previous"] == "jacobian"
    assert enabled.call("status")["controller"]["active"] == "mpc"
    bad = f"{workdir}/bad.onnx"
    with open(bad, "wb") as f:
        f.write(b"\x08\x07garbage that is not a model")
    with pytest.raises(ApiError) as err:
        enabled.call("controller.load", {"path": bad})
    assert err.value.code == -32007 and "bad.onnx" in err.value.message
    with pytest.raises(ApiError, match="unknown controller"):
        enabled.call("controller.activate", {"name": "nope"})
    assert enabled.call("status")["controller"]["active"] == "mpc"     # unchanged
    r = enabled.call("move_to", {"pose": {"position": [1.0, 6.0, 0.0]}, "duration_s": 2.0})
    assert r["controller"] == "mpc"


def test_closed_loop_jacobian_beats_open_loop_on_the_tracker(enabled) -> None:
    target = {"pose": {"position": [3.0, 10.0, 2.0], "quaternion": HOME_Q}, "duration_s": 3.0}
    open_loop = enabled.call("move_to", target)["tracker_error_mm"]
    enabled.call("move_to", {"pose": {"position": [0.0, 6.0, 0.0]}, "duration_s": 3.0})
    enabled.call("controller.activate", {"name": "jacobian_cl"})
    closed = enabled.call("move_to", target)["tracker_error_mm"]
    assert closed < open_loop and closed < 0.5


def test_a_long_track_starts_at_its_first_point_not_one_preflight_later(enabled) -> None:
    """The reference starts after its preflight check, which takes seconds on a long path:
    else the robot began seconds behind it (a learned controller refused the jump)."""
    enabled.call("move_to", {"pose": {"position": [0.0, 10.0, 0.0]}, "duration_s": 3.0})
    n = 1500                                    # 150 s of points: a preflight of seconds
    points = [[2.0 * math.sin(i / 50), 10.0, 2.0 * (1 - math.cos(i / 50))] for i in range(n)]
    times = [0.5 + 0.1 * i for i in range(n)]
    outcome: dict = {}

    def track() -> None:
        with ApiClient(enabled.socket) as client:
            try:
                outcome["reply"] = client.call("track", {"points": points, "times": times},
                                               timeout=400.0)
            except ApiError as exc:
                outcome["error"] = exc

    worker = threading.Thread(target=track)
    called = time.monotonic()
    worker.start()
    seen = t0 = None
    while worker.is_alive():
        motion = enabled.call("status")["controller"]["motion"] or {}
        if motion.get("label") == "track" and motion.get("running"):
            seen, t0 = time.monotonic(), motion["reference_t0"]
            break
        worker.join(0.02)                       # polls, ending early if the track call ends
    enabled.call("stop_motion")
    worker.join(10.0)
    assert seen is not None, f"the track did not start: {outcome}"
    assert seen - called > 0.5                  # the check took a while, else this shows nothing
    assert t0 >= seen - 0.3                     # the reference began with the motion


def test_the_swap_bench_swaps_in_blocks_while_the_circle_runs(daemon_sim) -> None:
    """tools/bench swap's real code path, small: ten swaps in one block, a control block as
    long, through a fresh daemon; it ends on the controller the last swap named."""
    from safety.pendant import load_key
    from tests.e2e.conftest import KEY_FILE
    from tools.lib.swapbench import run_swap_bench

    with ApiClient(daemon_sim.socket) as client:
        r = run_swap_bench(client, load_key(KEY_FILE), swaps=10, load="process")
    assert r["swap_count"] == 10 and r["swap_controllers"] >= 3
    assert r["swap_blocks_cycles"] > 0 and r["control_blocks_cycles"] > 0
    assert r["swap_faults"] == 0 and r["swap_fallbacks"] == 0 and r["swap_motion_error"] is None
    assert r["swap_all_while_driving"] == 1
    assert r["swap_under_load"] == 1 and r["swap_load_in_process"] == 0
    names = [c["name"] for c in daemon_sim.call("controller.list")
             if c["kind"] in ("jacobian", "mpc", "fnn", "lstm", "gru")]
    assert daemon_sim.call("status")["controller"]["active"] == names[10 % len(names)]
