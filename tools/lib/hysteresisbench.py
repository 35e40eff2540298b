"""Bench experiments on the twin: the paper's Table I cyclic test and open-loop nominal IK on
the nested rectangle and at task B's poses.

Table I (paper, "Hysteresis Analysis"): drift, normalised hysteresis area and stroke "under
repeated cyclic loading" at 0/50/100 g. The paper names the metrics but gives no formulas or
protocol, so this module fixes them (docs/twin.md; ASSUMED where not stated):

* protocol: one antagonistic slider pair (default prox_0) is cycled with a triangle
  0 -> +A -> -A -> 0, A = 7 mm (14 mm p-p, inside the +-8 mm slider range of config/sim.toml),
  at 2 mm/s, with the other motors at zero and the load hung at the tip for the whole run;
  the first cycle is preconditioning and discarded (continuum.md 3.4); the tracker samples the
  tip every ``step_mm`` of slider motion;
* the output of the loop is the tendon stroke reaching the segment as the tracker sees it:
  ``s = r_nominal * tip tilt`` in the pair's bending plane (from the tracked orientation);
* mean stroke = mean over cycles of ``max s - min s`` (mm);
* normalised hysteresis area = mean over cycles of ``|loop area in (u, s)| / (u_pp * s_pp)``
  (shoelace);
* mean drift = mean over cycles k >= 1 of ``|p_tip(end of cycle k) - p_tip(end of cycle 0)|``
  (tracked 3-D tip position, mm, at the cycle's return to zero command): the accumulated pose
  deviation over repeated cycles. The PI part is exactly periodic after the first cycle, so this
  isolates the slow drift.

Rectangle (paper, task A): the tip translates 15 mm along +Y to the plane, then tracks
concentric rectangles in the X-Z plane, each lap enlarged by 5 mm on every side, up to
40 mm (X) x 30 mm (Z), orientation held at home (tool along +Y), sampled at 5 Hz. Open-loop
"Jacobian" control: per sample, ``controllers.kinematics.ik`` on the nominal model (warm-started
from the previous solution) -> counts -> twin; RMSE against the tracked pose.

Task B (paper, orientation at a fixed tip point): the same open-loop IK at each of P1-P4 with
the 12 orientations of the 30° cone (tools/lib/evaluation/tasks.py), each held 1 s, scored at
rest against the RMSE the paper's Jacobian MAE | STD cells imply.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from controllers.kinematics import (
    R_TASK_MODEL,
    RobotGeometry,
    ik,
    joints_to_counts,
    quaternion_to_matrix,
    so3_log,
)
from hal.sim.twin import Twin, TwinParams

FloatArray = NDArray[np.float64]

# Paper Table I: load (g) -> (mean drift mm, normalised hysteresis area, mean stroke mm).
PAPER_TABLE1: dict[int, tuple[float, float, float]] = {
    0: (0.41, 0.0119, 13.40),
    50: (0.46, 0.0134, 11.16),
    100: (0.47, 0.0152, 9.72),
}
# Paper Table (task A, nested rectangle): Jacobian RMSE position (mm), orientation (deg).
PAPER_RECT_JACOBIAN = (2.38, 9.70)
METRICS = ("drift_mm", "hn", "stroke_mm")
SLIDERS = ("prox_0", "prox_90", "dist_45", "dist_135")


# --------------------------------------------------------------------------------------------
# Table I
# --------------------------------------------------------------------------------------------

def triangle_cycles(amplitude_mm: float, cycles: int, step_mm: float) -> FloatArray:
    """Slider command 0 -> +A -> -A -> 0, ``cycles`` times, every ``step_mm`` (turning points
    included exactly). Shape (cycles, n_per_cycle); each row ends at 0."""
    n = max(1, int(round(amplitude_mm / step_mm)))
    up = np.linspace(0.0, amplitude_mm, n + 1)[1:]
    down = np.linspace(amplitude_mm, -amplitude_mm, 2 * n + 1)[1:]
    back = np.linspace(-amplitude_mm, 0.0, n + 1)[1:]
    one = np.concatenate((up, down, back))
    return np.tile(one, (cycles, 1))


def _bending_direction_task(slider: int, geom: RobotGeometry) -> FloatArray:
    beta = math.radians((geom.proximal_offset_deg if slider < 2 else geom.distal_offset_deg)
                        + 90.0 * (slider % 2))
    return R_TASK_MODEL @ np.array([math.cos(beta), math.sin(beta), 0.0])


def shoelace(x: FloatArray, y: FloatArray) -> float:
    """Signed area of the closed polygon (x, y)."""
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def cyclic_test(params: TwinParams, load_g: float, *, seed: int = 0, slider: int = 0,
                cycles: int = 6, amplitude_mm: float = 7.0, step_mm: float = 0.05,
                speed_mm_s: float = 2.0) -> dict[str, Any]:
    """One row of Table I on a freshly reset twin. Returns the three metrics and the raw loop."""
    if cycles < 2:
        raise ValueError("cyclic_test needs >= 2 cycles (the first is discarded)")
    twin = Twin(params, seed)
    geom = twin.nominal
    cpu = twin.counts_per_unit
    r_nom = geom.r1 if slider < 2 else geom.r2
    e_bend = _bending_direction_task(slider, geom)
    e_axis = np.array([0.0, 1.0, 0.0])
    cmd = triangle_cycles(amplitude_mm, cycles, step_mm)
    dt = step_mm / speed_mm_s
    s = np.empty(cmd.shape)
    p_end = np.empty((cycles, 3))
    counts = np.zeros(6)
    for k in range(cycles):
        for j, u in enumerate(cmd[k]):
            counts[slider] = u * cpu[slider]
            p, quat = twin.step(counts, dt, load_g)
            a = quaternion_to_matrix(quat)[:, 1]               # tracked tool axis
            s[k, j] = r_nom * math.atan2(float(a @ e_bend), float(a @ e_axis))
        p_end[k] = p
    strokes, hns, drifts = [], [], []
    for k in range(1, cycles):
        u, y = cmd[k], s[k]
        s_pp = float(y.max() - y.min())
        u_pp = float(u.max() - u.min())
        strokes.append(s_pp)
        hns.append(abs(shoelace(u, y)) / (u_pp * s_pp))
        drifts.append(float(np.linalg.norm(p_end[k] - p_end[0])))
    return {"drift_mm": float(np.mean(drifts)), "hn": float(np.mean(hns)),
            "stroke_mm": float(np.mean(strokes)), "command_mm": cmd, "stroke_trace_mm": s,
            "cycle_end_positions_mm": p_end}


def table1(params: TwinParams, *, seed: int = 0, loads: tuple[int, ...] = (0, 50, 100),
           **kwargs: Any) -> dict[str, float]:
    """Table I on the twin, flat: ``load{m}_{metric}``, ``..._paper``, ``..._rel_dev``."""
    out: dict[str, float] = {}
    for m in loads:
        res = cyclic_test(params, float(m), seed=seed, **kwargs)
        for i, name in enumerate(METRICS):
            key = f"table1_load{m}_{name}"
            out[key] = res[name]
            if m in PAPER_TABLE1:
                ref = PAPER_TABLE1[m][i]
                out[key + "_paper"] = ref
                out[key + "_rel_dev"] = (res[name] - ref) / ref
    return out


# --------------------------------------------------------------------------------------------
# Nested rectangle, open loop
# --------------------------------------------------------------------------------------------

def nested_rectangle_waypoints(approach_mm: float = 15.0, outer_x_mm: float = 40.0,
                               outer_z_mm: float = 30.0, grow_mm: float = 5.0
                               ) -> FloatArray:
    """Corner points of the task-A path (task frame, mm).

    Home (0,0,0) -> (0, 15, 0) along +Y; then for each lap with half sizes (a, b) = outer/2
    minus 5 mm per lap from the inside out (a, b) = (10, 5), (15, 10), (20, 15): a straight
    segment along +X to (a, 15, 0), the lap (a,0) -> (a,b) -> (-a,b) -> (-a,-b) -> (a,-b) -> (a,0),
    i.e. 20x10, 30x20, 40x30 mm, each enlarged by 5 mm on every side.
    """
    ha, hb = outer_x_mm / 2.0, outer_z_mm / 2.0
    laps = []
    while hb > 1e-9 and ha > 1e-9:
        laps.append((ha, hb))
        ha, hb = ha - grow_mm, hb - grow_mm
    y = approach_mm
    pts = [(0.0, 0.0, 0.0), (0.0, y, 0.0)]
    for a, b in reversed(laps):
        pts += [(a, y, 0.0), (a, y, b), (-a, y, b), (-a, y, -b), (a, y, -b), (a, y, 0.0)]
    return np.array(pts)


def sample_path(waypoints: FloatArray, speed_mm_s: float, rate_hz: float) -> FloatArray:
    """Constant-speed samples along the polyline at the tracker rate (first point excluded)."""
    seg = np.diff(waypoints, axis=0)
    lengths = np.linalg.norm(seg, axis=1)
    cum = np.concatenate(([0.0], np.cumsum(lengths)))
    step = speed_mm_s / rate_hz
    s = np.arange(1, int(math.floor(cum[-1] / step + 1e-9)) + 1) * step
    if s.size == 0 or s[-1] < cum[-1] - 1e-9:
        s = np.append(s, cum[-1])
    out = np.empty((s.size, 3))
    for d in range(3):
        out[:, d] = np.interp(s, cum, waypoints[:, d])
    return out


def _open_loop(twin: Twin, targets: list[tuple[FloatArray, FloatArray]], dt: float,
               steps_per_target: int = 1) -> tuple[FloatArray, FloatArray, int]:
    """Nominal-model IK per target (warm-started from the previous solution) -> rounded counts
    -> the twin, stepped ``steps_per_target`` times by ``dt``; position (mm) and geodesic
    orientation (deg) error against the tracked pose after the last step, IK failures."""
    geom, cpu = twin.nominal, twin.counts_per_unit
    q = np.zeros(6)
    pos_err = np.empty(len(targets))
    ori_err = np.empty(len(targets))
    ik_failed = 0
    for i, (p_d, R_d) in enumerate(targets):
        q, info = ik(p_d, R_d, q, geom)
        ik_failed += not info.converged
        counts = np.rint(joints_to_counts(q, geom, cpu))
        for _ in range(steps_per_target):
            p, quat = twin.step(counts, dt)
        pos_err[i] = float(np.linalg.norm(p_d - p))
        ori_err[i] = float(np.linalg.norm(so3_log(R_d.T @ quaternion_to_matrix(quat))))
    return pos_err, np.degrees(ori_err), ik_failed


def _scored(prefix: str, pos_err: FloatArray, ori_deg: FloatArray, ik_failed: int,
            paper: tuple[float, float]) -> dict[str, Any]:
    pos_rmse = float(np.sqrt(np.mean(pos_err ** 2)))
    ori_rmse = float(np.sqrt(np.mean(ori_deg ** 2)))
    return {
        f"{prefix}_pos_rmse_mm": pos_rmse,
        f"{prefix}_pos_rmse_mm_paper": paper[0],
        f"{prefix}_pos_rmse_mm_rel_dev": (pos_rmse - paper[0]) / paper[0],
        f"{prefix}_ori_rmse_deg": ori_rmse,
        f"{prefix}_ori_rmse_deg_paper": paper[1],
        f"{prefix}_ori_rmse_deg_rel_dev": (ori_rmse - paper[1]) / paper[1],
        f"{prefix}_pos_max_mm": float(pos_err.max()),
        f"{prefix}_ori_max_deg": float(ori_deg.max()),
        f"{prefix}_samples": int(len(pos_err)),
        f"{prefix}_ik_not_converged": int(ik_failed),
    }


def open_loop_rectangle(params: TwinParams, *, seed: int = 0, speed_mm_s: float = 2.0,
                        rate_hz: float = 5.0, nominal: RobotGeometry | None = None
                        ) -> dict[str, Any]:
    """Open-loop nominal-model IK along the nested rectangle, commanded to the twin (load 0)."""
    targets = [(p, np.eye(3)) for p in sample_path(nested_rectangle_waypoints(), speed_mm_s,
                                                   rate_hz)]
    errors = _open_loop(Twin(params, seed, nominal), targets, 1.0 / rate_hz)
    return _scored("rect", *errors, PAPER_RECT_JACOBIAN)


def open_loop_orientation(params: TwinParams, *, seed: int = 0, settle_s: float = 1.0,
                          rate_hz: float = 5.0) -> dict[str, Any]:
    """Open-loop nominal-model IK at task B's 48 poses (P1-P4, the 12 cone orientations each),
    each held ``settle_s`` before it is scored, against what the paper's own MAE | STD cells
    imply for its Jacobian (its printed task B RMSEs are a third of that: docs/evaluate.md)."""
    from tools.lib.evaluation import paper, tasks      # tasks imports this module
    targets = [(np.array(p), R) for p in tasks.TASK_B_POINTS.values()
               for R in tasks.cone_rotations()]
    implied = paper.implied_rmse("orientation", "jacobian", list(tasks.TASK_B_POINTS))
    assert implied is not None
    errors = _open_loop(Twin(params, seed), targets, 1.0 / rate_hz,
                        max(1, round(settle_s * rate_hz)))
    return _scored("task_b", *errors, implied)


# --------------------------------------------------------------------------------------------
# Printing
# --------------------------------------------------------------------------------------------

def format_table1(res: dict[str, float], loads: tuple[int, ...] = (0, 50, 100)) -> str:
    head = (f"{'load':>6} | {'drift mm':>8} {'paper':>6} {'dev':>7} | {'H_n':>7} {'paper':>7} "
            f"{'dev':>7} | {'stroke mm':>9} {'paper':>6} {'dev':>7}")
    lines = ["Table I on the twin (cyclic test; paper values beside)", head, "-" * len(head)]
    for m in loads:
        k = f"table1_load{m}_"
        lines.append(
            f"{m:>4} g | {res[k + 'drift_mm']:8.3f} {res[k + 'drift_mm_paper']:6.2f} "
            f"{100 * res[k + 'drift_mm_rel_dev']:+6.1f}% | {res[k + 'hn']:7.4f} "
            f"{res[k + 'hn_paper']:7.4f} {100 * res[k + 'hn_rel_dev']:+6.1f}% | "
            f"{res[k + 'stroke_mm']:9.2f} {res[k + 'stroke_mm_paper']:6.2f} "
            f"{100 * res[k + 'stroke_mm_rel_dev']:+6.1f}%")
    return "\n".join(lines)


def format_open_loop(res: dict[str, Any], prefix: str, title: str) -> str:
    return "\n".join([
        title,
        f"  position RMSE    {res[prefix + '_pos_rmse_mm']:6.2f} mm   "
        f"paper {res[prefix + '_pos_rmse_mm_paper']:.2f}"
        f"   dev {100 * res[prefix + '_pos_rmse_mm_rel_dev']:+.1f}%",
        f"  orientation RMSE {res[prefix + '_ori_rmse_deg']:6.2f} deg  "
        f"paper {res[prefix + '_ori_rmse_deg_paper']:.2f}"
        f"   dev {100 * res[prefix + '_ori_rmse_deg_rel_dev']:+.1f}%",
        f"  max {res[prefix + '_pos_max_mm']:.2f} mm / {res[prefix + '_ori_max_deg']:.2f} deg "
        f"over {res[prefix + '_samples']} samples; IK not converged: "
        f"{res[prefix + '_ik_not_converged']}",
    ])
