"""The simulated "true" DESectBot: motor positions in, tracked tip pose out.

Why: controllers are designed on the nominal constant-curvature model
(:mod:`controllers.kinematics`); to tell them apart, the plant has to differ from that model the
way the hardware does (reference/continuum.md 3.4-3.5). :class:`Twin` uses the same kinematics
(``fk``, ``strokes_to_joints``, ``so3_exp``) on a *true* geometry and adds, in this order:

1. slider zero offsets, then per-slider tendon hysteresis (:mod:`hal.sim.hysteresis`: PI backlash,
   load-dependent stroke loss, slow drift); backlash on rotation and translation;
2. strokes -> bending with the true tendon radii and hole angles;
3. residual inter-segment coupling: a fraction ``c`` of the proximal bending leaks into the
   distal tendons, ``theta2 = M2^-1 s_dist - c theta1`` (continuum.md 1.5, "coupled routing");
4. twist of the cross-curved (SCD) joints: each segment end rolls by ``k theta_a theta_b``
   (theta in the disk-slot axes; continuum.md 3.5, BCH term), which turns the distal bending
   plane and rolls the tool;
5. gravity sag: each segment bends towards gravity in proportion to the lateral part of
   gravity in its base frame, more with a tip load;
6. true lengths in ``fk``; a sensor-mount rotation; then the tracker registration.

Registration: as on the robot (encoders zeroed at the straight home pose, tracker registered
there), the reported pose is the true pose relative to the true home pose, followed by a fixed
small registration error transform. So at zero counts after :meth:`Twin.reset` the output is
exactly that transform, and every other error shows only away from home.

Motor vector (6): ``[prox_0, prox_90, dist_45, dist_135, rotation, translation]`` in encoder
counts, the order and units of config/sim.toml's axes (forceps excluded). Output: position (mm)
and quaternion [w, x, y, z] in the task frame of :mod:`controllers.kinematics`.
All parameters live in config/twin.toml (:meth:`TwinParams.from_toml`).
"""

from __future__ import annotations

import hashlib
import json
import math
import tomllib
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any, Mapping

import numpy as np
from numpy.typing import ArrayLike, NDArray

from controllers.kinematics import (
    R_TASK_MODEL,
    RobotGeometry,
    fk,
    matrix_to_quaternion,
    so3_exp,
    strokes_to_joints,
)
from hal.sim.hysteresis import PrandtlIshlinskii, TendonHysteresis, TendonHysteresisParams

FloatArray = NDArray[np.float64]

__all__ = ["DEFAULT_PARAMS_PATH", "TwinParams", "Twin"]

DEFAULT_PARAMS_PATH = Path(__file__).resolve().parents[2] / "config" / "twin.toml"


# --------------------------------------------------------------------------------------------
# Parameters (one section per dataclass; every key required, unknown keys rejected)
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class AxesParams:
    counts_per_unit: tuple[float, ...]   # sliders, translation: counts/mm; rotation: counts/deg

    def __post_init__(self) -> None:
        c = self.counts_per_unit
        if len(c) != 6 or any(v == 0.0 or not math.isfinite(v) for v in c):
            raise ValueError("axes.counts_per_unit must be 6 finite non-zero numbers")


@dataclass(frozen=True)
class SliderParams:
    zero_sd_mm: float                    # sd of the slider zero offsets (drawn from the seed)


@dataclass(frozen=True)
class RotationParams:
    play_deg: float                      # backlash half-width of the rotation drive train
    zero_sd_deg: float                   # sd of the rotation zero offset (seed)


@dataclass(frozen=True)
class TranslationParams:
    play_mm: float                       # backlash half-width of the translation stage
    zero_sd_mm: float                    # sd of the translation zero offset (seed)


@dataclass(frozen=True)
class GeometryErrors:
    r1_error_frac: float
    r2_error_frac: float
    L1_error_frac: float
    L2_error_frac: float
    Lm_error_mm: float
    d_t_error_mm: float
    proximal_hole_error_deg: float
    distal_hole_error_deg: float


@dataclass(frozen=True)
class CouplingParams:
    distal_from_proximal: float          # c: fraction of theta1 seen by the distal tendons


@dataclass(frozen=True)
class TwistParams:
    proximal_rad_per_rad2: float
    distal_rad_per_rad2: float
    proximal_axes_deg: float             # disk-slot axes of the proximal SCD joints
    distal_axes_deg: float
    proximal_max_deg: float              # the roll saturates here (slot clearance); 0: never
    distal_max_deg: float


