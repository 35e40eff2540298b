"""The robot state machine and the body of the control cycle.

One :class:`Robot` owns the drive axes. Commands (enable, disable, estop, reset, jog) come
from other threads and only change requested state under a lock; the cycle thread does
all bus I/O: SYNC → wait for the TPDOs → checks → controlwords and targets out.

States (CONTRACT.md): ESTOP (latched at boot), DISABLED, ENABLING, ENABLED, FAULT (latched).
Leaving ESTOP/FAULT needs ``reset`` once the causes are gone, and reset never enables:
motion always needs a further explicit ``enable``.
"""

from __future__ import annotations

import dataclasses
import enum
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Callable

import can
import canopen
import structlog

from controllers.kinematics import RobotGeometry
from controllers.profile import step_towards
from daemon.config import AxisConfig, Config
from daemon.cycle import Tick
from hal.axes import DriveAxis
from hal.bus import corked
from hal.cia402 import (SW_TARGET_REACHED, Cw, Goal, PpSetpoint, State, decode,
                        describe_statusword, likely_cause)
from safety.estop import GUARD_STOP_REASON, EstopLatch, StopPath
from safety.limits import FAULT_AFTER as LIMIT_FAULT_AFTER
from safety.limits import AxisLimiter
from safety.liveness import Liveness
from safety.stopguard import SEND_LOCK_WAIT_S, GuardShared
from safety.workspace import KINEMATIC_AXES, BendingLimit

log = structlog.get_logger(__name__)

MODE_PP = 1
STANDSTILL_CYCLES = 5          # position unchanged this many cycles = standstill
RECOVERY_EVERY = 25            # cycles between recovery attempts while a reset is pending
BUS_LOST_S = 1.0               # sends failing this long = the bus is gone
NMT_OPERATIONAL, NMT_START = 5, 0x01


class RobotState(str, enum.Enum):
    ESTOP = "ESTOP"
    DISABLED = "DISABLED"
    ENABLING = "ENABLING"
    ENABLED = "ENABLED"
    FAULT = "FAULT"


class CommandError(Exception):
    """A command refused in the present state; nothing was changed."""


@dataclass
class Fault:
    code: str
    message: str
    time: float = field(default_factory=time.time)

    def as_dict(self) -> dict[str, Any]:
        return {"code": self.code, "message": self.message, "time": self.time}


class Trapezoid:
    """Time-optimal move from the present command to a goal within velocity/acceleration limits.

    Sampled once per cycle; the velocity it carries makes a new goal mid-move blend smoothly.
    """

    def __init__(self, position: float, vmax: float, amax: float) -> None:
        self.position = position
        self.velocity = 0.0
        self.goal = position
        self.vmax, self.amax = vmax, amax

    def step(self, dt: float) -> float:
        self.position, self.velocity = step_towards(self.position, self.velocity, self.goal,
                                                    self.vmax, self.amax, dt)
        return self.position

    def track(self, reference: float, reference_velocity: float, dt: float) -> float:
        """Follow a moving reference: the time-optimal step solved in the frame moving with
        the reference, so a kink in the reference never asks more than ``amax`` (its velocity
        jump is absorbed like an error) and a smooth one is followed without lag. A reference
        at rest is arrived at and held exactly, as by :meth:`step` (without the snap the
        discrete bang-bang dithers around it for ever)."""
        rel_p, rel_v = step_towards(self.position - (reference - reference_velocity * dt),
                                    self.velocity - reference_velocity, 0.0,
                                    2.0 * self.vmax, self.amax, dt,
                                    snap=reference_velocity == 0.0)
        velocity = max(-self.vmax, min(self.vmax, reference_velocity + rel_v))
        if velocity == reference_velocity + rel_v:
            self.position = reference + rel_p
        else:                                   # at the speed limit: move at it
            self.position += velocity * dt
        self.velocity = velocity
        self.goal = reference
        return self.position

    def hold(self, position: float) -> None:
        self.position = self.goal = position
        self.velocity = 0.0

    @property
    def moving(self) -> bool:
        return self.position != self.goal or self.velocity != 0.0


