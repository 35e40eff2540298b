"""A programmable haptic master for simulation and tests: a script, a live operator, tremor.

Why: teleoperation has to be tested (and the peg-transfer evaluation run) without a Sigma.7 and
without a person. The script is a list of segments evaluated against the time since ``open()``
(not against the number of reads, so the result does not depend on the daemon's rate):

* :class:`Reach` - minimum-jerk move to a position (mm) and/or orientation over ``duration_s``
  (``s = 10 tau^3 - 15 tau^4 + 6 tau^5``: zero velocity and acceleration at both ends, the
  profile of a human point-to-point reach, Flash & Hogan 1985);
* :class:`Hold` - stay;
* :class:`Clutch`, :class:`Presence`, :class:`Buttons` - instantaneous changes;
* :class:`Gripper` - set (or ramp, minimum-jerk) the opening.

After the last segment the device holds the final state. An ``operator`` callable can take over
any field live: it gets ``(t, previous_sample)`` (``t`` in s since open; the sample this master
returned last, so the operator "sees" where the handle is) and returns an
:class:`OperatorInput`; the fields it leaves ``None`` come from the script. A closed-loop
scripted surgeon (peg transfer) reads the tracker and returns the next handle position here.

Hand tremor (optional): per axis a sum of sinusoids with frequencies drawn uniformly in
``tremor_band_hz`` (8-12 Hz, physiological tremor) and random phases, scaled to an RMS of
``tremor_mm`` per axis. It is a function of time only, so it is deterministic for a seed, and it
is added only while the operator is present. Forces sent are kept in :attr:`forces`.
"""

from __future__ import annotations

import bisect
import math
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from controllers.trajectory import min_jerk
from hal.haptic.base import (
    DEFAULT_MAX_FORCE_N, DEFAULT_MAX_GRIPPER_FORCE_N, Clock, FloatArray, HapticSample,
    SimulatedMaster, slerp, unit_quaternion,
)

__all__ = [
    "Reach", "Hold", "Clutch", "Gripper", "Presence", "Buttons", "Segment", "OperatorInput",
    "Operator", "ScriptedMaster", "min_jerk", "parse_script",
]


def _duration(v: float, what: str) -> float:
    d = float(v)
    if not (math.isfinite(d) and d >= 0.0):
        raise ValueError(f"{what}.duration_s must be finite and >= 0, not {v!r}")
    return d


@dataclass(frozen=True)
class Reach:
    """Minimum-jerk move to ``position`` (mm) and/or ``rotation`` ([w,x,y,z]) in ``duration_s``.
    ``relative``: ``position`` is an offset from where the segment starts."""

    duration_s: float
    position: Sequence[float] | None = None
    rotation: Sequence[float] | None = None
    relative: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "duration_s", _duration(self.duration_s, "reach"))
        if self.position is None and self.rotation is None:
            raise ValueError("reach needs a position, a rotation or both")
        if self.position is not None:
            p = np.asarray(self.position, dtype=float)
            if p.shape != (3,) or not np.all(np.isfinite(p)):
                raise ValueError(f"reach.position must be 3 finite numbers (mm): {self.position!r}")
            object.__setattr__(self, "position", tuple(p.tolist()))
        if self.rotation is not None:
            object.__setattr__(self, "rotation", tuple(unit_quaternion(self.rotation).tolist()))


@dataclass(frozen=True)
class Hold:
    """Stay where the previous segment ended."""

    duration_s: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "duration_s", _duration(self.duration_s, "hold"))


@dataclass(frozen=True)
class Clutch:
    """Press (or release) the clutch."""

    pressed: bool = True
    duration_s = 0.0


@dataclass(frozen=True)
class Presence:
    """The operator leaves (``present=False``) or returns."""

    present: bool
    duration_s = 0.0


@dataclass(frozen=True)
class Buttons:
    """Set the raw button mask."""

    mask: int
    duration_s = 0.0

    def __post_init__(self) -> None:
        if not 0 <= int(self.mask) < 2**32:
            raise ValueError(f"buttons.mask must fit in 32 bits: {self.mask!r}")


@dataclass(frozen=True)
class Gripper:
    """Set the gripper opening (0 closed .. 1 open), ramped (minimum-jerk) over ``duration_s``."""

    opening: float
    duration_s: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 <= float(self.opening) <= 1.0:
            raise ValueError(f"gripper.opening must be in [0, 1]: {self.opening!r}")
        object.__setattr__(self, "duration_s", _duration(self.duration_s, "gripper"))


Segment = Reach | Hold | Clutch | Presence | Buttons | Gripper
_OPS: dict[str, type] = {"reach": Reach, "hold": Hold, "clutch": Clutch, "presence": Presence,
                         "buttons": Buttons, "gripper": Gripper}


