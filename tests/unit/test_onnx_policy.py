"""controllers.onnx_policy: load-time checks of model files (each bad file is a ModelError
naming the problem), the window a LearnedController builds, and its output guards. Models are
built in the test with onnx.helper (tests/unit/onnx_builders.py)."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import pytest
from numpy.typing import ArrayLike
from onnx import TensorProto

from controllers import learned_io as io
from controllers.base import ControlContext, ControlInput, ControllerError, HoldReference
from controllers.kinematics import KINEMATIC_AXES, RobotGeometry, so3_exp
from controllers.onnx_policy import LearnedController, ModelError, OnnxModel, load_model
from safety.workspace import BendingLimit
from tests.unit import onnx_builders as build

# config/sim.toml: sliders and translation 22528 counts/mm, rotation 125.156 counts/deg.
CTX = ControlContext(
    geometry=RobotGeometry(),
    counts_per_unit=np.array([22528.0] * 4 + [125.156, 22528.0]),
    min_counts=np.array([-180224.0] * 4 + [-22528.0, -225280.0]),
    max_counts=np.array([180224.0] * 4 + [22528.0, 675840.0]),
    max_counts_per_s=np.array([10 * 22528.0] * 4 + [90 * 125.156, 10 * 22528.0]))
PERIOD = 0.1                                       # build.metadata's sample period
HISTORY_PERIOD = 0.004                             # the runner's 250 Hz cycle
STRIDE = 25                                        # PERIOD / HISTORY_PERIOD


class LineReference:
    """A reference that moves in position and orientation, so each window row's time shows."""

    end_time = 1e9

    def pose(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        return np.array([t, 2.0 * t, -3.0 * t]), so3_exp([0.1 * t, 0.0, 0.2 * t])


def control_input(history: np.ndarray, reference: Any = None, t: float = 10.0,
                  drive_lag_s: float | None = None) -> ControlInput:
    ref = reference if reference is not None else HoldReference(np.zeros(3), np.eye(3))
    return ControlInput(t=t, reference=ref, measured_counts=history[-1], history=history,
                        history_period_s=HISTORY_PERIOD, drive_lag_s=drive_lag_s)


def at_rest(counts: ArrayLike, rows: int = 200) -> np.ndarray:
    return np.tile(np.asarray(counts, dtype=float), (rows, 1))


def save(tmp_path: Path, model: onnx.ModelProto, name: str = "model.onnx") -> Path:
    return build.save(model, tmp_path / name)


def load(tmp_path: Path, model: onnx.ModelProto) -> OnnxModel:
    return load_model(save(tmp_path, model), CTX)


def controller(tmp_path: Path, **hold_kwargs: Any) -> LearnedController:
    return LearnedController(load(tmp_path, build.hold_model(build.metadata(CTX), **hold_kwargs)),
                             CTX)


# --- loading ----------------------------------------------------------------------------------

def test_valid_model_loads_with_its_facts(tmp_path: Path) -> None:
    path = save(tmp_path, build.hold_model(build.metadata(CTX, kind="lstm")), "hold.onnx")
    model = load_model(path, CTX)
    assert model.path == path
    assert model.sha256 == hashlib.sha256(path.read_bytes()).hexdigest()
    assert model.kind == "lstm"
    assert model.sample_period_s == PERIOD
    assert model.meta["dataset_sha256"] == "ab" * 32


def test_runs_single_and_batched(tmp_path: Path) -> None:
    model = load(tmp_path, build.hold_model(build.metadata(CTX), offset=[1, 2, 3, 4, 5, 6]))
    windows = np.random.default_rng(1).uniform(-1000, 1000, (3, io.HISTORY, io.STEP_FEATURES))
    windows = np.round(windows)
    expected = windows[:, -1, io.PREVIOUS] + [1, 2, 3, 4, 5, 6]
    single = model.run(windows[0])
    assert single.shape == (1, 6) and single.dtype == np.float32
    np.testing.assert_array_equal(single[0], expected[0])
    np.testing.assert_array_equal(model.run(windows), expected)
    with pytest.raises(ValueError, match="window must be"):
        model.run(np.zeros((4, 15)))


def test_fixed_batch_of_one_runs_batches_sample_by_sample(tmp_path: Path) -> None:
    model = load(tmp_path, build.hold_model(build.metadata(CTX),
                                            input_shape=(1, 5, io.STEP_FEATURES),
                                            output_shape=(1, 6)))
    windows = np.arange(2 * 5 * io.STEP_FEATURES, dtype=float).reshape(2, 5, io.STEP_FEATURES)
    np.testing.assert_array_equal(model.run(windows), windows[:, -1, io.PREVIOUS])


def test_gru_sized_model_loads_and_steps(tmp_path: Path) -> None:
    ctl = LearnedController(load(tmp_path, build.gru_model(build.metadata(CTX))), CTX)
    inp = control_input(at_rest([1000.0, -2000.0, 500.0, 0.0, 300.0, 10000.0]))
    ctl.reset(inp)
    out = ctl.step(inp)
    assert np.all(np.abs(out - inp.commanded_counts) <= 100.0)


def test_unreadable_file(tmp_path: Path) -> None:
    with pytest.raises(ModelError, match=r"missing\.onnx: cannot read"):
        load_model(tmp_path / "missing.onnx", CTX)


def test_random_bytes_are_not_a_model(tmp_path: Path) -> None:
    path = tmp_path / "noise.onnx"
    path.write_bytes(np.random.default_rng(2).bytes(4096))
    with pytest.raises(ModelError, match=r"noise\.onnx: not a usable ONNX model"):
        load_model(path, CTX)


def test_truncated_file_is_not_a_model(tmp_path: Path) -> None:
    data = build.gru_model(build.metadata(CTX), layers=1, hidden=16).SerializeToString()
    path = tmp_path / "cut.onnx"
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ModelError, match=r"cut\.onnx: not a usable ONNX model"):
        load_model(path, CTX)