@dataclass(frozen=True)
class GravityParams:
    direction_task: tuple[float, ...]    # unit vector of gravity in task axes
    proximal_sag_deg: float              # sag of a horizontal proximal segment, no load
    distal_sag_deg: float
    sag_mass_g: float                    # sag scales with (1 + load / sag_mass_g)

    def __post_init__(self) -> None:
        if len(self.direction_task) != 3 or not math.isclose(
                float(np.linalg.norm(self.direction_task)), 1.0, rel_tol=1e-6):
            raise ValueError("gravity.direction_task must be a unit 3-vector")
        if self.sag_mass_g <= 0.0:
            raise ValueError("gravity.sag_mass_g must be > 0")


@dataclass(frozen=True)
class RegistrationParams:
    rotation_deg: tuple[float, ...]      # rotation vector (deg) of the registration error
    translation_mm: tuple[float, ...]

    def __post_init__(self) -> None:
        if len(self.rotation_deg) != 3 or len(self.translation_mm) != 3:
            raise ValueError("registration.rotation_deg and translation_mm must be 3-vectors")


@dataclass(frozen=True)
class SensorParams:
    mount_rotation_deg: tuple[float, ...]   # rotation vector (deg) sensor <- tool, tool axes

    def __post_init__(self) -> None:
        if len(self.mount_rotation_deg) != 3:
            raise ValueError("sensor.mount_rotation_deg must be a 3-vector")


_SECTIONS: dict[str, type] = {
    "axes": AxesParams,
    "tendon": TendonHysteresisParams,
    "sliders": SliderParams,
    "rotation": RotationParams,
    "translation": TranslationParams,
    "geometry": GeometryErrors,
    "coupling": CouplingParams,
    "twist": TwistParams,
    "gravity": GravityParams,
    "registration": RegistrationParams,
    "sensor": SensorParams,
}


def _is_vector(annotation: Any) -> bool:
    return "tuple" in str(annotation)


def _build(cls: type, section: str, data: Mapping[str, Any]) -> Any:
    """Dataclass from one TOML table: every field required, unknown keys named in the error."""
    if not isinstance(data, Mapping):
        raise ValueError(f"twin params: [{section}] must be a table")
    names = [f.name for f in fields(cls)]
    for key in data:
        if key not in names:
            raise ValueError(f"twin params: unknown key '{section}.{key}' "
                             f"(expected one of {', '.join(names)})")
    kwargs: dict[str, Any] = {}
    for f in fields(cls):
        if f.name not in data:
            raise ValueError(f"twin params: missing key '{section}.{f.name}'")
        v = data[f.name]
        if _is_vector(f.type):
            if not isinstance(v, (list, tuple)) or not all(
                    isinstance(e, (int, float)) and not isinstance(e, bool) for e in v):
                raise ValueError(f"twin params: '{section}.{f.name}' must be a list of numbers")
            kwargs[f.name] = tuple(float(e) for e in v)
        else:
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"twin params: '{section}.{f.name}' must be a finite number, "
                                 f"got {v!r}")
            kwargs[f.name] = float(v)
    try:
        return cls(**kwargs)
    except ValueError as exc:
        raise ValueError(f"twin params [{section}]: {exc}") from None


