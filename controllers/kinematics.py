"""Constant-curvature kinematics of the DESectBot two-segment continuum robot (nominal model).

Pure numpy: no I/O, no clocks, no mutable module state. Every controller, the simulator's
plant and the dataset tools share this one model, so the conventions below are the contract
between them. Formulas: /work/shared/reference/continuum.md section 1 (Webster & Jones 2010;
singularity-free bending coordinates of Della Santina et al. 2020).

Chain (model frame, backbone along +z; continuum.md 1.4)::

    T_model(q) = Tz(d) Rz(phi) Seg(theta_x1, theta_y1, L1) Tz(Lm) Seg(theta_x2, theta_y2, L2) Tz(d_t)

* ``Seg`` is the no-twist constant-curvature segment: rotation ``exp([omega]x)`` with
  ``omega = (-theta_y, theta_x, 0)``, so ``theta_x > 0`` bends the segment towards model +x and
  ``theta_y > 0`` towards model +y. ``theta = hypot(theta_x, theta_y)`` is the total bending angle
  and ``atan2(theta_y, theta_x)`` the bending-plane angle delta. The distal coordinates are
  expressed in the (non-twisting) frame at the end of the mid link.
* ``phi`` (rad) turns the whole instrument about its base axis (right hand about +z, i.e. task +Y);
  ``d`` (mm) translates it along that axis.

Task frame (CONTRACT.md: "origin at the tip in the straight home configuration, +Y along the
instrument axis"): a fixed right-handed relabelling of the model axes,

    task X = model x,   task Y = model z (backbone / instrument axis),   task Z = -model y,

i.e. ``v_task = R_TASK_MODEL @ v_model``, followed by subtracting the home tip position
``(0, 0, L1 + Lm + L2 + d_t)`` (model). Orientations are conjugated,
``R_task = R_TASK_MODEL R_model R_TASK_MODEL^T``, so at home (q = 0) the pose is p = 0, R = I, and
the tool axis (third column of R_model) is the second column of R_task: +Y at home.
Consequences: a pure ``theta_x1 > 0`` bend moves the tip towards task +X (and a little towards -Y);
``theta_y1 > 0`` moves it towards task -Z; ``d > 0`` advances it along +Y.

Joint vector ``q = [theta_x1, theta_y1, theta_x2, theta_y2, phi, d]``: rad, rad, rad, rad, rad, mm.
Motor vector (6 counts) ``[prox_0, prox_90, dist_45, dist_135, rotation, translation]`` in the
order of config/sim.toml; the forceps axis is not part of the kinematics.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any, Mapping, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

#: The six motors the kinematics use, in the order of q, strokes and counts (config axis names).
KINEMATIC_AXES = ("prox_0", "prox_90", "dist_45", "dist_135", "rotation", "translation")

FloatArray = NDArray[np.float64]

__all__ = [
    "R_TASK_MODEL",
    "RobotGeometry",
    "JointLimits",
    "IKInfo",
    "hat",
    "vee",
    "so3_exp",
    "so3_log",
    "quaternion_to_matrix",
    "matrix_to_quaternion",
    "home_tip_model",
    "fk",
    "jacobian",
    "pose_error",
    "ik",
    "backbone",
    "stroke_matrix",
    "joints_to_strokes",
    "strokes_to_joints",
    "counts_matrix",
    "joints_to_counts",
    "counts_to_joints",
]

# Fixed rotation task <- model (columns: images of model x, y, z). Read-only, so it is a
# constant rather than shared state.
R_TASK_MODEL: FloatArray = np.array([[1.0, 0.0, 0.0],
                                     [0.0, 0.0, 1.0],
                                     [0.0, -1.0, 0.0]])
R_TASK_MODEL.setflags(write=False)

_SERIES_T = 1e-2      # below this bending angle (rad) the series expansions are used
_EYE3 = np.eye(3)
_EYE3.setflags(write=False)


# --------------------------------------------------------------------------------------------
# Parameters
# --------------------------------------------------------------------------------------------

def _from_mapping(cls: type, data: Mapping[str, Any]) -> Any:
    """Build a flat dataclass from a (TOML) mapping; unknown keys are errors, so typos surface."""
    names = {f.name for f in fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown key(s) {unknown}; expected some of {sorted(names)}")
    kwargs: dict[str, float] = {}
    for key, value in data.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"{cls.__name__}.{key} must be a number, got {value!r}")
        kwargs[key] = float(value)
    return cls(**kwargs)


@dataclass(frozen=True)
class RobotGeometry:
    """Nominal geometry of the double active bending module (DABM) plus tool. Lengths in mm.

    Constructible from a TOML section via :meth:`from_dict` (keys = field names).
    """

    L1: float = 18.0        # proximal bending segment arc length; paper ("two 18 mm segments")
    L2: float = 18.0        # distal bending segment arc length; paper
    Lm: float = 5.0         # rigid mid-transition link; ASSUMED (continuum.md 1.4: 5-10 mm)
    d_t: float = 20.0       # distal segment end -> tracked point (Aurora coil in the tool);
    #                         ASSUMED: sleeve 15 + forceps 20 = 35 mm to the jaw tip, but the cone
    #                         task needs the sensor at ~15-20 mm (continuum.md section 2)
    r1: float = 4.0         # proximal tendon radius from the backbone; ASSUMED (continuum.md 1.5)
    r2: float = 4.0         # distal tendon radius; ASSUMED
    proximal_offset_deg: float = 0.0    # angle of the prox_0 tendon hole; paper: holes every 90 deg
    distal_offset_deg: float = 45.0     # angle of the dist_45 hole; paper: distal holes rotated 45 deg

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not math.isfinite(v):
                raise ValueError(f"RobotGeometry.{f.name} must be finite, got {v!r}")
        for name in ("L1", "L2", "r1", "r2"):
            if getattr(self, name) <= 0.0:
                raise ValueError(f"RobotGeometry.{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("Lm", "d_t"):
            if getattr(self, name) < 0.0:
                raise ValueError(f"RobotGeometry.{name} must be >= 0, got {getattr(self, name)!r}")

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> RobotGeometry:
        """From e.g. a ``[kinematics]`` TOML table; missing keys keep their nominal values."""
        return _from_mapping(cls, data)

    def to_dict(self) -> dict[str, float]:
        """Plain dict (for datasets/logs: store the model parameters with the data)."""
        return asdict(self)


@dataclass(frozen=True)
class JointLimits:
    """Joint-space limits used by :func:`ik` (human units, for TOML).

    The bending limit is on the total angle of each segment, hypot(theta_x, theta_y), because
    that is what the disks limit, independent of the bending direction.
    """

    theta_max_deg: float = 90.0     # per segment; ASSUMED (continuum.md section 2 recommendation)
    phi_min_deg: float = -180.0     # config/sim.toml rotation axis: +-22528 counts = +-180 deg
    phi_max_deg: float = 180.0
    d_min_mm: float = -10.0         # config/sim.toml translation axis: -10 ... +30 mm
    d_max_mm: float = 30.0

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not math.isfinite(v):
                raise ValueError(f"JointLimits.{f.name} must be finite, got {v!r}")
        if self.theta_max_deg <= 0.0:
            raise ValueError("JointLimits.theta_max_deg must be > 0")
        if self.phi_min_deg > self.phi_max_deg or self.d_min_mm > self.d_max_mm:
            raise ValueError("JointLimits: a minimum exceeds its maximum")

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> JointLimits:
        """From a TOML table; missing keys keep their defaults."""
        return _from_mapping(cls, data)

    def project(self, q: ArrayLike) -> FloatArray:
        """Nearest joint vector inside the limits (bending radially, phi and d clipped)."""
        out = np.array(q, dtype=float)
        tmax = math.radians(self.theta_max_deg)
        for i in (0, 2):
            t = math.hypot(out[i], out[i + 1])
            if t > tmax:
                out[i:i + 2] *= tmax / t
        out[4] = min(max(out[4], math.radians(self.phi_min_deg)), math.radians(self.phi_max_deg))
        out[5] = min(max(out[5], self.d_min_mm), self.d_max_mm)
        return out

    def contains(self, q: ArrayLike, tol: float = 1e-12) -> bool:
        """Whether q satisfies the limits (to ``tol``)."""
        qq = np.asarray(q, dtype=float)
        return bool(np.all(np.abs(self.project(qq) - qq) <= tol * (1.0 + np.abs(qq))))


# --------------------------------------------------------------------------------------------
# SO(3) helpers
# --------------------------------------------------------------------------------------------

def hat(w: ArrayLike) -> FloatArray:
    """Skew matrix [w]x, so that hat(w) @ v = cross(w, v)."""
    x, y, z = np.asarray(w, dtype=float)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def vee(S: ArrayLike) -> FloatArray:
    """Inverse of :func:`hat` (takes the skew part, so it also accepts a near-skew matrix)."""
    S = np.asarray(S, dtype=float)
    return 0.5 * np.array([S[2, 1] - S[1, 2], S[0, 2] - S[2, 0], S[1, 0] - S[0, 1]])


def so3_exp(w: ArrayLike) -> FloatArray:
    """Rotation matrix of rotation vector ``w`` (Rodrigues; series near 0)."""
    w = np.asarray(w, dtype=float)
    t = float(np.linalg.norm(w))
    K = hat(w)
    if t < _SERIES_T:
        t2 = t * t
        a = 1.0 - t2 / 6.0 + t2 * t2 / 120.0
        b = 0.5 - t2 / 24.0 + t2 * t2 / 720.0
    else:
        a = math.sin(t) / t
        b = 2.0 * math.sin(0.5 * t) ** 2 / (t * t)
    return _EYE3 + a * K + b * (K @ K)


def so3_log(R: ArrayLike) -> FloatArray:
    """Rotation vector (axis * angle, angle in [0, pi]) of rotation matrix R.

    Robust at both ends: the angle comes from atan2(sin, cos), the axis from the skew part away
    from pi and from the symmetric part near pi (where the skew part vanishes).
    """
    R = np.asarray(R, dtype=float)
    v = vee(R)                                   # = sin(t) * axis
    s = float(np.linalg.norm(v))
    c = 0.5 * (float(np.trace(R)) - 1.0)
    t = math.atan2(s, c)
    if t < 1e-4:
        return (1.0 + t * t / 6.0) * v           # t / sin t, series
    if t < math.pi - 1e-2:
        return (t / s) * v
    # Near pi: (R + R^T)/2 = c I + (1 - c) k k^T.
    B = (0.5 * (R + R.T) - c * _EYE3) / (1.0 - c)
    i = int(np.argmax(np.diag(B)))
    k = B[:, i] / math.sqrt(max(B[i, i], 1e-300))
    k /= np.linalg.norm(k)
    if float(k @ v) < 0.0:
        k = -k
    return t * k


def quaternion_to_matrix(qwxyz: ArrayLike) -> FloatArray:
    """Rotation matrix of a quaternion [w, x, y, z] (the API's order); normalises it first."""
    qq = np.asarray(qwxyz, dtype=float)
    n = float(np.linalg.norm(qq))
    if qq.shape != (4,) or not math.isfinite(n) or n < 1e-12:
        raise ValueError(f"quaternion must be 4 finite numbers, not all zero: {qwxyz!r}")
    w, x, y, z = qq / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def matrix_to_quaternion(R: ArrayLike) -> FloatArray:
    """Unit quaternion [w, x, y, z] of R with w >= 0 (Shepperd: pivot on the largest term).
    Plain floats inside: it runs for every recorded cycle and every tracker sample."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = np.asarray(R, dtype=float).tolist()
    tr = r00 + r11 + r22
    k = max(range(4), key=(tr, r00, r11, r22).__getitem__)
    if k == 0:
        s = 2.0 * math.sqrt(max(1.0 + tr, 0.0))
        q = (0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s)
    elif k == 1:
        s = 2.0 * math.sqrt(max(1.0 + r00 - r11 - r22, 0.0))
        q = ((r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s)
    elif k == 2:
        s = 2.0 * math.sqrt(max(1.0 - r00 + r11 - r22, 0.0))
        q = ((r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s)
    else:
        s = 2.0 * math.sqrt(max(1.0 - r00 - r11 + r22, 0.0))
        q = ((r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s)
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    sign = -1.0 if q[0] < 0.0 else 1.0
    return np.array([sign * v / n for v in q])


# --------------------------------------------------------------------------------------------
# Forward kinematics and Jacobian
# --------------------------------------------------------------------------------------------

def _coeffs(t: float) -> tuple[float, float, float, float, float]:
    """(f, g, h, F, G) of continuum.md 1.3/1.6 at bending angle t, by series for small t.

    f = (1-cos t)/t^2, g = sin t/t, h = (t-sin t)/t^3, F = f'(t)/t, G = g'(t)/t.
    """
    if t < _SERIES_T:
        t2 = t * t
        t4 = t2 * t2
        return (0.5 - t2 / 24.0 + t4 / 720.0,
                1.0 - t2 / 6.0 + t4 / 120.0,
                1.0 / 6.0 - t2 / 120.0 + t4 / 5040.0,
                -1.0 / 12.0 + t2 / 180.0 - t4 / 6720.0,
                -1.0 / 3.0 + t2 / 30.0 - t4 / 840.0)
    s, c = math.sin(t), math.cos(t)
    omc = 2.0 * math.sin(0.5 * t) ** 2            # 1 - cos t without cancellation
    t2 = t * t
    return (omc / t2, s / t, (t - s) / (t2 * t), (t * s - 2.0 * omc) / (t2 * t2),
            (t * c - s) / (t2 * t))


def _segment(tx: float, ty: float, L: float) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """One CC segment in its base frame: R, p, and the derivatives w[2,3] (spatial angular
    velocity per unit theta_x, theta_y) and dp[2,3]."""
    t = math.hypot(tx, ty)
    f, g, h, F, G = _coeffs(t)
    K = hat((-ty, tx, 0.0))
    K2 = K @ K
    R = _EYE3 + g * K + f * K2
    p = L * np.array([tx * f, ty * f, g])
    Jl = _EYE3 + f * K + h * K2                   # left Jacobian of SO(3) at omega
    w = np.array([Jl[:, 1], -Jl[:, 0]])           # d omega/d theta_x = e_y, /d theta_y = -e_x
    dp = L * np.array([[f + tx * tx * F, tx * ty * F, tx * G],
                       [tx * ty * F, f + ty * ty * F, ty * G]])
    return R, p, w, dp


def _check_q(q: ArrayLike) -> FloatArray:
    qq = np.asarray(q, dtype=float)
    if qq.shape != (6,):
        raise ValueError(f"q must have shape (6,), got {qq.shape}")
    return qq


def home_tip_model(geom: RobotGeometry) -> FloatArray:
    """Tip position at q = 0 in the model frame; the task frame's origin."""
    return np.array([0.0, 0.0, geom.L1 + geom.Lm + geom.L2 + geom.d_t])


def _chain(q: FloatArray, geom: RobotGeometry, with_jacobian: bool
           ) -> tuple[FloatArray, FloatArray, FloatArray | None]:
    """Model-frame tip pose (from the translation stage origin) and, optionally, the model-frame
    spatial Jacobian (rows v, w)."""
    tx1, ty1, tx2, ty2, phi, d = (float(v) for v in q)
    cphi, sphi = math.cos(phi), math.sin(phi)
    Rphi = np.array([[cphi, -sphi, 0.0], [sphi, cphi, 0.0], [0.0, 0.0, 1.0]])
    R1, p1, w1, dp1 = _segment(tx1, ty1, geom.L1)
    R2, p2, w2, dp2 = _segment(tx2, ty2, geom.L2)
    ez = np.array([0.0, 0.0, 1.0])

    tool2 = geom.d_t * R2[:, 2]                   # seg-2 end -> tip, in seg-2 base frame
    rest1 = R1 @ (geom.Lm * ez + p2 + tool2)      # seg-1 end -> tip, in seg-1 base frame
    Rb2 = Rphi @ R1                               # orientation of the seg-2 base frame
    p = d * ez + Rphi @ (p1 + rest1)
    R = Rb2 @ R2
    if not with_jacobian:
        return p, R, None

    # Row k of w @ hat(r) is w[k] x r; np.cross would cost ~5x for these small pairs, and
    # the Jacobian is in every IK iteration of every controller step.
    J = np.zeros((6, 6))
    J[:3, :2] = Rphi @ (dp1 + w1 @ hat(rest1)).T  # segment 1: theta_x1, theta_y1
    J[3:, :2] = Rphi @ w1.T
    J[:3, 2:4] = Rb2 @ (dp2 + w2 @ hat(tool2)).T  # segment 2: theta_x2, theta_y2
    J[3:, 2:4] = Rb2 @ w2.T
    J[:3, 4] = (-p[1], p[0], 0.0)                 # phi: ez x p, rotation about the base axis
    J[3:, 4] = ez
    J[:3, 5] = ez                                 # d: translation along the base axis
    return p, R, J


def fk(q: ArrayLike, geom: RobotGeometry) -> tuple[FloatArray, FloatArray]:
    """Tip pose in the task frame: position p[3] (mm) and rotation R[3x3] (tool axis = R[:, 1])."""
    p_m, R_m, _ = _chain(_check_q(q), geom, False)
    return R_TASK_MODEL @ (p_m - home_tip_model(geom)), R_TASK_MODEL @ R_m @ R_TASK_MODEL.T


def jacobian(q: ArrayLike, geom: RobotGeometry) -> FloatArray:
    """Analytic 6x6 Jacobian in the task frame.

    Rows: tip linear velocity (mm/s) then spatial angular velocity (rad/s), both in task axes;
    columns: q = [theta_x1, theta_y1, theta_x2, theta_y2, phi, d]. Consistent with
    :func:`pose_error`: e(q + dq) ~ e(q) - J dq.
    """
    _, _, J_m = _chain(_check_q(q), geom, True)
    assert J_m is not None
    return np.vstack((R_TASK_MODEL @ J_m[:3], R_TASK_MODEL @ J_m[3:]))


def pose_error(p_d: ArrayLike, R_d: ArrayLike, p: ArrayLike, R: ArrayLike) -> FloatArray:
    """e = [p_d - p (mm); log(R_d R^T) (rad, rotation vector in task axes)].

    The rotation part is the spatial rotation that takes R to R_d, matching the Jacobian's
    angular rows; no Euler angles (they wrap and lock).
    """
    e = np.empty(6)
    e[:3] = np.asarray(p_d, dtype=float) - np.asarray(p, dtype=float)
    e[3:] = so3_log(np.asarray(R_d, dtype=float) @ np.asarray(R, dtype=float).T)
    return e


# --------------------------------------------------------------------------------------------
# Inverse kinematics (damped least squares)
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class IKInfo:
    """Outcome of :func:`ik`."""

    converged: bool
    iterations: int          # trial steps taken (accepted + rejected)
    pos_err_mm: float        # |p_d - p| at the returned q
    rot_err_rad: float       # |log(R_d R^T)| at the returned q
    damping: float           # final damping lambda (dimensionless)
    max_step: float          # largest accepted |dq_i| / max_step[i] before projection (<= 1)
    reason: str              # "converged", "max_iter" or "stalled"


def ik(p_d: ArrayLike, R_d: ArrayLike, q0: ArrayLike, geom: RobotGeometry, *,
       limits: JointLimits | None = None,
       rot_scale_mm: float = 20.0,
       task_weights: Sequence[float] = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0),
       damping: float = 1e-2,
       max_iter: int = 200,
       tol_pos_mm: float = 1e-8,
       tol_rot_rad: float = 1e-9,
       max_step: Sequence[float] = (0.2, 0.2, 0.2, 0.2, 0.3, 5.0),
       ) -> tuple[FloatArray, IKInfo]:
    """Damped-least-squares IK to the task-frame pose (p_d, R_d) from q0; deterministic.

    Units are made commensurate with a characteristic length ``rot_scale_mm`` (1 rad ~ 20 mm,
    continuum.md 1.7): error rows are scaled by S = diag(1,1,1, l,l,l) * task_weights and the
    radian joints by l, giving the dimensionless Jacobian Js = S J Q^-1, Q = diag(l,l,l,l,l,1).
    The step dq = Q^-1 Js^T (Js Js^T + lambda^2 I)^-1 S e, i.e. the form
    dq = Q^-2 J^T (J Q^-2 J^T + lambda^2 W)^-1 e with W = S^-2, is then scaled down uniformly so
    that |dq_i| <= max_step[i] (rad, rad, rad, rad, rad, mm), and q is projected onto ``limits``.
    lambda adapts Levenberg-Marquardt style: a step that lowers |S e| is taken and lambda halved
    (not below ``damping``/1e3); otherwise lambda grows 4x and the step is retried. This keeps
    steps finite near singularities and at unreachable targets, where IK stops "stalled" at the
    closest pose it found. Converged means |p error| <= tol_pos_mm and |rot error| <= tol_rot_rad.
    Set a task weight to 0 to free that task direction (e.g. only position).
    """
    lim = limits if limits is not None else JointLimits()
    p_d = np.asarray(p_d, dtype=float)
    R_d = np.asarray(R_d, dtype=float)
    q = lim.project(_check_q(q0))
    steps = np.asarray(max_step, dtype=float)
    tw = np.asarray(task_weights, dtype=float)
    if p_d.shape != (3,) or R_d.shape != (3, 3) or steps.shape != (6,) or tw.shape != (6,):
        raise ValueError("ik: p_d must be (3,), R_d (3,3), max_step and task_weights (6,)")
    if not (np.all(np.isfinite(p_d)) and np.all(np.isfinite(R_d)) and np.all(np.isfinite(q))):
        raise ValueError("ik: non-finite target or start")
    if rot_scale_mm <= 0.0 or damping <= 0.0 or np.any(steps <= 0.0) or np.any(tw < 0.0):
        raise ValueError("ik: rot_scale_mm, damping and max_step must be > 0, task_weights >= 0")
    ell = float(rot_scale_mm)
    S = np.concatenate((np.ones(3), np.full(3, ell))) * tw
    Qinv = np.array([1.0 / ell] * 5 + [1.0])
    lam = float(damping)
    lam_min, lam_max = damping * 1e-3, 1e6

    def evaluate(qq: FloatArray) -> tuple[FloatArray, float]:
        p, R = fk(qq, geom)
        e = pose_error(p_d, R_d, p, R)
        return e, float(np.linalg.norm(S * e))

    e, cost = evaluate(q)
    it = 0
    worst = 0.0
    reason = "max_iter"
    while True:
        pe, re = float(np.linalg.norm(e[:3])), float(np.linalg.norm(e[3:]))
        if pe <= tol_pos_mm and (re <= tol_rot_rad or np.all(tw[3:] == 0.0)):
            reason = "converged"
            break
        if it >= max_iter:
            break
        Js = (S[:, None] * jacobian(q, geom)) * Qinv[None, :]
        A = Js @ Js.T
        while True:
            it += 1
            dq = Qinv * (Js.T @ np.linalg.solve(A + lam * lam * np.eye(6), S * e))
            ratio = float(np.max(np.abs(dq) / steps))
            if ratio > 1.0:
                dq /= ratio
            q_new = lim.project(q + dq)
            e_new, cost_new = evaluate(q_new)
            if cost_new < cost:
                worst = max(worst, min(ratio, 1.0))
                q, e, cost = q_new, e_new, cost_new
                lam = max(lam * 0.5, lam_min)
                break
            lam *= 4.0
            if lam > lam_max or it >= max_iter:
                break
        if lam > lam_max:
            reason = "stalled"
            break
    return q, IKInfo(converged=reason == "converged", iterations=it,
                     pos_err_mm=float(np.linalg.norm(e[:3])),
                     rot_err_rad=float(np.linalg.norm(e[3:])), damping=lam, max_step=worst,
                     reason=reason)