def test_missing_metadata(tmp_path: Path) -> None:
    with pytest.raises(ModelError, match="no 'desectbot' metadata"):
        load(tmp_path, build.hold_model(None))


def test_metadata_not_json(tmp_path: Path) -> None:
    model = build.hold_model(None)
    onnx.helper.set_model_props(model, {io.METADATA_KEY: "{not json"})
    with pytest.raises(ModelError, match="bad metadata"):
        load(tmp_path, model)


@pytest.mark.parametrize("change, problem", [
    ({"kind": "transformer"}, "kind 'transformer'"),
    ({"history": 4}, "history 4"),
    ({"format_version": 2}, "format_version 2"),
    ({"axes": list(reversed(KINEMATIC_AXES))}, "axes"),
])
def test_metadata_contract_violations(tmp_path: Path, change: dict[str, Any],
                                      problem: str) -> None:
    with pytest.raises(ModelError, match=f"bad metadata: .*{problem}"):
        load(tmp_path, build.hold_model(build.metadata(CTX, **change)))


def test_metadata_lacking_a_key(tmp_path: Path) -> None:
    meta = build.metadata(CTX)
    del meta["validation"]
    with pytest.raises(ModelError, match="lacks 'validation'"):
        load(tmp_path, build.hold_model(meta))


def test_counts_per_unit_of_another_robot(tmp_path: Path) -> None:
    cpu = CTX.counts_per_unit.tolist()
    cpu[4] = 125.156 * (1 + 1e-6)
    with pytest.raises(ModelError, match="counts_per_unit .* do not match"):
        load(tmp_path, build.hold_model(build.metadata(CTX, counts_per_unit=cpu)))


def test_wrong_input_name(tmp_path: Path) -> None:
    with pytest.raises(ModelError, match="input is named 'x', expected 'window'"):
        load(tmp_path, build.hold_model(build.metadata(CTX), input_name="x"))


def test_wrong_output_name(tmp_path: Path) -> None:
    with pytest.raises(ModelError, match="no graph output named 'counts'"):
        load(tmp_path, build.hold_model(build.metadata(CTX), output_name="y"))


def test_metadata_names_other_tensors(tmp_path: Path) -> None:
    with pytest.raises(ModelError, match="metadata names input/output 'x'"):
        load(tmp_path, build.hold_model(build.metadata(CTX, input_name="x")))


@pytest.mark.parametrize("shape", [("batch", 4, io.STEP_FEATURES), ("batch", 5, 16)])
def test_wrong_input_shape(tmp_path: Path, shape: tuple[Any, ...]) -> None:
    with pytest.raises(ModelError, match="input 'window' has shape"):
        load(tmp_path, build.hold_model(build.metadata(CTX), input_shape=shape))