def parse_script(items: Iterable[Segment | Mapping[str, Any]]) -> list[Segment]:
    """Segments from objects or dicts (config files, JSON): ``{"op": "reach", "position":
    [x, y, z], "duration_s": 2}``, ``{"op": "clutch", "pressed": true}``, ..."""
    out: list[Segment] = []
    for i, item in enumerate(items):
        if isinstance(item, tuple(_OPS.values())):
            out.append(item)  # type: ignore[arg-type]
            continue
        if not isinstance(item, Mapping) or "op" not in item:
            raise ValueError(f"script[{i}]: expected a segment or a dict with 'op', got {item!r}")
        args = dict(item)
        op = args.pop("op")
        cls = _OPS.get(op)
        if cls is None:
            raise ValueError(f"script[{i}]: unknown op {op!r}; ops: {', '.join(_OPS)}")
        allowed = {f.name for f in fields(cls)}
        unknown = set(args) - allowed
        if unknown:
            raise ValueError(f"script[{i}] ({op}): unknown keys {sorted(unknown)}; "
                             f"allowed: {sorted(allowed)}")
        try:
            out.append(cls(**args))
        except TypeError as exc:
            raise ValueError(f"script[{i}] ({op}): {exc}") from None
    return out


@dataclass(frozen=True)
class OperatorInput:
    """What the live operator does to the handle; ``None`` fields follow the script."""

    position: ArrayLike | None = None
    rotation: ArrayLike | None = None
    gripper: float | None = None
    clutch: bool | None = None
    operator_present: bool | None = None
    buttons: int | None = None


Operator = Callable[[float, HapticSample], OperatorInput | None]


@dataclass(frozen=True)
class _State:
    position: FloatArray
    rotation: FloatArray
    gripper: float
    buttons: int
    present: bool
    clutch: bool


@dataclass(frozen=True)
class _Span:
    t0: float
    t1: float
    segment: Segment
    before: _State
    after: _State


def _apply(seg: Segment, s: _State) -> _State:
    """The state at the end of ``seg``, started from ``s``."""
    if isinstance(seg, Reach):
        p = s.position
        if seg.position is not None:
            p = s.position + np.asarray(seg.position) if seg.relative else np.asarray(seg.position)
        q = s.rotation if seg.rotation is None else np.asarray(seg.rotation)
        return replace(s, position=np.asarray(p, dtype=float), rotation=q)
    if isinstance(seg, Clutch):
        return replace(s, clutch=bool(seg.pressed))
    if isinstance(seg, Presence):
        return replace(s, present=bool(seg.present))
    if isinstance(seg, Buttons):
        return replace(s, buttons=int(seg.mask))
    if isinstance(seg, Gripper):
        return replace(s, gripper=float(seg.opening))
    return s                                             # Hold


def _between(a: _State, after: _State, seg: Segment, s: float) -> _State:
    """The state a fraction ``s`` (already min-jerk shaped) through ``seg``, started at ``a``."""
    if isinstance(seg, Reach):
        return replace(a, position=a.position + s * (after.position - a.position),
                       rotation=slerp(a.rotation, after.rotation, s))
    if isinstance(seg, Gripper):
        return replace(a, gripper=a.gripper + s * (after.gripper - a.gripper))
    return a


