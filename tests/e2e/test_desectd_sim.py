"""`desectd --sim` end to end through the API and `desectctl`, as a user runs it."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import threading
import time

import pytest

from daemon.client import ApiClient, ApiError
from daemon.client import status_until
from tests.e2e.conftest import ROOT, arm, log_events, sim_config, start_daemon


def ctl(sock: str, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "daemon.ctl", "--socket", sock, *args],
                          capture_output=True, text=True, timeout=60, cwd=ROOT)


def test_status_has_the_contract_fields(daemon_sim) -> None:
    s = daemon_sim.call("status")
    assert s["state"] == "ESTOP"                      # safe boot
    assert len(s["axes"]) == 7
    for axis in s["axes"]:
        assert set(axis) >= {"name", "node_id", "cia402_state", "position_counts", "target_counts"}
        assert axis["cia402_state"] == "SWITCH ON DISABLED"
    assert set(s["tracker"]) >= {"valid", "pose", "frame"} and s["tracker"]["frame"] == "task"
    assert s["controller"]["active"] == "jacobian" and s["controller"]["motion"] is None
    assert {"jacobian", "jacobian_cl", "mpc", "gru", "gru_hybrid", "lstm", "fnn"} \
        <= set(s["controller"]["loaded"])                 # the shipped models validated at start
    assert set(s["loop"]) >= {"rate_hz", "cycles", "overruns", "period_p99_us"}
    assert s["loop"]["rate_hz"] == 250.0 and s["loop"]["cycles"] > 0
    assert isinstance(s["faults"], list)
    assert set(s["sim"]) >= {"can_endpoint", "tracker_port", "true_tip_pose"}
    assert set(s["sim"]["can_endpoint"]) == {"host", "port", "channel"}
    assert s["telemetry"]["recording"].endswith(".mcap")          # sim: recording by default
    assert s["telemetry"]["live_url"].startswith("ws://127.0.0.1:")
    live = s["safety"]["liveness"]
    assert set(live) == {"cycle", "tracker", "controller"} | {f"can.node{n}" for n in range(1, 8)}
    assert all(src["reaction"] for src in live.values())

    def dead() -> dict:                                   # the tracker may still connect
        return {n: src for n, src in live.items() if n != "tracker" and not src["alive"]}
    deadline = time.monotonic() + 10.0                    # a slow host's first beats are late
    while dead() and time.monotonic() < deadline:
        live = daemon_sim.call("status")["safety"]["liveness"]
    assert not dead(), dead()


def test_desectctl_reset_enable_jog_disable(daemon_sim) -> None:
    sock = daemon_sim.socket
    home = daemon_sim.call("status")["sim"]["true_tip_pose"]
    assert len(home["position"]) == 3 and len(home["quaternion"]) == 4
    arm(daemon_sim)
    assert json.loads(ctl(sock, "reset").stdout) == {"state": "DISABLED"}
    assert json.loads(ctl(sock, "enable").stdout) == {"state": "ENABLED"}
    out = ctl(sock, "jog", '{"axis": "prox_0", "counts": 22528, "wait": true}')
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["to_counts"] == 22528
    status = json.loads(ctl(sock, "status").stdout)
    # A reading just after "stopped" may be a count or two past, settling (tests/integration
    # conftest.py SETTLING_COUNTS).
    assert status["axes"][0]["position_counts"] == pytest.approx(22528, abs=3)
    # 1 mm on the 0° proximal slider bends the twin: its true tip moves along task X.
    moved = status["sim"]["true_tip_pose"]["position"]
    assert moved[0] - home["position"][0] > 1.0
    assert json.loads(ctl(sock, "disable").stdout) == {"state": "DISABLED"}


def test_desectctl_exit_codes(daemon_sim, workdir) -> None:
    sock = daemon_sim.socket
    assert ctl(sock, "status").returncode == 0
    bad = ctl(sock, "enable")                         # refused in ESTOP
    assert bad.returncode == 1 and "reset first" in bad.stderr
    assert ctl(sock, "no.such.method").returncode == 1
    assert ctl(sock, "jog", '{"axis": "nope", "counts": 1}').returncode == 1
    assert ctl(f"{workdir}/absent.sock", "status").returncode == 2


def test_bad_requests_get_errors_and_change_nothing(daemon_sim) -> None:
    before = daemon_sim.call("status")["state"]
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as raw:
        raw.connect(daemon_sim.socket)
        raw.sendall(b"{not json\n")
        assert json.loads(raw.recv(65536))["error"]["code"] == -32700
        raw.sendall(b'{"jsonrpc": "2.0", "id": 1, "method": "jog", "params": {"axis": 1}}\n')
        assert json.loads(raw.recv(65536))["error"]["code"] == -32602
        try:                                          # oversized: error, this client closed
            raw.sendall(b"x" * ((1 << 20) + 100) + b"\n")
        except BrokenPipeError:
            pass                                      # closed while we were still sending
        assert json.loads(raw.recv(65536).splitlines()[0])["error"]["code"] == -32600
    with pytest.raises(ApiError) as err:
        daemon_sim.call("sim.fault", {"kind": "meteor"})
    assert err.value.code == -32602
    assert daemon_sim.call("status")["state"] == before      # the other client is unaffected


def _jog_faulted_under_way(daemon_sim) -> dict:
    """A waited 600 000-count jog of the translation axis whose drive faults once it is under
    way; the jog's outcome (``result`` or ``error``) and where the axis ended."""
    outcome: dict = {}

    def jog() -> None:
        with ApiClient(daemon_sim.socket) as other:
            try:
                outcome["result"] = other.call("jog", {"axis": "translation", "counts": 600000,
                                                       "wait": True}, timeout=60.0)
            except ApiError as exc:
                outcome["error"] = exc
    start = daemon_sim.call("status")["axes"][5]["position_counts"]
    mover = threading.Thread(target=jog)
    mover.start()
    status_until(daemon_sim,                          # until the slider is under way
                 lambda s: abs(s["axes"][5]["position_counts"] - start) > 20000)
    daemon_sim.call("sim.fault", {"kind": "drive_fault", "node": 6})
    mover.join(60.0)
    outcome["travel"] = daemon_sim.call("status")["axes"][5]["position_counts"] - start
    return outcome


