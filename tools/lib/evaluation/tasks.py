"""The paper's evaluation tasks (section IV) as point lists for the daemon's ``track``.

A task is one or more legs; a leg is one ``track`` call. The robot is first brought to rest
at the leg's first pose (``move_to``), and the point list sent begins with that same pose at
``HOLD_S``: from then on the reference is exactly the daemon's (controllers/trajectory.py
``Waypoints``: min-jerk between points, every point at rest), whatever present tip the daemon
prepends at time 0. Positions in mm in the task frame, orientations as rotation matrices.
The definitions shown in the report are the builders' docstrings, so they cannot drift apart.
"""

from __future__ import annotations

import inspect
import math
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from controllers.kinematics import FloatArray, matrix_to_quaternion, so3_exp
from controllers.trajectory import Waypoints
from tools.lib.hysteresisbench import nested_rectangle_waypoints

HOLD_S = 0.5                   # rest at the first pose before the path starts (see above)
HOME = (0.0, 10.0, 0.0)        # every run starts here, so runs are comparable
DEFAULT_SPEED_MM_S = 4.0       # mean tip speed: the rectangle's +Y leg then needs 40 % of the
                               # translation axis's 10 mm/s, 75 % at the peaks of the min-jerk
                               # moves between points (the daemon refuses > 90 %)
POINT_DT_S = 0.1               # paths: a point every 0.1 s (the daemon's min-jerk between
                               # points then strays < 0.06 mm from constant speed at 4 mm/s)
RAMP_S = 1.0                   # paths: the speed rises and falls smoothly over this long

RECTANGLE_PLANE_Y = 15.0
RECTANGLE_STEP = 5.0
LISSAJOUS_CENTER = (0.0, 6.0, 0.0)
LISSAJOUS_AMPLITUDE = 15.0
TASK_B_POINTS = {"P1": (-6.0, 8.0, 0.0), "P2": (0.0, 8.0, -6.0),
                 "P3": (6.0, 8.0, 0.0), "P4": (0.0, 8.0, 6.0)}
CONE_TILT_DEG = 30.0
CONE_STEP_DEG = 30.0
CONE_STEPS = 12
ORIENTATION_STEP_S = 1.0       # each 30° step of the tool axis (a ~15° turn of the tip)
ORIENTATION_DWELL_S = 1.0      # then held

PEG_TRANSFER = "peg_transfer"  # teleoperated, not a path: tools/lib/evaluation/peg.py


@dataclass(frozen=True)
class Leg:
    """One ``track`` call: poses reached at ``times`` (s from the call), the first held."""

    label: str
    times: FloatArray          # (n,), times[0] == HOLD_S
    positions: FloatArray      # (n, 3)
    rotations: FloatArray      # (n, 3, 3)

    @property
    def duration_s(self) -> float:
        return float(self.times[-1])

    def track_params(self) -> dict[str, Any]:
        """The request; orientations are always given, so "held" never means the present
        (possibly tracked) orientation of the tip."""
        return {"points": self.positions.tolist(), "times": self.times.tolist(),
                "quaternions": [matrix_to_quaternion(R).tolist() for R in self.rotations]}

    def reference(self, t0: float) -> Waypoints:
        """The daemon's reference for a track that started at ``t0`` (status
        ``controller.motion.reference_t0``), exact from ``t0 + times[0]`` on."""
        return Waypoints(t0, self.times, self.positions, list(self.rotations))


@dataclass(frozen=True)
class Task:
    name: str
    title: str
    definition: str            # Markdown, from the builder's docstring
    legs: tuple[Leg, ...]


def _leg(label: str, times: FloatArray, positions: FloatArray,
         rotations: FloatArray | None = None) -> Leg:
    """A leg from a path whose first point is reached at time 0: shifted by HOLD_S and the
    start repeated at HOLD_S."""
    positions = np.asarray(positions, dtype=float)
    if rotations is None:
        rotations = np.repeat(np.eye(3)[None], len(positions), axis=0)
    return Leg(label, HOLD_S + np.asarray(times, dtype=float), positions,
               np.asarray(rotations, dtype=float))


