"""What the simulated Aurora measures: a true sensor pose, distorted and jittered like an EM tracker.

The error has two parts, both deterministic for a seed:

* a static, spatially smooth distortion of position and orientation (a small affine term plus a
  few long-wavelength sinusoids of position), the part that calibration against a reference
  would see as repeatable field error;
* white jitter, drawn anew for every measurement.

Their amplitudes are scaled at construction so that over the measurement volume the total RMS
error equals the datasheet figures (0.48 mm / 0.30 deg for a 6DOF sensor in the Planar FG cube;
``shared/reference/ndi.md`` §8). The true pose comes from a pose source: any callable returning
``(position_mm[3], quaternion_wxyz[4])`` in tracker coordinates, or None when no sensor is seen.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

__all__ = [
    "PoseSource", "Volume", "PLANAR_CUBE", "Measurement", "MeasurementModel", "LissajousPose",
    "quat_mul", "quat_from_rotvec", "rotation_error_deg",
]

Pose = tuple[Sequence[float], Sequence[float]]
PoseSource = Callable[[], Pose | None]

# Share of the mean-square error that is static distortion; the rest is jitter.
_DISTORTION_SHARE = 0.85
_TERMS = 6                  # sinusoids per distortion field
_NORMALISE_POINTS = 8192    # points over the volume used to scale the amplitudes
_JITTER_BOUND_SIGMAS = 6.0  # |3D gaussian| beyond 6 sigma per axis: p < 1e-7


@dataclass(frozen=True)
class Volume:
    """Axis-aligned box in tracker coordinates (mm): the characterised measurement volume."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]

    def contains(self, position: Sequence[float]) -> bool:
        return all(lo <= v <= hi for v, lo, hi in zip(position, self.lo, self.hi))

    @property
    def center(self) -> tuple[float, float, float]:
        return tuple((lo + hi) / 2 for lo, hi in zip(self.lo, self.hi))  # type: ignore[return-value]


# Aurora Planar field generator, "Cube" volume: 500 mm edge, starting 50 mm in front of the
# generator, which looks along -z (real Aurora readings have z < 0; ndi.md §7, §8).
PLANAR_CUBE = Volume((-250.0, -250.0, -550.0), (250.0, 250.0, -50.0))


def quat_mul(a: Sequence[float], b: Sequence[float]) -> np.ndarray:
    """Hamilton product a*b of quaternions (w, x, y, z)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array([aw * bw - ax * bx - ay * by - az * bz,
                     aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw])


def quat_from_rotvec(v: Sequence[float]) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of the rotation by |v| radians about v."""
    v = np.asarray(v, dtype=float)
    angle = float(np.linalg.norm(v))
    if angle < 1e-12:
        return np.array([1.0, *(v / 2)])
    return np.array([math.cos(angle / 2), *(math.sin(angle / 2) * v / angle)])


def rotation_error_deg(q_measured: Sequence[float], q_true: Sequence[float]) -> float:
    """Angle of the rotation between two orientations, in degrees (sign of q ignored)."""
    d = abs(float(np.dot(np.asarray(q_measured, float), np.asarray(q_true, float))))
    d /= float(np.linalg.norm(q_measured) * np.linalg.norm(q_true))
    return math.degrees(2 * math.acos(min(1.0, d)))


@dataclass(frozen=True)
class Measurement:
    """One measured pose. ``error_mm`` is the device's fit-error indicator (the BX/TX error
    field); ``out_of_volume`` means outside the characterised volume (port status 0x40)."""

    position_mm: tuple[float, float, float]
    quaternion: tuple[float, float, float, float]
    error_mm: float
    out_of_volume: bool


class _Field:
    """A smooth vector field over the volume: affine term plus sinusoids, RMS-normalised."""

    def __init__(self, rng: np.random.Generator, volume: Volume, rms: float) -> None:
        self._c = np.array(volume.center)
        half = (np.array(volume.hi) - np.array(volume.lo)) / 2
        self._affine = rng.normal(0.0, 1.0, (3, 3)) / float(np.mean(half))
        dirs = rng.normal(0.0, 1.0, (_TERMS, 3))
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        wavelength = rng.uniform(400.0, 1200.0, (_TERMS, 1))   # long against the 500 mm box
        self._k = 2 * math.pi * dirs / wavelength
        self._phase = rng.uniform(0.0, 2 * math.pi, _TERMS)
        self._amp = rng.normal(0.0, 1.0, (_TERMS, 3))
        pts = self._c + half * rng.uniform(-1.0, 1.0, (_NORMALISE_POINTS, 3))
        scale = rms / math.sqrt(float(np.mean(np.sum(self(pts) ** 2, axis=1))))
        self._affine *= scale
        self._amp *= scale
        corners = half * np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)])
        self.bound = (float(np.max(np.linalg.norm(corners @ self._affine.T, axis=1)))
                      + float(np.sum(np.linalg.norm(self._amp, axis=1))))

    def __call__(self, p: np.ndarray) -> np.ndarray:
        """Field values at the rows of ``p`` (N x 3, mm)."""
        return (p - self._c) @ self._affine.T + np.sin(p @ self._k.T + self._phase) @ self._amp