def test_a_waited_jog_cut_short_by_a_fault_answers_with_the_fault(daemon_sim) -> None:
    arm(daemon_sim)
    daemon_sim.call("reset")
    daemon_sim.call("enable")
    for _ in range(3):
        outcome = _jog_faulted_under_way(daemon_sim)
        if "result" not in outcome or outcome["travel"] < 599_000:
            break
        # The jog (2.7 s) was over before the fault landed: the host stalled the test for
        # that long, and the case was not tried. Back to the start and again.
        daemon_sim.call("reset")
        daemon_sim.call("enable")
        daemon_sim.call("jog", {"axis": "translation", "counts": -600000, "wait": True},
                        timeout=60.0)
    assert "error" in outcome, outcome                # not "done" halfway
    assert outcome["error"].code == -32006
    assert "jog of translation ended: the robot is FAULT" in str(outcome["error"])
    assert "node 6" in str(outcome["error"])


def test_drive_fault_through_the_api(daemon_sim) -> None:
    arm(daemon_sim)
    daemon_sim.call("reset")
    daemon_sim.call("enable")
    daemon_sim.call("sim.fault", {"kind": "drive_fault", "node": 2})
    client = daemon_sim.client
    s = status_until(client, lambda s: s["state"] == "FAULT")
    assert any(f["code"] == "drive_fault" and "node 2" in f["message"] for f in s["faults"])
    info = status_until(client,                       # 0x1001/0x603F come by SDO afterwards
                        lambda s: bool(s["axes"][1]["fault_info"]))["axes"][1]["fault_info"]
    assert info["error_code"] == 0x2310 and info["error_register"] & 0x02   # current bit
    dump = status_until(client,                       # the black box follows 0.5 s later
                        lambda s: bool(s["safety"]["blackbox"]["last_dump"])
                        )["safety"]["blackbox"]["last_dump"]
    import numpy as np
    rows = np.load(dump)["rows"]
    assert (np.diff(rows["cycle"]) > 0).all()         # oldest first, no gaps in order
    fault_rows = rows[rows["state"] == 4]             # FAULT
    assert len(fault_rows) > 0
    assert (fault_rows["statusword"][:, 1] & 0x0008).any()   # node 2's fault bit recorded
    with pytest.raises(ApiError):
        daemon_sim.call("enable")
    assert daemon_sim.call("reset") == {"state": "DISABLED"}, daemon_sim.call("status")["faults"]
    assert daemon_sim.call("enable") == {"state": "ENABLED"}


def test_subscribe_pushes_state_changes(daemon_sim) -> None:
    first = daemon_sim.call("subscribe")
    assert first["state"] == "ESTOP"
    arm(daemon_sim)
    daemon_sim.call("reset")
    seen = []
    while (note := daemon_sim.client.next_notification(5.0)) is not None:
        seen.append(note["params"].get("state"))
        if "DISABLED" in seen:
            break
    assert "DISABLED" in seen


def test_sigterm_disables_and_exits_zero(workdir) -> None:
    d = start_daemon(["--sim", "--config", str(sim_config(workdir))], workdir)
    try:
        arm(d)
        d.call("reset")
        d.call("enable")
    finally:
        rc = d.stop()
    assert rc == 0
    events = log_events(d.log)
    names = [e.get("event") for e in events]
    assert "desectd.stopped" in names
    assert any(e.get("event") == "robot.state" and e.get("new") == "ESTOP" for e in events)