def test_wrong_output_shape(tmp_path: Path) -> None:
    with pytest.raises(ModelError, match=r"output 'counts' has shape \['batch', 5\]"):
        load(tmp_path, build.hold_model(build.metadata(CTX), offset=[0.0] * 5,
                                        output_shape=("batch", 5)))


def test_fixed_batch_other_than_one(tmp_path: Path) -> None:
    with pytest.raises(ModelError, match="fixed batch of 8"):
        load(tmp_path, build.hold_model(build.metadata(CTX), input_shape=(8, 5, io.STEP_FEATURES),
                                        output_shape=(8, 6)))


def test_double_precision_model(tmp_path: Path) -> None:
    with pytest.raises(ModelError, match=r"tensor\(double\), expected tensor\(float\)"):
        load(tmp_path, build.hold_model(build.metadata(CTX), elem_type=TensorProto.DOUBLE))


def test_non_finite_output_on_probes(tmp_path: Path) -> None:
    with pytest.raises(ModelError, match="non-finite output on the probe inputs"):
        load(tmp_path, build.hold_model(build.metadata(CTX), offset=[0, 0, 0, np.nan, 0, 0]))


def test_output_beyond_the_limits_on_probes(tmp_path: Path) -> None:
    with pytest.raises(ModelError, match="output translation = .* outside the soft limits"):
        load(tmp_path, build.hold_model(build.metadata(CTX), offset=[0, 0, 0, 0, 0, 1e6]))


def test_probes_reach_rest_states_away_from_home(tmp_path: Path) -> None:
    """Home alone passes (600000 < 675840 counts); a probe state further out does not."""
    with pytest.raises(ModelError, match="output translation = .* on probe state"):
        load(tmp_path, build.hold_model(build.metadata(CTX), offset=[0, 0, 0, 0, 0, 600000.0]))


# --- the controller ---------------------------------------------------------------------------

def test_controller_facts(tmp_path: Path) -> None:
    path = save(tmp_path, build.hold_model(build.metadata(CTX, kind="fnn")), "fnn_v3.onnx")
    ctl = LearnedController(load_model(path, CTX), CTX)
    assert (ctl.name, ctl.kind, ctl.period_s) == ("fnn_v3", "fnn", PERIOD)
    assert LearnedController(load_model(path, CTX), CTX, name="mine").name == "mine"
    with pytest.raises(ValueError, match="max_step_fraction"):
        LearnedController(load_model(path, CTX), CTX, max_step_fraction=0.0)


def test_reset_builds_the_window_of_the_training_layout(tmp_path: Path) -> None:
    ctl = controller(tmp_path)
    history = np.arange(300 * 6, dtype=float).reshape(300, 6)
    t = 10.0
    inp = control_input(history, LineReference(), t)
    ctl.reset(inp)
    ref = LineReference()
    poses = [ref.pose(t + PERIOD - (4 - i) * PERIOD) for i in range(io.HISTORY)]   # row 4: target
    for i, (p, R) in enumerate(poses):
        np.testing.assert_allclose(ctl.window[i, :9], np.concatenate([p, R[:, 0], R[:, 1]]))
        np.testing.assert_array_equal(ctl.window[i, io.PREVIOUS], history[-1 - STRIDE * (4 - i)])
    nominal = io.nominal_counts([p for p, _ in poses], [R for _, R in poses], CTX.geometry,
                                CTX.counts_per_unit, CTX.joint_limits, history[-1])
    np.testing.assert_allclose(ctl.window[:, io.NOMINAL], nominal)


def test_reset_with_a_short_history_repeats_the_oldest_command(tmp_path: Path) -> None:
    ctl = controller(tmp_path)
    history = np.array([[1.0] * 6, [2.0] * 6, [3.0] * 6])
    ctl.reset(control_input(history))
    np.testing.assert_array_equal(ctl.window[:, io.PREVIOUS], [[1.0] * 6] * 4 + [[3.0] * 6])
    np.testing.assert_allclose(ctl.window[:, io.NOMINAL], 0.0, atol=5.0)    # the home pose
    np.testing.assert_array_equal(ctl.window[:, :9], [[0, 0, 0, 1, 0, 0, 0, 1, 0]] * 5)


