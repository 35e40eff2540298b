"""Daemon lifecycle: bus, bring-up, the cycle thread, the API, systemd, shutdown.

Safe boot: the daemon always starts latched in ESTOP with the drives disabled and never
resumes motion by itself; motion needs ``reset`` and then ``enable``.
"""

from __future__ import annotations

import asyncio
import dataclasses
import gc
import os
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import canopen
import structlog

from controllers.base import ControlContext
from daemon import calibration
from daemon.api import ApiServer, RpcError, app_error, invalid_params, require
from daemon.calibration import Calibration
from daemon.calibration_api import CalibrationApi
from daemon.changes import ChangeSignal
from daemon.config import Config
from daemon.live import LiveView
from daemon.telemetry import Recorder
from daemon.teleop_api import TeleopApi
from daemon.telemetry_schema import MODELS_METADATA
from daemon.telemetry_sources import (CycleSources, models_metadata, recording_metadata,
                                      start_telemetry)
from daemon.control import ControllerRunner
from daemon.cpuload import burn_cpu
from daemon.controllers import FEEDBACK_KINDS, builtin_controllers, load_models_dir
from daemon.motion_api import ERR_MOTION, MotionApi
from daemon.path_check import PathChecker
from daemon.cycle import BusSyncClock, CycleThread
from daemon.drivebus import connect_bus, make_drives
from daemon.memory import trim_heap
from daemon.realtime import name_os_threads, named_worker_pool
from daemon.notify import SystemdNotifier
from daemon.robot import CommandError, Robot, RobotState
from daemon.simlink import SimLink
from controllers.kinematics import KINEMATIC_AXES, RobotGeometry, counts_to_joints, fk
from daemon.tracker import Tracker
from safety.redundancy import Redundancy
from hal.registration import Registration
from hal.axes import bring_up
from hal.bus import bus_kwargs
from hal.emcy import describe_emcy
from safety.blackbox import BlackBox
from safety.estop import PendantListener
from safety.guardlink import GuardLink
from safety.stopguard import GuardShared, GuardSpec
from safety.pendant import CounterStore, Verifier, load_key
from safety.workspace import BendingLimit, Dome

log = structlog.get_logger(__name__)

ERR_STATE = -32001        # refused in the present state
ERR_LIMIT = -32002        # a limit would be violated
ERR_RESET = -32003        # latch cannot be cleared yet
ERR_NOT_SIM = -32004      # sim.* outside sim mode
ERR_TIMEOUT = -32005      # the robot did not get there in time
BLACKBOX_DELAY_S = 0.5      # after a latch, so the dump also shows the reaction
SWITCH_INTERVAL_S = 0.0001  # GIL hand-over: keeps the cycle thread's wake-ups on time


def state_directory() -> Path:
    """systemd's StateDirectory= when set, else the user's state folder."""
    state = os.environ.get("STATE_DIRECTORY")
    return Path(state) if state else Path.home() / ".local" / "state" / "desectbot"


def default_counter_path() -> Path:
    """Where the last accepted pendant counter lives when the config names no file."""
    return state_directory() / "estop-counter"


def make_pendant(config: Config, robot: Robot) -> PendantListener:
    """The UDP e-stop listener with the configured key and the persisted counter."""
    est = config.safety.estop
    key = load_key(config.resolve(est.key_file)) if est.key_file else None
    store = CounterStore(config.resolve(est.counter_file) if est.counter_file
                         else default_counter_path())
    verifier = Verifier(key, store.load())
    return PendantListener(est.bind, est.port, verifier, store, robot.stop_path,
                           est.heartbeat_timeout_ms / 1000.0, est.realtime_priority)


