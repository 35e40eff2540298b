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
  evaluation's ``truth`` (on the Lissajous the two differ by ~0.06 mm: the registration);
* with ``hybrid``, each model also runs as its ``NAME_hybrid`` (the daemon's construction and
  config/sim.toml's feedback settings, on a twin of its own) fed by :class:`BenchTracker`: the
  registered pose at the tracker's rate through the simulated Aurora's measurement model
  (its distortion and jitter) and registration, arriving ``tracker_latency_s`` late.

Left out, so these are not the evaluation's numbers: the drives' exact dynamics, the tracker's
latency, noise and field distortion for the learned controllers alone (the daemon's runs read
~0.1–0.3 mm apart, mostly along Y), the daemon's timing. The errors are against the registered
pose also for the hybrids, which steer the *tracked* pose onto the reference: their floor here
is the tracker's distortion, while the evaluation scores them against the tracker.
Deterministic: the same model gives the same numbers.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from controllers.base import ControlContext, ControlInput, Controller, Reference
from controllers.drive_lag import DriveLagEstimator
from controllers.kinematics import quaternion_to_matrix
from controllers.learned_io import nominal_counts
from controllers.onnx_policy import LearnedController, load_model
from controllers.trajectory import CountsPath
from daemon.config import Config, load_config, out_of_range
from daemon.controllers import learned_hybrid
from hal.registration import Registration
from hal.sim.tracker_model import MeasurementModel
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


class BenchTracker:
    """The Aurora as a hybrid's feedback sees it: the registered tip pose taken at the
    tracker's rate (at the first plant step of each frame), into the tracker's frame, through
    the simulated Aurora's measurement model, back into the task frame, and received
    ``latency_s`` later; the age a controller is given counts from the receipt, as the
    daemon's (it stamps a sample when it arrives), so the latency goes unreported."""

    def __init__(self, config: Config, latency_s: float) -> None:
        self.period_s = 1.0 / config.tracker.rate_hz
        self.latency_s = latency_s
        self.registration = Registration.from_toml(config.resolve(config.tracker.registration))
        self.model = MeasurementModel(config.sim.seed)
        self._due = 0.0
        in_flight = math.ceil(latency_s / self.period_s)       # taken, not yet received
        self._frames: deque[tuple[float, np.ndarray, np.ndarray]] = deque(maxlen=in_flight + 2)

    def sample(self, t: float, position: np.ndarray, quaternion: np.ndarray) -> None:
        if t < self._due:
            return
        self._due += self.period_s
        if self._due <= t:                          # behind by a frame or more: no burst
            self._due = t + self.period_s
        m = self.model.measure(*self.registration.to_tracker(position, quaternion))
        p, q = self.registration.to_task(np.array(m.position_mm), np.array(m.quaternion))
        self._frames.append((t + self.latency_s, np.asarray(p), quaternion_to_matrix(q)))

    def latest(self, t: float) -> tuple[np.ndarray, np.ndarray, float] | None:
        """(position, rotation, age) of the newest frame received by ``t``."""
        for received, p, R in reversed(self._frames):
            if received <= t:
                return p, R, t - received
        return None


class Plant:
    """The twin behind drives that follow their command with a first-order lag of ``lag_s``
    (0: at once), the command it was last given and the drives' lag as the daemon's runner
    estimates it from the same two positions; with a ``tracker``, what it reports."""

    def __init__(self, twin: Twin, ctx: ControlContext, lag_s: float = 0.0,
                 tracker: BenchTracker | None = None) -> None:
        self.twin = twin
        self.lag_s = lag_s
        self.tracker = tracker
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
        position, quaternion = self.twin.step(self.actual, dt)
        if self.tracker is not None:
            self.tracker.sample(self.t, position, quaternion)
        return position, quaternion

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
        """``t`` on the leg's clock; the tracker's age is a span, so it carries over."""
        seen = None if self.tracker is None else self.tracker.latest(self.t)
        position, rotation, age = (None, None, None) if seen is None else seen
        return ControlInput(t, reference, self.actual.copy(), history, period_s,
                            tracker_position=position, tracker_rotation=rotation,
                            tracker_age_s=age, drive_lag_s=self.estimator.lag_s)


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


def track(controller: Controller, plant: Plant, ctx: ControlContext, task: Task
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


def _in_config_range(section: Any, name: str, value: float) -> float:
    """``value`` if the daemon's config would accept it for ``name``, else ValueError: the
    bench measures only what the daemon can be configured to run."""
    bounds = out_of_range(next(f for f in fields(section) if f.name == name), value)
    if bounds is not None:
        raise ValueError(f"{name} {value:g} is outside the config's [{bounds[0]}, {bounds[1]}]")
    return value


def run_plant_bench(models: list[Path], task_names: list[str], run_in_s: float,
                    speed_mm_s: float = 4.0, quick: bool = False, seed: int = 0,
                    drive_lag_s: float = 0.0, lead_max_s: float | None = None,
                    hybrid: bool = False, tracker_latency_s: float = 0.03
                    ) -> dict[str, Any]:
    """Flat results: ``plant_{name}_{task}_{rmse_pos_mm,rmse_ori_deg}`` per controller and
    task (``_truth_`` before the metric: against the twin's truth), ``name`` the model's stem
    and, with ``hybrid``, also ``{stem}_hybrid`` (fed by a :class:`BenchTracker` whose frames
    arrive ``tracker_latency_s`` late); each controller on a fresh twin (config/sim.toml's
    seed) run in once; ``quick``: the evaluation's ``--quick`` paths; ``drive_lag_s``: the
    drives' first-order lag; ``lead_max_s``: the controllers' (default: config/sim.toml's)."""
    tasks = [build(name, speed_mm_s, quick) for name in task_names]   # ValueError: unknown
    config = load_config(ROOT / "config" / "sim.toml")
    ctx = ControlContext.from_config(config)
    dome = Dome(config.safety.dome_radius_mm, config.safety.dome_height_mm)
    cfg = config.controllers
    if lead_max_s is not None:
        cfg = replace(cfg, learned_lead_max_s=_in_config_range(cfg, "learned_lead_max_s",
                                                               lead_max_s))
    results: dict[str, Any] = {"plant_run_in_s": run_in_s, "plant_speed_mm_s": speed_mm_s,
                               "plant_quick": int(quick), "plant_drive_lag_s": drive_lag_s,
                               "plant_lead_max_s": cfg.learned_lead_max_s}
    if hybrid:
        results["plant_tracker_latency_s"] = tracker_latency_s
    for path in models:
        model = load_model(path, ctx)
        runs: list[tuple[str, Controller, BenchTracker | None]] = [
            (path.stem, LearnedController(model, ctx, lead_max_s=cfg.learned_lead_max_s), None)]
        if hybrid:
            runs.append((f"{path.stem}_hybrid", learned_hybrid(model, ctx, cfg, path.stem),
                         BenchTracker(config, tracker_latency_s)))
        for name, controller, tracker in runs:
            plant = Plant(Twin(TwinParams.from_toml(), config.sim.seed), ctx, drive_lag_s,
                          tracker)
            results.update(_bench_one(name, controller, plant, ctx, dome, tasks, run_in_s,
                                      seed))
    return results


def _bench_one(name: str, controller: Controller, plant: Plant, ctx: ControlContext,
               dome: Dome, tasks: list[Task], run_in_s: float, seed: int) -> dict[str, Any]:
    """One controller's run-in and tasks on its own plant, as flat results."""
    results: dict[str, Any] = {}
    if run_in_s > 0:
        results[f"plant_{name}_run_in_travel_mm"] = round(
            run_in(plant, ctx, dome, run_in_s, seed), 1)
    for task in tasks:
        registered, truth = (summarize(e) for e in track(controller, plant, ctx, task))
        for key in ("rmse_pos_mm", "rmse_ori_deg"):
            results[f"plant_{name}_{task.name}_{key}"] = registered[key]
            results[f"plant_{name}_{task.name}_truth_{key}"] = truth[key]
    if plant.estimator.lag_s is not None:               # the keys are numbers (CONTRACT.md)
        results[f"plant_{name}_estimated_lag_s"] = round(plant.estimator.lag_s, 4)
    return results