def constant_speed(polyline: FloatArray, speed: float, dt: float = POINT_DT_S,
                   ramp_s: float = RAMP_S) -> tuple[FloatArray, FloatArray]:
    """(times, points) every ``dt`` along ``polyline`` at ``speed``, the speed ramped up and
    down with a min-jerk profile over ``ramp_s``; the path starts and ends at rest."""
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(polyline, axis=0), axis=1))])
    length = float(cum[-1])
    ramp = min(ramp_s, length / speed)
    total = length / speed + ramp
    t = np.linspace(0.0, total, int(math.ceil(total / dt)) + 1)

    def ramped(x: FloatArray) -> FloatArray:   # ∫ min_jerk: distance covered while ramping
        x = np.clip(x, 0.0, 1.0)
        return speed * ramp * x ** 4 * (2.5 + x * (-3.0 + x))

    arc = np.where(t < ramp, ramped(t / ramp), speed * (t - ramp / 2.0))
    arc = np.where(t > total - ramp, length - ramped((total - t) / ramp), arc)
    points = np.stack([np.interp(arc, cum, polyline[:, i]) for i in range(3)], axis=1)
    return t, points


# ------------------------------------------------------------------------------ task A

def rectangle(speed: float, quick: bool = False) -> Task:
    """From the straight home pose (0, 0, 0) the tip goes 15 mm along +Y to the plane y = 15 mm,
    then along +X to (a, 15, 0) and once round the rectangle (a, 0) → (a, b) → (−a, b) →
    (−a, −b) → (a, −b) → (a, 0) in the X–Z plane; then out along +X to the next, larger one. Half sizes (a, b) = (10, 5), (15, 10), (20, 15) mm: 20 × 10, 30 × 20 and 40 × 30 mm (X × Z),
    each lap "enlarged by 5 mm on every side" up to the outermost 40 × 30 mm, the same path as
    the twin's calibration (tools/lib/hysteresisbench.py, docs/twin.md). Orientation held along
    +Y (identity). Points every 0.1 s at `--speed` mm/s along the path, as the calibration's
    samples are evenly spaced along it (speed ramped over 1 s at both ends; the corners are
    taken at speed). `--quick`: the first (20 × 10) rectangle only."""
    outer = (20.0, 10.0) if quick else (40.0, 30.0)
    times, points = constant_speed(
        nested_rectangle_waypoints(RECTANGLE_PLANE_Y, *outer, RECTANGLE_STEP), speed)
    return Task("rectangle", "Task A: nested rectangle", _doc(rectangle),
                (_leg("", times, points),))


def lissajous_polyline(loops: int = 2, n_per_loop: int = 2000) -> FloatArray:
    """The two figure-eights of :func:`lissajous`, densely sampled (loop 1 vertical, 2
    horizontal), from the centre back to the centre."""
    a = LISSAJOUS_AMPLITUDE
    s = np.linspace(0.0, 2.0 * math.pi, n_per_loop + 1)
    vertical = np.stack([a / 2.0 * np.sin(2.0 * s), np.zeros_like(s), a * np.sin(s)], axis=1)
    horizontal = np.stack([a * np.sin(s), np.zeros_like(s), a / 2.0 * np.sin(2.0 * s)], axis=1)
    curve = vertical if loops == 1 else np.vstack([vertical, horizontal[1:]])
    return curve + np.asarray(LISSAJOUS_CENTER)


