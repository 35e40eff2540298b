"""The paper's error metrics (Tables V and VI: MAE | STD per axis, RMSE), vs the tracker
and vs the twin's truth.

* Position error e_p = p_ref − p, mm, per task axis X/Y/Z.
* Orientation error e_o = log(R_ref Rᵀ), the rotation vector (in the task frame) that turns
  the measured orientation onto the reference, in degrees; X/Y/Z are its components, its norm
  is the angle between the two orientations.
* Per axis: MAE = mean |e|, STD = standard deviation (population) of |e|; RMSE_pos =
  √mean |e_p|², RMSE_ori = √mean angle². Pooled over every sample of every counted run.
* A sample counts from the first point sent (HOLD_S after ``reference_t0``, where the reference
  no longer depends on the pose the daemon prepends) to the reference's end; vs the tracker
  only where its pose was valid. A run that ended in an error or fell back to another
  controller is not counted, and is listed under ``failures``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from controllers.kinematics import FloatArray, so3_log
from tools.lib.evaluation.runner import LegRecord, RunRecord

@dataclass(frozen=True)
class Errors:
    pos: FloatArray            # (n, 3) mm
    ori: FloatArray            # (n, 3) degrees

    @staticmethod
    def concat(parts: list[Errors]) -> Errors:
        if not parts:
            return Errors(np.zeros((0, 3)), np.zeros((0, 3)))
        return Errors(np.vstack([e.pos for e in parts]), np.vstack([e.ori for e in parts]))


def pose_errors(p_ref: FloatArray, R_ref: FloatArray, p: FloatArray, R: FloatArray) -> Errors:
    """Errors of n measured poses (n, 3) / (n, 3, 3) against n reference poses."""
    ori = np.array([np.degrees(so3_log(Rd @ Rm.T)) for Rd, Rm in zip(R_ref, R)]).reshape(-1, 3)
    return Errors(np.asarray(p_ref, dtype=float) - np.asarray(p, dtype=float), ori)


def in_window(rec: LegRecord) -> np.ndarray:
    """The samples from the first sent point to the end of the reference."""
    t = rec.t - rec.reference_t0
    return (t >= rec.leg.times[0]) & (t <= rec.leg.times[-1])


def leg_errors(rec: LegRecord, source: str) -> Errors:
    """Errors of the leg's samples in the window against its reference, vs ``source``
    ("tracker" or "truth")."""
    p, R = (rec.tracker_p, rec.tracker_R) if source == "tracker" else (rec.truth_p, rec.truth_R)
    keep = in_window(rec) & np.all(np.isfinite(p), axis=1)
    ref = rec.leg.reference(rec.reference_t0)
    poses = [ref.pose(float(t)) for t in rec.t[keep]]
    return pose_errors(np.array([q for q, _ in poses]).reshape(-1, 3),
                       np.array([Rd for _, Rd in poses]).reshape(-1, 3, 3), p[keep], R[keep])


def summarize(e: Errors) -> dict[str, Any]:
    """The contract's metric keys (None where there is no sample) and the sample count."""
    n = len(e.pos)
    if n == 0:
        return {"rmse_pos_mm": None, "rmse_ori_deg": None, "mae_pos_mm": None,
                "std_pos_mm": None, "mae_ori_deg": None, "std_ori_deg": None, "samples": 0}
    ap, ao = np.abs(e.pos), np.abs(e.ori)
    return {"rmse_pos_mm": _rounded(math.sqrt(float(np.mean(np.sum(e.pos ** 2, axis=1))))),
            "rmse_ori_deg": _rounded(math.sqrt(float(np.mean(np.sum(e.ori ** 2, axis=1))))),
            "mae_pos_mm": _rounded(ap.mean(axis=0)), "std_pos_mm": _rounded(ap.std(axis=0)),
            "mae_ori_deg": _rounded(ao.mean(axis=0)), "std_ori_deg": _rounded(ao.std(axis=0)),
            "samples": n}


def _rounded(v: Any) -> Any:
    return [round(float(x), 4) for x in v] if np.ndim(v) else round(float(v), 4)


def counted(runs: list[RunRecord]) -> list[RunRecord]:
    return [r for r in runs if r.problem is None]


def errors_of(runs: list[RunRecord], source: str, label: str | None = None) -> Errors:
    """Pooled errors of the counted runs (of the legs named ``label``, or all)."""
    return Errors.concat([leg_errors(rec, source) for run in counted(runs) for rec in run.legs
                          if label is None or rec.leg.label == label])


def run_summary(run: RunRecord, source: str = "tracker") -> dict[str, Any]:
    """One run's metrics (the progress line, the per-run lists)."""
    return summarize(Errors.concat([leg_errors(rec, source) for rec in run.legs]))


def _vs_both(runs: list[RunRecord], label: str | None = None) -> dict[str, Any]:
    """The metrics vs the tracker, and the same vs the truth under ``truth`` (None without)."""
    truth = summarize(errors_of(runs, "truth", label))
    return {**summarize(errors_of(runs, "tracker", label)),
            "truth": truth if truth["samples"] else None}


def _last_lag(run: RunRecord) -> float | None:
    """The daemon's drive-lag estimate at the end of the run's last leg that reported one."""
    lags = [rec.drive_lag_s for rec in run.legs if rec.drive_lag_s is not None]
    return round(lags[-1], 4) if lags else None


def result_entry(controller: str, kind: str, runs: list[RunRecord]) -> dict[str, Any]:
    """One ``results`` item of the JSON (docs/evaluate.md): the contract's keys vs the
    tracker, the same vs the truth under ``truth``, per point for task B."""
    task = runs[0].task
    ok = counted(runs)
    entry: dict[str, Any] = {"controller": controller, "task": task.name, "runs": len(ok),
                             **_vs_both(runs), "kind": kind, "attempts": len(runs)}
    window = sum(int(in_window(rec).sum()) for run in ok for rec in run.legs)
    per_run = [run_summary(r) for r in ok]
    entry.update({"tracker_invalid": window - entry["samples"],
                  "run_rmse_pos_mm": [m["rmse_pos_mm"] for m in per_run],
                  "run_rmse_ori_deg": [m["rmse_ori_deg"] for m in per_run],
                  "run_drive_lag_s": [_last_lag(r) for r in ok],
                  "failures": [r.problem for r in runs if r.problem is not None]})
    labels = [leg.label for leg in task.legs if leg.label]
    if labels:
        entry["points"] = {label: _vs_both(runs, label) for label in labels}
    return entry
