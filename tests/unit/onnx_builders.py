"""Tiny ONNX models built with ``onnx.helper`` (no torch) for the learned-controller tests and
benchmarks: a "hold" model with optional offset and NaN tripwire, and a GRU the size of the
trained ones with random weights."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from controllers import learned_io as io
from controllers.base import ControlContext
from controllers.kinematics import KINEMATIC_AXES

OPSET = 17
IR_VERSION = 8          # old enough for any onnxruntime this project may pin


def metadata(ctx: ControlContext, **overrides: Any) -> dict[str, Any]:
    """Metadata that passes :func:`controllers.learned_io.check_metadata` for ``ctx``."""
    meta: dict[str, Any] = {
        "format_version": io.FORMAT_VERSION, "kind": "gru",
        "input_name": io.INPUT_NAME, "output_name": io.OUTPUT_NAME,
        "history": io.HISTORY, "sample_period_s": 0.1,
        "input_features": list(io.FEATURE_NAMES),
        "output_features": [f"{a}_counts" for a in KINEMATIC_AXES],
        "axes": list(KINEMATIC_AXES), "counts_per_unit": ctx.counts_per_unit.tolist(),
        "geometry": ctx.geometry.to_dict(),
        "normalisation": {"input_mean": [0.0] * io.STEP_FEATURES,
                          "input_std": [1.0] * io.STEP_FEATURES},
        "dataset_sha256": "ab" * 32, "code_version": "test", "trained_at": "2025-01-01T00:00:00Z",
        "validation": {"rmse_counts": 12.5},
    }
    meta.update(overrides)
    return meta


def _const(name: str, value: Any, dtype: Any = np.float32) -> onnx.TensorProto:
    return numpy_helper.from_array(np.asarray(value, dtype=dtype), name)


def _finish(graph: onnx.GraphProto, meta: dict[str, Any] | None) -> onnx.ModelProto:
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)])
    model.ir_version = IR_VERSION
    if meta is not None:
        helper.set_model_props(model, {io.METADATA_KEY: json.dumps(meta)})
    return model


def hold_model(meta: dict[str, Any] | None, *, offset: Sequence[float] = (0.0,) * 6,
               nan_beyond_mm: float | None = None, input_name: str = io.INPUT_NAME,
               output_name: str = io.OUTPUT_NAME,
               input_shape: Sequence[int | str] = ("batch", io.HISTORY, io.STEP_FEATURES),
               output_shape: Sequence[int | str] = ("batch", io.COUNT_FEATURES),
               elem_type: int = TensorProto.FLOAT) -> onnx.ModelProto:
    """counts = window[:, -1, PREVIOUS] + offset: the last previous command (plus a bias).

    With ``nan_beyond_mm`` the output is NaN where the target x exceeds it (a fault that
    load probes near home do not see). The other arguments break the contract on purpose.
    """
    dtype = helper.tensor_dtype_to_np_dtype(elem_type)
    n_out = len(offset)
    inits = [_const("last", -1, np.int64), _const("starts", [io.PREVIOUS.start], np.int64),
             _const("ends", [io.PREVIOUS.start + n_out], np.int64),
             _const("axes", [1], np.int64), _const("offset", offset, dtype)]
    nodes = [helper.make_node("Gather", [input_name, "last"], ["row"], axis=1),
             helper.make_node("Slice", ["row", "starts", "ends", "axes"], ["prev"])]
    result = "held"
    nodes.append(helper.make_node("Add", ["prev", "offset"], [result]))
    if nan_beyond_mm is not None:
        # 0 * sqrt(limit - x) is 0 for x <= limit and NaN beyond it.
        inits += [_const("x_end", [1], np.int64), _const("x_start", [0], np.int64),
                  _const("limit", nan_beyond_mm, dtype), _const("zero", 0.0, dtype)]
        nodes += [helper.make_node("Slice", ["row", "x_start", "x_end", "axes"], ["x"]),
                  helper.make_node("Sub", ["limit", "x"], ["room"]),
                  helper.make_node("Sqrt", ["room"], ["root"]),
                  helper.make_node("Mul", ["root", "zero"], ["trip"]),
                  helper.make_node("Add", [result, "trip"], ["tripped"])]
        result = "tripped"
    nodes.append(helper.make_node("Identity", [result], [output_name]))
    graph = helper.make_graph(
        nodes, "hold",
        [helper.make_tensor_value_info(input_name, elem_type, list(input_shape))],
        [helper.make_tensor_value_info(output_name, elem_type, list(output_shape))], inits)
    return _finish(graph, meta)


def gru_model(meta: dict[str, Any], *, layers: int = 4, hidden: int = 128, seed: int = 0,
              delta_counts: float = 100.0) -> onnx.ModelProto:
    """Stacked GRU like a torch export (time-major ONNX GRU ops, linear_before_reset):
    normalised window -> GRU layers -> last hidden -> linear -> tanh·delta + last command.

    Random weights in torch's init range; the residual form keeps outputs within
    ``delta_counts`` of the last command, so the model passes the load probes and guards.
    """
    rng = np.random.default_rng(seed)
    k = 1.0 / np.sqrt(hidden)
    scale = np.full(io.STEP_FEATURES, 1 / 22528, dtype=np.float32)  # counts -> mm
    scale[: io.POSE_FEATURES] = [0.05] * 3 + [1.0] * 6
    inits = [_const("in_scale", scale), _const("last", -1, np.int64),
             _const("starts", [io.PREVIOUS.start], np.int64),
             _const("ends", [io.PREVIOUS.stop], np.int64), _const("axes", [1], np.int64),
             _const("ax0", [0], np.int64), _const("ax1", [1], np.int64),
             _const("w_out", rng.uniform(-k, k, (hidden, io.COUNT_FEATURES))),
             _const("b_out", rng.uniform(-k, k, io.COUNT_FEATURES)),
             _const("delta", delta_counts)]
    nodes = [helper.make_node("Mul", [io.INPUT_NAME, "in_scale"], ["x_norm"]),
             helper.make_node("Transpose", ["x_norm"], ["seq0"], perm=[1, 0, 2])]
    width = io.STEP_FEATURES
    for layer in range(layers):
        w, r, b = f"W{layer}", f"R{layer}", f"B{layer}"
        inits += [_const(w, rng.uniform(-k, k, (1, 3 * hidden, width))),
                  _const(r, rng.uniform(-k, k, (1, 3 * hidden, hidden))),
                  _const(b, rng.uniform(-k, k, (1, 6 * hidden)))]
        nodes += [helper.make_node("GRU", [f"seq{layer}", w, r, b], [f"y{layer}", f"h{layer}"],
                                   hidden_size=hidden, linear_before_reset=1),
                  helper.make_node("Squeeze", [f"y{layer}", "ax1"], [f"seq{layer + 1}"])]
        width = hidden
    last = layers - 1
    nodes += [helper.make_node("Squeeze", [f"h{last}", "ax0"], ["h_last"]),
              helper.make_node("MatMul", ["h_last", "w_out"], ["lin"]),
              helper.make_node("Add", ["lin", "b_out"], ["lin_b"]),
              helper.make_node("Tanh", ["lin_b"], ["bounded"]),
              helper.make_node("Mul", ["bounded", "delta"], ["step"]),
              helper.make_node("Gather", [io.INPUT_NAME, "last"], ["row"], axis=1),
              helper.make_node("Slice", ["row", "starts", "ends", "axes"], ["prev"]),
              helper.make_node("Add", ["prev", "step"], [io.OUTPUT_NAME])]
    graph = helper.make_graph(
        nodes, "gru",
        [helper.make_tensor_value_info(io.INPUT_NAME, TensorProto.FLOAT,
                                       ["batch", io.HISTORY, io.STEP_FEATURES])],
        [helper.make_tensor_value_info(io.OUTPUT_NAME, TensorProto.FLOAT,
                                       ["batch", io.COUNT_FEATURES])], inits)
    return _finish(graph, meta)


def save(model: onnx.ModelProto, path: Path) -> Path:
    path.write_bytes(model.SerializeToString())
    return path
