"""Teleoperation mapping: haptic master pose → desired tip pose, forceps and boundary force.

Pure (no I/O, no clocks): the daemon's teleop thread calls :meth:`TeleopMapping.step` with each
master sample and sends the result on. The rules, after dVRK's teleop and the paper:

* **Engaged** only while the operator is present and the clutch is released. Engaging anchors
  the master pose and the present desired tip pose; from then on the tip follows the master's
  motion relative to that anchor: position scaled (0.2 / 0.3 / 0.5), orientation unscaled,
  both through the fixed device-to-task rotation ``A``. Pressing the clutch (or leaving)
  freezes the tip; releasing re-anchors, so the operator can re-centre the hand (indexing).
* The **scale** changes only while not engaged: a jump in scale under the hand would jump the tip.
* **Per-step clamps**: the desired pose moves at most ``max_step_mm`` / ``max_step_deg`` per
  step towards where the master says; a fast hand is followed at that speed, never in a jump.
* The **workspace** (the training dome) bounds the desired position; the part of the master's
  target outside it is rendered as a spring-damper force in the device frame, clamped.
* The **forceps** follow the gripper opening, rate-limited, so after a clutch (gripper moved
  while frozen) it catches up smoothly instead of snapping.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from controllers.kinematics import FloatArray, quaternion_to_matrix, so3_exp, so3_log
from safety.workspace import Dome

SCALES = (0.2, 0.3, 0.5)
# Device frame (Sigma.7: x towards the operator, y to the right, z up) → task frame (+Y along
# the instrument, into the tissue): pushing the handle away advances the tip. ASSUMED for the
# simulated master; a real set-up calibrates it against the endoscope view.
DEVICE_TO_TASK: FloatArray = np.array([[0.0, 1.0, 0.0],
                                       [-1.0, 0.0, 0.0],
                                       [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class TeleopSettings:
    scale: float = 0.3
    max_step_mm: float = 0.08           # per step: 8 mm/s at 100 Hz
    max_step_deg: float = 0.6           # per step: 60 deg/s at 100 Hz
    forceps_rate: float = 2.0           # gripper range per second (full stroke in 0.5 s)
    wall_stiffness_n_per_mm: float = 0.4   # per mm of the master beyond the boundary
    wall_damping_n_s_per_mm: float = 0.005
    max_force_n: float = 3.0
    device_to_task: FloatArray = field(default_factory=lambda: DEVICE_TO_TASK.copy())

    def __post_init__(self) -> None:
        if self.scale not in SCALES:
            raise ValueError(f"scale must be one of {SCALES}, got {self.scale}")
        for name in ("max_step_mm", "max_step_deg", "forceps_rate", "max_force_n"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0")
        A = np.asarray(self.device_to_task, dtype=float)
        if A.shape != (3, 3) or not np.allclose(A @ A.T, np.eye(3), atol=1e-6) \
                or np.linalg.det(A) < 0:
            raise ValueError("device_to_task must be a rotation matrix")


@dataclass(frozen=True)
class TeleopCommand:
    position: FloatArray          # desired tip, task frame, mm
    rotation: FloatArray          # desired tip orientation, 3x3
    gripper: float                # forceps opening to command, 0..1
    force: FloatArray             # to the master, device frame, N
    engaged: bool
    at_boundary: bool


class TeleopMapping:
    def __init__(self, settings: TeleopSettings, dome: Dome, tip_position: FloatArray,
                 tip_rotation: FloatArray, gripper: float = 0.0) -> None:
        self.settings = settings
        self.dome = dome
        self._A = np.asarray(settings.device_to_task, dtype=float)
        self.position = np.array(tip_position, dtype=float)
        self.rotation = np.array(tip_rotation, dtype=float)
        self.gripper = float(gripper)
        self.scale = settings.scale
        self.engaged = False
        self._anchor: tuple[FloatArray, FloatArray, FloatArray, FloatArray] | None = None
        self._last_master: FloatArray | None = None
        self._last_t: float | None = None

    def set_scale(self, scale: float) -> None:
        if scale not in SCALES:
            raise ValueError(f"scale must be one of {SCALES}, got {scale}")
        if self.engaged:
            raise ValueError("the scale changes only while clutched or not engaged")
        self.scale = scale

    def disengage(self) -> None:
        self.engaged = False
        self._anchor = None

    def step(self, t: float, master_p: FloatArray, master_q: FloatArray, gripper: float,
             present: bool, clutch: bool) -> TeleopCommand:
        """One master sample (valid) → the command; call :meth:`hold` for invalid ones."""
        s = self.settings
        dt = 0.0 if self._last_t is None else max(0.0, t - self._last_t)
        velocity = np.zeros(3) if self._last_master is None or dt <= 0 else \
            (master_p - self._last_master) / dt
        self._last_t, self._last_master = t, np.array(master_p, dtype=float)
        if not present or clutch:
            self.disengage()
            return self._command(np.zeros(3), False)
        R_m = quaternion_to_matrix(master_q)
        if not self.engaged:
            self.engaged = True
            self._anchor = (np.array(master_p, float), R_m, self.position.copy(),
                            self.rotation.copy())
        assert self._anchor is not None
        p_m0, R_m0, p_t0, R_t0 = self._anchor
        A = self._A
        wanted = p_t0 + self.scale * (A @ (master_p - p_m0))
        wanted_R = A @ R_m @ R_m0.T @ A.T @ R_t0
        inside = self.dome.clamp(wanted)
        self.position = self.position + _clamp(inside - self.position, s.max_step_mm)
        w = so3_log(wanted_R @ self.rotation.T)
        self.rotation = so3_exp(_clamp(w, math.radians(s.max_step_deg))) @ self.rotation
        self.gripper += float(np.clip(gripper - self.gripper, -s.forceps_rate * dt,
                                      s.forceps_rate * dt))
        beyond = A.T @ (wanted - inside) / self.scale          # mm of the master, device frame
        force = np.zeros(3)
        if np.linalg.norm(beyond) > 1e-9:
            normal = beyond / np.linalg.norm(beyond)
            outward_speed = max(0.0, float(velocity @ normal))
            force = -(s.wall_stiffness_n_per_mm * beyond
                      + s.wall_damping_n_s_per_mm * outward_speed * normal)
        return self._command(_clamp(force, s.max_force_n), bool(np.linalg.norm(beyond) > 1e-9))

    def hold(self) -> TeleopCommand:
        """An invalid or stale master sample: disengage, zero force, the tip stays."""
        self.disengage()
        self._last_master = self._last_t = None
        return self._command(np.zeros(3), False)

    def _command(self, force: FloatArray, at_boundary: bool) -> TeleopCommand:
        return TeleopCommand(self.position.copy(), self.rotation.copy(), self.gripper, force,
                             self.engaged, at_boundary)


def _clamp(v: FloatArray, limit: float) -> FloatArray:
    n = float(np.linalg.norm(v))
    return v if n <= limit else v * (limit / n)
