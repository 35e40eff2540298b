"""Learned controllers in closed loop on the twin's plant, without the daemon
(``tools/bench plant``): the evaluation's task paths in seconds instead of its minutes.

Why: ``tools/evaluate`` runs in real time through the daemon, ~25 min per model for five
runs of the three tasks on the 2-core VM, while one training's closed-loop error moves by
~0.1 mm with its seed alone (docs/controllers.md): a model has to be judged in the loop, not
by its validation MAE. This bench steps :class:`hal.sim.twin.Twin` directly, with the
daemon's own controller class and the evaluation's own task paths and metrics:

* the tendons are run in first with the excitation of ``tools/evaluate --run-in-s``, then
  the twin is brought home;
* per leg the robot is brought to the nominal counts of the leg's first pose in 5 s, the
  controller is reset there, and each controller period its command is reached linearly over
  the period (the drives' profile), followed by the drives with a first-order lag
  (``--drive-lag-ms``, default none; the daemon's drives show 9–32 ms on this VM), whose
  estimate the controller reads ahead by as in the daemon (:mod:`controllers.drive_lag`);
* the error is the twin's registered pose (what the Aurora is placed to see, without its
  latency, distortion and noise) against the reference, ten times per period, from the
  first point sent to the reference's end; and the twin's truth against it, as the
  evaluation's ``truth`` (on the Lissajous the two differ by ~0.06 mm: the registration).

Left out, so these are not the evaluation's numbers: the drives' exact dynamics, the tracker's latency,
noise and field distortion (the daemon's runs read ~0.1–0.3 mm apart, mostly along Y), the
daemon's timing. Deterministic: the same model gives the same numbers.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from controllers.base import ControlContext, ControlInput, Reference
from controllers.drive_lag import DriveLagEstimator
from controllers.kinematics import quaternion_to_matrix
from controllers.learned_io import nominal_counts
from controllers.onnx_policy import LearnedController, load_model
from controllers.trajectory import CountsPath
from daemon.config import load_config
from hal.sim.twin import Twin, TwinParams
from safety.workspace import Dome
from tools.lib.evaluation.metrics import Errors, pose_errors, summarize
from tools.lib.evaluation.run_in import RUN_IN_SPACE, slider_travel_mm
from tools.lib.evaluation.tasks import Task, build
from tools.lib.excitation import Excitation
from tools.lib.toolenv import ROOT

SUBSTEPS = 10                  # plant steps (and error samples) per controller period
MOVE_S = 5.0                   # to a leg's first pose
HISTORY_ROWS = 64


class Plant:
    """The twin behind drives that follow their command with a first-order lag of ``lag_s``
    (0: at once), the command it was last given and the drives' lag as the daemon's runner
    estimates it from the same two positions."""

    def __init__(self, twin: Twin, ctx: ControlContext, lag_s: float = 0.0) -> None:
        self.twin = twin
        self.lag_s = lag_s
        self.counts = np.zeros(6)
        self.actual = np.zeros(6)
        self.t = 0.0
        self.estimator = DriveLagEstimator(ctx.max_counts_per_s)

    def step(self, command: np.ndarray, dt: float, estimate: bool = True
             ) -> tuple[np.ndarray, np.ndarray]:
        """The drives ``dt`` towards ``command``, then the twin; its (position, quaternion).
        The drives' lag is stepped at ``dt``: a lag of τ reads as ~τ - dt/2 (45 ms for
        50 ms at the tracking's 10 ms steps)."""
        follow = 1.0 - np.exp(-dt / self.lag_s) if self.lag_s > 0 else 1.0
        self.actual = self.actual + (command - self.actual) * follow
        self.t += dt
        if estimate:
            self.estimator.update(self.t, command, self.actual)
        return self.twin.step(self.actual, dt)

    def ramp(self, target: np.ndarray, seconds: float, dt: float) -> None:
        """Linearly to ``target`` over ``seconds`` in steps of ``dt``; not estimated from
        (the daemon's moves between legs are, but at its runner's 20 ms, not these steps)."""
        start, n = self.counts, max(1, int(round(seconds / dt)))
        for i in range(1, n + 1):
            self.step(start + (target - start) * i / n, dt, estimate=False)
        self.counts = np.asarray(target, dtype=float)
        self.estimator.forget_previous()

    def control_input(self, t: float, reference: Reference, history: np.ndarray,
                      period_s: float) -> ControlInput:
        return ControlInput(t, reference, self.actual.copy(), history, period_s,
                            drive_lag_s=self.estimator.lag_s)


