"""The daemon's link to desect-sim: one control connection kept open for every request, the
twin's truth without sim.info's weight, and a request cut off mid-way (a caller's timeout)
never leaves its late reply to be read as the next request's."""

from __future__ import annotations

import asyncio

import numpy as np

from daemon.simlink import SimProcess
from tests.e2e.conftest import ROOT


async def _exercise() -> None:
    link = await SimProcess.start(str(ROOT / "config" / "sim.toml"), 30.0)
    try:
        for _ in range(5000):                       # until the drive clock's first twin step
            truth = (await link.truth())["true_tip_pose"]
            if truth is not None:
                break
        stream = link._stream
        info = await link.info()
        for _ in range(20):
            await link.truth()
        assert link._stream is stream and stream is not None          # one connection
        assert set(truth) == {"position", "quaternion"}
        np.testing.assert_allclose(truth["position"], info["true_tip_pose"]["position"],
                                   atol=1e-6)                     # the twin at rest: one pose
        assert "drives" in info and "drives" not in await link.truth()

        reader = stream[0]
        awaiting_reply = asyncio.Event()
        read_reply = reader.readline

        async def readline() -> bytes:
            awaiting_reply.set()
            return await read_reply()
        reader.readline = readline                  # type: ignore[method-assign]
        cut = asyncio.create_task(link.info())
        await awaiting_reply.wait()                 # the request is sent, its reply not read
        cut.cancel()
        try:
            await cut
        except asyncio.CancelledError:
            pass
        assert link._stream is None                 # dropped with whatever was in flight
        again = await link.truth()
        assert set(again) == {"true_tip_pose"}      # this request's reply, not sim.info's
        assert link._stream is not None
    finally:
        await link.close()


def test_one_connection_serves_every_request_and_a_cut_off_one_is_not_misread() -> None:
    asyncio.run(_exercise())
