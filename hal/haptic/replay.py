"""Recordings of a haptic master: the file format, an atomic writer, and replay in real time.

Why: a session's operator input is the one thing a simulator cannot make up. Recorded, it
re-drives the whole teleop stack offline (a regression fixture), and a recording from the cart
can be replayed against the simulated robot.

Format (JSON Lines, UTF-8; ``.gz`` suffix: gzip-compressed). Line 1 is a header::

    {"format": "desectbot.haptic", "version": 1, "source": "sigma7", "created": "...Z", ...}

then one object per line, in time order, either a sample or a force sent to the master::

    {"t": 0.001, "p": [x, y, z], "q": [w, x, y, z], "g": 0.8, "b": 1, "op": true,
     "cl": false, "v": true}                       (+ "r": reason when "v" is false)
    {"t": 0.002, "f": [fx, fy, fz], "fg": 0.0}

``t``: seconds since the first sample (monotonic clock); ``p`` mm, ``q`` unit quaternion
[w, x, y, z], ``g`` gripper opening 0..1, ``b`` button mask, ``op`` operator present, ``cl``
clutch, ``v`` valid; ``f``/``fg`` N, after the master's clamp. Floats are written with full
precision, so a replay reproduces the recorded numbers exactly.

The writer (:class:`HapticRecorder`) writes to a hidden temporary file beside the target and
renames it over the target on close (after fsync): the target path only ever holds a complete
recording. :class:`RecordingMaster` wraps any master and records what the daemon read and
sent. :class:`ReplayMaster` returns, at each ``read()``, the recorded sample that was current
at the same time since ``open()`` (times ``speed``), optionally looping.
"""

from __future__ import annotations

import bisect
import datetime
import gzip
import io
import json
import math
import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Self

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hal.haptic.base import (
    DEFAULT_MAX_FORCE_N, DEFAULT_MAX_GRIPPER_FORCE_N, Clock, FloatArray, HapticMaster,
    HapticSample, SimulatedMaster, unit_quaternion,
)

__all__ = ["FORMAT", "VERSION", "Recording", "load_recording", "HapticRecorder",
           "RecordingMaster", "ReplayMaster"]

FORMAT = "desectbot.haptic"
VERSION = 1
_SAMPLE_KEYS = {"t", "p", "q", "g", "b", "op", "cl", "v", "r"}
_FORCE_KEYS = {"t", "f", "fg"}


def _open_text(path: Path, mode: str, gz: bool) -> IO[str]:
    if gz:
        raw = gzip.open(path, mode + "b")
        return io.TextIOWrapper(raw, encoding="utf-8")  # type: ignore[arg-type]
    return open(path, mode, encoding="utf-8")


@dataclass(frozen=True)
class Recording:
    """A loaded recording: per-sample arrays (N rows) and the forces (M rows)."""

    header: dict[str, Any]
    t: FloatArray                   # (N,) s since the first sample, non-decreasing
    position: FloatArray            # (N, 3) mm
    rotation: FloatArray            # (N, 4) [w, x, y, z]
    gripper: FloatArray             # (N,)
    buttons: NDArray[np.int64]      # (N,)
    operator_present: NDArray[np.bool_]
    clutch: NDArray[np.bool_]
    valid: NDArray[np.bool_]
    reason: list[str | None]
    force_t: FloatArray             # (M,)
    force: FloatArray               # (M, 3) N
    gripper_force: FloatArray       # (M,) N

    def __len__(self) -> int:
        return len(self.t)

    def sample(self, i: int, t: float | None = None) -> HapticSample:
        """Row ``i`` as a sample (stamped ``t``, default the recorded time)."""
        return HapticSample(float(self.t[i]) if t is None else t, self.position[i],
                            self.rotation[i], float(self.gripper[i]), int(self.buttons[i]),
                            bool(self.operator_present[i]), bool(self.clutch[i]),
                            bool(self.valid[i]), self.reason[i])

    @property
    def period_s(self) -> float:
        """Length of one pass: last time plus the median sample interval."""
        if len(self.t) < 2:
            return float(self.t[-1]) if len(self.t) else 0.0
        return float(self.t[-1] + np.median(np.diff(self.t)))


