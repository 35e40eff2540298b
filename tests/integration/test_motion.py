"""Enable, jog, disable, e-stop and the latches, on the in-process rig."""

from __future__ import annotations

import dataclasses
import math

import pytest

from controllers.kinematics import RobotGeometry
from daemon.robot import CommandError, RobotState
from safety.workspace import BendingLimit


def _states(rig) -> set[str]:
    return {a["cia402_state"] for a in rig.robot.snapshot()["axes"]}


def test_boots_latched_and_refuses_enable(rig) -> None:
    assert rig.state() is RobotState.ESTOP
    with pytest.raises(CommandError, match="reset first"):
        rig.robot.enable()
    assert _states(rig) == {"SWITCH ON DISABLED"}


def test_enable_jog_disable(rig) -> None:
    rig.enable()
    assert _states(rig) == {"OPERATION ENABLED"}
    start = rig.sim.drives[1].motor.position
    result = rig.robot.jog("prox_0", 11264)
    assert result["to_counts"] == int(start) + 11264
    assert rig.jog_done("prox_0", start + 11264) == pytest.approx(start + 11264, abs=1)
    assert rig.sim.drives[2].motor.position == pytest.approx(0, abs=1)    # others held still
    rig.robot.disable()
    assert rig.wait_for(lambda: _states(rig) == {"SWITCH ON DISABLED"})
    assert rig.state() is RobotState.DISABLED


def test_jog_outside_soft_limits_is_rejected_and_changes_nothing(rig) -> None:
    rig.enable()
    axis = rig.config.axis("prox_0")
    with pytest.raises(CommandError, match="soft limits"):
        rig.robot.jog("prox_0", axis.max_counts + 1)
    assert rig.robot.snapshot()["axes"][0]["target_counts"] == 0
    assert not rig.robot.axis_moving("prox_0")


def test_jog_needs_enabled(rig) -> None:
    rig.robot.latch.arm()
    rig.robot.request_reset()
    assert rig.wait_for(lambda: rig.state() is RobotState.DISABLED)
    with pytest.raises(CommandError, match="ENABLED"):
        rig.robot.jog("prox_0", 100)


def test_estop_quick_stops_then_disables_and_never_resumes(rig) -> None:
    rig.enable()
    rig.robot.jog("translation", 400000)                  # a long move
    assert rig.wait_for(lambda: abs(rig.sim.drives[6].motor.velocity) > 1000)
    rig.robot.estop("test")
    assert rig.robot.latch.tripped                        # at once, from this thread
    assert rig.wait_for(lambda: rig.state() is RobotState.ESTOP, cycles=2)
    assert rig.wait_for(lambda: rig.sim.drives[6].motor.at_rest)
    assert rig.wait_for(lambda: _states(rig) == {"SWITCH ON DISABLED"})
    stopped_at = rig.sim.drives[6].motor.position
    assert stopped_at < 400000                            # the move was cut short
    with pytest.raises(CommandError, match="ARM!"):       # keyed: the pendant must release
        rig.robot.request_reset()
    rig.robot.latch.arm()
    rig.robot.request_reset()
    assert rig.wait_for(lambda: rig.state() is RobotState.DISABLED)
    assert rig.wait_for(lambda: False, cycles=25) is False   # 25 cycles later, still parked
    assert rig.sim.drives[6].motor.position == stopped_at
    assert _states(rig) == {"SWITCH ON DISABLED"}


def test_enable_is_bumpless(rig) -> None:
    """Enabling holds the measured position, whatever target the drive had before."""
    with rig.sim.lock:
        rig.sim.drives[3].motor.position = 5000.0         # moved by hand while disabled
    rig.enable()
    assert rig.wait_for(lambda: False, cycles=10) is False
    assert rig.sim.drives[3].motor.position == pytest.approx(5000.0, abs=1)
    assert rig.robot.snapshot()["axes"][2]["target_counts"] == pytest.approx(5000, abs=1)


def test_a_runaway_command_is_clipped_and_latches_fault(rig) -> None:
    """A target generator that jumps (a buggy controller) never reaches the drive."""
    rig.enable()
    axis = rig.robot.axes[0]
    with rig.robot._lock:
        axis.profile.position += 60000                    # teleport the command
        axis.profile.goal = axis.profile.position
    assert rig.wait_for(lambda: "limit" in rig.fault_codes(), cycles=20)
    fault = [f for f in rig.robot.snapshot()["faults"] if f["code"] == "limit"][0]
    assert "prox_0" in fault["message"] and "limit violated" in fault["message"]
    assert rig.state() is RobotState.FAULT
    assert abs(rig.sim.drives[1].motor.position) < 5000   # it moved a few steps, not 60000


