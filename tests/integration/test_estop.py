"""The stop path on the real rig: independent of the cycle and of the robot's lock."""

from __future__ import annotations

import threading
import time

import can
import pytest

from daemon.robot import RobotState
from safety.estop import PendantListener
from safety.pendant import CounterStore, PendantClient, Verifier, load_key

KEY = load_key("config/estop-sim.key")


def _pendant(rig, tmp_path) -> tuple[PendantListener, PendantClient]:
    store = CounterStore(tmp_path / "counter")
    listener = PendantListener("127.0.0.1", 0, Verifier(KEY, store.load()), store,
                               rig.robot.stop_path)
    listener.start()
    return listener, PendantClient("127.0.0.1", listener.port, KEY)


def _quick_stopped(rig) -> bool:
    return all(d.state.value in ("QUICK STOP ACTIVE", "SWITCH ON DISABLED")
               for d in rig.sim.drives.values())


def test_stop_works_with_the_cycle_hung(rig, tmp_path) -> None:
    listener, pendant = _pendant(rig, tmp_path)
    try:
        rig.enable()
        rig.robot.jog("translation", 400000)
        assert rig.wait_for(lambda: abs(rig.sim.drives[6].motor.velocity) > 1000)
        with rig.robot._lock:                     # the cycle blocks here: "hung"
            cycles = rig.cycle.cycles
            pendant.stop()
            deadline = time.monotonic() + 2.0
            while not _quick_stopped(rig) and time.monotonic() < deadline:
                rig.sim._stop.wait(0.001)         # condition poll on the simulator's clock
            assert _quick_stopped(rig)
            assert rig.cycle.cycles <= cycles + 1  # the cycle did not do it
        assert rig.wait_for(lambda: rig.state() is RobotState.ESTOP, cycles=5)
        assert rig.wait_for(lambda: rig.sim.drives[6].motor.at_rest)
    finally:
        pendant.close()
        listener.close()


def test_after_stop_release_needs_arm_then_reset_then_enable(rig, tmp_path) -> None:
    from daemon.robot import CommandError
    listener, pendant = _pendant(rig, tmp_path)
    try:
        rig.enable()
        pendant.stop()
        assert rig.wait_for(lambda: rig.state() is RobotState.ESTOP)
        with pytest.raises(CommandError, match="ARM!"):
            rig.robot.request_reset()
        pendant.arm()
        assert listener.wait_for(lambda: rig.robot.latch.armed, 5.0)
        rig.robot.request_reset()
        assert rig.wait_for(lambda: rig.state() is RobotState.DISABLED)
        assert not rig.robot.latch.tripped
        assert rig.wait_for(lambda: False, cycles=10) is False
        assert all(d.state.value == "SWITCH ON DISABLED" for d in rig.sim.drives.values())
        rig.robot.enable()
        assert rig.wait_for(lambda: rig.state() is RobotState.ENABLED)
    finally:
        pendant.close()
        listener.close()


def test_a_stop_between_the_cycles_goal_and_its_send_drops_that_cycles_frames(rig) -> None:
    """The cycle computes without the send lock (a stop never waits for its arithmetic), so
    a stop can land after the cycle chose "enable" and before it sent: those frames must
    not follow the quick stops."""
    from hal.cia402 import Cw
    robot = rig.robot
    rig.enable()
    sent: list[tuple[str, int]] = []                   # (thread, controlword), in bus order
    for axis in robot.axes:
        real_send = axis.drive.send

        def recording(cw: int, target: int, real_send=real_send) -> None:
            sent.append((threading.current_thread().name, cw & 0x8F))
            real_send(cw, target)
        axis.drive.send = recording
    real_check, injected = robot._check_bending, threading.Event()

    def stop_once_computed() -> None:                  # runs in the cycle, after the goal
        real_check()
        if not injected.is_set():
            injected.set()
            stopper = threading.Thread(target=robot.stop_path.stop, args=("test",),
                                       name="stopper")
            stopper.start()
            stopper.join()
    robot._check_bending = stop_once_computed
    assert rig.wait_for(lambda: robot.state is RobotState.ESTOP)
    first_stop = sent.index(("stopper", Cw.QUICK_STOP))
    assert sent[first_stop:first_stop + len(robot.axes)] == \
        [("stopper", Cw.QUICK_STOP)] * len(robot.axes)
    assert all(cw != Cw.ENABLE_OPERATION for _, cw in sent[first_stop:]), sent[first_stop:]
    assert robot.stop_overtaken_cycles == 1