def test_hold_model_continues_exactly_from_the_command(tmp_path: Path) -> None:
    ctl = controller(tmp_path)
    history = at_rest([12345.0, -6789.0, 150000.0, -170000.0, 2000.0, 600000.0])
    history[-1] += [100.0, -100.0, 0.0, 0.0, 10.0, 50.0]       # moving when the swap comes
    inp = control_input(history)
    ctl.reset(inp)
    np.testing.assert_array_equal(ctl.step(inp), history[-1])


def test_step_uses_the_present_inputs(tmp_path: Path) -> None:
    ctl = controller(tmp_path, offset=[500.0, 0, 0, 0, 0, 0])
    later = at_rest([1000.0, 0, 0, 0, 0, 0])
    np.testing.assert_array_equal(ctl.step(control_input(later, t=10.1)),
                                  [1500.0, 0, 0, 0, 0, 0])


def test_a_model_that_disagrees_with_the_present_command_takes_over_without_a_jump(
        tmp_path: Path) -> None:
    ctl = controller(tmp_path, offset=[0, 0, 0, 0, 0, 8000.0])          # the model wants +8000
    history = at_rest(np.zeros(6))
    ctl.reset(control_input(history))
    outputs = []
    for k in range(60):
        out = ctl.step(control_input(history, t=10.0 + k * PERIOD))
        outputs.append(out[5] - history[-1][5])
        history = np.vstack([history[1:], out])
    assert outputs[0] < 0.1 * 8000                 # no jump at the start
    assert np.all(np.diff(outputs) >= -1e-6)       # then it goes over smoothly
    assert history[-1][5] > 0.9 * 8000 * 10        # and follows the model (hold + 8000 per step)


def test_guard_non_finite_output(tmp_path: Path) -> None:
    ctl = controller(tmp_path, nan_beyond_mm=1000.0)
    far = HoldReference(np.array([2000.0, 0.0, 0.0]), np.eye(3))
    with pytest.raises(ControllerError, match="non-finite output"):
        ctl.step(control_input(at_rest(np.zeros(6)), far))
    assert ctl.guard_trips == 1


def test_guard_step_too_big(tmp_path: Path) -> None:
    ctl = controller(tmp_path, offset=[0, 0, 0, 50000.0, 0, 0])          # room: 22528 / period
    with pytest.raises(ControllerError, match="step of 50000 counts on dist_135 exceeds 22528 "
                                              "per period by more than 2×"):
        ctl.step(control_input(at_rest(np.zeros(6))))
    assert ctl.guard_trips == 1


def test_guard_step_fraction(tmp_path: Path) -> None:
    model = load(tmp_path, build.hold_model(build.metadata(CTX), offset=[0, 0, 0, 0, 0, 25000.0]))
    inp = control_input(at_rest(np.zeros(6)))
    assert LearnedController(model, CTX).step(inp)[5] == pytest.approx(22528.0)   # 1.1×: scaled
    with pytest.raises(ControllerError, match="on translation exceeds 11264"):
        LearnedController(model, CTX, max_step_fraction=0.5).step(inp)       # 2.2×


def test_guard_scales_a_step_a_little_over_the_velocity_limit_back_to_it(tmp_path: Path) -> None:
    """As the Jacobian's steps are: a model asking 1.3× the allowed step gets the allowed one,
    in the same direction (every axis scaled alike), counted, not a fallback."""
    ctl = controller(tmp_path, offset=[0, 0, -10000.0, 29000.0, 0, 0])    # room: 22528
    out = ctl.step(control_input(at_rest(np.zeros(6))))
    np.testing.assert_allclose(out, [0, 0, -22528.0 * 10000 / 29000, 22528.0, 0, 0])
    assert (ctl.limited_steps, ctl.guard_trips) == (1, 0) and ctl.last_step_limited


def test_guard_outside_the_soft_limits(tmp_path: Path) -> None:
    ctl = controller(tmp_path, offset=[0, 10000.0, 0, 0, 0, 0])
    with pytest.raises(ControllerError, match=r"prox_90 target 185000 is outside the soft "
                                              r"limits \[-180224, 180224\]"):
        ctl.step(control_input(at_rest([0, 175000.0, 0, 0, 0, 0])))
    assert ctl.guard_trips == 1


