"""Black box: the last seconds of cycle data in a memory-mapped ring file.

The cycle writes one row per cycle into a file-backed numpy array, so what it recorded is
in the page cache the moment it is written and survives the process being killed. On a
fault or an e-stop, :meth:`BlackBox.dump` copies the ring, oldest row first, into a
timestamped ``.npz`` beside it (from a worker thread, never the cycle).

Each process starts with an empty ring, so its dumps hold its own cycles only (an earlier
run's higher cycle numbers sorted after this run's as if they were the newest). What a
process left without a clean :meth:`close` (killed, crashed, power lost) is saved first, as
``blackbox-*-unclean.npz`` (:attr:`BlackBox.recovered`).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np


def _dtype(n_axes: int) -> np.dtype:
    return np.dtype([
        ("cycle", "<i8"),            # -1 = never written
        ("time", "<f8"),             # wall clock, s
        ("state", "u1"),             # index into STATES
        ("statusword", "<u2", (n_axes,)),
        ("controlword", "<u2", (n_axes,)),
        ("position", "<i4", (n_axes,)),
        ("target", "<i4", (n_axes,)),
    ])


class BlackBox:
    STATES = ("ESTOP", "DISABLED", "ENABLING", "ENABLED", "FAULT")

    def __init__(self, directory: Path, axis_names: list[str], rows: int) -> None:
        self.directory = directory
        self.axis_names = axis_names
        directory.mkdir(parents=True, exist_ok=True)
        self.ring_path = directory / "ring.bin"
        self._clean_mark = directory / "ring.closed"
        dtype = _dtype(len(axis_names))
        if self.ring_path.exists() and self.ring_path.stat().st_size != rows * dtype.itemsize:
            self.ring_path.unlink()             # another axis set or length: start over
        mode = "r+" if self.ring_path.exists() else "w+"
        self._ring = np.memmap(self.ring_path, dtype=dtype, mode=mode, shape=(rows,))
        self._rows = rows
        closed_cleanly = self._clean_mark.exists()
        self._clean_mark.unlink(missing_ok=True)
        left = self.rows() if mode == "r+" else self._ring[:0]
        self.recovered: Path | None = None      # the unclean run's rows, saved before reuse
        if len(left) and not closed_cleanly:
            self.recovered = self._save(left, "left by a process that did not stop cleanly",
                                        "unclean")
        self._ring["cycle"] = -1
        self._ring.flush()

    def record(self, cycle: int, state: str, statusword: list[int], controlword: list[int],
               position: list[int], target: list[int]) -> None:
        """One cycle (cycle thread): a plain store into the mapped row."""
        row = self._ring[cycle % self._rows]
        row["time"] = time.time()
        row["state"] = self.STATES.index(state)
        row["statusword"] = statusword
        row["controlword"] = controlword
        row["position"] = position
        row["target"] = target
        row["cycle"] = cycle                   # last: a torn row is recognisable

    def rows(self) -> np.ndarray:
        """The recorded rows, oldest first (a crashed run's ring reads the same way)."""
        data = np.array(self._ring)
        data = data[data["cycle"] >= 0]
        if len(data):                           # a late cycle skips numbers: its slot keeps
            data = data[data["cycle"] > data["cycle"].max() - self._rows]   # a lap-old row
        return data[np.argsort(data["cycle"], kind="stable")]

    def dump(self, reason: str) -> Path:
        return self._save(self.rows(), reason)

    def _save(self, rows: np.ndarray, reason: str, tag: str = "") -> Path:
        stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime())
        suffix = f"-{tag}" if tag else ""
        path = self.directory / (f"blackbox-{stamp}-{int(time.time() * 1000) % 1000:03d}"
                                 f"{suffix}.npz")
        meta: dict[str, Any] = {"reason": reason, "axes": self.axis_names,
                                "states": list(self.STATES)}
        np.savez_compressed(path, rows=rows, meta=np.array([repr(meta)]))
        return path

    def close(self) -> None:
        """A clean stop: the next process may reuse the ring without saving it."""
        self._ring.flush()
        del self._ring
        self._clean_mark.touch()