@dataclass(frozen=True)
class TwinParams:
    """All twin parameters (config/twin.toml). Geometry is given as errors on the nominal model."""

    axes: AxesParams
    tendon: TendonHysteresisParams
    sliders: SliderParams
    rotation: RotationParams
    translation: TranslationParams
    geometry: GeometryErrors
    coupling: CouplingParams
    twist: TwistParams
    gravity: GravityParams
    registration: RegistrationParams
    sensor: SensorParams

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> TwinParams:
        for name in data:
            if name not in _SECTIONS:
                raise ValueError(f"twin params: unknown section '[{name}]' "
                                 f"(expected {', '.join(_SECTIONS)})")
        missing = [name for name in _SECTIONS if name not in data]
        if missing:
            raise ValueError(f"twin params: missing section(s) {', '.join(missing)}")
        return cls(**{name: _build(sec, name, data[name]) for name, sec in _SECTIONS.items()})

    @classmethod
    def from_toml(cls, path: str | Path = DEFAULT_PARAMS_PATH) -> TwinParams:
        """Load and validate a parameter file; errors name the offending key."""
        with open(path, "rb") as f:
            try:
                data = tomllib.load(f)
            except tomllib.TOMLDecodeError as exc:
                raise ValueError(f"{path}: {exc}") from None
        try:
            return cls.from_dict(data)
        except ValueError as exc:
            raise ValueError(f"{path}: {exc}") from None

    def to_dict(self) -> dict[str, dict[str, Any]]:
        """Nested plain dict (tuples become lists), the inverse of :meth:`from_dict`."""
        out: dict[str, dict[str, Any]] = {}
        for name in _SECTIONS:
            sec = asdict(getattr(self, name))
            out[name] = {k: list(v) if isinstance(v, tuple) else v for k, v in sec.items()}
        return out

    def canonical_json(self) -> str:
        """Stable text of the parameters (sorted keys, repr floats) for hashing."""
        return json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))

    def sha256(self) -> str:
        return hashlib.sha256(self.canonical_json().encode()).hexdigest()

    def replace(self, **sections: Mapping[str, Any]) -> TwinParams:
        """Copy with some keys changed, e.g. ``replace(coupling={"distal_from_proximal": 0})``."""
        d = self.to_dict()
        for name, changes in sections.items():
            if name not in d:
                raise ValueError(f"twin params: unknown section '[{name}]'")
            d[name] = {**d[name], **changes}
        return TwinParams.from_dict(d)


# --------------------------------------------------------------------------------------------
# The twin
# --------------------------------------------------------------------------------------------

def _rot2(v: FloatArray, angle: float) -> FloatArray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1]])


def _saturated(roll: float, max_deg: float) -> float:
    """``roll`` (rad) for small bends, bounded by ``max_deg`` (tanh): the twist is the play of
    the disks' slots being taken up, and it runs out (``max_deg`` 0: unbounded)."""
    if max_deg <= 0.0:
        return roll
    bound = math.radians(max_deg)
    return bound * math.tanh(roll / bound)


