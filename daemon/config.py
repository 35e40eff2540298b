"""Typed daemon configuration loaded from TOML.

Every key is declared by a dataclass field; an unknown key, a wrong type or an
out-of-range value is a :class:`ConfigError` naming the file and the dotted key,
so a typo can never silently fall back to a default (Klipper's lesson: an option
no code reads is an error).
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal


class ConfigError(ValueError):
    """A configuration file is invalid; the message names the file and key."""


def _spec(default: Any = dataclasses.MISSING, *, lo: float | None = None, hi: float | None = None,
          doc: str = "", factory: Any = dataclasses.MISSING) -> Any:
    """A dataclass field with an allowed numeric range [lo, hi] and a one-line doc."""
    meta = {"lo": lo, "hi": hi, "doc": doc}
    if factory is not dataclasses.MISSING:
        return field(default_factory=factory, metadata=meta)
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class ApiConfig:
    socket: str = _spec("", doc="Unix socket path; empty = $XDG_RUNTIME_DIR/desectd.sock")
    max_request_bytes: int = _spec(1 << 20, lo=1024, hi=64 << 20)


@dataclass(frozen=True)
class BusConfig:
    interface: Literal["socketcan", "socketcand", "virtual"] = _spec("socketcan")
    channel: str = _spec("can0")
    bitrate: int = _spec(1_000_000, lo=10_000, hi=1_000_000)
    host: str = _spec("127.0.0.1", doc="socketcand only")
    port: int = _spec(29536, lo=0, hi=65535, doc="socketcand only; 0 = given by the simulator")
    cycle_hz: float = _spec(250.0, lo=10.0, hi=1000.0)
    cycle_realtime_priority: int = _spec(0, lo=0, hi=99, doc="SCHED_FIFO priority of the cycle "
                                         "thread (needs LimitRTPRIO or CAP_SYS_NICE; refused: "
                                         "logged, normal priority); 0 = normal scheduling")
    reader_realtime_priority: int = _spec(0, lo=0, hi=99, doc="SCHED_FIFO priority of the "
                                          "bus reader thread, which hands the cycle its TPDOs "
                                          "(below the cycle's); 0 = normal scheduling")
    sync_source: Literal["auto", "cycle", "kernel", "external"] = _spec(
        "auto", doc="who sends SYNC: the cycle thread, the kernel's broadcast manager "
                    "(SocketCAN), or another master; auto = kernel on socketcan, else cycle")
    master_node_id: int = _spec(127, lo=1, hi=127)
    master_heartbeat_ms: int = _spec(20, lo=1, hi=1000, doc="the daemon's own heartbeat period")
    consumer_heartbeat_ms: int = _spec(100, lo=10, hi=65535,
                                       doc="written to every drive's 0x1016: the drive stops if "
                                           "the daemon is silent this long")
    node_heartbeat_ms: int = _spec(20, lo=1, hi=65535, doc="each drive's producer period 0x1017")
    node_heartbeat_timeout_ms: int = _spec(100, lo=2, hi=65535,
                                           doc="a drive silent this long is a FAULT")
    sdo_timeout_s: float = _spec(0.3, lo=0.01, hi=10.0)
    tpdo_wait_us: int = _spec(1500, lo=50, hi=100_000,
                              doc="how long a cycle waits for the TPDOs after SYNC")
    stale_cycles_fault: int = _spec(5, lo=1, hi=1000,
                                    doc="consecutive cycles without a TPDO from a node → FAULT")
    overrun_fault: int = _spec(0, lo=0, hi=1_000_000,
                               doc="consecutive overruns that latch FAULT; 0 = only count them")


@dataclass(frozen=True)
class DriveConfig:
    """Settings written to every drive at bring-up and read back."""

    mode: Literal["csp", "pp"] = _spec("csp", doc="pp is the fallback for drives without CSP")
    vendor_id: int = _spec(0x9A, lo=0, hi=0xFFFFFFFF, doc="0x1018:1 expected (Elmo = 0x9A)")
    product_code: int = _spec(-1, lo=-1, hi=0xFFFFFFFF, doc="0x1018:2 expected; -1 = any")
    abort_connection_option: int = _spec(3, lo=1, hi=3,
                                         doc="0x6007: 1 fault, 2 disable voltage, 3 quick stop; "
                                             "0 (no action) is refused")
    comm_error_behaviour: int = _spec(0, lo=0, hi=2, doc="0x1029:1: 0 pre-operational, 2 stopped")
    quick_stop_option: int = _spec(2, lo=0, hi=8, doc="0x605A")
    quick_stop_decel: float = _spec(200.0, lo=0.001, doc="0x6085 in axis units/s^2")
    following_error_window: float = _spec(2.0, lo=0.0, doc="0x6065 in axis units; 0 = off")
    following_error_timeout_ms: int = _spec(50, lo=0, hi=65535, doc="0x6066")
    enable_timeout_s: float = _spec(1.0, lo=0.01, hi=30.0)
    calibration_file: str = _spec("", doc="the axes' zeros (tools/jog); relative to this file; "
                                  "empty = $STATE_DIRECTORY or ~/.local/state/desectbot/"
                                  "calibration.json, with --sim a file for this run only")


@dataclass(frozen=True)
class AxisConfig:
    name: str
    node_id: int = _spec(lo=1, hi=127)
    counts_per_unit: float = _spec(lo=1e-6, hi=1e9)
    min_counts: int = _spec(lo=-(2**31), hi=2**31 - 1)
    max_counts: int = _spec(lo=-(2**31), hi=2**31 - 1)
    max_velocity: float = _spec(lo=1e-6, doc="axis units/s")
    max_acceleration: float = _spec(lo=1e-6, doc="axis units/s^2")
    unit: Literal["mm", "deg"] = _spec("mm")

    def counts(self, units: float) -> int:
        return int(round(units * self.counts_per_unit))


@dataclass(frozen=True)
class EstopConfig:
    """The UDP pendant (CONTRACT.md: e-stop datagrams)."""

    port: int = _spec(7701, lo=0, hi=65535, doc="0 = any free port (tests)")
    bind: str = _spec("127.0.0.1")
    key_file: str = _spec("", doc="64 hex chars; relative to this config file; "
                                  "empty = no key: STOP works, BEAT/ARM! are rejected")
    counter_file: str = _spec("", doc="last accepted counter; empty = "
                                      "$STATE_DIRECTORY or ~/.local/state/desectbot")
    heartbeat_timeout_ms: int = _spec(0, lo=0, hi=60_000, doc="0 = no pendant heartbeat")
    reaction: Literal["quick_stop", "disable_voltage"] = _spec(
        "quick_stop", doc="quick stop ramps down, then torque off at standstill; "
                          "disable_voltage takes the torque off at once")
    realtime_priority: int = _spec(0, lo=0, hi=99, doc="SCHED_FIFO priority of the UDP stop "
                                   "thread (needs LimitRTPRIO or CAP_SYS_NICE; refused: "
                                   "logged, normal priority); 0 = normal scheduling")
    guard_process: bool = _spec(True, doc="STOP answered by a process of its own "
                                "(safety/stopguard.py), out of the daemon's interpreter lock; "
                                "needs a bus other processes can join (not virtual)")


@dataclass(frozen=True)
class SafetyConfig:
    estop: EstopConfig = _spec(factory=EstopConfig)
    blackbox_seconds: float = _spec(10.0, lo=0.5, hi=600.0, doc="cycle history kept")
    following_lag_s: float = _spec(0.05, lo=0.0, hi=1.0,
                                   doc="host following-error bound: drives.following_error_window"
                                       " + |commanded velocity| x this lag")
    following_cycles: int = _spec(5, lo=1, hi=1000, doc="cycles beyond the bound that latch FAULT")
    max_bend_deg: float = _spec(90.0, lo=1.0, hi=180.0, doc="per segment, on every command")
    dome_radius_mm: float = _spec(30.0, lo=1.0, hi=500.0, doc="training dome base radius (paper φ60)")
    dome_height_mm: float = _spec(45.0, lo=1.0, hi=500.0, doc="training dome height (paper 45)")
    redundancy_mm: float = _spec(15.0, lo=0.5, hi=200.0,
                                 doc="tracker vs model tip distance allowed while enabled")
    redundancy_latency_s: float = _spec(0.25, lo=0.01, hi=10.0,
                                        doc="how long a disagreement or a silent tracker lasts "
                                            "before FAULT")
    blackbox_dir: str = _spec("", doc="empty = $STATE_DIRECTORY or ~/.local/state/desectbot, "
                                      "then blackbox/")


@dataclass(frozen=True)
class KinematicsConfig:
    """The nominal constant-curvature model (controllers.kinematics.RobotGeometry), in mm."""

    L1: float = _spec(18.0, lo=1.0, hi=200.0, doc="proximal segment; paper: 18 mm")
    L2: float = _spec(18.0, lo=1.0, hi=200.0, doc="distal segment; paper: 18 mm")
    Lm: float = _spec(5.0, lo=0.0, hi=100.0, doc="rigid mid link; ASSUMED")
    d_t: float = _spec(20.0, lo=0.0, hi=100.0, doc="distal end to the Aurora coil; ASSUMED")
    r1: float = _spec(4.0, lo=0.1, hi=20.0, doc="proximal tendon radius; ASSUMED")
    r2: float = _spec(4.0, lo=0.1, hi=20.0, doc="distal tendon radius; ASSUMED")
    proximal_offset_deg: float = _spec(0.0, lo=-180.0, hi=180.0, doc="paper: pair at 0/90 deg")
    distal_offset_deg: float = _spec(45.0, lo=-180.0, hi=180.0, doc="paper: rotated 45 deg")


@dataclass(frozen=True)
class TrackerConfig:
    """The NDI Aurora on a serial line (sim: the simulator's pty)."""

    enabled: bool = _spec(False)
    port: str = _spec("", doc="serial device; empty with --sim = the simulator's pty")
    baud: int = _spec(115200, lo=9600, hi=1_228_739)
    rate_hz: float = _spec(40.0, lo=1.0, hi=100.0)
    handle: int = _spec(0, lo=0, hi=15, doc="which of the device's handles is the tip sensor")
    registration: str = _spec("", doc="tracker-to-task calibration file, relative to this file")
    realtime_priority: int = _spec(0, lo=0, hi=99, doc="SCHED_FIFO priority of the serial "
                                   "I/O thread (a late poll misses frames: BX returns only the "
                                   "latest); 0 = normal scheduling")


@dataclass(frozen=True)
class ControllersConfig:
    """The controller runner and the built-in controllers (controllers/, daemon/control.py)."""

    active: str = _spec("jacobian", doc="active at start: jacobian, jacobian_cl, mpc or a model")
    runner_hz: float = _spec(50.0, lo=1.0, hi=250.0, doc="the runner's tick; periods are rounded "
                             "to whole ticks")
    runner_realtime_priority: int = _spec(0, lo=0, hi=99, doc="SCHED_FIFO priority of the "
                                          "runner thread (refused: logged, normal priority); "
                                          "0 = normal scheduling")
    jacobian_hz: float = _spec(50.0, lo=1.0, hi=250.0)
    mpc_hz: float = _spec(50.0, lo=1.0, hi=250.0)
    mpc_horizon: int = _spec(10, lo=1, hi=100)
    feedback_gain: float = _spec(0.3, lo=0.01, hi=0.99, doc="fraction of the tracker error "
                                 "integrated per sample (jacobian_cl, hybrid)")
    feedback_max_offset_mm: float = _spec(5.0, lo=0.0, hi=50.0)
    feedback_max_offset_deg: float = _spec(10.0, lo=0.0, hi=90.0)
    feedback_max_rate_mm_s: float = _spec(4.0, lo=0.1, hi=50.0, doc="the offset moves at most "
                                          "this fast (controllers/feedback.py)")
    feedback_max_rate_deg_s: float = _spec(8.0, lo=0.1, hi=90.0, doc="... and turns at most "
                                           "this fast")
    feedback_max_ref_speed_mm_s: float = _spec(8.0, lo=0.0, hi=100.0, doc="the hybrids "
                                               "integrate only while the reference is slower")
    feedback_max_ref_rate_deg_s: float = _spec(30.0, lo=0.0, hi=360.0, doc="... and turns "
                                               "slower than this (task B peaks at 28°/s)")
    deadline_periods: float = _spec(5.0, lo=1.5, hi=100.0, doc="a controller feeding no target "
                                    "for this many of its periods (+0.2 s) latches FAULT")
    models_dir: str = _spec("", doc="ONNX models loaded at start, relative to this file; empty = none")
    move_settle_s: float = _spec(0.3, lo=0.0, hi=10.0, doc="move_to keeps control this long "
                                 "after the reference ends")
    learned_lead_max_s: float = _spec(0.1, lo=0.0, hi=0.2, doc="learned controllers read the "
                                      "reference ahead by the drives' measured lag, up to "
                                      "this; 0 = not at all (controllers/drive_lag.py)")


@dataclass(frozen=True)
class TeleopConfig:
    """Teleoperation with the haptic master (daemon/teleop.py, controllers/teleop.py)."""

    master: Literal["sigma7", "scripted", "replay", "udp"] = _spec(
        "sigma7", doc="backend teleop.start uses when the call names none (hal/haptic)")
    rate_hz: float = _spec(100.0, lo=10.0, hi=1000.0, doc="master read / mapping rate")
    stale_s: float = _spec(0.05, lo=0.005, hi=1.0, doc="a master sample older than this "
                           "disengages (the haptic liveness deadline)")
    scale: float = _spec(0.3, lo=0.2, hi=0.5, doc="0.2, 0.3 or 0.5; changed only while clutched")
    max_step_mm: float = _spec(0.08, lo=0.001, hi=5.0, doc="desired-pose step clamp per step")
    max_step_deg: float = _spec(0.6, lo=0.01, hi=30.0)
    forceps_rate: float = _spec(2.0, lo=0.01, hi=100.0, doc="gripper range per second the "
                                "forceps catch up at")
    forceps_axis: str = _spec("forceps", doc="empty = no forceps")
    forceps_open_counts: int = _spec(90112, doc="forceps counts at a fully open gripper")
    forceps_closed_counts: int = _spec(0)
    wall_stiffness_n_per_mm: float = _spec(0.4, lo=0.0, hi=10.0, doc="boundary spring, per mm "
                                           "of the master beyond the dome")
    wall_damping_n_s_per_mm: float = _spec(0.005, lo=0.0, hi=1.0)
    max_force_n: float = _spec(3.0, lo=0.1, hi=20.0, doc="force feedback clamp")


@dataclass(frozen=True)
class TelemetryConfig:
    """Every cycle to MCAP (daemon/telemetry.py), a decimated live Foxglove view (daemon/live.py)."""

    record: bool = _spec(True, doc="one /control/cycle message per cycle")
    dir: str = _spec("", doc="relative to this file; empty = $STATE_DIRECTORY or "
                             "~/.local/state/desectbot, then recordings/")
    keep_files: int = _spec(0, lo=0, hi=100_000, doc="oldest recordings beyond this many are "
                                                    "deleted at start; 0 = keep all")
    live: bool = _spec(False, doc="Foxglove WebSocket server on 127.0.0.1")
    live_port: int = _spec(8765, lo=0, hi=65535, doc="0 = any free port (status tells it)")
    live_hz: float = _spec(25.0, lo=0.1, hi=250.0, doc="decimated rate of the live view")


@dataclass(frozen=True)
class SimConfig:
    """What ``desectd --sim`` asks of the simulator it starts."""

    seed: int = _spec(0, lo=0, hi=2**32 - 1)
    start_timeout_s: float = _spec(20.0, lo=1.0, hi=300.0)
    twin_params: str = _spec("", doc="digital-twin parameters, relative to this file; "
                                     "empty = the bundled config/twin.toml")
    twin_rate_hz: float = _spec(100.0, lo=5.0, hi=1000.0, doc="how often the twin is stepped")
    hub_realtime_priority: int = _spec(0, lo=0, hi=99, doc="SCHED_FIFO priority of the "
                                       "simulated bus (its own process, hal/sim/hubprocess.py)"
                                       "; 0 = normal scheduling")
    drives_realtime_priority: int = _spec(0, lo=0, hi=99, doc="SCHED_FIFO priority of the "
                                          "simulated drives' bus reader, which answers SYNC "
                                          "(their clock one below): a loaded machine delays "
                                          "their answers no more than hardware's; 0 = normal")


@dataclass(frozen=True)
class Config:
    axes: tuple[AxisConfig, ...]
    bus: BusConfig = _spec(factory=BusConfig)
    drives: DriveConfig = _spec(factory=DriveConfig)
    api: ApiConfig = _spec(factory=ApiConfig)
    safety: SafetyConfig = _spec(factory=SafetyConfig)
    tracker: TrackerConfig = _spec(factory=TrackerConfig)
    kinematics: KinematicsConfig = _spec(factory=KinematicsConfig)
    controllers: ControllersConfig = _spec(factory=ControllersConfig)
    telemetry: TelemetryConfig = _spec(factory=TelemetryConfig)
    teleop: TeleopConfig = _spec(factory=TeleopConfig)
    sim: SimConfig = _spec(factory=SimConfig)
    log_level: Literal["debug", "info", "warning", "error"] = _spec("info")
    source: str = field(default="<memory>", metadata={"internal": True})

    @property
    def cycle_period_s(self) -> float:
        return 1.0 / self.bus.cycle_hz

    def resolve(self, path: str) -> Path:
        """A path from this file, relative to the folder the file is in."""
        p = Path(path).expanduser()
        return p if p.is_absolute() else Path(self.source).parent / p

    @property
    def sync_source(self) -> str:
        """The resolved SYNC source ("auto" decided by the interface)."""
        if self.bus.sync_source != "auto":
            return self.bus.sync_source
        return "kernel" if self.bus.interface == "socketcan" else "cycle"

    def axis(self, name: str) -> AxisConfig:
        for ax in self.axes:
            if ax.name == name:
                return ax
        raise KeyError(name)


def _check_scalar(value: Any, tp: Any, where: str) -> Any:
    """Check one value against a field type; ints are accepted where floats are."""
    if typing.get_origin(tp) is Literal:
        if value not in typing.get_args(tp):
            allowed = ", ".join(repr(a) for a in typing.get_args(tp))
            raise ConfigError(f"{where}: {value!r} is not one of {allowed}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(f"{where}: must be finite, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    raise TypeError(f"unsupported config type {tp!r} at {where}")  # a bug in this module


def out_of_range(f: dataclasses.Field[Any], value: float) -> tuple[Any, Any] | None:
    """The field's allowed [lo, hi] when ``value`` lies outside it, else None (also for tools
    that set a value without a file, so they accept only what a config file could say)."""
    lo, hi = f.metadata.get("lo"), f.metadata.get("hi")
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        return lo, hi
    return None


def _key(source: str, prefix: str, name: str) -> str:
    return f"{source}: {prefix}.{name}" if prefix else f"{source}: {name}"


def _build(cls: type, data: Any, source: str, prefix: str = "") -> Any:
    """Build dataclass ``cls`` from a TOML table; errors name ``source`` and the dotted key."""
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: {prefix or '<top>'}: expected a table, got {data!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if not f.metadata.get("internal")}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(f"{_key(source, prefix, unknown[0])}: unknown key "
                          f"(known here: {', '.join(sorted(fields))})")
    kwargs: dict[str, Any] = {}
    for name, f in fields.items():
        where = _key(source, prefix, name)
        dotted = f"{prefix}.{name}" if prefix else name
        if name not in data:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise ConfigError(f"{where}: missing required key")
            continue
        tp, value = hints[name], data[name]
        if dataclasses.is_dataclass(tp):
            kwargs[name] = _build(tp, value, source, dotted)
        elif typing.get_origin(tp) is tuple:
            if not isinstance(value, list):
                raise ConfigError(f"{where}: expected an array of tables")
            item_tp = typing.get_args(tp)[0]
            kwargs[name] = tuple(_build(item_tp, v, source, f"{dotted}[{i}]")
                                 for i, v in enumerate(value))
        else:
            value = _check_scalar(value, tp, where)
            bounds = out_of_range(f, value)
            if bounds is not None:
                raise ConfigError(f"{where}: {value!r} is outside [{bounds[0]}, {bounds[1]}]")
            kwargs[name] = value
    return cls(**kwargs)


def _check_consistency(cfg: Config, where: str) -> None:
    """Cross-field rules that a single field's range cannot express."""
    if not cfg.axes:
        raise ConfigError(f"{where}: axes: at least one axis is required")
    names = [a.name for a in cfg.axes]
    ids = [a.node_id for a in cfg.axes]
    for label, values in (("name", names), ("node_id", ids)):
        dup = {v for v in values if values.count(v) > 1}
        if dup:
            raise ConfigError(f"{where}: axes: duplicate {label} {sorted(dup)[0]!r}")
    if cfg.bus.master_node_id in ids:
        raise ConfigError(f"{where}: bus.master_node_id: {cfg.bus.master_node_id} is also an axis node id")
    for i, ax in enumerate(cfg.axes):
        if ax.min_counts >= ax.max_counts:
            raise ConfigError(f"{where}: axes[{i}].min_counts: must be below max_counts ({ax.name})")
    period_ms = 1000.0 / cfg.bus.cycle_hz
    if cfg.bus.consumer_heartbeat_ms <= 2 * cfg.bus.master_heartbeat_ms:
        raise ConfigError(f"{where}: bus.consumer_heartbeat_ms: must exceed twice "
                          f"bus.master_heartbeat_ms ({cfg.bus.master_heartbeat_ms})")
    if cfg.bus.node_heartbeat_timeout_ms <= cfg.bus.node_heartbeat_ms:
        raise ConfigError(f"{where}: bus.node_heartbeat_timeout_ms: must exceed bus.node_heartbeat_ms")
    if cfg.sim.twin_params and not cfg.resolve(cfg.sim.twin_params).is_file():
        raise ConfigError(f"{where}: sim.twin_params: {cfg.resolve(cfg.sim.twin_params)} "
                          "does not exist")
    if cfg.tracker.enabled:
        reg = cfg.tracker.registration
        if not reg or not cfg.resolve(reg).is_file():
            raise ConfigError(f"{where}: tracker.registration: a registration file is required "
                              f"when the tracker is enabled ({cfg.resolve(reg) if reg else 'none'})")
    key_file = cfg.safety.estop.key_file
    if key_file and not cfg.resolve(key_file).is_file():
        raise ConfigError(f"{where}: safety.estop.key_file: {cfg.resolve(key_file)} does not exist")
    if cfg.bus.sync_source == "kernel" and cfg.bus.interface != "socketcan":
        raise ConfigError(f"{where}: bus.sync_source: 'kernel' needs interface 'socketcan'")
    if cfg.bus.tpdo_wait_us / 1000.0 >= period_ms:
        raise ConfigError(f"{where}: bus.tpdo_wait_us: must be shorter than the cycle ({period_ms:.3f} ms)")


def parse_config(data: dict[str, Any], source: str = "<memory>") -> Config:
    """Validate a parsed TOML document into a :class:`Config`."""
    cfg = dataclasses.replace(_build(Config, data, source), source=source)
    _check_consistency(cfg, source)
    return cfg


def load_config(path: str | Path) -> Config:
    """Read and validate a TOML file; every problem is a ConfigError naming the file."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read: {exc.strerror}") from None
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from None
    return parse_config(data, str(p))


def repo_root() -> Path:
    """The source tree root (config/ lives there in an editable install)."""
    return Path(__file__).resolve().parent.parent


def twin_params_path(cfg: Config) -> Path:
    return cfg.resolve(cfg.sim.twin_params) if cfg.sim.twin_params \
        else repo_root() / "config" / "twin.toml"


def default_sim_config_path() -> Path:
    return repo_root() / "config" / "sim.toml"


__all__ = ["ApiConfig", "AxisConfig", "BusConfig", "Config", "ConfigError", "DriveConfig",
           "EstopConfig", "KinematicsConfig", "SafetyConfig", "SimConfig", "TrackerConfig", "load_config", "parse_config", "default_sim_config_path", "repo_root"]