class ScriptedMaster(SimulatedMaster):
    """Simulated master driven by a script, an optional live ``operator`` and optional tremor.

    ``clock`` (default ``time.monotonic``) is injectable: tests step a fake clock instead of
    sleeping. :meth:`at` evaluates the script (with tremor) at a script time without reading.
    """

    kind = "scripted"

    def __init__(self, script: Iterable[Segment | Mapping[str, Any]] = (), *,
                 start_position: Sequence[float] = (0.0, 0.0, 0.0),
                 start_rotation: Sequence[float] = (1.0, 0.0, 0.0, 0.0),
                 start_gripper: float = 1.0, operator_present: bool = True,
                 clutch: bool = False, buttons: int = 0,
                 operator: Operator | None = None, tremor_mm: float = 0.0,
                 tremor_band_hz: tuple[float, float] = (8.0, 12.0), tremor_terms: int = 16,
                 seed: int = 0, name: str = "scripted", max_force_n: float = DEFAULT_MAX_FORCE_N,
                 max_gripper_force_n: float = DEFAULT_MAX_GRIPPER_FORCE_N,
                 force_log_size: int = 100_000, clock: Clock = time.monotonic) -> None:
        super().__init__(name=name, max_force_n=max_force_n,
                         max_gripper_force_n=max_gripper_force_n,
                         force_log_size=force_log_size, clock=clock)
        start = _State(np.asarray(start_position, dtype=float).reshape(3),
                       unit_quaternion(start_rotation), float(start_gripper), int(buttons),
                       bool(operator_present), bool(clutch))
        if not (np.all(np.isfinite(start.position)) and 0.0 <= start.gripper <= 1.0):
            raise ValueError("start_position must be finite and start_gripper in [0, 1]")
        self.script = parse_script(script)
        self.operator = operator
        self._start = start
        self._spans: list[_Span] = []
        t, state = 0.0, start
        for seg in self.script:
            after = _apply(seg, state)
            self._spans.append(_Span(t, t + seg.duration_s, seg, state, after))
            t, state = t + seg.duration_s, after
        self._t0s = [sp.t0 for sp in self._spans]
        self._final = state
        self.duration_s = t
        self._tremor = self._tremor_terms(tremor_mm, tremor_band_hz, tremor_terms, seed)
        self._t_open: float | None = None
        self._previous: HapticSample | None = None

    @staticmethod
    def _tremor_terms(rms_mm: float, band: tuple[float, float], n: int,
                      seed: int) -> tuple[FloatArray, FloatArray, float] | None:
        rms = float(rms_mm)
        if not (math.isfinite(rms) and rms >= 0.0):
            raise ValueError(f"tremor_mm must be finite and >= 0: {rms_mm!r}")
        lo, hi = float(band[0]), float(band[1])
        if not (0.0 < lo <= hi) or n < 1:
            raise ValueError(f"tremor_band_hz must be 0 < lo <= hi, tremor_terms >= 1: {band}, {n}")
        if rms == 0.0:
            return None
        rng = np.random.default_rng(seed)
        freqs = rng.uniform(lo, hi, size=(3, n))
        phases = rng.uniform(0.0, 2.0 * math.pi, size=(3, n))
        amplitude = rms * math.sqrt(2.0 / n)         # n sinusoids of amplitude a: RMS a*sqrt(n/2)
        return 2.0 * math.pi * freqs, phases, amplitude

    # -- evaluation ------------------------------------------------------------------------

    def tremor(self, t: float) -> FloatArray:
        """The tremor displacement (mm, (3,)) at script time ``t``."""
        if self._tremor is None:
            return np.zeros(3)
        omega, phase, amp = self._tremor
        return amp * np.sin(omega * t + phase).sum(axis=1)

    def _state(self, t: float) -> _State:
        i = bisect.bisect_right(self._t0s, t) - 1
        if i < 0:
            return self._start
        span = self._spans[i]
        if t >= span.t1:
            return span.after
        s = min_jerk((t - span.t0) / (span.t1 - span.t0))
        return _between(span.before, span.after, span.segment, s)

    def at(self, t: float, *, stamp: float | None = None) -> HapticSample:
        """The scripted sample at script time ``t`` s (tremor included, no operator)."""
        st = self._state(t)
        p = st.position + self.tremor(t) if st.present else st.position
        return HapticSample(t if stamp is None else stamp, p, st.rotation, st.gripper,
                            st.buttons, st.present, st.clutch, True)

    @property
    def script_time(self) -> float:
        """Seconds since open (0 before)."""
        return 0.0 if self._t_open is None else self.clock() - self._t_open

    @property
    def finished(self) -> bool:
        """The script has run to its end (the device now holds the final state)."""
        return self._t_open is not None and self.script_time >= self.duration_s

    # -- HapticMaster ----------------------------------------------------------------------

    def _open(self) -> None:
        self._t_open = self.clock()
        self._previous = None

    def _read(self) -> HapticSample:
        now = self.clock()
        assert self._t_open is not None
        t = now - self._t_open
        sample = self.at(t, stamp=now)
        if self.operator is not None:
            cmd = self.operator(t, self._previous if self._previous is not None else sample)
            if cmd is not None:
                sample = self._override(sample, cmd, t)
        self._previous = sample
        return sample

    def _override(self, s: HapticSample, cmd: OperatorInput, t: float) -> HapticSample:
        present = s.operator_present if cmd.operator_present is None else bool(cmd.operator_present)
        position = s.position
        if cmd.position is not None:
            position = np.asarray(cmd.position, dtype=float) + (self.tremor(t) if present else 0.0)
        rotation = s.rotation if cmd.rotation is None else unit_quaternion(cmd.rotation)
        gripper = s.gripper if cmd.gripper is None else min(1.0, max(0.0, float(cmd.gripper)))
        return HapticSample(s.t, position, rotation, gripper,
                            s.buttons if cmd.buttons is None else int(cmd.buttons), present,
                            s.clutch if cmd.clutch is None else bool(cmd.clutch), True)

    def status(self) -> dict[str, Any]:
        st = super().status()
        st.update(script_time_s=self.script_time, duration_s=self.duration_s,
                  finished=self.finished, forces_received=self.forces.total)
        return st