def _finite_list(v: Any, n: int, where: str, what: str) -> list[float]:
    if not (isinstance(v, list) and len(v) == n
            and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)):
        raise ValueError(f"{where}: {what} must be a list of {n} numbers, got {v!r}")
    out = [float(x) for x in v]
    if not all(math.isfinite(x) for x in out):
        raise ValueError(f"{where}: {what} must be finite, got {v!r}")
    return out


def load_recording(path: str | Path) -> Recording:
    """Read and check a recording; ValueError with the file and line for anything wrong."""
    p = Path(path)
    try:
        with _open_text(p, "r", p.name.endswith(".gz")) as f:
            lines = f.read().splitlines()
    except (OSError, EOFError, UnicodeDecodeError) as exc:
        raise ValueError(f"{p}: cannot read the haptic recording: {exc}") from None
    if not lines:
        raise ValueError(f"{p}: empty file, not a haptic recording")
    try:
        header = json.loads(lines[0])
    except json.JSONDecodeError as exc:
        raise ValueError(f"{p}:1: header is not JSON: {exc}") from None
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        raise ValueError(f"{p}:1: not a {FORMAT} recording (header {lines[0][:80]!r})")
    if header.get("version") != VERSION:
        raise ValueError(f"{p}:1: recording version {header.get('version')!r}, this code reads "
                         f"version {VERSION}")
    cols: dict[str, list[Any]] = {k: [] for k in ("t", "p", "q", "g", "b", "op", "cl", "v", "r")}
    ft: list[float] = []
    ff: list[list[float]] = []
    fg: list[float] = []
    last_t = -math.inf
    for n, line in enumerate(lines[1:], start=2):
        where = f"{p}:{n}"
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError as exc:
            raise ValueError(f"{where}: not JSON: {exc}") from None
        if not isinstance(rec, dict) or not isinstance(rec.get("t"), (int, float)):
            raise ValueError(f"{where}: expected an object with a time 't'")
        t = float(rec["t"])
        if not math.isfinite(t) or t < last_t:
            raise ValueError(f"{where}: time {t} is not finite or goes backwards (after {last_t})")
        last_t = t
        if "f" in rec:
            if set(rec) - _FORCE_KEYS:
                raise ValueError(f"{where}: unknown keys {sorted(set(rec) - _FORCE_KEYS)}")
            ft.append(t)
            ff.append(_finite_list(rec["f"], 3, where, "f"))
            fg.append(_finite_list([rec.get("fg", 0.0)], 1, where, "fg")[0])
            continue
        if set(rec) - _SAMPLE_KEYS or not {"p", "q", "g", "b", "op", "cl", "v"} <= set(rec):
            raise ValueError(f"{where}: a sample needs t p q g b op cl v (and r), "
                             f"got {sorted(rec)}")
        cols["t"].append(t)
        cols["p"].append(_finite_list(rec["p"], 3, where, "p"))
        try:
            cols["q"].append(unit_quaternion(_finite_list(rec["q"], 4, where, "q")))
        except ValueError as exc:
            raise ValueError(f"{where}: {exc}") from None
        g = _finite_list([rec["g"]], 1, where, "g")[0]
        if not 0.0 <= g <= 1.0:
            raise ValueError(f"{where}: gripper opening {g} is outside [0, 1]")
        cols["g"].append(g)
        if not isinstance(rec["b"], int) or isinstance(rec["b"], bool) or not 0 <= rec["b"] < 2**32:
            raise ValueError(f"{where}: buttons must be an unsigned 32-bit integer")
        cols["b"].append(rec["b"])
        for k in ("op", "cl", "v"):
            if not isinstance(rec[k], bool):
                raise ValueError(f"{where}: {k} must be true or false")
            cols[k].append(rec[k])
        cols["r"].append(rec.get("r"))
    if not cols["t"]:
        raise ValueError(f"{p}: the recording has no samples")
    return Recording(
        header=header, t=np.array(cols["t"]) - cols["t"][0],
        position=np.array(cols["p"]), rotation=np.array(cols["q"]), gripper=np.array(cols["g"]),
        buttons=np.array(cols["b"], dtype=np.int64), operator_present=np.array(cols["op"]),
        clutch=np.array(cols["cl"]), valid=np.array(cols["v"]), reason=list(cols["r"]),
        force_t=np.array(ft), force=np.array(ff).reshape(-1, 3), gripper_force=np.array(fg))