def _rz(angle: float) -> FloatArray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class Twin:
    """The true robot for one parameter set and seed; deterministic.

    The seed draws what a real unit has but nobody measured: slider, rotation and translation
    zero offsets (sd from the params) and the direction in which each tendon pair settles.
    Everything else comes from ``params``. ``nominal`` is the controllers' model (default
    :class:`RobotGeometry`); the true geometry is it with ``params.geometry`` errors applied.
    """

    def __init__(self, params: TwinParams, seed: int = 0,
                 nominal: RobotGeometry | None = None) -> None:
        self.params = params
        self.seed = int(seed)
        self.nominal = nominal if nominal is not None else RobotGeometry()
        g, n = params.geometry, self.nominal
        self.true_geometry = RobotGeometry(
            L1=n.L1 * (1.0 + g.L1_error_frac), L2=n.L2 * (1.0 + g.L2_error_frac),
            Lm=n.Lm + g.Lm_error_mm, d_t=n.d_t + g.d_t_error_mm,
            r1=n.r1 * (1.0 + g.r1_error_frac), r2=n.r2 * (1.0 + g.r2_error_frac),
            proximal_offset_deg=n.proximal_offset_deg + g.proximal_hole_error_deg,
            distal_offset_deg=n.distal_offset_deg + g.distal_hole_error_deg)
        self.counts_per_unit = np.asarray(params.axes.counts_per_unit, dtype=float)

        rng = np.random.default_rng(self.seed)
        self.slider_zero_mm = rng.normal(0.0, params.sliders.zero_sd_mm, 4)
        self.rotation_zero_deg = float(rng.normal(0.0, params.rotation.zero_sd_deg))
        self.translation_zero_mm = float(rng.normal(0.0, params.translation.zero_sd_mm))
        self.drift_direction = rng.choice([-1.0, 1.0], 4)

        self._tendons = TendonHysteresis(params.tendon, 4, self.drift_direction)
        self._drive = PrandtlIshlinskii([[params.rotation.play_deg],
                                         [params.translation.play_mm]], [1.0], 2)
        self._g_model = R_TASK_MODEL.T @ np.asarray(params.gravity.direction_task, dtype=float)
        self._R_mount = so3_exp(np.radians(params.sensor.mount_rotation_deg))
        self._R_reg = so3_exp(np.radians(params.registration.rotation_deg))
        self._t_reg = np.asarray(params.registration.translation_mm, dtype=float)
        self._x0 = np.concatenate((self.slider_zero_mm,
                                   [self.rotation_zero_deg, self.translation_zero_mm]))
        self.reset()
        self._p_home, self._R_home = self._static_pose(
            self._tendons.output(0.0), self._drive.output(self._x0[4:]), 0.0)

    # -- state -------------------------------------------------------------------------------

    def reset(self) -> None:
        """Back to the state after homing: every play centred at zero counts, no drift."""
        self._tendons.reset(self._x0[:4])
        self._drive.reset(self._x0[4:])

    def state(self) -> dict[str, FloatArray]:
        """Copy of the whole memory (for snapshots and replays)."""
        s = {f"tendon_{k}": v for k, v in self._tendons.state().items()}
        s["drive_plays"] = self._drive.state()
        return s

    def set_state(self, state: Mapping[str, ArrayLike]) -> None:
        self._tendons.set_state({k[len("tendon_"):]: v for k, v in state.items()
                                 if k.startswith("tendon_")})
        self._drive.set_state(state["drive_plays"])

    def params_hash(self) -> str:
        """sha256 of the canonical dump of everything that defines this twin: the parameters,
        the seed (it draws zero offsets and drift directions) and the nominal geometry."""
        dump = {"params": self.params.to_dict(), "seed": self.seed,
                "nominal": self.nominal.to_dict()}
        return hashlib.sha256(json.dumps(dump, sort_keys=True, separators=(",", ":"))
                              .encode()).hexdigest()

    # -- model -------------------------------------------------------------------------------

    def _static_pose(self, strokes: FloatArray, drive: FloatArray, load_g: float
                     ) -> tuple[FloatArray, FloatArray]:
        """Unregistered true tip pose (task frame of the true geometry) for effective strokes
        (mm), rotation (deg) and translation (mm) after the drive trains. Memory-free."""
        P = self.params
        geom = self.true_geometry
        th = strokes_to_joints(strokes, geom)
        th1 = th[:2].copy()
        th2 = th[2:] - P.coupling.distal_from_proximal * th1

        tw = P.twist
        a1 = _rot2(th1, -math.radians(tw.proximal_axes_deg))
        a2 = _rot2(th2, -math.radians(tw.distal_axes_deg))
        tau1 = _saturated(tw.proximal_rad_per_rad2 * a1[0] * a1[1], tw.proximal_max_deg)
        tau2 = _saturated(tw.distal_rad_per_rad2 * a2[0] * a2[1], tw.distal_max_deg)
        th2 = _rot2(th2, tau1)                     # distal disks turned with the proximal end

        phi = math.radians(float(drive[0]))
        gr = P.gravity
        scale = 1.0 + load_g / gr.sag_mass_g
        g1 = _rz(phi).T @ self._g_model            # gravity in the proximal base frame
        th1 = th1 + math.radians(gr.proximal_sag_deg) * scale * g1[:2]
        g2 = so3_exp((-th1[1], th1[0], 0.0)).T @ g1
        th2 = th2 + math.radians(gr.distal_sag_deg) * scale * g2[:2]

        q = np.array([th1[0], th1[1], th2[0], th2[1], phi, float(drive[1])])
        self.last_joints = q          # true joint vector of the last pose, for diagnostics
        p, R = fk(q, geom)
        roll = R_TASK_MODEL @ _rz(tau1 + tau2) @ R_TASK_MODEL.T   # about the tool axis
        return p, R @ roll @ self._R_mount

    def step(self, motor_counts: ArrayLike, dt: float, load_g: float = 0.0
             ) -> tuple[FloatArray, FloatArray]:
        """Advance to the 6 motor positions (counts) over ``dt`` s with ``load_g`` grams at the
        tip; returns the tracked tip (position_mm[3], quaternion_wxyz[4]) in the task frame."""
        u = np.asarray(motor_counts, dtype=float)
        if u.shape != (6,) or not np.all(np.isfinite(u)):
            raise ValueError(f"motor_counts must be 6 finite numbers, got shape {u.shape}")
        x = u / self.counts_per_unit + self._x0
        strokes = self._tendons.update(x[:4], dt, load_g)
        drive = self._drive.update(x[4:])
        p, R = self._static_pose(strokes, drive, load_g)
        p_rel = self._R_home.T @ (p - self._p_home)
        R_rel = self._R_home.T @ R
        self.last_true = (p_rel, matrix_to_quaternion(R_rel))   # truth, before registration
        p_meas = self._R_reg @ p_rel + self._t_reg
        R_meas = self._R_reg @ R_rel
        return p_meas, matrix_to_quaternion(R_meas)
