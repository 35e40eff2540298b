"""A cycle clocked by SYNC from elsewhere (SocketCAN's broadcast manager, another master)."""

from __future__ import annotations

import can
import pytest

from daemon.cycle import BusSyncClock
from daemon.robot import RobotState
from tests.integration.conftest import Rig, rig_config


def test_external_sync_clocks_the_cycle(make_rig) -> None:
    cfg = rig_config(sync_source="external")
    rig: Rig = make_rig(cfg)
    # Stands in for the kernel's broadcast manager: a periodic SYNC from another sender.
    master = can.Bus(interface="virtual", channel=cfg.bus.channel)
    task = master.send_periodic(can.Message(arbitration_id=0x80, data=b"",
                                            is_extended_id=False), cfg.cycle_period_s)
    try:
        rig.bring_up()
        clock = rig.cycle.clock
        assert isinstance(clock, BusSyncClock)
        assert rig.robot.produces_sync is False
        rig.enable()
        rig.robot.jog("prox_0", 20000)
        assert rig.jog_done("prox_0", 20000) == pytest.approx(20000, abs=1)
        # Every cycle ran on a SYNC it saw, and the drives answered each.
        assert clock.syncs >= rig.cycle.cycles - 2
        task.stop()                                       # the SYNC master goes away
        assert rig.wait_for(lambda: "pdo_timeout" in rig.fault_codes(), cycles=200)
        assert rig.state() is RobotState.FAULT
    finally:
        task.stop()
        master.shutdown()


def test_kernel_sync_needs_socketcan() -> None:
    import tomllib

    from daemon.config import ConfigError, parse_config
    data = tomllib.loads(open("config/sim.toml").read())
    data["bus"]["sync_source"] = "kernel"             # sim.toml is on socketcand
    with pytest.raises(ConfigError, match="bus.sync_source"):
        parse_config(data, "config/sim.toml")
    data["bus"]["interface"] = "socketcan"
    assert parse_config(data, "config/sim.toml").sync_source == "kernel"