# --------------------------------------------------------------------------------------------
# Shape
# --------------------------------------------------------------------------------------------

def backbone(q: ArrayLike, geom: RobotGeometry, n: int = 20) -> FloatArray:
    """Backbone points in the task frame, base to tip, for visualisation: [2n + 3, 3].

    Base of segment 1, n points along segment 1 (equal arc length; the curvature is constant so
    a partial arc is the same bend scaled), end of the mid link, n points along segment 2, and
    the tracked tool point (equal to ``fk(q)[0]``).
    """
    qq = _check_q(q)
    if n < 1:
        raise ValueError("backbone: n must be >= 1")
    tx1, ty1, tx2, ty2, phi, d = (float(v) for v in qq)
    cphi, sphi = math.cos(phi), math.sin(phi)
    Rphi = np.array([[cphi, -sphi, 0.0], [sphi, cphi, 0.0], [0.0, 0.0, 1.0]])
    pts = [np.array([0.0, 0.0, d])]
    base_p, base_R = np.array([0.0, 0.0, d]), Rphi
    for tx, ty, L, tail in ((tx1, ty1, geom.L1, geom.Lm), (tx2, ty2, geom.L2, geom.d_t)):
        for k in range(1, n + 1):
            s = k / n
            Rs, ps, _, _ = _segment(tx * s, ty * s, L * s)
            pts.append(base_p + base_R @ ps)
        R_end = base_R @ Rs
        base_p = base_p + base_R @ ps + tail * R_end[:, 2]
        base_R = R_end
        pts.append(base_p)
    P = np.array(pts) - home_tip_model(geom)
    return P @ R_TASK_MODEL.T


