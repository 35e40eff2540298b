"""The stop path on the real rig: independent of the cycle and of the robot's lock."""

from __future__ import annotations

import time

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