class HapticRecorder:
    """Writes a recording atomically: a temp file beside ``path``, renamed over it on close().

    ``record(sample)`` and ``record_force(t, force, gripper_force)`` append lines (times are
    made relative to the first sample). ``abort()`` discards everything. A context manager
    closes (keeps the file) on exit, also after an exception: what was recorded is complete.
    """

    def __init__(self, path: str | Path, *, source: str = "", **header: Any) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=self.path.parent, prefix=f".{self.path.name}.",
                                   suffix=".part")
        os.close(fd)
        self._tmp = Path(tmp)
        self._file: IO[str] | None = _open_text(self._tmp, "w", self.path.name.endswith(".gz"))
        self._t0: float | None = None
        self.samples = 0
        self.forces = 0
        head = {"format": FORMAT, "version": VERSION, "source": source,
                "created": datetime.datetime.now(datetime.timezone.utc)
                .isoformat(timespec="seconds").replace("+00:00", "Z"), **header}
        self._write(head)

    def _write(self, obj: dict[str, Any]) -> None:
        if self._file is None:
            raise RuntimeError(f"recorder for {self.path} is closed")
        self._file.write(json.dumps(obj, separators=(",", ":"), allow_nan=False) + "\n")

    def _rel(self, t: float) -> float:
        if self._t0 is None:
            self._t0 = t
        return t - self._t0

    def record(self, s: HapticSample) -> None:
        rec: dict[str, Any] = {"t": self._rel(s.t), "p": s.position.tolist(),
                               "q": s.rotation.tolist(), "g": s.gripper, "b": s.buttons,
                               "op": bool(s.operator_present), "cl": bool(s.clutch),
                               "v": bool(s.valid)}
        if not s.valid:
            rec["r"] = s.reason
        self._write(rec)
        self.samples += 1

    def record_force(self, t: float, force_n: ArrayLike, gripper_force_n: float) -> None:
        """A force (N); before the first sample it is dropped (no time origin yet)."""
        if self._t0 is None:
            return
        self._write({"t": max(0.0, t - self._t0),
                     "f": [float(v) for v in np.asarray(force_n, dtype=float)],
                     "fg": float(gripper_force_n)})
        self.forces += 1

    def close(self) -> Path:
        """Flush, fsync, rename over ``path``; returns it. Idempotent."""
        if self._file is None:
            return self.path
        f, self._file = self._file, None
        try:
            f.flush()
            f.close()
            with open(self._tmp, "rb") as raw:
                os.fsync(raw.fileno())
            os.replace(self._tmp, self.path)
        except BaseException:
            self._tmp.unlink(missing_ok=True)
            raise
        try:
            dfd = os.open(self.path.parent, os.O_RDONLY)
            try:
                os.fsync(dfd)
            finally:
                os.close(dfd)
        except OSError:
            pass
        return self.path

    def abort(self) -> None:
        """Discard the recording; the target path is left as it was."""
        if self._file is not None:
            f, self._file = self._file, None
            try:
                f.close()
            finally:
                self._tmp.unlink(missing_ok=True)

    @property
    def closed(self) -> bool:
        return self._file is None

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class RecordingMaster(HapticMaster):
    """Any master, with every sample read and every force sent also written to ``path``.

    The daemon uses it exactly like the wrapped master; ``close()`` closes the wrapped master
    (zero force first) and then finalises the file.
    """

    def __init__(self, master: HapticMaster, path: str | Path, *,
                 record_forces: bool = True) -> None:
        super().__init__(name=master.name, max_force_n=master.max_force_n,
                         max_gripper_force_n=master.max_gripper_force_n, clock=master.clock)
        self.kind = master.kind
        self.inner = master
        self.path = Path(path)
        self.record_forces = record_forces
        self.recorder: HapticRecorder | None = None

    def _open(self) -> None:
        self.inner.open()
        self.recorder = HapticRecorder(self.path, source=self.inner.kind, name=self.inner.name)

    def _read(self) -> HapticSample:
        s = self.inner.read()
        assert self.recorder is not None
        self.recorder.record(s)
        return s

    def _apply_force(self, force_n: FloatArray, gripper_force_n: float) -> None:
        sent = self.inner.set_force(force_n, gripper_force_n)
        if self.record_forces and self.recorder is not None and not self.recorder.closed:
            self.recorder.record_force(self.clock(), sent, self.inner.last_gripper_force)

    def _close(self) -> None:
        try:
            self.inner.close()
        finally:
            if self.recorder is not None:
                self.recorder.close()

    def status(self) -> dict[str, Any]:
        st = self.inner.status()
        st["recording"] = {"path": str(self.path),
                           "samples": self.recorder.samples if self.recorder else 0}
        return st


