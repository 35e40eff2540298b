"""The haptic master interface: one sample type, one base class, the force limit in one place.

Why one place: the daemon renders the workspace boundary as a clamped spring-damper force, and a
bug there (a NaN from a singular Jacobian, a gain typed in N/mm instead of N/m) must never reach
the operator's hand. :meth:`HapticMaster.set_force` checks and clamps once, for every backend;
a backend only ever sees finite, clamped values in :meth:`HapticMaster._apply_force`.

Conventions (every backend, the UDP datagrams and the recording format share them):

* ``position``: mm, in the device's own frame (no camera or robot mapping: that is the teleop
  layer's job, so a recording can be re-mapped later).
* ``rotation``: unit quaternion ``[w, x, y, z]`` with ``w >= 0``, device frame; the same order as
  the tracker and the kinematics (:func:`controllers.kinematics.quaternion_to_matrix`).
  :attr:`HapticSample.matrix` gives the 3x3 matrix.
* ``gripper``: opening, 0 = closed, 1 = fully open (each backend maps its own range onto it).
* ``buttons``: raw bitmask, bit i = button i, as the device reports it.
* ``t``: ``time.monotonic()`` (or the backend's injected clock) when the sample was taken.
"""

from __future__ import annotations

import collections
import math
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar, Self

import numpy as np
from numpy.typing import ArrayLike, NDArray

from controllers.kinematics import quaternion_to_matrix

__all__ = [
    "DEFAULT_MAX_FORCE_N", "DEFAULT_MAX_GRIPPER_FORCE_N", "IDENTITY_QUATERNION",
    "HapticUnavailable", "HapticSample", "ForceRecord", "ForceLog", "HapticMaster",
    "SimulatedMaster",
    "Clock", "unit_quaternion", "slerp",
]

FloatArray = NDArray[np.float64]
Clock = Callable[[], float]

DEFAULT_MAX_FORCE_N = 5.0           # well under a Sigma.7's 20 N; the boundary spring is a cue
DEFAULT_MAX_GRIPPER_FORCE_N = 2.0   # the Sigma.7's gripper can do ~8 N
IDENTITY_QUATERNION: FloatArray = np.array([1.0, 0.0, 0.0, 0.0])
IDENTITY_QUATERNION.setflags(write=False)
_ZERO3: FloatArray = np.zeros(3)
_ZERO3.setflags(write=False)


class HapticUnavailable(RuntimeError):
    """A backend cannot run here (SDK or device missing); the message says what to install."""


def unit_quaternion(q: ArrayLike) -> FloatArray:
    """``q`` normalised, with ``w >= 0``; ValueError for a wrong shape, non-finite or zero."""
    a = np.asarray(q, dtype=float)
    if a.shape != (4,):
        raise ValueError(f"a quaternion needs 4 numbers [w, x, y, z], got shape {a.shape}")
    n = float(np.linalg.norm(a))
    if not math.isfinite(n) or n < 1e-9:
        raise ValueError(f"quaternion must be finite and non-zero: {a.tolist()}")
    a = a / n
    return -a if a[0] < 0.0 else a


def slerp(q0: ArrayLike, q1: ArrayLike, s: float) -> FloatArray:
    """Spherical interpolation of unit quaternions along the shorter arc (s in [0, 1])."""
    a, b = unit_quaternion(q0), unit_quaternion(q1)
    d = float(np.dot(a, b))
    if d < 0.0:
        b, d = -b, -d
    if d > 0.9995:                                  # nearly equal: lerp is exact enough
        return unit_quaternion(a + s * (b - a))
    theta = math.acos(min(1.0, d))
    return unit_quaternion((math.sin((1 - s) * theta) * a + math.sin(s * theta) * b)
                           / math.sin(theta))


