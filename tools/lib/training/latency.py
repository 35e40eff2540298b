"""How long the tracked pose lags the commanded counts in a recording, and the recording with
each command paired with the pose it produced.

Why: a sample of ``tools/acquire`` pairs the counts the daemon had commanded at that moment
with the Aurora's latest pose, which shows the tip as it was tens of milliseconds earlier
(the drives follow their command, the tracker measures at 40 Hz and its frame then crosses
the serial line). Trained on those pairs, a model learns to command ahead of the pose it is
asked for by the recording's tip speed times that lag: paired as recorded, the GRU's tip
led the nested rectangle's reference on the twin by up to ~0.8 mm while moving
(docs/controllers.md). On the twin's dataset the estimate below is 45 ms (the tracker's
30 ms behind the truth plus its 40 Hz frame hold; the drives' ~25 ms of following is
mostly inside the 100 ms command steps).

The lag is estimated from the recording itself: the shift ``D`` for which the nominal model's
tip at the commanded counts best matches the tracked position ``D`` later, over the samples
in motion, after removing the mean offset (the nominal model's static error is not a lag),
found per speed band and reduced to its speed-independent part (the play's apparent lag
falls with speed, a latency does not: :func:`estimate_pose_delay`).
The pose at ``t + D`` is interpolated between the two samples around it (positions linearly,
orientations by normalised quaternion interpolation); it is valid only where both are.
"""

from __future__ import annotations

import numpy as np

from controllers.base import ControlContext
from controllers.dataset import Dataset
from controllers.kinematics import counts_to_joints, fk

MAX_DELAY_S = 0.25
STEP_S = 0.005
MOVING_MM_S = 5.0              # tip speed (nominal model) above which a sample counts as moving
MIN_MOVING = 50                # fewer moving samples: no estimate (0 s)
SPEED_BINS = 5                 # speed quantile bins for separating latency from play
MIN_INVERSE_SPEED_SPREAD = 1e-3   # s/mm across the bins, below which the speeds are one


def estimate_pose_delay(ds: Dataset, ctx: ControlContext) -> float:
    """The constant lag L (s, a multiple of ``STEP_S`` in [0, MAX_DELAY_S]) of the tracked
    position behind the nominal tip of the commanded counts; 0 when the recording barely moves.

    The best shift is found in ``SPEED_BINS`` bins of tip speed and fitted as D(v) = L + b/v:
    the tendons' play is taken up in a time that shrinks with speed (width / speed), the
    drives' and the tracker's latency does not. The whole recording's best shift would
    mix both (70 ms on the twin's dataset, whose latency part is ~45 ms), and a model
    paired that late learns to lag on fast, turning paths (docs/controllers.md).
    """
    t = ds.arrays["t_s"]
    if len(t) < 3:
        return 0.0
    tip = np.array([fk(counts_to_joints(u, ctx.geometry, ctx.counts_per_unit), ctx.geometry)[0]
                    for u in ds.arrays["commanded_counts"]])
    speed = np.linalg.norm(np.gradient(tip, t, axis=0), axis=1)
    moving = speed > MOVING_MM_S
    if moving.sum() < MIN_MOVING:
        return 0.0
    edges = np.quantile(speed[moving], np.linspace(0.0, 1.0, SPEED_BINS + 1))
    bins = [moving & (speed >= lo) & (speed <= hi) for lo, hi in zip(edges[:-1], edges[1:])]
    delays = np.arange(0.0, MAX_DELAY_S + STEP_S / 2, STEP_S)
    rms = np.full((len(delays), len(bins)), np.inf)
    for i, delay in enumerate(delays):
        position, _, valid = _at(ds, t + delay)
        for j, in_bin in enumerate(bins):
            keep = in_bin & valid
            if keep.sum() >= 3:
                residual = tip[keep] - position[keep]
                residual -= residual.mean(axis=0)
                rms[i, j] = np.sqrt(np.mean(np.sum(residual ** 2, axis=1)))
    best = delays[np.argmin(rms, axis=0)]
    inverse_speed = np.array([1.0 / np.median(speed[b]) for b in bins])
    if np.ptp(inverse_speed) < MIN_INVERSE_SPEED_SPREAD:      # one speed: nothing to separate
        lag = float(np.mean(best))
    else:
        lag = float(np.polyfit(inverse_speed, best, 1)[1])
    return round(float(np.clip(round(lag / STEP_S) * STEP_S, 0.0, MAX_DELAY_S)), 3)


def with_pose_delay(ds: Dataset, delay_s: float) -> Dataset:
    """``ds`` with each sample's tracker pose replaced by the pose ``delay_s`` later (and its
    ``tracker_valid``/``usable`` where that pose exists); unchanged for 0."""
    if delay_s == 0.0:
        return ds
    position, quaternion, valid = _at(ds, ds.arrays["t_s"] + delay_s)
    arrays = dict(ds.arrays, tracker_position=np.where(valid[:, None], position, np.nan),
                  tracker_quaternion=np.where(valid[:, None], quaternion, np.nan),
                  tracker_valid=valid, usable=ds.arrays["usable"] & valid)
    return Dataset(arrays, ds.meta, ds.sha256)


def _at(ds: Dataset, times: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Tracked position, quaternion and validity interpolated at ``times`` (NaN/False past
    the recording's end or next to an invalid sample)."""
    a = ds.arrays
    t, p, q, ok = a["t_s"], a["tracker_position"], a["tracker_quaternion"], a["tracker_valid"]
    j = np.clip(np.searchsorted(t, times, side="right") - 1, 0, len(t) - 2)
    k = j + 1
    inside = (times >= t[0]) & (times <= t[-1])
    valid = inside & ok[j] & ok[k]
    w = np.clip((times - t[j]) / np.maximum(t[k] - t[j], 1e-9), 0.0, 1.0)[:, None]
    position = (1.0 - w) * p[j] + w * p[k]
    qk = q[k] * np.where(np.sum(q[j] * q[k], axis=1, keepdims=True) < 0.0, -1.0, 1.0)
    quaternion = (1.0 - w) * q[j] + w * qk
    norm = np.linalg.norm(quaternion, axis=1, keepdims=True)
    valid &= np.isfinite(norm[:, 0]) & (norm[:, 0] > 0.0)
    quaternion = quaternion / np.where(norm > 0.0, norm, 1.0)
    return position, quaternion, valid