def lissajous(speed: float, quick: bool = False) -> Task:
    """Two 1:2 Lissajous figure-eights of 15 mm amplitude in the plane y = 6 mm (6 mm above
    the X–Z plane), both centred on the start (0, 6, 0): first the vertical one (along Z),
    x = 7.5 sin 2s, z = 15 sin s, then the horizontal one (along X), x = 15 sin s,
    z = 7.5 sin 2s, s from 0 to 2π each (mm). With the short axis at half the amplitude the
    two loops meet at the centre with the same tangent and speed, the paper's "transitions
    smoothly". The paper gives the amplitude, the loops in Z then X, the common centre and
    the 6 mm; the 1:2 ratio and the half-amplitude short axis are our reading. Orientation
    held along +Y. Points every 0.1 s at `--speed` mm/s along the curve (speed ramped over
    1 s at both ends). `--quick`: the vertical loop only."""
    times, points = constant_speed(lissajous_polyline(1 if quick else 2), speed)
    return Task("lissajous", "Task A: Lissajous", _doc(lissajous), (_leg("", times, points),))


# ------------------------------------------------------------------------------ task B

def cone_rotations(steps: int = CONE_STEPS, tilt_deg: float = CONE_TILT_DEG,
                   step_deg: float = CONE_STEP_DEG) -> FloatArray:
    """R_k, k = 0..steps-1: tool axis (R_k e_y) ``tilt_deg`` from +Y, turned k·``step_deg``
    about Y; R_k is the rotation of ``tilt_deg`` about e_y × axis (no roll)."""
    tilt, out = math.radians(tilt_deg), []
    for k in range(steps):
        phi = math.radians(step_deg * k)
        out.append(so3_exp(tilt * np.array([math.cos(phi), 0.0, -math.sin(phi)])))
    return np.array(out)


def tool_axis(R: FloatArray) -> FloatArray:
    """The instrument axis (+Y of the tip frame) in the task frame."""
    return np.asarray(R)[..., :, 1]


def orientation(speed: float, quick: bool = False) -> Task:
    """At each of P1 (−6, 8, 0), P2 (0, 8, −6), P3 (6, 8, 0), P4 (0, 8, 6) mm the position is
    held while the tool axis, 30° from +Y, turns about Y in 12 steps of 30° (φ = 0°, 30°, …
    330°), sweeping a cone of 30° half-angle: axis a_k = (sin 30° sin φ_k, cos 30°,
    sin 30° cos φ_k), orientation R_k the 30° rotation about e_y × a_k, i.e. no roll about the
    tool axis. (Turning the whole pose about Y, the literal reading, would roll the tool a
    full turn, beyond the rotation axis's ±180°.) The robot moves to (P, R_0) first; each
    step then takes 1 s (min-jerk) and is held 1 s. One leg (`track` call) per point; `--speed`
    does not apply. `--quick`: P1 and the first 4 orientations only."""
    rotations = cone_rotations(4 if quick else CONE_STEPS)
    period = ORIENTATION_STEP_S + ORIENTATION_DWELL_S
    times = [0.0]
    for k in range(1, len(rotations)):
        times += [k * period - ORIENTATION_DWELL_S, k * period]
    held = np.repeat(rotations, 2, axis=0)[1:]
    legs = []
    for label, p in list(TASK_B_POINTS.items())[:1 if quick else None]:
        legs.append(_leg(label, np.array(times), np.repeat([p], len(times), axis=0), held))
    return Task("orientation", "Task B: orientation at a fixed tip position", _doc(orientation),
                tuple(legs))


def _doc(builder: Callable[..., Task]) -> str:
    return " ".join(inspect.cleandoc(builder.__doc__ or "").split())


BUILDERS: dict[str, Callable[[float, bool], Task]] = {
    "rectangle": rectangle, "lissajous": lissajous, "orientation": orientation}


def build(name: str, speed: float = DEFAULT_SPEED_MM_S, quick: bool = False) -> Task:
    """The path task ``name``; ValueError for the peg transfer (not a path) or an unknown one."""
    if name == PEG_TRANSFER:
        raise ValueError(f"{name} is teleoperated, not a path (tools/lib/evaluation/peg.py)")
    if name not in BUILDERS:
        known = ", ".join([*BUILDERS, PEG_TRANSFER])
        raise ValueError(f"unknown task {name!r} (tasks: {known})")
    if not (math.isfinite(speed) and speed > 0.0):
        raise ValueError("the speed must be > 0 mm/s")
    return BUILDERS[name](speed, quick)