def test_a_stop_guard_stop_between_the_cycles_goal_and_its_send_drops_that_cycles_frames(
        rig, tmp_path) -> None:
    """The same with the stop guard's own stop (its code, in-process on the virtual bus):
    the cycle sees the guard's count under the guard's lock, latches and drops its frames."""
    from hal.cia402 import Cw
    from safety.estop import GUARD_STOP_REASON
    from safety.stopguard import CanSender, GuardShared, GuardSpec, guard_stop
    robot = rig.robot
    rig.enable()
    shared = GuardShared.create(tmp_path, len(robot.axes))
    robot.attach_guard(shared)
    spec = GuardSpec(bus={}, cob_ids=[a.drive.rpdo1_cob for a in robot.axes],
                     controlword=robot.stop_controlword, shared=str(shared.path))
    guard_side = GuardShared.open(shared.path, len(robot.axes))
    sender = CanSender({"interface": "virtual", "channel": rig.config.bus.channel})
    observer = can.Bus(interface="virtual", channel=rig.config.bus.channel)
    real_check, injected = robot._check_bending, threading.Event()

    def guard_stops_once_computed() -> None:
        real_check()
        if not injected.is_set():
            injected.set()
            guard_stop(guard_side, sender, spec)
    try:
        robot._check_bending = guard_stops_once_computed
        assert rig.wait_for(lambda: robot.state is RobotState.ESTOP)
        assert robot.latch.reason == GUARD_STOP_REASON and robot.stop_overtaken_cycles == 1
        rpdos = {a.drive.rpdo1_cob for a in robot.axes}
        cws = []
        while (msg := observer.recv(0)) is not None:
            if msg.arbitration_id in rpdos:
                cws.append(msg.data[0] & 0x8F)
        first_stop = cws.index(Cw.QUICK_STOP)
        assert all(cw != Cw.ENABLE_OPERATION for cw in cws[first_stop:]), cws[first_stop:]
    finally:
        robot._check_bending = real_check
        observer.shutdown()
        sender.close()
        guard_side.close()


def test_a_stop_guard_stuck_holding_the_send_lock_latches_once(rig, tmp_path) -> None:
    """A guard hung mid-stop (its bus write blocked) holds the lock: the cycle latches
    ESTOP once, drops what it computed from "enable", and goes on sending stops."""
    from safety.stopguard import GuardShared
    robot = rig.robot
    rig.enable()
    shared = GuardShared.create(tmp_path, len(robot.axes))
    robot.attach_guard(shared)
    stuck = GuardShared.open(shared.path, len(robot.axes))
    assert stuck.lock(5.0)
    try:
        assert rig.wait_for(lambda: robot.state is RobotState.ESTOP)
        cycles = rig.cycle.cycles
        assert rig.wait_for(lambda: rig.cycle.cycles >= cycles + 10, cycles=50)
        assert robot.latch.reason == "the stop guard held the send lock too long"
        assert [f for f in robot.snapshot()["faults"] if f["code"] == "estop"][-1]["message"] \
            == robot.latch.reason
        assert robot.latch.trips == 1 and robot.stop_overtaken_cycles == 1
    finally:
        stuck.unlock()
        stuck.close()


def test_an_enable_computed_before_the_latch_was_set_is_never_sent(rig) -> None:
    """A trip sets the latch before it counts the trip: a cycle that read the old count
    and then finds the latch set drops the "enable" it computed (the half-done trip is
    made here from the cycle itself, between its goal and its send)."""
    from hal.cia402 import Cw
    robot = rig.robot
    rig.enable()
    sent: list[int] = []
    for axis in robot.axes:
        real_send = axis.drive.send

        def recording(cw: int, target: int, real_send=real_send) -> None:
            sent.append(cw & 0x8F)
            real_send(cw, target)
        axis.drive.send = recording
    real_check, injected_at = robot._check_bending, []

    def half_trip_once() -> None:
        real_check()
        if not injected_at:
            injected_at.append(len(sent))
            robot.latch._tripped.set()                 # the first half of a trip
    robot._check_bending = half_trip_once
    try:
        assert rig.wait_for(lambda: bool(injected_at) and robot.stop_overtaken_cycles == 1)
        robot.stop_path.stop("the trip's second half")
        assert rig.wait_for(lambda: robot.state is RobotState.ESTOP)
        assert all(cw != Cw.ENABLE_OPERATION for cw in sent[injected_at[0]:])
    finally:
        robot._check_bending = real_check
