"""In-process rig: the simulated drives and the daemon core on one python-can virtual bus."""

from __future__ import annotations

import dataclasses
import itertools
import threading
import time
from collections.abc import Callable, Iterator

import canopen
import pytest

from daemon.config import Config, load_config
from daemon.cycle import CycleThread
from daemon.service import make_cycle
from daemon.robot import Robot, RobotState
from hal.axes import DriveAxis, bring_up
from hal.sim.simulator import BusTransport, Simulator

_channels = itertools.count()
#: How far past its goal a motor may still be when the daemon calls a jog done: a stalled
#: simulator tick overshoots by a count or two (1.3 seen); stopping early would be far more.
SETTLING_COUNTS = 100


def rig_config(**bus_overrides: object) -> Config:
    cfg = load_config("config/sim.toml")
    bus = dataclasses.replace(cfg.bus, interface="virtual",
                              channel=f"rig{next(_channels)}-{threading.get_ident()}",
                              **bus_overrides)
    return dataclasses.replace(cfg, bus=bus)


class Rig:
    """Simulator + bring-up + robot + cycle thread; waits are counted in cycles."""

    def __init__(self, config: Config, sim_setup: Callable[[Simulator], None] | None = None):
        self.config = config
        self.sim = Simulator(config, BusTransport({"interface": "virtual",
                                                   "channel": config.bus.channel}))
        self.sim.start()
        if sim_setup is not None:
            sim_setup(self.sim)
        self.network = canopen.Network()
        self.network.NOTIFIER_SHUTDOWN_TIMEOUT = 0.2
        self.network.connect(interface="virtual", channel=config.bus.channel)
        self.drives = [DriveAxis(self.network, a, config.drives, config.bus,
                                 config.cycle_period_s) for a in config.axes]
        self.cycle: CycleThread | None = None
        self.robot: Robot | None = None
        self.healthy_cycles = 0

    def bring_up(self) -> list:
        reports = bring_up(self.network, self.drives)
        self.robot = Robot(self.config, self.network, self.drives,
                           on_healthy_cycle=self._healthy,
                           produces_sync=self.config.sync_source == "cycle")
        self.cycle = make_cycle(self.config, self.network, self.robot)
        self.cycle.start()
        assert self.cycle.wait_cycles(3, 5.0)
        return reports

    def _healthy(self) -> None:
        self.healthy_cycles += 1

    def wait_for(self, predicate: Callable[[], bool], cycles: int = 500) -> bool:
        """Re-check ``predicate`` after every cycle, for at most ``cycles`` cycles."""
        assert self.cycle is not None
        for _ in range(cycles):
            if predicate():
                return True
            if not self.cycle.wait_cycles(1, 2.0):
                return predicate()
        return predicate()

    def jog_done(self, axis: str, goal: float) -> float:
        """Wait for the daemon to call ``axis`` stopped and for its simulated motor to settle;
        where it settled. The daemon judges on the drive's integer reading (within a count
        of the goal), so a stalled simulator tick can leave the motor a little past the goal,
        still coming back, when the daemon says it stopped: near it, not yet on it."""
        assert self.robot is not None
        motor = self.sim.drives[self.config.axis(axis).node_id].motor
        assert self.wait_for(lambda: not self.robot.axis_moving(axis), cycles=1000)
        assert abs(motor.position - goal) < SETTLING_COUNTS, (motor.position, goal)
        assert self.wait_for(lambda: motor.at_rest, cycles=50)
        with self.sim.lock:
            return motor.position

    def state(self) -> RobotState:
        assert self.robot is not None
        return self.robot.state

    def enable(self) -> None:
        """From the boot ESTOP latch to ENABLED, as an operator would."""
        assert self.robot is not None
        self.robot.latch.arm()              # what a valid ARM! from the pendant does
        self.robot.request_reset()
        assert self.wait_for(lambda: self.state() is RobotState.DISABLED), self.robot.reset_blockers
        self.robot.enable()
        assert self.wait_for(lambda: self.state() is RobotState.ENABLED), self.robot.snapshot()

    def close(self) -> None:
        if self.cycle is not None:
            self.cycle.stop()
        self.network.disconnect()
        self.sim.stop()

    def fault_codes(self) -> list[str]:
        assert self.robot is not None
        return [f["code"] for f in self.robot.snapshot()["faults"]]


@pytest.fixture
def rig() -> Iterator[Rig]:
    r = Rig(rig_config())
    try:
        r.bring_up()
        yield r
    finally:
        r.close()


@pytest.fixture
def make_rig() -> Iterator[Callable[..., Rig]]:
    made: list[Rig] = []

    def factory(config: Config | None = None, sim_setup=None) -> Rig:
        r = Rig(config or rig_config(), sim_setup)
        made.append(r)
        return r

    yield factory
    for r in made:
        r.close()


def monotonic_ms() -> float:
    return time.monotonic() * 1000.0
