"""Tracker-to-robot registration: a calibration result, kept apart from the configuration.

``p_task = R p_tracker + t``: poses the Aurora reports in its own frame become poses in the
task frame of CONTRACT.md (origin at the tip in the straight home configuration, +Y along
the instrument). The file also records how good the fit was (``residual_mm``).
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from controllers.kinematics import matrix_to_quaternion, quaternion_to_matrix

_KEYS = {"quaternion", "translation_mm", "residual_mm", "method", "date"}


@dataclass(frozen=True)
class Registration:
    rotation: np.ndarray          # 3x3, tracker → task
    translation_mm: np.ndarray    # 3
    residual_mm: float
    method: str
    source: str

    @classmethod
    def from_toml(cls, path: str | Path) -> Registration:
        p = Path(path)
        try:
            data = tomllib.loads(p.read_text())["registration"]
        except (OSError, tomllib.TOMLDecodeError, KeyError) as exc:
            raise ValueError(f"{p}: not a registration file ([registration] table): {exc}") from None
        unknown = sorted(set(data) - _KEYS)
        if unknown:
            raise ValueError(f"{p}: registration.{unknown[0]}: unknown key")
        try:
            q = np.asarray(data["quaternion"], dtype=float)
            t = np.asarray(data["translation_mm"], dtype=float)
            residual = float(data["residual_mm"])
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{p}: registration: {exc}") from None
        if q.shape != (4,) or t.shape != (3,) or not np.isfinite([*q, *t, residual]).all():
            raise ValueError(f"{p}: registration: quaternion needs 4 and translation_mm 3 numbers")
        if abs(np.linalg.norm(q) - 1.0) > 1e-6:
            raise ValueError(f"{p}: registration.quaternion is not a unit quaternion")
        return cls(quaternion_to_matrix(q), t, residual, str(data.get("method", "")), str(p))

    def to_task(self, position: np.ndarray, quaternion: np.ndarray) -> tuple[list[float], list[float]]:
        p = self.rotation @ np.asarray(position, dtype=float) + self.translation_mm
        R = self.rotation @ quaternion_to_matrix(quaternion)
        return p.tolist(), matrix_to_quaternion(R).tolist()

    def to_tracker(self, position: np.ndarray, quaternion: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
        """The inverse (the simulator places the true tip in the tracker's frame with it)."""
        p = self.rotation.T @ (np.asarray(position, dtype=float) - self.translation_mm)
        R = self.rotation.T @ quaternion_to_matrix(quaternion)
        return p, matrix_to_quaternion(R)
