"""Fixtures shared by the unit tests."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from hal.sim.hub import CanHub


@pytest.fixture
def hub() -> Iterator[CanHub]:
    """A loopback CAN hub on its own thread, stopped after the test."""
    hub = CanHub()
    hub.start_in_thread()
    yield hub
    hub.stop_in_thread()