def make_cycle(config: Config, network: canopen.Network, robot: Robot) -> CycleThread:
    """The cycle thread, clocked per ``bus.sync_source``.

    cycle: the thread keeps time and sends SYNC itself. kernel: SocketCAN's broadcast
    manager sends SYNC with no Python jitter and the thread runs on each SYNC it sees.
    external: another SYNC master on the bus clocks the thread the same way.
    """
    source = config.sync_source
    priority = config.bus.cycle_realtime_priority
    if source == "cycle":
        return CycleThread(config.cycle_period_s, robot.cycle, realtime_priority=priority)
    clock = BusSyncClock(hook=robot.arm_rx)
    network.subscribe(0x80, clock.on_sync)
    if source == "kernel":
        network.sync.start(config.cycle_period_s)
    return CycleThread(config.cycle_period_s, robot.cycle, realtime_priority=priority,
                       clock=clock)


class Daemon:
    """Everything ``desectd`` runs; ``run`` returns the exit code."""

    def __init__(self, config: Config, api_socket: str, sim: SimLink | None = None,
                 notifier: SystemdNotifier | None = None) -> None:
        self.config = config
        self.sim = sim
        self.notifier = notifier or SystemdNotifier()
        self.api = ApiServer(api_socket, config.api.max_request_bytes)
        self.network = canopen.Network()
        self.network.NOTIFIER_SHUTDOWN_TIMEOUT = 1.0
        self.robot: Robot | None = None
        self.cycle: CycleThread | None = None
        self.pendant: PendantListener | None = None
        self.tracker: Tracker | None = None
        self.runner: ControllerRunner | None = None
        self.blackbox: BlackBox | None = None
        self.last_blackbox: str | None = None
        self.calibration: Calibration | None = None
        self.recorder: Recorder | None = None
        self.teleop: TeleopApi | None = None
        self.path_checker = PathChecker()
        self.live: LiveView | None = None
        self._run_dir: tempfile.TemporaryDirectory[str] | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._changes: ChangeSignal | None = None
        self._stop = asyncio.Event()
        self._subscribers: set[Any] = set()
        self._last_watchdog = 0.0
        self.started_at = time.monotonic()
        self.reader_realtime = False            # the bus reader thread under FIFO (status)
        self.bringup_s: float | None = None
        self._exit_code = 0

    # ----------------------------------------------------------------------- lifecycle
    async def start(self) -> None:
        """Connect, bring the drives up, start the cycle and the API."""
        self._loop = asyncio.get_running_loop()
        self._loop.set_default_executor(named_worker_pool())
        self._changes = ChangeSignal(self._loop)
        port = self.sim.endpoint["can_endpoint"]["port"] if self.sim else None
        self.reader_realtime = connect_bus(self.network, self.config, port)
        drives = make_drives(self.config, self.network)
        self.calibration = calibration.load(self._calibration_path(),
                                            [a.name for a in self.config.axes])
        for drive in drives:
            drive.zero_offset = self.calibration.offset(drive.cfg.name)
        log.info("calibration.loaded", **self.calibration.describe(list(self.calibration.offsets)))
        safety = self.config.safety
        self.blackbox = BlackBox(
            self.config.resolve(safety.blackbox_dir) if safety.blackbox_dir
            else state_directory() / "blackbox", [a.name for a in self.config.axes],
            rows=int(safety.blackbox_seconds * self.config.bus.cycle_hz))
        if self.blackbox.recovered is not None:
            log.warning("blackbox.recovered", path=str(self.blackbox.recovered),
                        reason="the previous process did not stop cleanly")
        await self._start_telemetry()
        t0 = time.monotonic()
        reports = await asyncio.to_thread(bring_up, self.network, drives)
        self.bringup_s = time.monotonic() - t0
        log.info("drives.configured", seconds=round(self.bringup_s, 3),
                 nodes=[{"node": r.node_id, "mode": r.mode, **r.identity} for r in reports])
        self.robot = Robot(self.config, self.network, drives, on_change=self._signal_change,
                           on_healthy_cycle=self._feed_watchdog,
                           produces_sync=self.config.sync_source == "cycle",
                           on_bus_lost=self._bus_lost, on_latch=self._latched,
                           recorder=self._record_cycle)
        self.cycle = make_cycle(self.config, self.network, self.robot)
        self.pendant = make_pendant(self.config, self.robot)
        if self.config.safety.estop.guard_process:
            await self._start_stop_guard(port)
        self.pendant.start()
        self.tracker = self._make_tracker()
        self._register_liveness()
        sys.setswitchinterval(SWITCH_INTERVAL_S)
        gc.collect()
        gc.freeze()                  # start-up objects never reach a gen-2 pause again
        self.cycle.start()
        if not await asyncio.to_thread(self.cycle.wait_cycles, 3, 2.0):
            raise RuntimeError("the control cycle did not start")
        self.runner = await asyncio.to_thread(self._make_runner)
        if self.recorder is not None and self.runner is not None:
            self.recorder.write_metadata(MODELS_METADATA, models_metadata(self.runner))
        self._register_api()
        trim_heap()
        await self.api.start()
        name_os_threads()            # top -H shows which thread takes the CPU
        self.notifier.ready(f"{self.robot.state.value}: {len(drives)} drives up, motion disabled")
        log.info("desectd.ready", socket=self.api.path, state=self.robot.state.value)

    async def run(self) -> int:
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, self._stop.set)
        try:
            await self.start()
        except Exception as exc:
            log.error("desectd.start_failed", error=str(exc))
            await self.shutdown()
            return 1
        tasks = [asyncio.create_task(self._push_changes()),
                 asyncio.create_task(self._read_fault_objects())]
        if self.tracker is not None:
            tasks.append(asyncio.create_task(self._watch_redundancy()))
        await self._stop.wait()
        for task in tasks:
            task.cancel()
        await self.shutdown()
        return self._exit_code

    async def _start_stop_guard(self, sim_port: int | None) -> None:
        """The pendant's STOP answered out of this process's interpreter lock
        (safety/stopguard.py); the cycle sends in step with it from now on."""
        assert self.robot is not None and self.pendant is not None
        if self.config.bus.interface == "virtual":
            raise RuntimeError("safety.estop.guard_process needs a bus other processes can "
                               "join; a virtual bus is in-process only")
        shared = GuardShared.create(Path(self.api.path).parent, len(self.robot.axes))
        spec = GuardSpec(bus=bus_kwargs(self.config.bus, sim_port),
                         cob_ids=[a.drive.rpdo1_cob for a in self.robot.axes],
                         controlword=self.robot.stop_controlword,
                         shared=str(shared.path),
                         realtime_priority=self.config.safety.estop.realtime_priority)
        try:
            link = await asyncio.to_thread(GuardLink.spawn, spec, self.pendant.socket, shared)
        except RuntimeError:
            shared.close(remove=True)
            raise
        self.pendant.attach_guard(link)
        self.robot.attach_guard(shared)

    async def _start_telemetry(self) -> None:
        assert self.calibration is not None
        twin = ""
        if self.sim is not None:
            twin = (await self.sim.info()).get("twin_params_hash", "")
        metadata = recording_metadata(self.config, self.calibration.path, twin)
        sources = CycleSources(lambda: self.runner, lambda: self.tracker)
        self.recorder, self.live = start_telemetry(self.config, sources, metadata,
                                                   state_directory() / "recordings")
        log.info("telemetry.started", recording=self.recorder and str(self.recorder.path),
                 live_url=self.live and self.live.url)

    def _record_cycle(self, *row: Any) -> None:
        """Cycle thread: the black box ring and the recorder's queue."""
        assert self.blackbox is not None
        self.blackbox.record(*row)
        if self.recorder is not None:
            self.recorder.record(*row)

    def _calibration_path(self) -> Path:
        """The configured file; with --sim and none configured a file of this run only: a
        fresh simulator starts at its true zero, like drives after a power cycle."""
        if self.config.drives.calibration_file:
            return self.config.resolve(self.config.drives.calibration_file)
        if self.sim is not None:
            self._run_dir = tempfile.TemporaryDirectory(prefix="desectd-sim-")
            return Path(self._run_dir.name) / "calibration.json"
        return state_directory() / "calibration.json"

    def request_stop(self) -> None:
        self._stop.set()

    def _bus_lost(self, reason: str) -> None:
        """Cycle thread: the CAN bus stayed unusable; stop with an error exit code."""
        if self._loop is not None and self._exit_code == 0:
            self._exit_code = 1
            log.error("desectd.bus_lost", reason=reason)
            self._loop.call_soon_threadsafe(self._stop.set)

    async def shutdown(self) -> None:
        """Stop motion and disable the axes, then close everything. Safe to call twice."""
        self.notifier.stopping()
        if self.robot is not None and self.cycle is not None and self.cycle.alive:
            self.robot.disable()
            self.robot.estop("daemon stopping")
            await self._wait(lambda: self._all_disabled(), 1.0)
            self.cycle.stop()
            self.network.sync.stop()
        if self.teleop is not None and self.teleop.session is not None:
            await asyncio.to_thread(self.teleop.session.stop, "daemon stopping")
        if self.runner is not None:
            self.runner.stop()
        await asyncio.to_thread(self.path_checker.close)
        if self.pendant is not None:
            if self.robot is not None:
                self.robot.detach_guard()        # the guard's file closes with the pendant
            self.pendant.close()
        if self.tracker is not None:
            await asyncio.to_thread(self.tracker.close)
        if self.blackbox is not None:
            self.blackbox.close()
        if self.recorder is not None:
            await asyncio.to_thread(self.recorder.close)
        if self.live is not None:
            self.live.close()
        await self.api.stop()
        if self.network.bus is not None:
            self.network.disconnect()
        if self.sim is not None:
            await self.sim.close()
        if self._run_dir is not None:
            self._run_dir.cleanup()
        log.info("desectd.stopped")

    def _all_disabled(self) -> bool:
        assert self.robot is not None
        return all(a["cia402_state"] in ("SWITCH ON DISABLED", "NOT READY TO SWITCH ON", "FAULT")
                   for a in self.robot.snapshot()["axes"])

    # ----------------------------------------------------------------------- threads → loop
    def _signal_change(self) -> None:
        """Called from the cycle/API threads; wakes waiters and subscribers in the loop."""
        if self._changes is not None:
            self._changes.signal()
            state = self.robot.state.value if self.robot else "?"
            self.notifier.status(f"state {state}")

    def _tracker_pose(self) -> Any:
        return None if self.tracker is None else self.tracker.task_pose()

    def _make_runner(self) -> ControllerRunner | None:
        """The controller runner with the built-ins and the configured models (thread:
        loading a model validates it, which takes a while)."""
        assert self.robot is not None
        names = {a.name for a in self.config.axes}
        if not names.issuperset(KINEMATIC_AXES):
            log.warning("controllers.off", reason="the config lacks a kinematic axis")
            return None
        cfg = self.config.controllers
        ctx = ControlContext.from_config(self.config)
        runner = ControllerRunner(self.robot, ctx, cfg, self._tracker_pose,
                                  on_change=self._signal_change)
        for controller in builtin_controllers(ctx, cfg):
            runner.add(controller)
        if cfg.models_dir:
            load_models_dir(runner, ctx, self.config.resolve(cfg.models_dir))
        if cfg.active not in runner.controllers:
            raise RuntimeError(f"controllers.active = {cfg.active!r} is not loaded "
                               f"(loaded: {', '.join(sorted(runner.controllers))})")
        runner.request_activate(cfg.active)
        runner.start()
        return runner

    def _make_tracker(self) -> Tracker | None:
        cfg = self.config.tracker
        if not cfg.enabled:
            return None
        port = cfg.port or (self.sim.endpoint.get("tracker_port") if self.sim else None)
        if not port:
            raise RuntimeError("tracker.enabled but no tracker.port (and no simulator pty)")
        tracker = Tracker(cfg, port, Registration.from_toml(self.config.resolve(cfg.registration)))
        tracker.start()
        return tracker

    def _register_liveness(self) -> None:
        """The sources the cycle does not watch itself; they are shown in status."""
        assert self.robot is not None and self.cycle is not None and self.pendant is not None
        live, cycle, pendant = self.robot.liveness, self.cycle, self.pendant
        live.register("cycle", 3 * self.config.cycle_period_s,
                      "systemd watchdog (fed only by a healthy cycle) restarts the daemon; "
                      "the drives stop on the missing heartbeat", lambda: cycle.last_start)
        if self.tracker is not None:
            live.register("tracker", 3.0 / self.config.tracker.rate_hz,
                          "status.tracker.valid = false (never the last good pose); "
                          "tracker-based control stops", self.tracker.last_valid)
        timeout_ms = self.config.safety.estop.heartbeat_timeout_ms
        if timeout_ms > 0:
            live.register("pendant", timeout_ms / 1000.0,
                          "ESTOP, by the e-stop thread itself", lambda: pendant.last_beat)

    def _latched(self, reason: str) -> None:
        """Cycle/API thread: FAULT or ESTOP entered. Dump the black box half a second later,
        so the file also holds the reaction, from a worker thread."""
        if self._loop is not None and not self._loop.is_closed():
            self._loop.call_soon_threadsafe(
                self._loop.call_later, BLACKBOX_DELAY_S,
                lambda: asyncio.ensure_future(self._dump_blackbox(reason)))

    async def _dump_blackbox(self, reason: str) -> None:
        if self._stop.is_set() or self.blackbox is None:
            return                              # stopping: the ring file itself stays
        path = await asyncio.to_thread(self.blackbox.dump, reason)
        self.last_blackbox = str(path)
        log.warning("blackbox.dumped", path=str(path), reason=reason)
        self._signal_change()

    async def _next_change(self, timeout: float) -> None:
        assert self._changes is not None
        await self._changes.next(timeout)

    def _feed_watchdog(self) -> None:
        interval = self.notifier.watchdog_interval_s
        now = time.monotonic()
        if interval is not None and now - self._last_watchdog >= interval / 2:
            self._last_watchdog = now
            self.notifier.watchdog()

    async def _wait(self, predicate: Any, timeout: float, signaled: bool = False) -> bool:
        """Wait for ``predicate()``, re-checked on every change signal and, unless
        ``signaled`` (it turns true only with a signal: the robot's state, the runner's
        swaps and motions' ends), every two cycle periods as well."""
        assert self._changes is not None
        poll = None if signaled else self.config.cycle_period_s * 2
        return await self._changes.wait(predicate, timeout, poll)

    async def _push_changes(self) -> None:
        """Push the status fields that changed to every subscriber (Klipper-style)."""
        last: dict[str, Any] = {}
        while True:
            await self._next_change(1.0)
            if not self._subscribers:
                continue
            now = self._status()
            diff = {k: v for k, v in now.items() if k != "loop" and last.get(k) != v}
            last = now
            if diff:
                for conn in list(self._subscribers):
                    if not conn.notify("status", diff):
                        self._subscribers.discard(conn)
            await asyncio.sleep(0.02)        # coalesce bursts: at most 50 pushes/s

    async def _watch_redundancy(self) -> None:
        """While enabled, the tracker's tip must agree with the model at the measured counts."""
        assert self.robot is not None and self.tracker is not None
        robot, tracker, safety = self.robot, self.tracker, self.config.safety
        check = Redundancy(safety.redundancy_mm, safety.redundancy_latency_s)
        geom = RobotGeometry.from_dict(dataclasses.asdict(self.config.kinematics))
        names = {a.name for a in self.config.axes}
        if not names.issuperset(KINEMATIC_AXES):
            log.warning("redundancy.off", reason="the config lacks a kinematic axis",
                        needed=list(KINEMATIC_AXES))
            return
        cpu = [self.config.axis(n).counts_per_unit for n in KINEMATIC_AXES]
        while True:
            await asyncio.sleep(1.0 / self.config.tracker.rate_hz)
            if robot.state is not RobotState.ENABLED:
                check.reset()
                continue
            _, measured = robot.kinematic_commands()     # no lock the cycle takes
            q = counts_to_joints(measured, geom, cpu)
            model_p, _ = fk(q, geom)
            sample, handle = tracker.tip()
            seen = None if handle is None else tracker.status()["pose"]["position"]
            age = None if handle is None else time.monotonic() - sample.time_monotonic
            problem = check.update(time.monotonic(), model_p.tolist(), seen, age)
            if problem is not None:
                robot.fault("redundancy", f"tracker-vs-model check: {problem}")
                check.reset()

    async def _read_fault_objects(self) -> None:
        """After a drive fault, read its 0x1001/0x603F by SDO, off the cycle and notifier."""
        assert self.robot is not None
        while True:
            await self._next_change(1.0)
            for drive in self.robot.take_fault_info_requests():
                try:
                    info = await asyncio.to_thread(drive.read_fault_info)
                except Exception as exc:             # a silent node cannot answer: say so
                    info = {"error": f"SDO read failed: {exc}"}
                else:
                    info["text"] = describe_emcy(info["error_code"], info["error_register"])
                log.warning("drive.fault_objects", node=drive.node_id, **info)
                self.robot.record_fault_info(drive.node_id, info)

    # ----------------------------------------------------------------------- API
    def _register_api(self) -> None:
        api = self.api
        api.register("status", self._api_status)
        api.register("enable", self._api_enable)
        api.register("disable", self._api_disable)
        api.register("estop", self._api_estop)
        api.register("reset", self._api_reset)
        api.register("jog", self._api_jog)
        api.register("tracker", self._api_tracker)
        api.register("subscribe", self._api_subscribe, pass_connection=True)
        api.register("sim.fault", self._api_sim_fault)
        api.register("sim.clear", self._api_sim_clear)
        api.register("sim.info", self._api_sim_info)
        api.register("loop.reset_stats", self._api_reset_stats)
        api.register("sim.load", self._api_sim_load)
        assert self.calibration is not None
        CalibrationApi(self.config, self._robot(), self.calibration).register(api)
        if self.runner is not None:
            safety, ctx = self.config.safety, self.runner.ctx
            dome = Dome(safety.dome_radius_mm, safety.dome_height_mm)
            motion = MotionApi(self._robot(), self.runner, ctx, dome,
                               BendingLimit(ctx.geometry, ctx.counts_per_unit, safety.max_bend_deg),
                               self._wait, self.config.controllers.move_settle_s, FEEDBACK_KINDS,
                               self._tracker_pose if self.tracker is not None else None,
                               self.path_checker.check)
            motion.register(api)
            self.path_checker.start()
            log.info("path_check.started", pid=self.path_checker.pid)
            self.teleop = TeleopApi(self.config, self._robot(), self.runner, dome,
                                    motion.start_pose)
            self.teleop.register(api)

    def _tracker_status(self) -> dict[str, Any]:
        if self.tracker is None:
            return {"valid": False, "pose": None, "frame": "task",
                    "reason": "no tracker configured"}
        return self.tracker.status()

    async def _api_tracker(self, params: Any) -> dict[str, Any]:
        """Just the tracker (status without the rest): for tools that watch the tip fast."""
        return self._tracker_status()

    def _status(self) -> dict[str, Any]:
        assert self.robot is not None and self.cycle is not None
        snap = self.robot.snapshot()
        stats = self.cycle.stats()
        status: dict[str, Any] = {
            **snap,
            "tracker": self._tracker_status(),
            "controller": self.runner.status() if self.runner is not None else {"active": None},
            "teleop": self.teleop.status() if self.teleop is not None else {"running": False},
            "loop": {"rate_hz": stats.rate_hz, "cycles": stats.cycles,
                     "overruns": stats.overruns, "missed_deadlines": stats.missed_deadlines,
                     "period_p50_us": round(stats.period_p50_us, 1),
                     "period_p99_us": round(stats.period_p99_us, 1),
                     "period_max_us": round(stats.period_max_us, 1),
                     "body_p99_us": round(stats.body_p99_us, 1),
                     "tpdo_late_cycles": self.robot.tpdo_late_cycles,
                     "realtime": self.cycle.realtime,
                     "reader_realtime": self.reader_realtime},
            "telemetry": {"recording": self.recorder and str(self.recorder.path),
                          "live_url": self.live and self.live.url,
                          **(self.recorder.status() if self.recorder else {})},
            "safety": {"estop": self._estop_status(),
                       "liveness": self.robot.liveness.status(),
                       "workspace": {"dome_radius_mm": self.config.safety.dome_radius_mm,
                                     "dome_height_mm": self.config.safety.dome_height_mm,
                                     "max_bend_deg": self.config.safety.max_bend_deg,
                                     "bending_overshoot_cycles":
                                         self.robot.bending_overshoot_cycles},
                       "blackbox": {"ring": str(self.blackbox.ring_path),
                                    "last_dump": self.last_blackbox,
                                    "recovered": None if self.blackbox.recovered is None
                                    else str(self.blackbox.recovered)}},
            "api": {"clients": self.api.connections},
            "uptime_s": round(time.monotonic() - self.started_at, 3),
            "bringup_s": None if self.bringup_s is None else round(self.bringup_s, 4),
            "pid": os.getpid(),
        }
        if self.sim is not None:
            status["sim"] = {**self.sim.endpoint, "true_tip_pose": None}
        return status

    def _estop_status(self) -> dict[str, Any]:
        assert self.robot is not None and self.pendant is not None
        latch = self.robot.latch
        path = self.robot.stop_path
        last, at = path.last_stop_s, path.last_stop_at
        return {"latched": latch.tripped, "keyed": latch.keyed, "armed": latch.armed,
                "reason": latch.reason if latch.tripped else None,
                "last_stop_us": None if last is None else round(last * 1e6, 1),
                "last_stop_at_s": at,
                "last_stop_by": path.last_stop_by,
                "overtaken_cycles": self.robot.stop_overtaken_cycles,
                **self.pendant.status()}

    async def _api_status(self, params: Any) -> dict[str, Any]:
        status = self._status()
        if self.sim is not None:         # the twin's truth, from the simulator (sim mode only)
            try:
                truth = await asyncio.wait_for(self.sim.truth(), 0.5)
                status["sim"]["true_tip_pose"] = truth["true_tip_pose"]
            except (asyncio.TimeoutError, OSError, RpcError) as exc:
                log.warning("sim.truth_failed", error=str(exc))
        return status

    def _robot(self) -> Robot:
        assert self.robot is not None
        return self.robot

    async def _api_enable(self, params: Any) -> dict[str, Any]:
        robot = self._robot()
        try:
            robot.enable()
        except CommandError as exc:
            raise app_error(ERR_STATE, str(exc)) from None
        await self._wait(lambda: robot.state is not RobotState.ENABLING,
                         self.config.drives.enable_timeout_s + 0.5, signaled=True)
        if robot.state is not RobotState.ENABLED:
            faults = robot.snapshot()["faults"]
            raise app_error(ERR_STATE, f"enable failed, state {robot.state.value}: "
                            + "; ".join(f["message"] for f in faults[-2:]))
        return {"state": robot.state.value}

    async def _api_disable(self, params: Any) -> dict[str, Any]:
        self._robot().disable()
        await self._wait(self._all_disabled, 1.0)
        return {"state": self._robot().state.value}

    async def _api_estop(self, params: Any) -> dict[str, Any]:
        robot = self._robot()
        robot.estop("API estop")                 # the drives are told now; the state follows
        await self._wait(lambda: robot.state is RobotState.ESTOP, 0.5, signaled=True)
        return {"state": robot.state.value}

    async def _api_reset(self, params: Any) -> dict[str, Any]:
        robot = self._robot()
        if robot.state not in (RobotState.ESTOP, RobotState.FAULT):
            return {"state": robot.state.value}
        # An ARM! sent just before (tools/estop arm; desectctl reset) gets 100 ms to arrive.
        await self._wait(robot.latch.may_release, 0.1)
        try:
            robot.request_reset()
        except CommandError as exc:
            raise app_error(ERR_RESET, str(exc)) from None
        await self._wait(lambda: not robot.reset_pending, 1.0)
        if robot.reset_pending:
            robot.cancel_reset()
            raise app_error(ERR_RESET, "cannot reset yet: " + "; ".join(robot.reset_blockers))
        return {"state": robot.state.value}

    async def _api_jog(self, params: Any) -> dict[str, Any]:
        robot = self._robot()
        axis = require(params, "axis", (str, int))
        counts = require(params, "counts", int)
        wait = require(params, "wait", bool, default=False)
        name = self._axis_name(axis)
        try:
            result = robot.jog(name, counts)
        except CommandError as exc:
            code = ERR_LIMIT if "limit" in str(exc) else ERR_STATE
            raise app_error(code, str(exc)) from None
        if wait:
            ax = self.config.axis(name)
            timeout = abs(counts) / (ax.max_velocity * ax.counts_per_unit) + 2.0
            if not await self._wait(lambda: not robot.axis_moving(name), timeout):
                raise app_error(ERR_TIMEOUT, f"{name} did not reach {result['to_counts']}")
            if robot.state is not RobotState.ENABLED:        # it stopped, but was stopped
                raise app_error(ERR_MOTION, f"jog of {name} ended: the robot is "
                                            f"{robot.state.value} ({robot.cause_text()})")
        return result

    def _axis_name(self, axis: str | int) -> str:
        for ax in self.config.axes:
            if axis in (ax.name, ax.node_id):
                return ax.name
        known = ", ".join(a.name for a in self.config.axes)
        raise invalid_params(f"unknown axis {axis!r} (known: {known}, or a node id)")

    async def _api_subscribe(self, params: Any, conn: Any) -> dict[str, Any]:
        self._subscribers.add(conn)
        conn.closed.add_done_callback(lambda _f: self._subscribers.discard(conn))
        return self._status()

    async def _api_sim_fault(self, params: Any) -> dict[str, Any]:
        if self.sim is None:
            raise app_error(ERR_NOT_SIM, "sim.fault is only available in sim mode")
        return await self.sim.fault(params)

    async def _api_sim_load(self, params: Any) -> dict[str, Any]:
        """Sim mode only: burn CPU in a daemon thread (Python, holding the GIL) for
        ``seconds``, so benchmarks can show the cycle and the e-stop under load."""
        if self.sim is None:
            raise app_error(ERR_NOT_SIM, "sim.load is only available in sim mode")
        seconds = require(params, "seconds", float)
        if not 0.0 < seconds <= 600.0:
            raise invalid_params("seconds must be in (0, 600]")
        threading.Thread(target=burn_cpu, args=(seconds,), name="sim-load", daemon=True).start()
        return {"seconds": seconds}

    async def _api_reset_stats(self, params: Any) -> dict[str, Any]:
        assert self.cycle is not None
        self.cycle.reset_stats()
        return {"reset": True}

    async def _api_sim_info(self, params: Any) -> dict[str, Any]:
        if self.sim is None:
            raise app_error(ERR_NOT_SIM, "sim.info is only available in sim mode")
        return await self.sim.info()

    async def _api_sim_clear(self, params: Any) -> dict[str, Any]:
        if self.sim is None:
            raise app_error(ERR_NOT_SIM, "sim.clear is only available in sim mode")
        return await self.sim.clear()