class MeasurementModel:
    """Static distortion + white jitter with a total RMS of ``rms_pos_mm`` / ``rms_rot_deg``
    over ``volume`` (RMS of the 3D position error and of the rotation-error angle).

    ``error_bound_mm`` / ``error_bound_deg`` bound the error inside the volume (distortion
    maximum plus 6 sigma of jitter), for checks that a reported pose is the true one.
    """

    def __init__(self, seed: int = 0, rms_pos_mm: float = 0.48, rms_rot_deg: float = 0.30,
                 volume: Volume = PLANAR_CUBE) -> None:
        self.seed = seed
        self.volume = volume
        self.rms_pos_mm = rms_pos_mm
        self.rms_rot_deg = rms_rot_deg
        field_seq, jitter_seq = np.random.SeedSequence(seed).spawn(2)
        field_rng = np.random.default_rng(field_seq)
        rms_rot = math.radians(rms_rot_deg)
        self._pos_field = _Field(field_rng, volume, rms_pos_mm * math.sqrt(_DISTORTION_SHARE))
        self._rot_field = _Field(field_rng, volume, rms_rot * math.sqrt(_DISTORTION_SHARE))
        # 3D jitter of mean square (1 - share) * rms^2, split over three axes
        self._sigma_pos = rms_pos_mm * math.sqrt((1 - _DISTORTION_SHARE) / 3)
        self._sigma_rot = rms_rot * math.sqrt((1 - _DISTORTION_SHARE) / 3)
        self._jitter = np.random.default_rng(jitter_seq)
        self.error_bound_mm = self._pos_field.bound + _JITTER_BOUND_SIGMAS * self._sigma_pos
        self.error_bound_deg = math.degrees(self._rot_field.bound
                                            + _JITTER_BOUND_SIGMAS * self._sigma_rot)

    def distortion(self, position_mm: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
        """The static part at a position: (position offset mm, rotation vector rad)."""
        p = np.asarray(position_mm, dtype=float).reshape(1, 3)
        return self._pos_field(p)[0], self._rot_field(p)[0]

    def measure(self, position_mm: Sequence[float], quaternion: Sequence[float]) -> Measurement:
        """What the tracker reports for a sensor truly at this pose (draws fresh jitter)."""
        p = np.asarray(position_mm, dtype=float)
        d_pos, d_rot = self.distortion(p)
        n = self._jitter.normal(0.0, 1.0, 6)
        pos = p + d_pos + self._sigma_pos * n[:3]
        q_err = quat_from_rotvec(d_rot + self._sigma_rot * n[3:])
        q = quat_mul(q_err, quaternion)
        q /= np.linalg.norm(q)
        if q[0] < 0:                 # the device reports q0 >= 0
            q = -q
        indicator = math.sqrt(float(d_pos @ d_pos) + 3 * self._sigma_pos ** 2)
        return Measurement(tuple(float(v) for v in pos),        # type: ignore[arg-type]
                           tuple(float(v) for v in q),          # type: ignore[arg-type]
                           indicator, not self.volume.contains(p))


class LissajousPose:
    """Default pose source: a slow Lissajous figure around ``center_mm`` with a gentle
    tumbling orientation, so the simulator streams something plausible on its own.
    Deterministic in time since the first call (``clock`` is injectable for tests)."""

    def __init__(self, center_mm: Sequence[float] = (0.0, 0.0, -250.0),
                 amplitude_mm: Sequence[float] = (60.0, 40.0, 30.0),
                 periods_s: Sequence[float] = (7.0, 11.0, 13.0), tilt_deg: float = 15.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self._center = np.asarray(center_mm, dtype=float)
        self._amp = np.asarray(amplitude_mm, dtype=float)
        self._omega = 2 * math.pi / np.asarray(periods_s, dtype=float)
        self._tilt = math.radians(tilt_deg)
        self._clock = clock
        self._t0: float | None = None

    def __call__(self) -> Pose:
        now = self._clock()
        if self._t0 is None:
            self._t0 = now
        t = now - self._t0
        pos = self._center + self._amp * np.sin(self._omega * t)
        rotvec = self._tilt * np.array([math.sin(2 * math.pi * t / 17.0),
                                        math.sin(2 * math.pi * t / 19.0),
                                        0.5 * math.sin(2 * math.pi * t / 23.0)])
        return tuple(pos.tolist()), tuple(quat_from_rotvec(rotvec).tolist())