class ReplayMaster(SimulatedMaster):
    """Replays a recording in real time: ``read()`` returns the row current at
    ``(clock() - open time) * speed`` (stamped with now). ``loop`` repeats it; otherwise,
    after the end every read is invalid with ``reason="ended"``. Forces go to :attr:`forces`.
    """

    kind = "replay"

    def __init__(self, path: str | Path, *, loop: bool = False, speed: float = 1.0,
                 name: str = "replay", max_force_n: float = DEFAULT_MAX_FORCE_N,
                 max_gripper_force_n: float = DEFAULT_MAX_GRIPPER_FORCE_N,
                 force_log_size: int = 100_000, clock: Clock = time.monotonic) -> None:
        super().__init__(name=name, max_force_n=max_force_n,
                         max_gripper_force_n=max_gripper_force_n,
                         force_log_size=force_log_size, clock=clock)
        self.path = Path(path)
        if not (math.isfinite(float(speed)) and float(speed) > 0.0):
            raise ValueError(f"speed must be finite and > 0, not {speed!r}")
        self.speed = float(speed)
        self.loop = bool(loop)
        self.recording: Recording | None = None
        self._t_open = 0.0
        self._period = 0.0

    def _open(self) -> None:
        self.recording = load_recording(self.path)
        self._period = self.recording.period_s
        self._t_open = self.clock()

    @property
    def finished(self) -> bool:
        """Past the end of a non-looping replay."""
        return (self.recording is not None and not self.loop
                and (self.clock() - self._t_open) * self.speed >= self._period)

    def _read(self) -> HapticSample:
        rec = self.recording
        assert rec is not None
        now = self.clock()
        tr = (now - self._t_open) * self.speed
        if self.loop and self._period > 0.0:
            tr %= self._period
        elif tr >= self._period and len(rec) > 1:
            return HapticSample.invalid(now, "ended")
        i = max(0, bisect.bisect_right(rec.t, tr) - 1)
        return rec.sample(i, now)

    def status(self) -> dict[str, Any]:
        st = super().status()
        st.update(path=str(self.path), loop=self.loop, speed=self.speed,
                  samples=len(self.recording) if self.recording else 0,
                  period_s=self._period)
        return st