def _frozen(a: ArrayLike, shape: tuple[int, ...], what: str) -> FloatArray:
    arr = np.array(a, dtype=float)
    if arr.shape != shape:
        raise ValueError(f"{what} must have shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{what} must be finite: {arr.tolist()}")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class HapticSample:
    """One reading of the master. Use the pose only when ``valid``; ``reason`` says why not
    (``closed``, ``no_data``, ``stale``, ``ended``, ``device_error``, ``sender_invalid``).
    Arrays are copied and read-only; every number is finite (an invalid sample carries the
    origin and the identity rotation, never a substitute of the last good pose)."""

    t: float
    position: FloatArray            # (3,) mm, device frame
    rotation: FloatArray            # (4,) unit quaternion [w, x, y, z], w >= 0
    gripper: float                  # opening, 0 closed .. 1 open
    buttons: int                    # bit i = button i
    operator_present: bool          # presence / dead-man switch
    clutch: bool                    # clutch pedal or button pressed
    valid: bool
    reason: str | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "position", _frozen(self.position, (3,), "position"))
        object.__setattr__(self, "rotation", _frozen(self.rotation, (4,), "rotation"))
        g = float(self.gripper)
        if not math.isfinite(g):
            raise ValueError(f"gripper must be finite: {g}")
        object.__setattr__(self, "gripper", g)
        object.__setattr__(self, "buttons", int(self.buttons))

    @classmethod
    def invalid(cls, t: float, reason: str) -> HapticSample:
        """A sample that carries nothing but its time and why it is not valid."""
        return cls(t, _ZERO3, IDENTITY_QUATERNION, 0.0, 0, False, False, False, reason)

    @property
    def matrix(self) -> FloatArray:
        """The rotation as a 3x3 matrix (device frame)."""
        return quaternion_to_matrix(self.rotation)

    def to_dict(self) -> dict[str, Any]:
        """Plain types, for telemetry and status."""
        return {"t": self.t, "position_mm": self.position.tolist(),
                "rotation_wxyz": self.rotation.tolist(), "gripper": self.gripper,
                "buttons": self.buttons, "operator_present": self.operator_present,
                "clutch": self.clutch, "valid": self.valid, "reason": self.reason}


@dataclass(frozen=True)
class ForceRecord:
    """A force a backend was actually given (after the check and the clamp)."""

    t: float
    force: FloatArray               # (3,) N
    gripper_force: float            # N


@dataclass
class ForceLog:
    """The forces a simulated backend was sent, newest last, bounded (1 kHz for hours)."""

    maxlen: int = 100_000
    records: collections.deque[ForceRecord] = field(init=False)
    total: int = 0

    def __post_init__(self) -> None:
        self.records = collections.deque(maxlen=self.maxlen)

    def append(self, t: float, force: FloatArray, gripper_force: float) -> None:
        self.records.append(ForceRecord(t, force.copy(), gripper_force))
        self.total += 1

    def __len__(self) -> int:
        return len(self.records)

    def __getitem__(self, i: int) -> ForceRecord:
        return self.records[i]

    @property
    def last(self) -> ForceRecord | None:
        return self.records[-1] if self.records else None


def _positive(value: float, what: str) -> float:
    v = float(value)
    if not (math.isfinite(v) and v > 0.0):
        raise ValueError(f"{what} must be a finite number > 0, not {value!r}")
    return v


