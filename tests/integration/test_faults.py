"""Fault paths on the in-process rig: drive fault, silent node, frame loss, bus health."""

from __future__ import annotations

import time

import can
import pytest

from daemon.cycle import Tick
from daemon.robot import CommandError, RobotState


def test_drive_fault_latches_fault_and_reset_clears_it(rig) -> None:
    rig.enable()
    rig.sim.inject("drive_fault", {"node": 3, "code": 0x2310})
    assert rig.wait_for(lambda: rig.state() is RobotState.FAULT)
    fault = rig.robot.snapshot()["faults"][-1]
    assert fault["code"] == "drive_fault"
    assert "node 3" in fault["message"] and "0x2310" in fault["message"]
    # Every other axis was quick-stopped and disabled.
    assert rig.wait_for(lambda: all(a["cia402_state"] in ("SWITCH ON DISABLED", "FAULT")
                                    for a in rig.robot.snapshot()["axes"]))
    with pytest.raises(CommandError):
        rig.robot.enable()
    rig.robot.request_reset()                             # fault reset edge to node 3
    assert rig.wait_for(lambda: rig.state() is RobotState.DISABLED), rig.robot.reset_blockers
    assert rig.sim.drives[3].state.value == "SWITCH ON DISABLED"
    rig.robot.enable()
    assert rig.wait_for(lambda: rig.state() is RobotState.ENABLED)


def test_silent_node_faults_within_its_heartbeat_timeout(rig) -> None:
    rig.enable()
    t0 = time.monotonic()
    late = rig.robot.tpdo_late_cycles
    rig.sim.inject("node_silent", {"node": 5})
    assert rig.wait_for(lambda: "node_silent" in rig.fault_codes()), rig.robot.snapshot()
    detected = time.monotonic() - t0
    assert rig.robot.tpdo_late_cycles - late >= 5        # each cycle waited out its TPDO
    assert rig.state() is RobotState.FAULT
    timeout = rig.config.bus.node_heartbeat_timeout_ms / 1000.0
    silent = [f["message"] for f in rig.robot.snapshot()["faults"] if f["code"] == "node_silent"]
    assert any(m.startswith("node 5 ") for m in silent), silent
    assert detected >= timeout * 0.5, silent              # not before the node could be late
    rig.robot.request_reset()                             # cause still present: refused
    assert rig.wait_for(lambda: bool(rig.robot.reset_blockers), cycles=50), rig.robot.snapshot()
    assert any("node 5" in b for b in rig.robot.reset_blockers), rig.robot.reset_blockers
    rig.robot.cancel_reset()
    cleared = time.monotonic()
    rig.sim.clear()
    rig.robot.request_reset()
    # Back on the bus, the node's own consumer timeout may still run out (it heard no
    # heartbeat of ours either): the reset waits that out instead of passing at once.
    assert rig.wait_for(lambda: any("node 5" in b and "is back" in b
                                    for b in rig.robot.reset_blockers), cycles=500), (
        rig.robot.reset_blockers)
    assert rig.wait_for(lambda: rig.state() is RobotState.DISABLED, cycles=2000), (
        rig.robot.reset_blockers, rig.robot.snapshot()["faults"], rig.cycle.alive, rig.cycle.error,
        {n: (d.state.value, d.nmt_state, d.silent) for n, d in rig.sim.drives.items()})
    assert time.monotonic() - cleared >= rig.config.bus.consumer_heartbeat_ms / 1000.0
    rig.robot.enable()
    assert rig.wait_for(lambda: rig.state() is RobotState.ENABLED)


def test_five_percent_frame_loss_keeps_running(rig) -> None:
    rig.enable()
    rig.sim.inject("frame_loss", {"probability": 0.05})
    rig.robot.jog("dist_45", 20000)
    assert rig.jog_done("dist_45", 20000) == pytest.approx(20000, abs=1)   # late frames catch up
    assert rig.state() is RobotState.ENABLED, rig.robot.snapshot()["faults"]
    assert rig.sim.info()["frames_dropped"] > 0


