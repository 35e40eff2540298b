"""The data contract of the learned controllers: features, windows, ONNX names and metadata.

One module shared by ``tools/acquire`` (writes datasets), ``tools/train`` (builds windows,
exports ONNX) and the ONNX runner (checks metadata, builds the same window at run time), so
the three cannot drift apart.

Model (paper section IV): the motor counts u_k from the desired pose and the 6 motor counts
of the previous steps. A window of ``HISTORY`` = 5 rows for target step k, oldest first::

    row i (i = 0..4, time k-4+i) =
        [pose_features(x_{k-4+i}) (9), m_{k-4+i} (6), u_{k-5+i} (6)]              -> 21 numbers

so the last row carries the desired pose x_k, its nominal counts m_k and the previous command
u_{k-1}. ``m`` is the nominal constant-curvature model's answer for the pose (its inverse
kinematics, :func:`nominal_counts`): the model learns what the nominal model gets wrong
(hysteresis, model mismatch, load) on top of it, instead of the whole inverse map from a few
thousand samples, and its output is anchored to the pose rather than to its own previous
outputs (which, fed back in closed loop, let a teacher-forced model drift away). Output: u_k
(6 counts). The FNN sees the window flattened, the LSTM/GRU as a sequence. The ONNX graph
takes and returns raw units (mm, unit-vector components, encoder counts, float32); its
normalisation is inside the graph and recorded in the metadata, with the nominal geometry
the anchors were computed with (the daemon refuses a model made for another geometry).

Pose features: position (mm, task frame) and the first two columns of the rotation matrix
(the continuous 6-D rotation representation of Zhou et al. 2019: no wrap, no sign ambiguity).
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from controllers.kinematics import (KINEMATIC_AXES, FloatArray, JointLimits, RobotGeometry,
                                    counts_to_joints, ik, joints_to_counts)

HISTORY = 5
POSE_FEATURES = 9
COUNT_FEATURES = len(KINEMATIC_AXES)
NOMINAL = slice(POSE_FEATURES, POSE_FEATURES + COUNT_FEATURES)          # m in a row
PREVIOUS = slice(POSE_FEATURES + COUNT_FEATURES, POSE_FEATURES + 2 * COUNT_FEATURES)   # u
STEP_FEATURES = POSE_FEATURES + 2 * COUNT_FEATURES     # 21
INPUT_NAME = "window"                              # float32 (batch, HISTORY, STEP_FEATURES)
OUTPUT_NAME = "counts"                             # float32 (batch, 6)
METADATA_KEY = "desectbot"                         # ONNX metadata_props key, value = JSON
FORMAT_VERSION = 1
KINDS = ("fnn", "lstm", "gru")

FEATURE_NAMES = (["x_mm", "y_mm", "z_mm", "r00", "r10", "r20", "r01", "r11", "r21"]
                 + [f"{a}_nominal_counts" for a in KINEMATIC_AXES]
                 + [f"{a}_prev_counts" for a in KINEMATIC_AXES])

#: Keys every model's metadata must have (see :func:`check_metadata`).
REQUIRED_METADATA = {
    "format_version": int, "kind": str, "input_name": str, "output_name": str,
    "history": int, "sample_period_s": float, "input_features": list, "output_features": list,
    "axes": list, "counts_per_unit": list, "geometry": dict, "normalisation": dict,
    "dataset_sha256": str,
    "code_version": str, "validation": dict,
}


def pose_features(position: FloatArray, rotation: FloatArray) -> FloatArray:
    """(..., 3) positions and (..., 3, 3) rotations -> (..., 9) features."""
    p = np.asarray(position, dtype=float)
    R = np.asarray(rotation, dtype=float)
    return np.concatenate([p, R[..., :, 0], R[..., :, 1]], axis=-1)


def nominal_counts(positions: FloatArray, rotations: FloatArray, geometry: RobotGeometry,
                   counts_per_unit: FloatArray, limits: JointLimits,
                   start_counts: FloatArray | None = None) -> FloatArray:
    """(N, 6) counts the nominal model needs for each of N poses (inverse kinematics, each
    warm-started at the previous answer, the first at ``start_counts`` or home)."""
    q = np.zeros(6) if start_counts is None else counts_to_joints(start_counts, geometry,
                                                                  counts_per_unit)
    out = np.empty((len(positions), COUNT_FEATURES))
    for i, (p, R) in enumerate(zip(positions, rotations)):
        q, _ = ik(p, R, q, geometry, limits=limits, max_iter=60, tol_pos_mm=1e-4,
                  tol_rot_rad=1e-5)
        out[i] = joints_to_counts(q, geometry, counts_per_unit)
    return out


def training_windows(poses: FloatArray, nominal: FloatArray, counts: FloatArray,
                     usable: np.ndarray) -> tuple[FloatArray, FloatArray, np.ndarray]:
    """All windows of a recording: X (M, HISTORY, 21), Y (M, 6) and the target index of each.

    ``poses`` (N, 9) measured pose features, ``nominal`` (N, 6) their nominal counts,
    ``counts`` (N, 6) commanded counts, ``usable`` (N,) bool: a window is built only where
    its HISTORY pose rows and the HISTORY + 1 commands are all usable (no gap, no rejected
    sample inside a window).
    """
    poses = np.asarray(poses, dtype=float)
    nominal = np.asarray(nominal, dtype=float)
    counts = np.asarray(counts, dtype=float)
    ok = np.asarray(usable, dtype=bool)
    n = len(poses)
    if counts.shape != (n, COUNT_FEATURES) or nominal.shape != (n, COUNT_FEATURES) \
            or poses.shape != (n, POSE_FEATURES) or ok.shape != (n,):
        raise ValueError("training_windows: poses (N,9), nominal and counts (N,6), usable (N,)")
    need = HISTORY + 1                                   # samples k-5 .. k
    if n < need:
        return (np.zeros((0, HISTORY, STEP_FEATURES)), np.zeros((0, COUNT_FEATURES)),
                np.zeros(0, dtype=int))
    run = np.convolve(ok.astype(int), np.ones(need, dtype=int), mode="valid")  # run[j]: j..j+5
    targets = np.nonzero(run == need)[0] + HISTORY       # k = j + 5
    rows = targets[:, None] + np.arange(-HISTORY + 1, 1)[None, :]              # k-4 .. k
    X = np.concatenate([poses[rows], nominal[rows], counts[rows - 1]], axis=2)
    return X, counts[targets], targets


def check_metadata(meta: Any) -> dict[str, Any]:
    """The metadata dict if it is complete and consistent with this code, else ValueError
    naming the first problem."""
    if not isinstance(meta, dict):
        raise ValueError("model metadata must be a JSON object")
    for key, typ in REQUIRED_METADATA.items():
        if key not in meta:
            raise ValueError(f"model metadata lacks {key!r}")
        value = meta[key]
        if typ is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if not isinstance(value, typ) or isinstance(value, bool):
            raise ValueError(f"model metadata {key!r} must be {typ.__name__}, got {value!r}")
    if meta["format_version"] != FORMAT_VERSION:
        raise ValueError(f"model format_version {meta['format_version']} is not {FORMAT_VERSION}")
    if meta["kind"] not in KINDS:
        raise ValueError(f"model kind {meta['kind']!r} is not one of {KINDS}")
    if meta["history"] != HISTORY:
        raise ValueError(f"model history {meta['history']} is not {HISTORY}")
    if list(meta["axes"]) != list(KINEMATIC_AXES):
        raise ValueError(f"model axes {meta['axes']} are not {list(KINEMATIC_AXES)}")
    if list(meta["input_features"]) != FEATURE_NAMES:
        raise ValueError("model input_features do not match this code's window layout")
    try:
        RobotGeometry.from_dict(meta["geometry"])
    except (ValueError, TypeError) as exc:
        raise ValueError(f"model geometry is not a nominal geometry: {exc}") from None
    if not 0.001 <= float(meta["sample_period_s"]) <= 10.0:
        raise ValueError(f"model sample_period_s {meta['sample_period_s']} is out of range")
    return meta


def encode_metadata(meta: dict[str, Any]) -> str:
    return json.dumps(check_metadata(meta), sort_keys=True)