def test_reset_refuses_a_model_that_would_trip_at_once(tmp_path: Path) -> None:
    ctl = controller(tmp_path, offset=[0, 0, 0, 50000.0, 0, 0])
    with pytest.raises(ControllerError, match="step of 50000"):
        ctl.reset(control_input(at_rest(np.zeros(6))))


def test_describe(tmp_path: Path) -> None:
    ctl = controller(tmp_path, offset=[0, 0, 0, 50000.0, 0, 0])
    with pytest.raises(ControllerError):
        ctl.step(control_input(at_rest(np.zeros(6))))
    facts = ctl.describe()
    json.dumps(facts)
    assert facts["name"] == "model" and facts["kind"] == "gru"
    assert facts["path"] == str(tmp_path / "model.onnx")
    assert facts["sha256"] == ctl.model.sha256
    assert facts["sample_period_s"] == PERIOD
    assert facts["model"] == {"validation": {"rmse_counts": 12.5}, "dataset_sha256": "ab" * 32,
                              "trained_at": "2025-01-01T00:00:00Z", "code_version": "test"}
    assert facts["timing"]["steps"] == 1
    assert facts["guard_trips"] == 1


def test_a_step_shifts_the_target_rows_and_solves_only_the_new_one(tmp_path: Path) -> None:
    ctl = controller(tmp_path)
    history = at_rest(np.zeros(6))
    ref = LineReference()
    ctl.reset(control_input(history, ref, t=0.5))
    before = ctl.window
    ctl.step(control_input(history, ref, t=0.5 + PERIOD))
    after = ctl.window
    np.testing.assert_array_equal(after[:-1, : io.NOMINAL.stop], before[1:, : io.NOMINAL.stop])
    p, R = ref.pose(0.5 + 2 * PERIOD)
    np.testing.assert_allclose(after[-1, :9], np.concatenate([p, R[:, 0], R[:, 1]]))


def pose_rows(ref: LineReference, times: list[float]) -> np.ndarray:
    return np.array([np.concatenate([p, R[:, 0], R[:, 1]]) for p, R in map(ref.pose, times)])


def test_the_reference_is_read_ahead_by_the_drives_lag_up_to_the_lead_limit(
        tmp_path: Path) -> None:
    model = load(tmp_path, build.hold_model(build.metadata(CTX)))
    ctl = LearnedController(model, CTX, lead_max_s=0.05)
    history, ref, t = at_rest(np.zeros(6)), LineReference(), 0.5

    def rows(now: float, lead: float) -> np.ndarray:
        return pose_rows(ref, [now + lead + PERIOD - (4 - i) * PERIOD for i in range(io.HISTORY)])
    ctl.reset(control_input(history, ref, t, drive_lag_s=0.03))
    np.testing.assert_allclose(ctl.window[:, :9], rows(t, 0.03))
    ctl.step(control_input(history, ref, t + PERIOD, drive_lag_s=0.031))   # within 2 ms: kept
    np.testing.assert_allclose(ctl.window[:, :9], rows(t + PERIOD, 0.03))
    ctl.step(control_input(history, ref, t + 2 * PERIOD, drive_lag_s=0.2))  # capped, rebuilt
    np.testing.assert_allclose(ctl.window[:, :9], rows(t + 2 * PERIOD, 0.05))
    assert ctl.lead_s == 0.05 and ctl.describe()["lead_s"] == 0.05
    ctl.step(control_input(history, ref, t + 3 * PERIOD, drive_lag_s=None))  # not known: none
    np.testing.assert_allclose(ctl.window[:, :9], rows(t + 3 * PERIOD, 0.0))


def test_without_a_lead_limit_the_drives_lag_is_not_read_ahead(tmp_path: Path) -> None:
    ctl = controller(tmp_path)
    history, ref = at_rest(np.zeros(6)), LineReference()
    ctl.reset(control_input(history, ref, 0.5, drive_lag_s=0.04))
    rows = [0.5 + PERIOD - (4 - i) * PERIOD for i in range(io.HISTORY)]
    np.testing.assert_allclose(ctl.window[:, :9], pose_rows(ref, rows))
    with pytest.raises(ValueError, match="lead_max_s"):
        LearnedController(ctl.model, CTX, lead_max_s=-0.01)