class SetpointStream:
    """Kinematic-axis goals from the controller runner, linearly interpolated per cycle.

    The runner pushes the counts a controller wants reached one controller period later;
    the cycle reads the interpolated value as each axis's trajectory goal, so the
    velocity/acceleration-limited profile (and every limit after it) still shapes the
    motion. ``deadline_s``: a stream not fed for that long is a missed inference deadline.
    """

    def __init__(self, start: list[float], deadline_s: float) -> None:
        now = time.monotonic()
        self._from = list(start)
        self._to = list(start)
        self._t0, self._duration = now, 1.0
        self.last_push = now
        self.deadline_s = deadline_s
        self.pushes = 0

    def value(self, i: int, now: float) -> float:
        s = min(1.0, max(0.0, (now - self._t0) / self._duration))
        return self._from[i] + s * (self._to[i] - self._from[i])

    def velocity(self, i: int, now: float) -> float:
        if not 0.0 <= now - self._t0 < self._duration:
            return 0.0
        return (self._to[i] - self._from[i]) / self._duration

    def push(self, counts: list[float], duration_s: float) -> None:
        now = time.monotonic()
        self._from = [self.value(i, now) for i in range(len(self._to))]
        self._to = list(counts)
        self._t0, self._duration = now, max(duration_s, 1e-3)
        self.last_push = now
        self.pushes += 1

    @property
    def final(self) -> list[float]:
        return list(self._to)


class AxisRuntime:
    """Per-axis cycle state kept by the robot (the drive's view lives in DriveAxis)."""

    def __init__(self, drive: DriveAxis, cfg: AxisConfig) -> None:
        self.drive = drive
        self.cfg = cfg
        c = cfg.counts_per_unit
        self.profile = Trapezoid(float(drive.position), cfg.max_velocity * c,
                                 cfg.max_acceleration * c)
        self.pp = PpSetpoint()
        self.limiter = AxisLimiter.for_axis(cfg, drive.cycle_period_s)
        self.seen_tpdos = drive.tpdo_count
        self.stale_cycles = 0
        self.still_cycles = 0
        self.last_position = drive.position
        self.target = drive.position
        self.last_cw = 0
        self.lag_cycles = 0
        self.following = False          # this cycle's target comes from the trajectory (CSP)
        self.stream_ref: tuple[float, float] | None = None   # (position, velocity) to track