# --------------------------------------------------------------------------------------------
# Tendon strokes and motor counts
# --------------------------------------------------------------------------------------------

def _pair_matrix(r: float, b_deg: float) -> FloatArray:
    b = math.radians(b_deg)
    c, s = math.cos(b), math.sin(b)
    return r * np.array([[c, s], [-s, c]])


def stroke_matrix(geom: RobotGeometry) -> FloatArray:
    """4x4 map [theta_x1, theta_y1, theta_x2, theta_y2] (rad) -> slider strokes (mm).

    Stroke k = r * theta * cos(delta - beta_k) = -(length change of the tendon at beta_k): positive
    = the slider pulls (shortens) the tendon at beta_k and releases its antagonist, bending the
    segment towards beta_k (continuum.md 1.5). beta = 0, 90 deg (proximal; offset
    ``proximal_offset_deg``) and 45, 135 deg (distal; ``distal_offset_deg``), measured from model
    +x towards +y. With the defaults: qA = r1 theta_x1, qB = r1 theta_y1,
    qC = r2 (theta_x2 c45 + theta_y2 s45), qD = r2 (-theta_x2 s45 + theta_y2 c45). Ideal
    decoupled routing: the proximal sliders see only segment 1, the distal only segment 2.
    """
    M = np.zeros((4, 4))
    M[:2, :2] = _pair_matrix(geom.r1, geom.proximal_offset_deg)
    M[2:, 2:] = _pair_matrix(geom.r2, geom.distal_offset_deg)
    return M