def run_in(plant: Plant, ctx: ControlContext, dome: Dome, seconds: float, seed: int = 0,
           dt: float = 0.01) -> float:
    """``seconds`` of the run-in's excitation, then home; the mean slider travel (mm)."""
    points, times = Excitation(ctx, dome, seed, RUN_IN_SPACE).chunk(plant.counts, seconds)
    path = CountsPath(0.0, np.concatenate([[0.0], times]), np.vstack([plant.counts, points]))
    travel = slider_travel_mm(plant.counts, points, ctx.counts_per_unit)
    for t in np.arange(dt, times[-1] + dt / 2, dt):
        plant.step(path.counts(float(t)), dt)
    plant.counts = points[-1]
    plant.ramp(np.zeros(6), MOVE_S, 0.1)
    return travel


def track(controller: LearnedController, plant: Plant, ctx: ControlContext, task: Task
          ) -> tuple[Errors, Errors]:
    """The task's legs in closed loop; errors vs the twin's registered pose (what the
    models were trained to reach) and vs its truth (as the evaluation's ``truth``)."""
    period = controller.period_s
    registered, truth = [], []
    for leg in task.legs:
        reference = leg.reference(0.0)
        start = nominal_counts(leg.positions[:1], leg.rotations[:1], ctx.geometry,
                               ctx.counts_per_unit, ctx.joint_limits)[0]
        plant.ramp(start, MOVE_S, period)
        history = np.tile(plant.counts, (HISTORY_ROWS, 1))
        controller.reset(plant.control_input(0.0, reference, history, period))
        times, seen, true = [], [], []
        for k in range(int(np.ceil(leg.times[-1] / period))):
            t = k * period
            u = controller.step(plant.control_input(t, reference, history, period))
            for j in range(1, SUBSTEPS + 1):
                seen.append(plant.step(history[-1] + (u - history[-1]) * j / SUBSTEPS,
                                       period / SUBSTEPS))
                true.append(plant.twin.last_true)
                times.append(t + j * period / SUBSTEPS)
            plant.counts = u
            history = np.vstack([history[1:], u])
        keep = np.array(times) >= leg.times[0]
        poses = [reference.pose(float(t)) for t in np.array(times)[keep]]
        p_ref, R_ref = np.array([p for p, _ in poses]), np.array([R for _, R in poses])
        for errors, samples in ((registered, seen), (truth, true)):
            kept = [s for s, k in zip(samples, keep) if k]
            errors.append(pose_errors(p_ref, R_ref, np.array([p for p, _ in kept]),
                                      np.array([quaternion_to_matrix(q) for _, q in kept])))
    return Errors.concat(registered), Errors.concat(truth)


def run_plant_bench(models: list[Path], task_names: list[str], run_in_s: float,
                    speed_mm_s: float = 4.0, quick: bool = False, seed: int = 0,
                    drive_lag_s: float = 0.0, lead_max_s: float | None = None
                    ) -> dict[str, Any]:
    """Flat results: ``plant_{model}_{task}_{rmse_pos_mm,rmse_ori_deg}`` per model and task
    (``_truth_`` before the metric: against the twin's truth),
    each model on a fresh twin (config/sim.toml's seed) run in once; ``quick``: the
    evaluation's ``--quick`` paths; ``drive_lag_s``: the drives' first-order lag;
    ``lead_max_s``: the controllers' (default: config/sim.toml's)."""
    tasks = [build(name, speed_mm_s, quick) for name in task_names]   # ValueError: unknown
    config = load_config(ROOT / "config" / "sim.toml")
    ctx = ControlContext.from_config(config)
    dome = Dome(config.safety.dome_radius_mm, config.safety.dome_height_mm)
    lead = config.controllers.learned_lead_max_s if lead_max_s is None else lead_max_s
    results: dict[str, Any] = {"plant_run_in_s": run_in_s, "plant_speed_mm_s": speed_mm_s,
                               "plant_quick": int(quick), "plant_drive_lag_s": drive_lag_s,
                               "plant_lead_max_s": lead}
    for path in models:
        controller = LearnedController(load_model(path, ctx), ctx, lead_max_s=lead)
        plant = Plant(Twin(TwinParams.from_toml(), config.sim.seed), ctx, drive_lag_s)
        if run_in_s > 0:
            results[f"plant_{path.stem}_run_in_travel_mm"] = round(
                run_in(plant, ctx, dome, run_in_s, seed), 1)
        for task in tasks:
            registered, truth = (summarize(e) for e in track(controller, plant, ctx, task))
            for key in ("rmse_pos_mm", "rmse_ori_deg"):
                results[f"plant_{path.stem}_{task.name}_{key}"] = registered[key]
                results[f"plant_{path.stem}_{task.name}_truth_{key}"] = truth[key]
        if plant.estimator.lag_s is not None:           # the keys are numbers (CONTRACT.md)
            results[f"plant_{path.stem}_estimated_lag_s"] = round(plant.estimator.lag_s, 4)
    return results
