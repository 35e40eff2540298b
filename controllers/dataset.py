"""Recorded datasets of ``tools/acquire``: one ``.npz`` file, arrays plus JSON metadata.

Arrays (N samples at ``meta.rate_hz``, oldest first):

=====================  ===========  ==========================================================
``t_s``                (N,)         seconds since the start of the acquisition (monotonic)
``commanded_counts``   (N, 6)       targets sent at the sample (order ``KINEMATIC_AXES``)
``measured_counts``    (N, 6)       drive positions at the sample
``tracker_valid``      (N,)         the Aurora sample was valid
``tracker_position``   (N, 3)       task frame, mm; NaN where not valid
``tracker_quaternion`` (N, 4)       task frame, [w, x, y, z]; NaN where not valid
``true_position``      (N, 3)       the twin's truth (sim only; NaN elsewhere)
``true_quaternion``    (N, 4)
``in_dome``            (N,)         the measured tip lies in the training dome
``usable``             (N,)         tracker_valid & in_dome: rows a training window may use
=====================  ===========  ==========================================================

Samples outside the dome are kept but marked (not dropped): dropping them would silently
join the two ends of a gap into one window. ``meta`` is a JSON object with at least
``format_version, rate_hz, seed, twin_params_hash, axes, counts_per_unit, created,
code_version, samples``. Files are written to a temporary name and renamed, so a crash never
leaves a torn file.
"""

from __future__ import annotations

import hashlib
import json
import os
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from controllers.kinematics import KINEMATIC_AXES, quaternion_to_matrix
from controllers.learned_io import pose_features

FORMAT_VERSION = 1
ARRAYS = {"t_s": 1, "commanded_counts": 6, "measured_counts": 6, "tracker_valid": 1,
          "tracker_position": 3, "tracker_quaternion": 4, "true_position": 3,
          "true_quaternion": 4, "in_dome": 1, "usable": 1}
REQUIRED_META = ("format_version", "rate_hz", "seed", "twin_params_hash", "axes",
                 "counts_per_unit", "created", "code_version", "samples")


@dataclass
class Dataset:
    arrays: dict[str, np.ndarray]
    meta: dict[str, Any]
    sha256: str = ""

    def __len__(self) -> int:
        return len(self.arrays["t_s"])

    @property
    def sample_period_s(self) -> float:
        return 1.0 / float(self.meta["rate_hz"])

    def poses(self) -> tuple[np.ndarray, np.ndarray]:
        """Measured positions (N, 3) and rotations (N, 3, 3); rows without a valid tracker
        sample hold the home pose (they are never usable)."""
        q = np.where(self.arrays["tracker_valid"][:, None], self.arrays["tracker_quaternion"],
                     np.array([1.0, 0.0, 0.0, 0.0]))
        R = np.stack([quaternion_to_matrix(row) for row in q]) if len(q) else np.zeros((0, 3, 3))
        return np.nan_to_num(self.arrays["tracker_position"]), R

    def pose_features(self) -> np.ndarray:
        """(N, 9) features of the measured poses."""
        return pose_features(*self.poses())


def validate(arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> None:
    """ValueError naming the first inconsistency."""
    missing = [k for k in ARRAYS if k not in arrays]
    if missing:
        raise ValueError(f"dataset lacks arrays {missing}")
    n = len(arrays["t_s"])
    for key, width in ARRAYS.items():
        shape = arrays[key].shape
        want = (n,) if width == 1 else (n, width)
        if shape != want:
            raise ValueError(f"dataset array {key!r} has shape {shape}, expected {want}")
    for key in REQUIRED_META:
        if key not in meta:
            raise ValueError(f"dataset metadata lacks {key!r}")
    if meta["format_version"] != FORMAT_VERSION:
        raise ValueError(f"dataset format_version {meta['format_version']} is not {FORMAT_VERSION}")
    if list(meta["axes"]) != list(KINEMATIC_AXES):
        raise ValueError(f"dataset axes {meta['axes']} are not {list(KINEMATIC_AXES)}")
    if not float(meta["rate_hz"]) > 0:
        raise ValueError("dataset rate_hz must be > 0")


def save(path: str | Path, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> str:
    """Write atomically; returns the file's sha256."""
    validate(arrays, meta)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as fh:
        np.savez_compressed(fh, meta=np.array(json.dumps(meta, sort_keys=True)),
                            **{k: np.asarray(arrays[k]) for k in ARRAYS})
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    return file_sha256(path)


def load(path: str | Path) -> Dataset:
    """Read and validate; a corrupt or incomplete file is a ValueError that says so."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files if k != "meta"}
            meta = json.loads(str(z["meta"]))
    except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise ValueError(f"{path}: not a readable dataset: {exc}") from None
    validate(arrays, meta)
    return Dataset(arrays, meta, file_sha256(path))


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