def joints_to_strokes(q: ArrayLike, geom: RobotGeometry) -> FloatArray:
    """Slider strokes [qA, qB, qC, qD] (mm) = [prox_0, prox_90, dist_45, dist_135].

    ``q`` is (..., 6) or (..., 4) (only the bending coordinates are used); batched.
    """
    qq = np.asarray(q, dtype=float)
    if qq.shape[-1] not in (4, 6):
        raise ValueError(f"q must end in 4 or 6 entries, got shape {qq.shape}")
    return qq[..., :4] @ stroke_matrix(geom).T


def strokes_to_joints(strokes: ArrayLike, geom: RobotGeometry) -> FloatArray:
    """Inverse of :func:`joints_to_strokes`: (..., 4) strokes (mm) -> bending coordinates (rad)."""
    s = np.asarray(strokes, dtype=float)
    if s.shape[-1] != 4:
        raise ValueError(f"strokes must end in 4 entries, got shape {s.shape}")
    # Each pair matrix is r times a rotation, so its inverse is its transpose over r^2.
    M = stroke_matrix(geom)
    Minv = np.zeros((4, 4))
    Minv[:2, :2] = M[:2, :2].T / geom.r1 ** 2
    Minv[2:, 2:] = M[2:, 2:].T / geom.r2 ** 2
    return s @ Minv.T