def test_total_frame_loss_faults_and_starves_the_watchdog(rig) -> None:
    rig.enable()
    rig.sim.inject("frame_loss", {"probability": 1.0})
    assert rig.wait_for(lambda: "pdo_timeout" in rig.fault_codes())
    assert rig.state() is RobotState.FAULT
    rig.wait_for(lambda: False, cycles=int(1.2 * rig.config.bus.cycle_hz))  # > 1 s, no TPDO
    fed = rig.healthy_cycles
    rig.wait_for(lambda: False, cycles=50)
    assert rig.healthy_cycles == fed                      # a dead bus no longer feeds it


def test_heartbeat_loss_on_the_drive_side_quick_stops_it(rig) -> None:
    """If the daemon's heartbeat stops, each drive stops itself per 0x6007 (quick stop)."""
    rig.enable()
    rig.robot.jog("translation", 400000)
    assert rig.wait_for(lambda: abs(rig.sim.drives[6].motor.velocity) > 1000)
    rig.cycle.stop()                                      # daemon "hangs": no SYNC, no heartbeat
    deadline = time.monotonic() + 5.0
    drive = rig.sim.drives[6]
    while time.monotonic() < deadline and not (drive.motor.at_rest
                                               and drive.state.value == "SWITCH ON DISABLED"):
        rig.sim._stop.wait(0.01)                          # condition poll on the sim's clock
    assert drive.motor.at_rest and drive.state.value == "SWITCH ON DISABLED"
    assert drive.error_code == 0x8130
    assert drive.nmt_state == 127                         # 0x1029 = 0: pre-operational


def test_late_cycles_that_skip_cycle_numbers_still_send_the_heartbeat(rig) -> None:
    """A late cycle skips the cycle numbers it missed: with beats counted in cycles, a host
    that ran behind skipped them, and the drives' consumer timeout quick-stopped them."""
    rig.enable()
    rig.cycle.stop()                                      # the test steps the cycle itself
    listener = can.Bus(interface="virtual", channel=rig.config.bus.channel)
    try:
        period = rig.config.cycle_period_s
        t0 = time.monotonic()
        beats = []
        for k in range(1, 121, 2):                        # every other cycle missed: odd ones
            rig.robot.cycle(Tick(k, t0 + k * period, t0 + k * period, 1))
            while (msg := listener.recv(0)) is not None:
                if msg.arbitration_id == 0x700 + rig.config.bus.master_node_id:
                    beats.append(k * period)
    finally:
        listener.shutdown()
    gap = rig.config.bus.master_heartbeat_ms / 1000.0 + 2 * period
    assert beats and beats[0] <= gap and 120 * period - beats[-1] <= gap, beats
    assert max(b - a for a, b in zip(beats, beats[1:])) <= gap, beats


def test_host_following_error_catches_a_blocked_axis(rig) -> None:
    """The drive's own window is switched off here: the daemon's bound must catch it."""
    rig.enable()
    drive = rig.sim.drives[4]
    with rig.sim.lock:
        drive.node.data_store.setdefault(0x6065, {})[0] = (0).to_bytes(4, "little")
        drive.motor.max_velocity = 0.0                    # mechanically blocked
    rig.robot.jog("dist_135", 100000)                     # 63° of bending: allowed
    assert rig.wait_for(lambda: "following_error" in rig.fault_codes(), cycles=400)
    fault = [f for f in rig.robot.snapshot()["faults"] if f["code"] == "following_error"][0]
    assert fault["message"].startswith("dist_135:")
    assert drive.error_code != 0x8611                     # not the drive: the host saw it


def test_fast_correct_moves_do_not_trip_the_following_bound(rig) -> None:
    rig.enable()
    for counts in (100000, -200000, 100000):
        rig.robot.jog("prox_90", counts)
        assert rig.wait_for(lambda: not rig.robot.axis_moving("prox_90"), cycles=1000)
    assert rig.state() is RobotState.ENABLED, rig.robot.snapshot()["faults"]
