"""The CANopen network on the configured bus and the drives on it, ready for the cycle.

Shared by the daemon and by benchmarks that run the cycle without the rest of the daemon
(``tools/bench isolation``), so both bring up exactly the same bus and drives.
"""

from __future__ import annotations

import canopen

from daemon.config import Config
from daemon.realtime import request_fifo_for_readers
from hal.axes import DriveAxis
from hal.bus import open_bus


def connect_bus(network: canopen.Network, config: Config, sim_port: int | None) -> bool:
    """Open the bus and connect ``network``; True when python-can's reader thread runs under
    FIFO (``bus.reader_realtime_priority``): it hands the cycle its TPDOs, and must not be
    left behind a CPU-bound thread when the answer to a SYNC comes."""
    network.bus = open_bus(config.bus, sim_port)
    network.connect()
    return request_fifo_for_readers(network.notifier, config.bus.reader_realtime_priority,
                                    "bus-reader")


def make_drives(config: Config, network: canopen.Network) -> list[DriveAxis]:
    """One CiA 402 drive per configured axis, not yet brought up (``hal.axes.bring_up``)."""
    return [DriveAxis(network, a, config.drives, config.bus, config.cycle_period_s)
            for a in config.axes]