def counts_matrix(geom: RobotGeometry, counts_per_unit: Sequence[float]) -> FloatArray:
    """6x6 linear map q -> motor counts (the whole chain counts <-> strokes <-> bending is linear).

    ``counts_per_unit``: 6 numbers in the order of config/sim.toml's axes: four sliders in
    counts/mm, rotation in counts/deg, translation in counts/mm. Counts are 0 at q = 0 (the paper
    zeroes the encoders at the straight home pose). Positive counts = positive stroke (pull),
    +phi, +d; a drive wired the other way is described by a negative counts_per_unit.
    Useful as the actuator Jacobian: d(counts) = C dq, so J_u = J C^-1.
    """
    c = np.asarray(counts_per_unit, dtype=float)
    if c.shape != (6,) or not np.all(np.isfinite(c)) or np.any(c == 0.0):
        raise ValueError("counts_per_unit must be 6 finite non-zero numbers")
    C = np.zeros((6, 6))
    C[:4, :4] = c[:4, None] * stroke_matrix(geom)
    C[4, 4] = c[4] * 180.0 / math.pi
    C[5, 5] = c[5]
    return C


def joints_to_counts(q: ArrayLike, geom: RobotGeometry, counts_per_unit: Sequence[float]
                     ) -> FloatArray:
    """Motor counts [prox_0, prox_90, dist_45, dist_135, rotation, translation] for q (..., 6).

    Returned as floats; round (np.rint) when commanding drives.
    """
    qq = np.asarray(q, dtype=float)
    if qq.shape[-1] != 6:
        raise ValueError(f"q must end in 6 entries, got shape {qq.shape}")
    return qq @ counts_matrix(geom, counts_per_unit).T


def counts_to_joints(counts: ArrayLike, geom: RobotGeometry, counts_per_unit: Sequence[float]
                     ) -> FloatArray:
    """Inverse of :func:`joints_to_counts`: (..., 6) motor counts -> q (..., 6)."""
    u = np.asarray(counts, dtype=float)
    if u.shape[-1] != 6:
        raise ValueError(f"counts must end in 6 entries, got shape {u.shape}")
    c = np.asarray(counts_per_unit, dtype=float)
    counts_matrix(geom, c)                                   # validates c
    bend = strokes_to_joints(u[..., :4] / c[:4], geom)
    out = np.empty(u.shape)
    out[..., :4] = bend
    out[..., 4] = np.radians(u[..., 4] / c[4])
    out[..., 5] = u[..., 5] / c[5]
    return out
