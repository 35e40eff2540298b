"""Bring-up of seven simulated drives: the daemon configures everything, trusts nothing."""

from __future__ import annotations

import dataclasses
import time

import pytest

from hal.axes import BringUpError
from tests.integration.conftest import Rig, rig_config


def test_bring_up_configures_every_drive_and_reads_it_back(make_rig) -> None:
    rig: Rig = make_rig()
    # The simulated drives boot like unconfigured Elmos: no consumer heartbeat, 0x6007 = 0.
    for drive in rig.sim.drives.values():
        assert drive._raw(0x6007, 0) == 0 and drive._raw(0x1016, 1) == 0
    t0 = time.monotonic()
    reports = rig.bring_up()
    elapsed = time.monotonic() - t0
    assert sorted(r.node_id for r in reports) == [1, 2, 3, 4, 5, 6, 7]
    bus = rig.config.bus
    for rep in reports:
        assert rep.identity["vendor_id"] == 0x9A
        assert rep.mode == 8                                  # CSP, confirmed by 0x6061
        rb = rep.read_back
        assert rb["consumer_heartbeat"] == (bus.master_node_id << 16) | bus.consumer_heartbeat_ms
        assert rb["abort_connection_option"] == rig.config.drives.abort_connection_option
        assert rb["comm_error_behaviour"] == rig.config.drives.comm_error_behaviour
        assert rb["interpolation_period"] == 4 and rb["interpolation_exponent"] == -3
        axis = rig.config.axes[rep.node_id - 1]
        assert (rb["soft_limit_min"], rb["soft_limit_max"]) == (axis.min_counts, axis.max_counts)
    for drive in rig.sim.drives.values():            # and the drives really hold it
        assert drive._raw(0x6007, 0) == rig.config.drives.abort_connection_option
        assert drive._raw(0x1A00, 1) == 0x60410010 and drive._raw(0x1A00, 2) == 0x60640020
        assert drive._raw(0x1801, 1) & 0x8000_0000          # unused PDOs switched off
        assert drive.nmt_state == 5
    assert elapsed < 5.0, elapsed                    # sanity bound; the target lives in tools/bench


def test_wrong_vendor_is_refused_naming_the_node(make_rig) -> None:
    cfg = rig_config()
    cfg = dataclasses.replace(cfg, drives=dataclasses.replace(cfg.drives, vendor_id=0x1234))
    rig: Rig = make_rig(cfg)
    with pytest.raises(BringUpError, match=r"node \d .*vendor 0x9A is not the configured 0x1234"):
        rig.bring_up()


def test_missing_node_is_named(make_rig) -> None:
    rig: Rig = make_rig(sim_setup=lambda sim: sim.drives[4].set_silent(True))
    with pytest.raises(BringUpError, match=r"node 4 \(dist_135\) sent no boot-up"):
        rig.bring_up()


def test_drive_without_csp_falls_back_to_profile_position(make_rig) -> None:
    def no_csp(sim) -> None:
        for drive in sim.drives.values():
            drive.node.data_store[0x6502] = {0: (0x65).to_bytes(4, "little")}   # PP PV HM IP
    rig: Rig = make_rig(sim_setup=no_csp)
    reports = rig.bring_up()
    assert {r.mode for r in reports} == {1}
    rig.enable()
    goal = 22528
    rig.robot.jog("prox_90", goal)
    assert rig.wait_for(lambda: not rig.robot.axis_moving("prox_90"), cycles=1000)
    assert rig.sim.drives[2].motor.position == pytest.approx(goal, abs=1)