def test_udp_stop_under_an_api_flood_and_no_replay_after_restart(workdir) -> None:
    import threading

    from daemon.client import ApiClient
    from safety.pendant import PendantClient, load_key, sign, ARM
    from tests.e2e.conftest import KEY_FILE

    cfg = sim_config(workdir)
    d = start_daemon(["--sim", "--config", str(cfg)], workdir)
    key = load_key(KEY_FILE)
    try:
        port = d.call("status")["safety"]["estop"]["port"]
        pendant = PendantClient("127.0.0.1", port, key)
        counter = pendant.arm()
        recorded = sign(ARM, counter, key)            # an eavesdropper keeps this one
        status_until(d, lambda s: s["safety"]["estop"]["armed"])
        d.call("reset")
        d.call("enable")
        flooding = threading.Event()
        flooding.set()

        def flood() -> None:
            with ApiClient(d.socket) as c:
                while flooding.is_set():
                    c.call("status")

        floods = [threading.Thread(target=flood) for _ in range(4)]
        for t in floods:
            t.start()
        try:
            pendant.stop()
            assert status_until(d, lambda s: s["state"] == "ESTOP")["state"] == "ESTOP"
        finally:
            flooding.clear()
            for t in floods:
                t.join()
        pendant.close()
    finally:
        assert d.stop() == 0
    # A restarted daemon remembers the counter: the recorded ARM! is a replay now.
    d = start_daemon(["--sim", "--config", str(cfg)], workdir)
    try:
        port = d.call("status")["safety"]["estop"]["port"]
        replayer = PendantClient("127.0.0.1", port, key)
        replayer._sock.sendto(recorded, ("127.0.0.1", port))
        replayer.stop()                                # a STOP after it, to know it was read
        est = status_until(d, lambda s: s["safety"]["estop"]["stops"] >= 1)["safety"]["estop"]
        assert est["rejected"].get("replayed") == 1 and est["arms"] == 0
        assert est["armed"] is False
        with pytest.raises(ApiError, match="ARM!"):
            d.call("reset")
    finally:
        assert d.stop() == 0


def _estop_until(d, predicate) -> dict:
    est = status_until(d, lambda s: predicate(s["safety"]["estop"]))["safety"]["estop"]
    assert predicate(est), est
    return est


def test_the_stop_guard_answers_stop_and_its_death_latches_and_hands_back_the_pendant(
        daemon_sim) -> None:
    import os
    import signal

    from safety.estop import GUARD_STOP_REASON
    from safety.pendant import PendantClient, load_key
    from tests.e2e.conftest import KEY_FILE

    est = daemon_sim.call("status")["safety"]["estop"]
    guard = est["guard"]
    assert guard["alive"] and not guard["lost"], guard
    pendant = PendantClient("127.0.0.1", est["port"], load_key(KEY_FILE))
    try:
        arm(daemon_sim)
        daemon_sim.call("reset")
        daemon_sim.call("enable")
        pendant.stop()
        est = _estop_until(daemon_sim, lambda e: e["stops"] == 1)
        assert est["last_stop_by"] == "stop guard" and est["reason"] == GUARD_STOP_REASON
        arm(daemon_sim)
        daemon_sim.call("reset")
        os.kill(guard["pid"], signal.SIGKILL)
        est = _estop_until(daemon_sim, lambda e: e["guard"]["lost"])
        assert est["latched"] and "stop guard died" in est["reason"]
        assert daemon_sim.call("status")["state"] == "ESTOP"
        arm(daemon_sim)                               # the daemon's own thread reads it now
        daemon_sim.call("reset")
        daemon_sim.call("enable")
        pendant.stop()
        est = _estop_until(daemon_sim, lambda e: e["stops"] == 2)
        assert est["last_stop_by"] == "daemon" and est["reason"] == "pendant STOP"
    finally:
        pendant.close()


def test_the_estop_bench_splits_every_stop_into_its_way_there_the_daemons_part_and_the_bus(
        daemon_sim) -> None:
    from safety.pendant import load_key
    from tests.e2e.conftest import KEY_FILE
    from tools.lib.estopbench import run_estop_bench

    out = run_estop_bench(daemon_sim.client, load_key(KEY_FILE), trials=3, load=False)
    assert out["estop_idle_trials"] == 3 and out["estop_idle_missed"] == 0
    # the daemon began its stop after the datagram left and spent time on it
    assert out["estop_idle_to_daemon_max_us"] > 0 and out["estop_idle_daemon_max_us"] > 0
    est = daemon_sim.call("status")["safety"]["estop"]
    assert est["last_stop_at_s"] < time.monotonic() and est["last_stop_us"] > 0
    for part in ("to_daemon", "daemon"):              # parts of a whole, trial by trial
        assert out[f"estop_idle_{part}_max_us"] <= out["estop_idle_written_max_us"]
    # the hub stamps the last quick stop before it writes it to the observer
    assert 0 < out["estop_idle_to_bus_max_us"] <= out["estop_idle_max_us"]
    assert out["estop_idle_by_guard"] == 1            # sim.toml: the stop guard made them