class HapticMaster(ABC):
    """A haptic master: ``open()``, ``read()`` at the teleop rate, ``set_force()``, ``close()``.

    ``read()`` never blocks for long (it is called from the daemon's teleop thread at
    200-1000 Hz) and never raises for a device problem: it returns an invalid sample with a
    reason. ``set_force(f, fg)`` clamps ``|f|`` to ``max_force_n`` (direction kept) and ``fg``
    to ``+-max_gripper_force_n``; a non-finite value sends zero instead (counted in
    ``counts["forces_rejected"]``). ``close()`` sends zero force first. ``last_sample_time``
    is the time of the newest valid sample, for the liveness registry. A context manager
    opens and closes.

    Subclasses implement ``_open``, ``_read``, ``_apply_force`` (values already safe) and
    ``_close``.
    """

    kind: ClassVar[str] = "abstract"

    def __init__(self, *, name: str, max_force_n: float = DEFAULT_MAX_FORCE_N,
                 max_gripper_force_n: float = DEFAULT_MAX_GRIPPER_FORCE_N,
                 clock: Clock = time.monotonic) -> None:
        self.name = name
        self.max_force_n = _positive(max_force_n, "max_force_n")
        self.max_gripper_force_n = _positive(max_gripper_force_n, "max_gripper_force_n")
        self.clock = clock
        self.last_sample_time: float | None = None
        self.last_force: FloatArray = np.zeros(3)
        self.last_gripper_force = 0.0
        self.counts: collections.Counter[str] = collections.Counter()
        self._open_flag = False
        self._closed = False

    # -- the interface ---------------------------------------------------------------------

    @property
    def is_open(self) -> bool:
        return self._open_flag

    def open(self) -> Self:
        """Connect (idempotent while open). A closed master is not reopened: make a new one."""
        if self._closed:
            raise RuntimeError(f"haptic master {self.name!r} is closed; create a new one")
        if not self._open_flag:
            self._open()
            self._open_flag = True
        return self

    def read(self) -> HapticSample:
        """The latest sample (invalid with ``reason="closed"`` when not open)."""
        if not self._open_flag:
            return HapticSample.invalid(self.clock(), "closed")
        sample = self._read()
        if sample.valid:
            self.last_sample_time = sample.t
        return sample

    def set_force(self, force_n: ArrayLike, gripper_force_n: float = 0.0) -> FloatArray:
        """Render ``force_n`` (3,) N and a gripper force (N); returns the force actually sent.

        Non-finite input sends zero. A wrong shape is a bug: zero is sent, then ValueError.
        """
        try:
            f = np.array(force_n, dtype=float).reshape(3)
        except (TypeError, ValueError):
            self._send(np.zeros(3), 0.0)
            self.counts["forces_rejected"] += 1
            raise ValueError(f"force must be 3 numbers (N), got {force_n!r}") from None
        f, g = self.limit_force(f, gripper_force_n)
        self._send(f, g)
        return f

    def limit_force(self, force_n: FloatArray, gripper_force_n: float) -> tuple[FloatArray, float]:
        """The check and the clamp of :meth:`set_force`, without sending (counts updated)."""
        try:
            g = float(gripper_force_n)
        except (TypeError, ValueError):
            g = math.nan
        if not (np.all(np.isfinite(force_n)) and math.isfinite(g)):
            self.counts["forces_rejected"] += 1
            return np.zeros(3), 0.0
        f = np.array(force_n, dtype=float)
        norm = float(np.linalg.norm(f))
        if norm > self.max_force_n:
            f *= self.max_force_n / norm
            self.counts["forces_clamped"] += 1
        if abs(g) > self.max_gripper_force_n:
            g = math.copysign(self.max_gripper_force_n, g)
            self.counts["forces_clamped"] += 1
        return f, g

    def close(self) -> None:
        """Zero force, then disconnect. Safe to call twice."""
        if self._open_flag:
            try:
                self._send(np.zeros(3), 0.0)
            finally:
                self._open_flag = False
                self._closed = True          # also when the backend's close raises
                self._close()
        self._closed = True

    def status(self) -> dict[str, Any]:
        """For the daemon's status object: identity, liveness, the last force, counters."""
        return {"name": self.name, "kind": self.kind, "open": self._open_flag,
                "last_sample_time": self.last_sample_time,
                "force_n": self.last_force.tolist(), "gripper_force_n": self.last_gripper_force,
                "max_force_n": self.max_force_n, "counts": dict(self.counts)}

    def __enter__(self) -> Self:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- for subclasses --------------------------------------------------------------------

    def _send(self, f: FloatArray, g: float) -> None:
        self.last_force, self.last_gripper_force = f, g
        if self._open_flag:
            self._apply_force(f, g)

    @abstractmethod
    def _open(self) -> None: ...

    @abstractmethod
    def _read(self) -> HapticSample: ...

    @abstractmethod
    def _apply_force(self, force_n: FloatArray, gripper_force_n: float) -> None: ...

    @abstractmethod
    def _close(self) -> None: ...


class SimulatedMaster(HapticMaster):
    """A master with no device behind it (scripted, replay): the forces it is sent are kept
    in :attr:`forces` so tests and evaluations can check what the operator would feel."""

    def __init__(self, *, name: str, max_force_n: float = DEFAULT_MAX_FORCE_N,
                 max_gripper_force_n: float = DEFAULT_MAX_GRIPPER_FORCE_N,
                 force_log_size: int = 100_000, clock: Clock = time.monotonic) -> None:
        super().__init__(name=name, max_force_n=max_force_n,
                         max_gripper_force_n=max_gripper_force_n, clock=clock)
        self.forces = ForceLog(force_log_size)

    def _apply_force(self, force_n: FloatArray, gripper_force_n: float) -> None:
        self.forces.append(self.clock(), force_n, gripper_force_n)

    def _close(self) -> None:
        pass