def test_jogs_reversed_at_key_repeat_speed_never_trip_a_limit(rig) -> None:
    """An operator holding an arrow key and switching direction: a new goal every few
    cycles, often the other way right after arriving (tools/jog). Regression: the profile's
    snap to rest on arrival made the next reversed step twice the allowed acceleration."""
    rig.enable()
    for k in range(120):
        rig.robot.jog("prox_0", 500 if (k // 2) % 2 == 0 else -500)
        rig.wait_for(lambda: False, cycles=3 + k % 9)
    assert rig.wait_for(lambda: not rig.robot.axis_moving("prox_0"), cycles=1000)
    assert rig.state() is RobotState.ENABLED, rig.robot.snapshot()["faults"]
    assert "limit" not in rig.fault_codes()
    assert rig.robot.axes[0].limiter.violations == 0


def test_jog_past_the_bending_limit_is_refused_naming_it(rig) -> None:
    rig.enable()
    with pytest.raises(CommandError, match=r"bending limit: segment 1 bending 9\d\.\d° exceeds 90°"):
        rig.robot.jog("prox_0", 150000)                   # 6.7 mm of stroke = 95°
    assert not rig.robot.axis_moving("prox_0")
    rig.robot.jog("prox_0", 100000)                       # 63°: fine
    assert rig.wait_for(lambda: not rig.robot.axis_moving("prox_0"), cycles=1000)


def _bending_limit(rig) -> BendingLimit:
    """The robot's bending limit, built from its config as the robot builds its own."""
    axes = rig.robot.axes[:6]
    return BendingLimit(RobotGeometry.from_dict(dataclasses.asdict(rig.config.kinematics)),
                        [a.cfg.counts_per_unit for a in axes], rig.config.safety.max_bend_deg)


def _sent_bend_deg(limit: BendingLimit, rig) -> float:
    return math.degrees(max(limit.bends([a.target for a in rig.robot.axes[:6]])))


def _prox_0_at(limit: BendingLimit, deg: float) -> float:
    """Counts of prox_0 alone that bend segment 1 by ``deg`` (the map is linear)."""
    return 100000.0 * deg / math.degrees(limit.bends([100000.0, 0, 0, 0, 0, 0])[0])


def test_a_stream_past_the_bending_limit_is_clipped_and_latches_fault(rig) -> None:
    rig.enable()
    limit, worst = _bending_limit(rig), [0.0]      # the largest bending sent, per cycle
    rig.robot.begin_stream(5.0)
    rig.robot.push_stream([_prox_0_at(limit, 95.0), 0, 0, 0, 0, 0], 0.8)

    def faulted() -> bool:
        worst[0] = max(worst[0], _sent_bend_deg(limit, rig))
        return "limit" in rig.fault_codes()
    assert rig.wait_for(faulted, cycles=1000)
    fault = [f for f in rig.robot.snapshot()["faults"] if f["code"] == "limit"][0]
    assert "segment 1 bending" in fault["message"] and "for 3 cycles" in fault["message"]
    assert worst[0] <= 90.0 + 0.01                       # never sent past it (one count)


def test_the_profile_overshooting_a_goal_just_inside_the_bending_limit_is_clipped_not_a_fault(
        rig) -> None:
    """A stream arriving at speed at 89.95° (a learned controller along the limit) makes the
    tracking profile overshoot by v²/2a (about 1.8° here): clipped, counted, no FAULT."""
    rig.enable()
    limit, worst = _bending_limit(rig), [0.0]      # the largest bending sent, per cycle
    goal = _prox_0_at(limit, 89.95)
    speed = 0.5 * rig.robot.axes[0].profile.vmax
    rig.robot.begin_stream(5.0)
    rig.robot.push_stream([goal, 0, 0, 0, 0, 0], goal / speed)

    def settled() -> bool:
        worst[0] = max(worst[0], _sent_bend_deg(limit, rig))
        return abs(rig.robot.axes[0].target - goal) < 2 and not rig.robot.axes[0].profile.moving
    assert rig.wait_for(settled, cycles=1000)
    assert rig.state() is RobotState.ENABLED, rig.robot.snapshot()["faults"]
    assert rig.robot.bending_overshoot_cycles >= 3       # it did overshoot, for several cycles
    assert worst[0] <= 90.0 + 0.01
    rig.robot.end_stream()


def test_enabled_past_the_bending_limit_the_segment_holds_and_may_only_come_back(make_rig) -> None:
    """A posture past the limit (after a zero, an overshoot) must not fault at every enable,
    or the robot could never be moved back."""
    def bent(sim) -> None:
        sim.drives[1].motor.position = 150000.0            # node 1, prox_0: 95° of bending
    rig = make_rig(sim_setup=bent)
    rig.bring_up()
    rig.enable()
    rig.wait_for(lambda: rig.state() is not RobotState.ENABLED, cycles=20)   # it faulted in 3
    assert rig.state() is RobotState.ENABLED and "limit" not in rig.fault_codes()
    with pytest.raises(CommandError, match="bending limit"):
        rig.robot.jog("prox_0", 2000)                      # further out: refused
    rig.robot.jog("prox_0", -60000)                        # back inside
    assert rig.wait_for(lambda: not rig.robot.axis_moving("prox_0"), cycles=1000)
    assert rig.state() is RobotState.ENABLED, rig.robot.snapshot()["faults"]
    assert rig.robot.axes[0].drive.position == pytest.approx(90000, abs=50)
