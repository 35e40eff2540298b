"""AuroraDriver against the Aurora simulator over a real pseudo-terminal.

In-process: AuroraSim serves the pty from a thread, the driver opens the symlink. One test runs
the simulator as its own process (``python -m hal.sim.aurora``), driven by signals. Every wait
is on the driver's sample queue (or the subprocess's output), bounded by a timeout.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import queue
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from hal.aurora import AuroraDriver, TrackerSample
from hal.ndi import FRAME_STEP
from hal.sim.aurora import AuroraSim
from hal.sim.tracker_model import rotation_error_deg

pytestmark = pytest.mark.timeout(30)

Samples = queue.Queue[TrackerSample | None]


def next_sample(q: Samples, timeout: float = 5.0) -> TrackerSample:
    sample = q.get(timeout=timeout)
    assert sample is not None, "driver closed"
    return sample


def until(q: Samples, predicate: Callable[[TrackerSample], bool],
          timeout: float = 10.0) -> list[TrackerSample]:
    """Samples up to and including the first that satisfies ``predicate``."""
    deadline = time.monotonic() + timeout
    seen = []
    while True:
        left = deadline - time.monotonic()
        assert left > 0, f"timed out; last samples: {seen[-3:]}"
        seen.append(next_sample(q, left))
        if predicate(seen[-1]):
            return seen


def valid(s: TrackerSample) -> bool:
    return s.valid


def assert_true_pose(sim: AuroraSim, s: TrackerSample) -> None:
    """A valid sample is the sensor's true pose within the measurement model's error."""
    assert s.valid and s.frame_number is not None
    (h,) = s.handles
    true = sim.true_pose(s.frame_number)
    assert true is not None
    assert math.dist(h.position_mm, true[0]) < sim.model.error_bound_mm
    assert rotation_error_deg(h.quaternion, true[1]) < sim.model.error_bound_deg


@pytest.fixture
def sim(tmp_path: Path) -> Iterator[AuroraSim]:
    s = AuroraSim(tmp_path / "aurora", seed=11)
    s.start()
    yield s
    s.stop()


@pytest.fixture
def driver(sim: AuroraSim) -> Iterator[AuroraDriver]:
    d = AuroraDriver(str(sim.link), retry_interval_s=0.05, reply_timeout_s=0.3)
    yield d
    d.close()


def test_connects_and_streams_40_hz_true_poses(sim: AuroraSim, driver: AuroraDriver) -> None:
    q = driver.subscribe()
    driver.start()
    first = until(q, valid)[-1]
    assert driver.connected and driver.poll_command == "BX"
    assert driver.device_info["apirev"] == "D.002.007"
    assert driver.device_info["handles"] == [0x0A]
    assert sim.device.mode == "tracking" and sim.device.comm == "00000"   # no COMM on a pty
    samples = [first] + [next_sample(q) for _ in range(79)]
    frames = [s.frame_number for s in samples]
    assert all(s.valid and s.reason is None for s in samples)
    assert all(b > a and (b - a) % FRAME_STEP == 0 for a, b in zip(frames, frames[1:]))
    elapsed = samples[-1].time_monotonic - samples[0].time_monotonic
    device_frames = (frames[-1] - frames[0]) / FRAME_STEP
    assert device_frames / elapsed == pytest.approx(40, rel=0.15)    # the device's rate
    assert len(samples) / device_frames > 0.75                       # few frames missed
    for s in samples:
        assert_true_pose(sim, s)
    driver.close()
    assert sim.device.mode == "setup"                                 # TSTOP on close
    while q.get(timeout=1) is not None:      # samples still queued, then the end of the stream
        pass


def test_async_stream_does_not_block_the_loop(sim: AuroraSim, driver: AuroraDriver) -> None:
    async def main() -> tuple[list[TrackerSample], int]:
        loop = asyncio.get_running_loop()
        ticks = 0
        handle: asyncio.Handle | None = None

        def tick() -> None:                  # counts the loop's turns while the stream runs
            nonlocal ticks, handle
            ticks += 1
            handle = loop.call_soon(tick)

        tick()
        got = []
        async for s in driver.poses():
            if s.valid:
                got.append(s)
            if len(got) == 10:
                break
        assert handle is not None
        handle.cancel()
        return got, ticks

    driver.start()
    got, ticks = asyncio.run(main())
    assert [s.frame_number for s in got] == sorted({s.frame_number for s in got})
    assert ticks > 100


def test_unplug_gives_invalid_samples_then_reconnects(sim: AuroraSim,
                                                      driver: AuroraDriver) -> None:
    q = driver.subscribe()
    driver.start()
    until(q, valid)
    sim.unplug()
    assert not sim.link.exists()
    gone = until(q, lambda s: not s.valid)[-1]
    assert gone.reason == "disconnected" and gone.handles == [] and gone.frame_number is None
    # while unplugged the driver keeps retrying and every sample says so
    for _ in range(3):
        s = next_sample(q)
        assert not s.valid and s.reason == "disconnected"
    assert not driver.connected
    sim.replug()
    seen = until(q, valid)
    assert all(s.reason == "disconnected" for s in seen[:-1])
    back = [seen[-1]] + [next_sample(q) for _ in range(10)]
    assert all(s.valid for s in back)
    frames = [s.frame_number for s in back]
    assert frames == sorted(set(frames))
    for s in back:
        assert_true_pose(sim, s)
    assert driver.counts["connections"] == 2


def test_garbage_is_detected_and_never_yields_a_wrong_pose(sim: AuroraSim,
                                                           driver: AuroraDriver) -> None:
    q = driver.subscribe()
    driver.start()
    until(q, valid)
    sim.inject_garbage(400)
    reasons: set[str | None] = set()
    valid_after_garbage = 0
    deadline = time.monotonic() + 15
    while valid_after_garbage < 20:
        assert time.monotonic() < deadline, reasons
        s = next_sample(q)
        if s.valid:
            assert_true_pose(sim, s)      # checked now, before a reconnect reuses the number
            if sim.garbage_left == 0:
                valid_after_garbage += 1
        else:
            reasons.add(s.reason)
            assert s.handles == []
    assert "corrupt" in reasons
    assert reasons <= {"corrupt", "disconnected"}
    assert driver.counts["corrupt"] >= 1


def test_frozen_device_gives_stale_samples(tmp_path: Path) -> None:
    with AuroraSim(tmp_path / "aurora", clock=lambda: 5.0) as sim, \
            AuroraDriver(str(sim.link), retry_interval_s=0.05) as driver:
        q = driver.subscribe()
        first = until(q, valid)[-1]
        for _ in range(3):
            s = next_sample(q)
            assert s.reason == "stale" and s.frame_number == first.frame_number
            assert s.handles == []
        assert s.time_monotonic - first.time_monotonic >= 3 * driver.stale_after_s


def test_device_frames_the_driver_never_read_are_counted_missed(tmp_path: Path) -> None:
    now = [5.0]                                  # the device's clock, moved by the test only
    with AuroraSim(tmp_path / "aurora", clock=lambda: now[0]) as sim, \
            AuroraDriver(str(sim.link), retry_interval_s=0.05, stale_after_s=60.0) as driver:
        q = driver.subscribe()
        first = until(q, valid)[-1]
        now[0] += 5.5 / sim.device.rate_hz       # five frames pass; BX shows only the last
        later = until(q, lambda s: s.valid and s.frame_number != first.frame_number)[-1]
        assert later.frame_number == first.frame_number + 5 * FRAME_STEP
        assert driver.counts["missed_frames"] == 4


def test_break_lost_on_a_pty_falls_back_to_reset_command(tmp_path: Path) -> None:
    with AuroraSim(tmp_path / "aurora") as sim, \
            AuroraDriver(str(sim.link), reset="break", reset_timeout_s=0.2,
                         change_baud=True) as driver:
        q = driver.subscribe()
        until(q, valid)
        assert sim.device.comm == "50000"          # COMM 115200 8N1
    assert sim.device.comm == "00000"              # restored on close
    assert sim.device.mode == "setup"


def test_tx_fallback_when_the_device_rejects_bx(tmp_path: Path) -> None:
    with AuroraSim(tmp_path / "aurora", bx_supported=False) as sim, \
            AuroraDriver(str(sim.link), retry_interval_s=0.05) as driver:
        q = driver.subscribe()
        got = [s for s in until(q, valid)[-1:]] + [next_sample(q) for _ in range(5)]
        assert driver.poll_command == "TX"
        for s in got:
            assert_true_pose(sim, s)


def test_out_of_volume_sensor_gives_invalid_samples(tmp_path: Path) -> None:
    pose = {"p": ((0.0, 0.0, -300.0), (1.0, 0.0, 0.0, 0.0))}
    with AuroraSim(tmp_path / "aurora", pose_source=lambda: pose["p"]) as sim, \
            AuroraDriver(str(sim.link), retry_interval_s=0.05) as driver:
        q = driver.subscribe()
        until(q, valid)
        pose["p"] = ((0.0, 0.0, -900.0), (1.0, 0.0, 0.0, 0.0))
        out = until(q, lambda s: not s.valid)[-1]
        assert out.reason == "out_of_volume" and out.handles[0].out_of_volume
        pose["p"] = None
        assert until(q, lambda s: s.reason == "missing")[-1].handles[0].status == "missing"
        pose["p"] = ((0.0, 0.0, -300.0), (1.0, 0.0, 0.0, 0.0))
        until(q, valid)


def _ready_line(proc: subprocess.Popen[str]) -> dict:
    assert proc.stdout is not None
    for line in proc.stdout:
        event = json.loads(line)
        if event.get("event") == "aurora_sim.ready":
            return event
    raise AssertionError(f"simulator exited with {proc.wait()} before it was ready")


def test_standalone_simulator_process(tmp_path: Path) -> None:
    link = tmp_path / "aurora"
    link.symlink_to(tmp_path / "gone")          # a stale link from an earlier run
    proc = subprocess.Popen([sys.executable, "-m", "hal.sim.aurora", "--link", str(link),
                             "--rate", "40"], stdout=subprocess.PIPE, text=True,
                            cwd=Path(__file__).resolve().parents[2])
    try:
        ready = _ready_line(proc)
        assert os.readlink(link) == ready["slave"] and ready["link"] == str(link)
        with AuroraDriver(str(link), retry_interval_s=0.05) as driver:
            q = driver.subscribe()
            until(q, valid)
            frames = [next_sample(q).frame_number for _ in range(5)]
            assert frames == sorted(set(frames))
            proc.send_signal(signal.SIGUSR2)                      # tracker_garbage
            until(q, lambda s: s.reason == "corrupt")
            until(q, valid)
            proc.send_signal(signal.SIGUSR1)                      # tracker_unplug
            until(q, lambda s: s.reason == "disconnected")
            proc.send_signal(signal.SIGUSR1)                      # and back
            until(q, valid)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
        assert not os.path.lexists(link)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
