"""The drive simulator: seven simulated drives on one CAN bus, a drive clock, fault injection.

Used in two ways: in-process on python-can's ``virtual`` bus for tests, and inside the
``desect-sim`` process as a client of the socketcand hub (a process of its own), where
separate processes share the bus.
"""

from __future__ import annotations

import random
import threading
import time
from typing import Any, Protocol

import can
import canopen
import structlog

from daemon.config import AxisConfig, Config, twin_params_path
from daemon.realtime import request_fifo_for, request_fifo_for_readers
from controllers.kinematics import KINEMATIC_AXES
from hal.bus import CorkingSocketcandBus, corked
from hal.sim.hub import LOOPBACK_HOST
from hal.sim.hubprocess import HubProcess
from hal.sim.twin import Twin, TwinParams
from hal.sim.drive import EMCY_OVERCURRENT, SimDrive
from hal.sim.motor import AxisMotor

log = structlog.get_logger(__name__)

# The simulated motors are faster than the daemon's configured limits, as real ones are:
# the limits are policy, not physics.
MOTOR_HEADROOM = 2.0


class LossyBus(can.BusABC):
    """Wraps a bus to drop frames in both directions (``frame_loss`` on a local bus)."""

    def __init__(self, inner: can.BusABC, seed: int = 0) -> None:
        self._inner = inner
        self._rng = random.Random(seed)
        self.drop_probability = 0.0
        self.dropped = 0
        super().__init__(channel=getattr(inner, "channel_info", "lossy"))

    def _drop(self) -> bool:
        if self.drop_probability > 0.0 and self._rng.random() < self.drop_probability:
            self.dropped += 1
            return True
        return False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if not self._drop():
            self._inner.send(msg, timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        msg = self._inner.recv(timeout)
        if msg is not None and self._drop():
            return None, False
        return msg, False

    def shutdown(self) -> None:
        super().shutdown()
        self._inner.shutdown()


class Transport(Protocol):
    """How the simulated drives reach the bus."""

    def connect(self, network: canopen.Network) -> None: ...

    def set_frame_loss(self, probability: float) -> None: ...

    def frames_dropped(self) -> int: ...


class BusTransport:
    """Any python-can bus (``virtual`` in tests): canopen's notifier thread reads it."""

    def __init__(self, bus_kwargs: dict[str, Any], seed: int = 0) -> None:
        self._kwargs = bus_kwargs
        self._seed = seed
        self._bus: LossyBus | None = None

    def connect(self, network: canopen.Network) -> None:
        self._bus = LossyBus(can.Bus(**self._kwargs), self._seed)
        network.bus = self._bus
        network.connect()

    def set_frame_loss(self, probability: float) -> None:
        assert self._bus is not None
        self._bus.drop_probability = probability

    def frames_dropped(self) -> int:
        return self._bus.dropped if self._bus else 0


class HubProcessTransport:
    """The drives as a socketcand client of the simulated bus's own process
    (hal/sim/hubprocess.py), like the daemon; frame loss is the hub's, for every receiver."""

    def __init__(self, hub: HubProcess, channel: str, seed: int = 0) -> None:
        self._hub = hub
        self._channel = channel
        self._seed = seed

    def connect(self, network: canopen.Network) -> None:
        network.bus = CorkingSocketcandBus(host=LOOPBACK_HOST, port=self._hub.port,
                                           channel=self._channel, tcp_tune=True)
        network.connect()

    def set_frame_loss(self, probability: float) -> None:
        self._hub.set_drop_probability(self._channel, probability, seed=self._seed)

    def frames_dropped(self) -> int:
        return int(self._hub.stats(self._channel)["frames_dropped"])


class _AnswersInOneWrite(canopen.Network):
    """What the drives send while they handle one frame leaves in one write where the bus
    can (hal.bus.corked): the seven TPDOs that answer a SYNC wake the hub and the daemon
    once, not seven times."""

    def notify(self, can_id: int, data: bytearray, timestamp: float) -> None:
        with corked(self.bus):
            super().notify(can_id, data, timestamp)


class Simulator:
    """Simulated drives for every configured axis; ``start`` connects, ``stop`` disconnects."""

    FAULT_KINDS = ("drive_fault", "node_silent", "frame_loss")

    def __init__(self, config: Config, transport: Transport, tick_hz: float = 1000.0) -> None:
        self.config = config
        self._transport = transport
        self._tick_period = 1.0 / tick_hz
        self.lock = threading.RLock()
        self.network = _AnswersInOneWrite()
        self.network.NOTIFIER_SHUTDOWN_TIMEOUT = 0.2
        self.network.NOTIFIER_CYCLE = 0.1      # stop() then takes 0.1 s, not 1 s
        self.drives: dict[int, SimDrive] = {}
        self._stop = threading.Event()
        self._clock_thread: threading.Thread | None = None
        self.faults: list[dict[str, Any]] = []
        self.twin = Twin(TwinParams.from_toml(twin_params_path(config)),
                         seed=config.sim.seed)
        names = {a.name: a.node_id for a in config.axes}
        self._twin_nodes = [names[n] for n in KINEMATIC_AXES] \
            if all(n in names for n in KINEMATIC_AXES) else None
        self.true_tip: tuple[list[float], list[float]] | None = None
        self.tracked_tip: tuple[Any, Any] | None = None
        self.realtime = False           # the bus reader and the clock both under FIFO

    def start(self) -> None:
        self._transport.connect(self.network)
        for axis in self.config.axes:
            self.drives[axis.node_id] = SimDrive(self.network, axis.node_id,
                                                 self._motor_for(axis), self.lock)
        self._stop.clear()
        self._clock_thread = threading.Thread(target=self._run_clock, name="sim-drive-clock",
                                              daemon=True)
        self._clock_thread.start()
        self.realtime = self._request_realtime(self._clock_thread)
        log.info("sim.started", drives=sorted(self.drives), realtime=self.realtime)

    def _request_realtime(self, clock: threading.Thread) -> bool:
        """Hardware drives answer a SYNC whatever the host runs; these answer from a Python
        thread, which a busy machine would leave waiting for a core (and their clock, which
        holds the drives' lock, likewise), so a benchmark would measure the simulator. Under
        FIFO (``sim.drives_realtime_priority``) they take a core when a frame comes."""
        priority = self.config.sim.drives_realtime_priority
        if priority <= 0:
            return False
        readers = request_fifo_for_readers(self.network.notifier, priority, "sim-drives")
        return readers and priority > 1 and request_fifo_for(clock, priority - 1,
                                                              "sim-drive-clock")

    def stop(self) -> None:
        self._stop.set()
        if self._clock_thread is not None:
            self._clock_thread.join(timeout=2.0)
        for drive in self.drives.values():
            drive.node.nmt.stop_heartbeat()
        self.network.disconnect()
        log.info("sim.stopped")

    @staticmethod
    def _motor_for(axis: AxisConfig) -> AxisMotor:
        return AxisMotor(max_velocity=axis.max_velocity * axis.counts_per_unit * MOTOR_HEADROOM,
                         max_acceleration=axis.max_acceleration * axis.counts_per_unit
                         * MOTOR_HEADROOM)

    def _run_clock(self) -> None:
        """The drives' own control loop: it runs whether or not the master sends SYNC.
        The twin (the mechanics on the sliders) is stepped at ``sim.twin_rate_hz``."""
        last = last_twin = time.monotonic()
        next_t = last + self._tick_period
        twin_period = 1.0 / self.config.sim.twin_rate_hz
        while not self._stop.is_set():
            time.sleep(max(0.0, next_t - time.monotonic()))
            now = time.monotonic()
            dt, last = now - last, now
            next_t = max(next_t + self._tick_period, now)
            with self.lock:
                for drive in self.drives.values():
                    drive.tick(dt)
                twin_due = self._twin_nodes is not None and now - last_twin >= twin_period
                if twin_due:
                    counts = [self.drives[n].motor.position for n in self._twin_nodes]
            if twin_due:                               # outside the lock: a SYNC that comes
                p, q = self.twin.step(counts, now - last_twin)   # meanwhile is answered now
                last_twin = now
                self.tracked_tip = (p, q)              # what a registered tracker sees
                tp, tq = self.twin.last_true
                self.true_tip = (tp.tolist(), tq.tolist())

    # ----------------------------------------------------------------------- faults
    def inject_request(self, params: Any) -> dict[str, Any]:
        """``sim.fault`` params as they came over an API: ``{"kind": ..., ...}``."""
        if not isinstance(params, dict) or not isinstance(params.get("kind"), str):
            raise ValueError("params must be an object with a string 'kind'")
        rest = {k: v for k, v in params.items() if k != "kind"}
        return self.inject(params["kind"], rest)

    def inject(self, kind: str, params: dict[str, Any]) -> dict[str, Any]:
        """Inject one fault; raises ValueError with a clear message on bad input."""
        if kind == "drive_fault":
            drive = self._drive(params)
            code = params.get("code", EMCY_OVERCURRENT)
            if not isinstance(code, int) or not 0x1000 <= code <= 0xFFFF:
                raise ValueError("code must be an EMCY error code 0x1000..0xFFFF")
            drive.inject_fault(code)
        elif kind == "node_silent":
            self._drive(params).set_silent(True)
        elif kind == "frame_loss":
            p = params.get("probability")
            if isinstance(p, bool) or not isinstance(p, (int, float)) or not 0.0 <= p <= 1.0:
                raise ValueError("probability must be a number in [0, 1]")
            self._transport.set_frame_loss(float(p))
        else:
            raise ValueError(f"unknown fault kind {kind!r} (known: {', '.join(self.FAULT_KINDS)})")
        record = {"kind": kind, **params}
        self.faults.append(record)
        log.warning("sim.fault_injected", **record)
        return record

    def _drive(self, params: dict[str, Any]) -> SimDrive:
        node = params.get("node")
        if isinstance(node, bool) or not isinstance(node, int) or node not in self.drives:
            raise ValueError(f"node must be one of {sorted(self.drives)}, got {node!r}")
        return self.drives[node]

    def clear(self) -> None:
        """Remove injected faults that are conditions (silence, loss); latched drive faults stay
        until the master resets them, as on a real drive."""
        for drive in self.drives.values():
            if drive.silent:
                drive.set_silent(False)
        self._transport.set_frame_loss(0.0)
        self.faults.clear()
        log.info("sim.faults_cleared")

    def true_tip_pose(self) -> dict[str, Any] | None:
        """The twin's tip as the drive clock last computed it (one tuple, set whole)."""
        tip = self.true_tip
        return None if tip is None else {"position": tip[0], "quaternion": tip[1]}

    def info(self) -> dict[str, Any]:
        dropped = self._transport.frames_dropped()     # may ask another process: unlocked
        with self.lock:
            return {
                "faults": list(self.faults),
                "frames_dropped": dropped,
                "true_tip_pose": self.true_tip_pose(),
                "twin_params_hash": self.twin.params_hash(),
                "drives_realtime": self.realtime,
                "drives": {nid: {"position": d.motor.position, "velocity": d.motor.velocity,
                                 "state": d.state.value, "nmt": d.nmt_state,
                                 "controlword": d.controlword,
                                 "error_code": d.error_code} for nid, d in self.drives.items()},
            }
