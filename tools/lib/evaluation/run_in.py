"""Tendon run-in before a controller's runs (``tools/evaluate --run-in-s``).

Why: each tendon pair settles with use and relaxes again at rest (docs/twin.md, the slow
drift ``z``: up to 0.08 mm of stroke per slider on the twin, about 1 mm at the tip). The
learned controllers are trained on data recorded from a robot in use (``tools/acquire``:
half an hour of motion), so a robot just homed after a rest is a different plant to them:
on the twin the GRU's nested rectangle right after the daemon starts was 1.5–1.7 mm RMSE
against 1.2–1.3 mm after a run-in (docs/evaluate.md). The paper's Table I method discards
its first cycle for the same reason (preconditioning). Every controller gets the same
run-in, so none inherits a robot the one before it ran in.

What it does: random motor-space waypoints of the acquisition's excitation (inside the
training dome, the same generator as ``tools/acquire``), faster and without rests, as one
``move_counts``: no controller is involved.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from controllers.kinematics import KINEMATIC_AXES
from controllers.trajectory import peak_speed_factor
from daemon.client import ApiClient, motion_timeout
from tools.lib.acquisition import context_from_status
from tools.lib.excitation import Excitation, ExcitationSpace

RUN_IN_SPACE = ExcitationSpace(segment_s=(0.5, 1.5), rest_probability=0.0)   # faster, no rests
SLIDERS = 4                      # the first four kinematic axes carry the tendons


def run_in(client: ApiClient, motion: ApiClient, seconds: float, seed: int = 0
           ) -> dict[str, Any]:
    """Move the robot through ``seconds`` of random waypoints and back to where it was;
    returns the time taken and the mean tendon-slider travel (mm). Raises ApiError when the
    daemon refuses or the motion ends in a fault."""
    status = client.call("status")
    ctx, dome = context_from_status(status)
    axes = {a["name"]: a for a in status["axes"]}
    here = np.array([axes[n]["target_counts"] for n in KINEMATIC_AXES], dtype=float)
    points, times = Excitation(ctx, dome, seed, RUN_IN_SPACE).chunk(here, seconds)
    home_s = float(np.max(peak_speed_factor * np.abs(here - points[-1])
                          / (RUN_IN_SPACE.speed_fraction * ctx.max_counts_per_s)))
    points, times = np.vstack([points, here]), np.append(times, times[-1] + max(1.0, home_s))
    motion.call("move_counts", {"waypoints": points.round().tolist(), "times": times.tolist()},
                timeout=motion_timeout(float(times[-1])))
    travel = slider_travel_mm(here, points, ctx.counts_per_unit)
    return {"seconds": round(float(times[-1]), 1), "slider_travel_mm": round(travel, 1)}


def slider_travel_mm(start: np.ndarray, points: np.ndarray, counts_per_unit: np.ndarray) -> float:
    """Mean travel of the tendon sliders along ``start`` → ``points`` (mm): how much use
    the run-in gave the tendons, reported beside its duration."""
    path = np.vstack([start, points])[:, :SLIDERS] / counts_per_unit[:SLIDERS]
    return float(np.abs(np.diff(path, axis=0)).sum(axis=0).mean())
