"""The shipped models run on their own outputs, as in the daemon, without oscillating.

Why: a model trained teacher-forced can look fine on held-out windows and still oscillate
or drift once its commands become its history (docs/controllers.md, TrainConfig). Each
model in models_onnx/ holds a pose and follows a slow circle, one step per model period,
its output fed back as the next command; the step-to-step change of its correction to the
nominal model (u - m) must stay small and no step may be refused by its guards."""

from __future__ import annotations

import numpy as np
import pytest

from controllers.base import ControlContext, ControllerError
from controllers.learned_io import nominal_counts
from controllers.onnx_policy import LearnedController, load_model
from controllers.trajectory import Waypoints, builtin
from daemon.config import load_config
from tools.lib.inferencebench import closed_loop
from tools.lib.toolenv import ROOT

CTX = ControlContext.from_config(load_config(ROOT / "config" / "sim.toml"))
MODELS = sorted((ROOT / "models_onnx").glob("*.onnx"))
STEPS = 60
SETTLE = 15                          # steps before the wobble is measured
MAX_WOBBLE_MM = 0.1                  # sliders and translation; an oscillating model: ~1 mm
MAX_WOBBLE_DEG = 1.0                 # rotation


def _wobble(controller: LearnedController, reference, start: np.ndarray) -> np.ndarray:
    """Largest step-to-step change of u - m per axis, in axis units."""
    corrections = []

    def step(inp):
        u = controller.step(inp)                 # a refusal raises: the test fails
        p, R = reference.pose(inp.t + controller.period_s)
        m = nominal_counts([p], [R], CTX.geometry, CTX.counts_per_unit, CTX.joint_limits)[0]
        corrections.append(u - m)
        return u

    closed_loop(controller, CTX, reference, start, STEPS, step)
    steps = np.abs(np.diff(np.array(corrections[SETTLE:]), axis=0)).max(axis=0)
    return steps / np.abs(CTX.counts_per_unit)


@pytest.mark.parametrize("path", MODELS, ids=[p.stem for p in MODELS])
def test_a_shipped_model_holds_and_circles_on_its_own_outputs_without_wobble(path) -> None:
    assert MODELS, "models_onnx/ holds the shipped models"
    controller = LearnedController(load_model(path, CTX), CTX)
    start = np.array([5.0, 15.0, -5.0])
    hold = Waypoints(0.0, [0.0, 100.0], [start, start], [np.eye(3)] * 2)
    circle = builtin("circle", start, np.eye(3), 0.0, size_mm=5.0,
                     period_s=STEPS * controller.period_s)
    for reference in (hold, circle):
        try:
            wobble = _wobble(controller, reference, start)
        except ControllerError as exc:
            pytest.fail(f"{path.stem}: a step was refused: {exc}")
        assert np.all(wobble[[0, 1, 2, 3, 5]] <= MAX_WOBBLE_MM), wobble
        assert wobble[4] <= MAX_WOBBLE_DEG, wobble