def _tracker(d, predicate):
    s = status_until(d, predicate)
    assert predicate(s), s["tracker"]
    return s


def test_the_tracker_bench_accounts_for_every_frame_the_device_produced(daemon_sim) -> None:
    from tools.lib.trackerbench import run_daemon_tracker_bench

    _tracker(daemon_sim, lambda s: s["tracker"]["valid"])
    out = run_daemon_tracker_bench(daemon_sim.client, seconds=1.0)
    produced = out["daemon_tracker_frames_expected"]
    assert produced >= 20                             # 40 Hz for a second
    seen = out["daemon_tracker_frames_received"] + out["daemon_tracker_invalid_samples"]
    # each produced frame was read or counted missed (counts and frame number are read a
    # moment apart, at both ends)
    assert abs(seen + out["daemon_tracker_frames_lost"] - produced) <= 2, out
    assert out["daemon_tracker_reconnects"] == 0
    status = daemon_sim.call("status")["tracker"]
    assert "missed_frames" in status["counts"]        # counted from the second frame on
    assert isinstance(status["realtime"], bool)


def test_the_realtime_threads_get_fifo_wherever_this_machine_allows_it(daemon_sim) -> None:
    """The simulated bus and drives, the daemon's tracker, cycle, bus reader, controller runner
    and stop threads (sim.toml: 78, 77 and 76, 70, 75, 74, 73, 80): granted exactly when a
    thread here may have SCHED_FIFO at that priority."""
    import threading

    from daemon.realtime import request_fifo

    def may_have_fifo(priority: int) -> bool:
        out: list[bool] = []                          # a thread of its own: policy is per thread
        t = threading.Thread(target=lambda: out.append(request_fifo(priority, "probe")))
        t.start()
        t.join(10)
        return out[0]

    s = daemon_sim.call("status")
    info = daemon_sim.call("sim.info")
    assert info["hub_realtime"] is may_have_fifo(78)
    assert info["drives_realtime"] is (may_have_fifo(77) and may_have_fifo(76))
    assert s["tracker"]["realtime"] is may_have_fifo(70)
    assert s["loop"]["realtime"] is may_have_fifo(75)
    assert s["loop"]["reader_realtime"] is may_have_fifo(74)
    assert s["controller"]["runner"]["realtime"] is may_have_fifo(73)
    assert s["safety"]["estop"]["realtime"] is may_have_fifo(80)


def test_the_daemon_reads_the_simulated_aurora_in_the_task_frame(daemon_sim) -> None:
    import numpy as np
    s = _tracker(daemon_sim, lambda s: s["tracker"]["valid"])
    seen, truth = s["tracker"]["pose"], s["sim"]["true_tip_pose"]
    err = np.linalg.norm(np.subtract(seen["position"], truth["position"]))
    assert err < 3.0, (seen, truth)                   # 0.48 mm RMS tracker + registration
    assert abs(np.linalg.norm(seen["quaternion"]) - 1.0) < 1e-6
    assert s["safety"]["liveness"]["tracker"]["alive"]
    arm(daemon_sim)
    daemon_sim.call("reset")
    daemon_sim.call("enable")                         # enabled: the redundancy check runs
    daemon_sim.call("jog", {"axis": "prox_90", "counts": 45056, "wait": True})
    assert daemon_sim.call("status")["state"] == "ENABLED"   # model and tracker agree
    daemon_sim.call("sim.fault", {"kind": "tracker_unplug"})
    s = _tracker(daemon_sim, lambda s: not s["tracker"]["valid"])
    assert s["tracker"]["pose"] is None and s["tracker"]["reason"]   # never the last good pose
    s = _tracker(daemon_sim, lambda s: s["state"] == "FAULT")
    assert any(f["code"] == "redundancy" for f in s["faults"]), s["faults"]
    daemon_sim.call("sim.clear")
    _tracker(daemon_sim, lambda s: s["tracker"]["valid"])             # reconnected
    daemon_sim.call("sim.fault", {"kind": "tracker_garbage"})
    s = _tracker(daemon_sim, lambda s: s["tracker"]["counts"].get("corrupt", 0) > 0
                 or not s["tracker"]["valid"])
    _tracker(daemon_sim, lambda s: s["tracker"]["valid"])             # and recovered