class Robot:
    """State machine + cycle body for all axes."""

    def __init__(self, config: Config, network: canopen.Network, drives: list[DriveAxis],
                 on_change: Callable[[], None] | None = None,
                 on_healthy_cycle: Callable[[], None] | None = None,
                 produces_sync: bool = True,
                 on_bus_lost: Callable[[str], None] | None = None,
                 on_latch: Callable[[str], None] | None = None,
                 recorder: Callable[..., None] | None = None) -> None:
        self.config = config
        self._on_bus_lost = on_bus_lost or (lambda reason: None)
        self._on_latch = on_latch or (lambda reason: None)     # FAULT/ESTOP entered
        self._record = recorder                                  # the black box
        self._bus_error_since: float | None = None
        estop_cfg = config.safety.estop
        self.latch = EstopLatch(keyed=bool(estop_cfg.key_file))
        self._stop_cw = Cw.QUICK_STOP if estop_cfg.reaction == "quick_stop" else Cw.DISABLE_VOLTAGE
        self.send_lock = threading.Lock()       # one writer of the RPDOs at a time
        self.stop_path = StopPath(self.latch, self._send_stop_all, self.send_lock)
        self.stop_overtaken_cycles = 0            # cycles whose frames a stop overtook
        self.tpdo_late_cycles = 0               # cycles that went on before every TPDO came
        self._guard: GuardShared | None = None
        self.produces_sync = produces_sync      # False: the SYNC comes from the kernel/bus
        self.network = network
        self.axes = [AxisRuntime(d, d.cfg) for d in drives]
        self._by_name = {a.cfg.name: a for a in self.axes}
        self._lock = threading.Lock()
        self.state = RobotState.ESTOP
        self.faults: list[Fault] = [Fault("estop", "e-stop latched at boot: reset to continue")]
        self._latched_trips = 0                 # latch trips already turned into ESTOP
        self._reset_requested = False
        self._reset_cycles = 0
        self._enable_deadline = 0.0
        self._rx_event = threading.Event()
        self._on_change = on_change or (lambda: None)
        self._on_healthy_cycle = on_healthy_cycle or (lambda: None)
        self._heartbeat_period_s = config.bus.master_heartbeat_ms / 1000.0
        self._next_heartbeat = 0.0
        self._master_hb_id = 0x700 + config.bus.master_node_id
        self._last_rx_time = time.monotonic()
        self.reset_blockers: list[str] = []
        self.fault_info_wanted: set[int] = set()          # nodes whose fault objects to read
        self.fault_info: dict[int, dict[str, Any]] = {}   # node → what 0x1001/0x603F said
        for axis in self.axes:
            axis.drive.on_tpdo = self._tpdo_arrived
        self._awaited: dict[int, int] = {}      # node -> TPDO count that is fresh
        by_name = {a.cfg.name: a for a in self.axes}
        self._kinematic = [by_name[n] for n in KINEMATIC_AXES if n in by_name]
        self._bending = BendingLimit(
            RobotGeometry.from_dict(dataclasses.asdict(config.kinematics)),
            [a.cfg.counts_per_unit for a in self._kinematic],
            config.safety.max_bend_deg) if len(self._kinematic) == len(KINEMATIC_AXES) else None
        self._bending_streak = 0
        self.bending_overshoot_cycles = 0   # the profile's overshoot past the limit, clipped
        self._bending_sent: list[float] | None = None    # last cycle's kinematic targets
        self._stream: SetpointStream | None = None
        self.liveness = Liveness()
        self.liveness.register("controller", 1.0, "FAULT: the controller missed its inference "
                               "deadline while driving the robot (the stream's own deadline)",
                               self._stream_last_push)
        self._node_sources: dict[str, DriveAxis] = {}
        timeout_s = config.bus.node_heartbeat_timeout_ms / 1000.0
        for axis in self.axes:
            name = f"can.node{axis.drive.node_id}"
            self._node_sources[name] = axis.drive
            self.liveness.register(name, timeout_s, "FAULT: node silent; the drive itself "
                                   "stops on the daemon's heartbeat (0x1016/0x6007)",
                                   lambda d=axis.drive: d.last_heartbeat)

    # ----------------------------------------------------------------------- commands
    def enable(self) -> None:
        with self._lock:
            if self.state in (RobotState.ESTOP, RobotState.FAULT):
                raise CommandError(f"cannot enable in {self.state.value}: reset first "
                                   f"({self.cause_text()})")
            if self.state in (RobotState.ENABLED, RobotState.ENABLING):
                return
            self._set_state(RobotState.ENABLING)
            self._enable_deadline = time.monotonic() + self.config.drives.enable_timeout_s

    def disable(self) -> None:
        with self._lock:
            if self.state in (RobotState.ENABLED, RobotState.ENABLING):
                self._set_state(RobotState.DISABLED)

    def estop(self, reason: str) -> None:
        """Same as a pendant STOP: latch, quick-stop every axis now, from this thread."""
        self.stop_path.stop(reason)

    def _send_stop_all(self) -> None:
        """The stop path's own bus writes (caller holds ``send_lock``), then a SYNC so the
        synchronous RPDOs are applied now, not at the next cycle; on a TCP bus (the
        simulator) in one write, a hand-back of the GIL instead of eight."""
        with corked(self.network.bus):
            for axis in self.axes:
                axis.drive.send(self._stop_cw, axis.drive.position)
            self.network.sync.transmit()

    def _obey_latch(self) -> None:
        """Cycle: a trip of the latch (any thread) becomes the ESTOP state here."""
        if self.latch.trips != self._latched_trips and self.latch.tripped:
            self._latched_trips = self.latch.trips
            self.faults.append(Fault("estop", self.latch.reason))
            log.warning("robot.estop", reason=self.latch.reason)
            self._reset_requested = False
            self._set_state(RobotState.ESTOP)

    def fault(self, code: str, message: str) -> None:
        with self._lock:
            self._fault_locked(code, message)

    def _fault_locked(self, code: str, message: str) -> bool:
        """Record a fault (once) and latch FAULT; True when it is new."""
        if any(f.code == code and f.message == message for f in self.faults):
            return False
        self.faults.append(Fault(code, message))
        log.error("robot.fault", code=code, message=message)
        if self.state is not RobotState.ESTOP:
            self._set_state(RobotState.FAULT)
        else:
            self._on_change()
        return True

    def request_reset(self) -> None:
        """Ask the cycle to clear the latch once its causes are gone (see reset_blockers)."""
        with self._lock:
            if self.state not in (RobotState.ESTOP, RobotState.FAULT):
                return
            if self.latch.tripped and not self.latch.may_release():
                raise CommandError("the e-stop is latched: release the pendant (ARM!) first")
            self._reset_requested = True
            self._reset_cycles = 0

    def take_fault_info_requests(self) -> list[DriveAxis]:
        with self._lock:
            nodes, self.fault_info_wanted = self.fault_info_wanted, set()
        return [a.drive for a in self.axes if a.drive.node_id in nodes]

    def record_fault_info(self, node_id: int, info: dict[str, Any]) -> None:
        with self._lock:
            self.fault_info[node_id] = info
        self._on_change()

    def cancel_reset(self) -> None:
        with self._lock:
            self._reset_requested = False

    @property
    def reset_pending(self) -> bool:
        return self._reset_requested

    def jog(self, name: str, counts: int) -> dict[str, Any]:
        """Relative move of one axis (the API's ``jog``)."""
        with self._lock:
            return self._move_axis(name, lambda goal: goal + counts, "jog")

    def move_axis(self, name: str, goal: float) -> dict[str, Any]:
        """One axis to ``goal`` counts with the same checks as a jog (teleop's forceps)."""
        with self._lock:
            return self._move_axis(name, lambda _goal: goal, "move")

    def _move_axis(self, name: str, to: Callable[[float], float], what: str) -> dict[str, Any]:
        if self.state is not RobotState.ENABLED:
            raise CommandError(f"{what} needs ENABLED, state is {self.state.value}")
        axis = self._by_name.get(name)
        if axis is None:
            raise KeyError(name)
        if self._stream is not None and axis in self._kinematic:
            raise CommandError(f"{what} of {name} refused: a task-space motion is running")
        start = axis.profile.goal
        goal = to(start)
        lo, hi = axis.cfg.min_counts, axis.cfg.max_counts
        if not lo <= goal <= hi:
            raise CommandError(f"{what} of {name} to {goal:.0f} counts leaves the soft limits "
                               f"[{lo}, {hi}]")
        if self._bending is not None and axis in self._kinematic:
            present = [a.profile.goal for a in self._kinematic]
            goals = [g + (goal - start if a is axis else 0) for a, g in zip(self._kinematic, present)]
            _, violation = self._bending.clip(goals, present)
            if violation is not None:
                raise CommandError(f"{what} of {name} refused by the bending limit: {violation}")
        axis.profile.goal = goal
        if axis.drive.mode == MODE_PP:
            axis.pp.request(int(goal))
        return {"axis": name, "from_counts": int(start), "to_counts": int(goal)}

    def zero_here(self, names: list[str]) -> dict[str, int]:
        """Make the present position of ``names`` their zero (DISABLED only, so nothing can
        be following a target that moves under it); returns the new raw zero offsets."""
        with self._lock:
            self._require_disabled("zero")
            return {n: self._by_name[n].drive.raw_position() for n in names}

    def apply_zero(self, offsets: dict[str, int]) -> None:
        """Switch to new zero offsets between two cycles: position, target and the profile
        shift with them, so the shift is never seen as motion."""
        with self._lock, self.send_lock:
            self._require_disabled("zero")
            for name, offset in offsets.items():
                axis = self._by_name[name]
                d = axis.drive
                delta = offset - d.zero_offset
                d.zero_offset = offset
                d.position -= delta
                axis.last_position -= delta
                axis.target -= delta
                axis.profile.hold(float(d.position))
                axis.limiter.reset(d.position)

    def _require_disabled(self, what: str) -> None:
        if self.state is not RobotState.DISABLED:
            raise CommandError(f"{what} needs DISABLED, state is {self.state.value}")

    def begin_stream(self, deadline_s: float) -> list[float]:
        """Hand the kinematic axes to the controller runner; returns their present goals.
        An axis still on its way (a jog, the end of the last motion) is taken over where it
        is: the profile tracks the stream from its present position and speed."""
        with self._lock:
            if self.state is not RobotState.ENABLED:
                raise CommandError(f"task-space motion needs ENABLED, state is {self.state.value}")
            if len(self._kinematic) != len(KINEMATIC_AXES):
                raise CommandError("task-space motion needs all six kinematic axes configured")
            if any(a.drive.mode == MODE_PP for a in self._kinematic):
                raise CommandError("task-space motion needs CSP on the kinematic axes")
            if self._stream is not None:
                raise CommandError("a task-space motion is already running")
            start = [a.profile.goal for a in self._kinematic]
            self.liveness.set_deadline("controller", deadline_s)
            self._stream = SetpointStream(start, deadline_s)
            return start

    def push_stream(self, counts: list[float], duration_s: float) -> bool:
        """False when the stream has ended (a stop, a fault): the target is dropped."""
        stream = self._stream
        if stream is None:
            return False
        stream.push(counts, duration_s)
        return True

    def end_stream(self) -> None:
        """Back to holding: each axis's goal becomes the stream's last target."""
        with self._lock:
            stream, self._stream = self._stream, None
            if stream is not None:
                for axis, goal in zip(self._kinematic, stream.final):
                    axis.profile.goal = goal

    @property
    def streaming(self) -> bool:
        return self._stream is not None

    def _stream_last_push(self) -> float:
        stream = self._stream
        if stream is None or self.state is not RobotState.ENABLED:
            return time.monotonic()          # not driven by a controller: nothing to miss
        return stream.last_push

    def kinematic_commands(self) -> tuple[list[float], list[int]]:
        """Present trajectory goals and measured positions of the six kinematic axes."""
        return ([a.profile.goal for a in self._kinematic],
                [a.drive.position for a in self._kinematic])

    def axis_moving(self, name: str) -> bool:
        axis = self._by_name[name]
        if abs(axis.drive.position - axis.profile.goal) > 1:
            return True
        if axis.drive.mode == MODE_PP:               # the drive's own profile: passing the goal
            return not axis.drive.statusword & SW_TARGET_REACHED   # at speed is not there
        return axis.profile.moving

    # ----------------------------------------------------------------------- helpers
    def _set_state(self, state: RobotState) -> None:
        if state is not self.state:
            log.info("robot.state", old=self.state.value, new=state.value)
            self.state = state
            self._on_change()
            if state in (RobotState.FAULT, RobotState.ESTOP):
                self._on_latch(f"{state.value}: {self.cause_text()}")

    def cause_text(self) -> str:
        """The latest recorded faults, for messages."""
        return "; ".join(f.message for f in self.faults[-3:]) or "no recorded cause"

    def arm_rx(self) -> None:
        """Called at each SYNC: from now on wait for one fresh TPDO per axis."""
        self._rx_event.clear()
        self._awaited = {a.drive.node_id: a.drive.tpdo_count + 1 for a in self.axes}

    def _tpdo_arrived(self, drive: DriveAxis) -> None:
        """Notifier thread: signal the cycle once every axis has reported for this SYNC.
        Each fresh TPDO takes its node off the awaited ones (dict operations are atomic
        under the GIL); the last one sets the event."""
        awaited = self._awaited
        fresh = awaited.get(drive.node_id)
        if fresh is not None and drive.tpdo_count >= fresh:
            awaited.pop(drive.node_id, None)
            if not awaited:
                self._rx_event.set()

    # ----------------------------------------------------------------------- the cycle
    def cycle(self, tick: Tick) -> None:
        """One control cycle. Runs in the cycle thread only."""
        try:
            if self.produces_sync:
                self.arm_rx()
                self.network.sync.transmit()
            if not self._rx_event.wait(self.config.bus.tpdo_wait_us / 1e6):
                self.tpdo_late_cycles += 1
            now = time.monotonic()
            with self._lock:
                self._check_inputs(now)
                self._advance_state(now)
                dt = 1.0 / self.config.bus.cycle_hz
                self._apply_stream(now)
                trips = self.latch.trips
                goal = self._axis_goal()
                for axis in self.axes:
                    self._command_axis(axis, goal, dt)
                self._check_bending()
                self._send_unless_stopped_since(trips, goal, tick.started)
            if self._record is not None:
                ax = self.axes
                self._record(tick.index, self.state.value, [a.drive.statusword for a in ax],
                             [a.last_cw for a in ax], [a.drive.position for a in ax],
                             [a.target for a in ax])
        except (can.CanError, OSError) as exc:
            # The bus is gone (adapter unplugged, hub closed): latch, keep trying a while,
            # then report it lost: the service exits and systemd restarts it cleanly.
            self.fault("bus_error", f"CAN bus error: {exc}")
            now = time.monotonic()
            self._bus_error_since = self._bus_error_since or now
            if now - self._bus_error_since > BUS_LOST_S:
                self._on_bus_lost(str(exc))
            return
        self._bus_error_since = None
        if now - self._last_rx_time < 1.0 and tick.overrun_streak < 3:
            self._on_healthy_cycle()        # feeds the systemd watchdog

    def _send_unless_stopped_since(self, trips: int, goal: Goal, started: float) -> None:
        """Send this cycle's RPDOs, unless a stop tripped the latch after they were computed
        from it (the count moved, or an "enable" meets a set latch): its quick stops are
        then (or will be) on the bus, and these must not follow them. Only the send holds
        the send lock, so a stop waits one write at most; with a stop guard the cycle also
        holds the guard's lock and reads its stop count under it."""
        with self.send_lock, self._guard_locked():
            if self.latch.trips != trips or (goal is Goal.ENABLED and self.latch.tripped):
                self.stop_overtaken_cycles += 1
                return
            with corked(self.network.bus):           # one write on a TCP bus (the simulator)
                for axis in self.axes:
                    axis.drive.send(axis.last_cw, axis.target)
                self._send_heartbeat_when_due(started)
            if self._guard is not None:
                self._guard.write_targets(self._raw_targets())

    @contextmanager
    def _guard_locked(self) -> Iterator[None]:
        """The stop guard's lock, and its stops latched; a guard stuck holding the lock
        (mid-stop) latches too, once: a latched cycle sends only stops, which cannot
        contradict the guard's."""
        guard = self._guard
        if guard is None:
            yield
            return
        got = guard.lock(SEND_LOCK_WAIT_S)
        try:
            if not got and not self.latch.tripped:
                self.latch.trip("the stop guard held the send lock too long")
            self.latch.trip_for_guard(guard.stops(), GUARD_STOP_REASON)
            yield
        finally:
            if got:
                guard.unlock()

    def attach_guard(self, shared: GuardShared) -> None:
        """From now on the cycle sends in step with the stop guard (safety/stopguard.py)."""
        shared.write_targets(self._raw_targets())
        self._guard = shared

    def detach_guard(self) -> None:
        """Before the shared file is closed: no cycle uses it from here on."""
        with self.send_lock:
            self._guard = None

    @property
    def stop_controlword(self) -> int:
        return int(self._stop_cw)

    def _raw_targets(self) -> list[int]:
        return [a.target + a.drive.zero_offset for a in self.axes]

    def _send_heartbeat_when_due(self, now: float) -> None:
        """Our own heartbeat, by the clock: a late cycle skips cycle numbers, and a count of
        cycles then skipped beats until the drives' consumer timeout quick-stopped them."""
        if now >= self._next_heartbeat:
            self.network.send_message(self._master_hb_id, [0x05])
            self._next_heartbeat = now + self._heartbeat_period_s

    def _apply_stream(self, now: float) -> None:
        """While ENABLED, the runner's interpolated targets are the kinematic axes' goals.
        Leaving ENABLED ends the stream: after a stop nothing resumes by itself."""
        stream = self._stream
        if stream is not None and self.state is not RobotState.ENABLED:
            self._stream = stream = None
        for i, axis in enumerate(self._kinematic):
            axis.stream_ref = None if stream is None else (stream.value(i, now),
                                                           stream.velocity(i, now))

    def _check_inputs(self, now: float) -> None:
        bus = self.config.bus
        any_fresh = False
        for axis in self.axes:
            d = axis.drive
            if d.tpdo_count > axis.seen_tpdos:
                axis.seen_tpdos = d.tpdo_count
                axis.stale_cycles = 0
                any_fresh = True
            else:
                axis.stale_cycles += 1
                if axis.stale_cycles == bus.stale_cycles_fault:
                    self._fault_locked("pdo_timeout", f"node {d.node_id} ({d.cfg.name}): no TPDO "
                                       f"for {axis.stale_cycles} cycles")
            if decode(d.statusword) in (State.FAULT, State.FAULT_REACTION_ACTIVE) \
                    and not d.driver.resetting:
                emcy = d.last_emcy.text if d.last_emcy else "no EMCY received"
                if self._fault_locked("drive_fault", f"node {d.node_id} ({d.cfg.name}): "
                                      f"drive fault: {emcy}"):
                    self.fault_info_wanted.add(d.node_id)     # 0x1001/0x603F, read by SDO
            self._check_following(axis)
            moved = abs(d.position - axis.last_position) > 1
            axis.still_cycles = 0 if moved else axis.still_cycles + 1
            axis.last_position = d.position
        if any_fresh:
            self._last_rx_time = now
        for src in self.liveness.check(now):
            if src.name == "controller":
                self._fault_locked("controller_deadline", "the controller fed no target for "
                                   f"more than {src.deadline_s:.2f} s while driving the robot")
                continue
            d = self._node_sources.get(src.name)
            if d is not None:
                self._fault_locked("node_silent", f"node {d.node_id} ({d.cfg.name}): no heartbeat "
                                   f"for more than {bus.node_heartbeat_timeout_ms} ms")

    def _check_following(self, axis: AxisRuntime) -> None:
        """Velocity-scaled following error: measured position vs the last target sent.

        The drive has its own fixed window (0x6065); this bound grows with the commanded
        speed, so it stays tight at rest and does not trip during fast, correct moves.
        """
        d, safety = axis.drive, self.config.safety
        if d.mode == MODE_PP or d.driver.last_state is not State.OPERATION_ENABLED:
            axis.lag_cycles = 0
            return
        c = axis.cfg.counts_per_unit
        bound = (self.config.drives.following_error_window * c
                 + abs(axis.profile.velocity) * safety.following_lag_s)
        lag = abs(axis.target - d.position)
        axis.lag_cycles = axis.lag_cycles + 1 if lag > bound else 0
        if axis.lag_cycles == safety.following_cycles:
            self._fault_locked("following_error", f"{axis.cfg.name}: {lag:.0f} counts behind the "
                               f"command for {axis.lag_cycles} cycles (bound {bound:.0f})")

    def _causes_gone(self, now: float) -> list[str]:
        silent = {self._node_sources[s.name].node_id for s in self.liveness.stale("can.", now)}
        # A node cut off the bus heard no heartbeat of ours either: its consumer timeout
        # (0x1016) can still run out after it is back, and then it leaves OPERATIONAL. Wait
        # that out, or the reset passes and the next enable faults on its missing TPDOs.
        consumer_ms = self.config.bus.consumer_heartbeat_ms
        settling = {self._node_sources[s.name].node_id
                    for s in self.liveness.back_within("can.", consumer_ms / 1000.0, now)}
        causes = []
        for axis in self.axes:
            d = axis.drive
            if d.node_id in silent:
                causes.append(f"node {d.node_id} ({d.cfg.name}) is silent")
            elif d.node_id in settling:
                causes.append(f"node {d.node_id} ({d.cfg.name}) is back: waiting out its "
                              f"heartbeat consumer time ({consumer_ms} ms)")
            elif decode(d.statusword) in (State.FAULT, State.FAULT_REACTION_ACTIVE):
                causes.append(f"node {d.node_id} ({d.cfg.name}) is still in FAULT")
            elif axis.stale_cycles > 0:
                causes.append(f"node {d.node_id} ({d.cfg.name}) sends no TPDO")
        return causes

    def _recover_drives(self) -> None:
        """While a reset is pending: fault-reset faulted drives, restart stopped nodes.

        Repeated every RECOVERY_EVERY cycles, since a node that just came back may report
        its NMT state only after the reset was asked for.
        """
        if self._reset_cycles % RECOVERY_EVERY == 0:
            for axis in self.axes:
                d = axis.drive
                if decode(d.statusword) is State.FAULT and not d.driver.resetting:
                    d.driver.request_fault_reset()
                if d.nmt_state not in (None, NMT_OPERATIONAL):
                    self.network.send_message(0, [NMT_START, d.node_id])
        self._reset_cycles += 1

    def _advance_state(self, now: float) -> None:
        self._obey_latch()
        if self._reset_requested:
            self._recover_drives()
            causes = self._causes_gone(now)
            self.reset_blockers = causes
            if not causes and not any(a.drive.driver.resetting for a in self.axes):
                self.latch.release()
                self._latched_trips = self.latch.trips
                self.faults.clear()
                self.fault_info.clear()
                self._set_state(RobotState.DISABLED)
                # Last: an API waiting on reset_pending (read without the lock) must see the
                # new state as soon as it sees the request done.
                self._reset_requested = False
        if self.state is RobotState.ENABLING:
            if all(a.drive.driver.at_goal(Goal.ENABLED) for a in self.axes):
                self._set_state(RobotState.ENABLED)
            elif now > self._enable_deadline:
                self._fault_locked("enable_timeout", self._enable_failure_text())

    def _enable_failure_text(self) -> str:
        parts = []
        for axis in self.axes:
            d = axis.drive
            if d.driver.at_goal(Goal.ENABLED):
                continue
            emcy = d.last_emcy.text if d.last_emcy else "none"
            parts.append(f"node {d.node_id} ({d.cfg.name}) stuck: statusword "
                         f"{describe_statusword(d.statusword)}; last EMCY: {emcy}; likely cause: "
                         f"{likely_cause(Goal.ENABLED, d.statusword)}")
        return "enable timed out: " + " | ".join(parts)

    def _axis_goal(self) -> Goal:
        if self.latch.tripped:
            return Goal.QUICK_STOP if self._stop_cw is Cw.QUICK_STOP else Goal.DISABLED
        if self.state in (RobotState.ENABLED, RobotState.ENABLING):
            return Goal.ENABLED
        if self.state is RobotState.DISABLED:
            return Goal.DISABLED
        return Goal.QUICK_STOP

    def _command_axis(self, axis: AxisRuntime, goal: Goal, dt: float) -> None:
        """This cycle's controlword and target of one axis (sent after the checks)."""
        d = axis.drive
        axis.following = False
        if goal is Goal.QUICK_STOP and axis.still_cycles >= STANDSTILL_CYCLES \
                and d.driver.last_state is not State.OPERATION_ENABLED:
            goal = Goal.DISABLED            # stopped: take the torque off once at standstill
        d.driver.goal = goal
        result = d.driver.step(d.statusword)
        cw = result.controlword
        if result.state is State.OPERATION_ENABLED and goal is Goal.ENABLED:
            if d.mode == MODE_PP:        # the drive profiles; the jog checked the soft limits
                cw |= axis.pp.bits(d.statusword)
                axis.target = axis.pp.target
            else:
                ref = axis.stream_ref
                wanted = axis.profile.step(dt) if ref is None else axis.profile.track(*ref, dt)
                axis.target = self._limited(axis, wanted)
                axis.following = True
        else:
            axis.profile.hold(float(d.position))   # bumpless: enable holds the measured position
            axis.pp.target = d.position
            axis.target = d.position
            axis.limiter.reset(d.position)
        axis.last_cw = cw

    def _check_bending(self) -> None:
        """Task-space net under every CSP command: segment bending scaled back to its limit.
        Only while all kinematic axes follow targets: a hold is never turned into a move.
        Repeated violations latch FAULT only when what was asked (the stream's or the
        profile's goal) is past the limit; the profile's own overshoot past a goal inside
        it (a controller steering along the limit) is clipped and counted, not a fault."""
        kin = self._kinematic
        if self._bending is None:
            return
        present, self._bending_sent = self._bending_sent, [a.target for a in kin]
        if not all(a.following for a in kin):
            self._bending_streak = 0
            return
        clipped, violation = self._bending.clip(self._bending_sent, present)
        if violation is None:
            self._bending_streak = 0
            return
        for axis, value in zip(kin, clipped):
            axis.target = int(round(value))
        self._bending_sent = [a.target for a in kin]
        if self._bending.clip([a.profile.goal for a in kin], present)[1] is None:   # asked
            self.bending_overshoot_cycles += 1
            self._bending_streak = 0
            return
        self._bending_streak += 1
        if self._bending_streak == 1:
            log.warning("limits.violation", limit="bending", detail=violation)
        if self._bending_streak >= LIMIT_FAULT_AFTER:
            self._fault_locked("limit", f"{violation} for {self._bending_streak} cycles")

    def _limited(self, axis: AxisRuntime, target: float) -> int:
        """Every CSP target passes the motor-space limits; repeated violations latch FAULT."""
        value, violation = axis.limiter.apply(target)
        if violation is not None:
            if axis.limiter.streak == 1:
                log.warning("limits.violation", axis=axis.cfg.name, limit=violation,
                            wanted=round(target), sent=value)
            if axis.limiter.streak >= LIMIT_FAULT_AFTER:
                self._fault_locked("limit", f"{axis.cfg.name}: {violation} limit violated "
                                   f"{axis.limiter.streak} cycles in a row")
        return value

    # ----------------------------------------------------------------------- status
    def snapshot(self) -> dict[str, Any]:
        """State, axes and faults for ``status``. The cycle's lock is held only to copy what
        the cycle changes under it: a reader at normal priority that the machine keeps off a
        core, or that loses the interpreter lock, while it builds the dicts must not hold
        the next cycle up (the drives' own fields come from the bus reader, unlocked)."""
        with self._lock:
            state = self.state.value
            targets = [axis.target for axis in self.axes]
            faults = list(self.faults)
            fault_info = dict(self.fault_info)
        now = time.monotonic()
        axes = []
        for axis, target in zip(self.axes, targets):
            d = axis.drive
            age = d.heartbeat_age(now)
            axes.append({
                "name": d.cfg.name, "node_id": d.node_id,
                "cia402_state": d.driver.last_state.value if d.driver.last_state else None,
                "position_counts": d.position, "target_counts": target,
                "counts_per_unit": axis.cfg.counts_per_unit, "unit": axis.cfg.unit,
                "statusword": d.statusword, "nmt_state": d.nmt_state,
                "heartbeat_age_ms": None if age is None else round(age * 1000.0, 1),
                "last_emcy": None if d.last_emcy is None else {
                    "code": d.last_emcy.code, "text": d.last_emcy.text,
                    "time": d.last_emcy.time},
                "fault_info": fault_info.get(d.node_id),
            })
        return {"state": state, "axes": axes, "faults": [f.as_dict() for f in faults]}
