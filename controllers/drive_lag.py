"""How far the drives' measured positions lag the commanded ones, estimated online.

Why: a command takes effect only as fast as the drives follow it (their tuning, the bus,
the cycle missing deadlines on a loaded host), and that costs the turning paths: on the
twin's plant a first-order lag of 50 ms takes the ensemble's Lissajous from 0.85 to 0.92 mm
while the rectangle does not move, and reading the model's reference ahead by the estimated
lag gives it back (docs/controllers.md). The lag is a property of the running drives, so it
is measured on them rather than tuned on the test paths.

Estimate: for a follower with delay τ, ``commanded(t) - measured(t) ≈ τ · d commanded/dt``
on a smooth path. τ is the exponentially weighted least-squares slope of the following
error on the commanded velocity, pooled over the axes with each axis scaled by its velocity
limit (so no axis weighs more for its counts per mm). A sample faster than the velocity
limit (a jump of the command, not a motion) or after a gap in the samples is left out; while
the robot is still there is nothing to estimate from and the last estimate is kept, and
nothing is reported before a tenth of the window has been filled.
"""

from __future__ import annotations

import math

import numpy as np

from controllers.kinematics import FloatArray

__all__ = ["DriveLagEstimator"]

#: Squared fraction of the velocity limit (summed over the axes) averaged over the window
#: below which the robot counts as still and the estimate is not updated.
MIN_MOTION = 1e-3
#: The estimate needs this much of the window filled (0..1, ~0.3 s of a 3 s window), so a
#: motion's first few samples do not set it alone.
MIN_WEIGHT = 0.1
#: The largest lag the estimate reports (controllers.learned_lead_max_s stays within it).
MAX_LAG_S = 0.2
#: Faster than the velocity limit by this factor: the command jumped, not moved.
JUMP_FACTOR = 1.5


class DriveLagEstimator:
    """Feed it the commanded and measured counts as they come; read ``lag_s``."""

    def __init__(self, max_counts_per_s: FloatArray, *, window_s: float = 3.0,
                 max_lag_s: float = MAX_LAG_S, max_gap_s: float = 0.1) -> None:
        scale = np.asarray(max_counts_per_s, dtype=float)
        if scale.ndim != 1 or not np.all(scale > 0):
            raise ValueError("max_counts_per_s must be positive, one per axis")
        if not window_s > 0 or not max_lag_s > 0 or not max_gap_s > 0:
            raise ValueError("window_s, max_lag_s and max_gap_s must be > 0")
        self._scale = scale
        self._window_s = window_s
        self._max_lag_s = max_lag_s
        self._max_gap_s = max_gap_s
        self._previous: tuple[float, FloatArray] | None = None
        self._sum_ev = 0.0
        self._sum_vv = 0.0
        self._sum_w = 0.0                  # the window's filled weight
        self._lag_s: float | None = None
        self.samples = 0                   # samples that moved the estimate

    @property
    def lag_s(self) -> float | None:
        """The estimate in [0, max_lag_s]; None until the robot has moved."""
        return self._lag_s

    def forget_previous(self) -> None:
        """The next sample starts a new stretch (the command was not being followed between)."""
        self._previous = None

    def update(self, t: float, commanded: FloatArray, measured: FloatArray) -> None:
        c = np.asarray(commanded, dtype=float) / self._scale
        previous, self._previous = self._previous, (t, c)
        if previous is None:
            return
        dt = t - previous[0]
        if not 0.0 < dt <= self._max_gap_s:
            return
        v = (c - previous[1]) / dt                       # fractions of the velocity limit
        if not np.all(np.abs(v) <= JUMP_FACTOR):          # also NaN
            return
        e = c - np.asarray(measured, dtype=float) / self._scale    # seconds at full speed
        if not np.all(np.isfinite(e)):
            return
        keep = math.exp(-dt / self._window_s)
        self._sum_ev = keep * self._sum_ev + (1.0 - keep) * float(e @ v)
        self._sum_vv = keep * self._sum_vv + (1.0 - keep) * float(v @ v)
        self._sum_w = keep * self._sum_w + (1.0 - keep)
        if self._sum_w >= MIN_WEIGHT and self._sum_vv > MIN_MOTION * self._sum_w:
            self._lag_s = min(max(self._sum_ev / self._sum_vv, 0.0), self._max_lag_s)
            self.samples += 1
