"""Tracker-vs-model redundancy: the measured tip must agree with the kinematic model.

While the robot is enabled, the tip the Aurora measures and the tip the nominal model puts at
the measured motor positions may differ by the model's known error (hysteresis, sag: a few
mm), not by more than ``distance_mm`` for longer than ``latency_s``; and the tracker's sample
must not be older than ``latency_s``. Either is a FAULT (a sensor slipped, a tendon broke,
the registration is wrong, the tracker is gone).
"""

from __future__ import annotations

import math
from collections.abc import Sequence


class Redundancy:
    def __init__(self, distance_mm: float, latency_s: float) -> None:
        self.distance_mm = distance_mm
        self.latency_s = latency_s
        self._bad_since: float | None = None
        self.last_distance_mm: float | None = None

    def reset(self) -> None:
        self._bad_since = None

    def update(self, now: float, model_mm: Sequence[float], tracker_mm: Sequence[float] | None,
               tracker_age_s: float | None) -> str | None:
        """A fault message once the disagreement has lasted ``latency_s``, else None."""
        if tracker_mm is None or tracker_age_s is None or tracker_age_s > self.latency_s:
            problem = "no valid tracker sample within %.0f ms" % (self.latency_s * 1000)
            self.last_distance_mm = None
        else:
            self.last_distance_mm = math.dist(model_mm, tracker_mm)
            if self.last_distance_mm <= self.distance_mm:
                self._bad_since = None
                return None
            problem = (f"tracker and model disagree by {self.last_distance_mm:.1f} mm "
                       f"(> {self.distance_mm:.1f} mm)")
        if self._bad_since is None:
            self._bad_since = now
        if now - self._bad_since >= self.latency_s:
            return problem + f" for {(now - self._bad_since) * 1000:.0f} ms"
        return None