def test_guard_scales_a_small_overshoot_of_the_bending_limit_back_to_it(tmp_path: Path) -> None:
    ctl = controller(tmp_path, offset=[10000.0, 0, 0, 0, 0, 0])          # 140000 -> 150000
    out = ctl.step(control_input(at_rest([140000.0, 0, 0, 0, 0, 0])))      # 89° -> 95°
    limit = BendingLimit(CTX.geometry, CTX.counts_per_unit, 90.0)
    assert 89.9 < math.degrees(limit.bends(out)[0]) < 90.0             # just inside it
    assert limit.clip(np.rint(out))[1] is None                          # also as counts
    assert 140000.0 < out[0] < 150000.0
    assert (ctl.limited_steps, ctl.guard_trips) == (1, 0)
    assert ctl.describe()["limited_steps"] == 1 and ctl.last_step_limited
    ctl.step(control_input(at_rest([100000.0, 0, 0, 0, 0, 0])))          # 64° -> 70°: free
    assert not ctl.last_step_limited and ctl.limited_steps == 1


def test_guard_refuses_far_past_the_bending_limit_but_a_segment_there_may_hold(
        tmp_path: Path) -> None:
    ctl = controller(tmp_path, offset=[19000.0, 0, 0, 0, 0, 0])          # 140000 -> 159000
    with pytest.raises(ControllerError, match=r"segment 1 bending 101\.\d° exceeds 100° "
                                              r"\(bending limit \+ 10° margin\)"):
        ctl.step(control_input(at_rest([140000.0, 0, 0, 0, 0, 0])))      # 89° -> 101°
    assert (ctl.limited_steps, ctl.guard_trips) == (0, 1)
    holding = controller(tmp_path, offset=[0.0] * 6)
    out = holding.step(control_input(at_rest([150000.0, 0, 0, 0, 0, 0])))  # at 95° already
    assert out[0] == 150000.0 and holding.limited_steps == 0


class _Runner:
    """What daemon.controllers.load_learned needs of the runner: its config and ``add``."""

    def __init__(self, **controllers_config: Any) -> None:
        from daemon.config import load_config
        cfg = load_config(Path(__file__).resolve().parents[2] / "config" / "sim.toml")
        self.cfg = dataclasses.replace(cfg.controllers, **controllers_config)
        self.controllers: dict[str, Any] = {}

    def add(self, c: Any) -> None:
        self.controllers[c.name] = c


def test_a_loaded_models_hybrid_gates_its_feedback_as_configured(tmp_path: Path) -> None:
    from daemon.controllers import load_learned
    runner = _Runner(feedback_max_ref_speed_mm_s=3.0, feedback_max_ref_rate_deg_s=10.0)
    _, name = load_learned(runner, CTX, save(tmp_path, build.hold_model(build.metadata(CTX))))
    hybrid = runner.controllers[name]
    assert hybrid.max_ref_speed_mm_s == 3.0
    assert hybrid.max_ref_rate_rad_s == pytest.approx(np.radians(10.0))


def test_a_loaded_models_hybrid_holds_its_tilt_offset_while_the_model_is_at_the_bending_limit(
        tmp_path: Path) -> None:
    from daemon.controllers import load_learned
    runner = _Runner()
    path = save(tmp_path, build.hold_model(build.metadata(CTX), offset=[10000.0, 0, 0, 0, 0, 0]))
    _, name = load_learned(runner, CTX, path)      # 140000 -> 150000: 95°, scaled back
    hybrid = runner.controllers[name]
    history = at_rest([140000.0, 0, 0, 0, 0, 0])
    tilted = so3_exp([0.0, 0.0, np.radians(3.0)])
    for k in range(4):                             # the tip seen 1 mm and 3° off, every sample fresh
        inp = dataclasses.replace(control_input(history, t=10.0 + k * PERIOD),
                                  tracker_position=np.array([1.0, 0.0, 0.0]),
                                  tracker_rotation=tilted, tracker_age_s=0.01)
        hybrid.step(inp)
    assert hybrid.updates == 4 and hybrid.held_saturated == 3   # the first one, free, grew it
    assert np.degrees(np.linalg.norm(hybrid.dw)) < 3.0 * hybrid.gain * 1.0001   # held since
    assert np.linalg.norm(hybrid.dp) > 2.0 * hybrid.gain        # the position goes on
