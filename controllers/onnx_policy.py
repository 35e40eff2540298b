"""The ONNX runner of the learned controllers (FNN/LSTM/GRU exported by ``tools/train``).

:func:`load_model` checks a model file against the contract of :mod:`controllers.learned_io`
before it can drive the robot: names, shapes, dtypes, metadata, the robot's count scaling,
and its outputs on probe states (home and a few in-limit rest states, each holding its own
model pose) must be finite and near the soft limits. A file that fails is a
:class:`ModelError` naming the file and the first problem, so a bad export never reaches
the runner.

:class:`LearnedController` builds the model window from the reference and the commanded
history each step, runs it on one CPU thread and guards the output (finite, a feasible step,
inside the soft limits); a tripped guard is a :class:`ControllerError` and the runner falls
back. The window is rebuilt from the inputs every step, so the controller holds no state a
swap could leave stale.
"""

from __future__ import annotations

import hashlib
import math
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort

from controllers import learned_io as io
from controllers.base import ControlContext, ControlInput, ControllerError, StepTimer
from controllers.kinematics import KINEMATIC_AXES, FloatArray, counts_to_joints, fk
from safety.workspace import BendingLimit

__all__ = ["ModelError", "OnnxModel", "load_model", "LearnedController"]

WINDOW_SHAPE = (io.HISTORY, io.STEP_FEATURES)
PROBE_STATES = 4                 # random rest states probed besides home
PROBE_SEED = 0                   # fixed, so a model passes or fails the same way every load
PROBE_SPREAD = 0.25              # probe states lie within this fraction of home-to-limit
PROBE_MARGIN = 0.05              # probe outputs may pass the soft limits by this part of the range


class ModelError(ControllerError):
    """A model file cannot be used: unreadable, not ONNX, or not matching the contract."""


class OnnxModel:
    """A checked ONNX session plus what the file says about itself (built by :func:`load_model`).

    :meth:`run` feeds single windows through a preallocated float32 buffer, so the per-step
    path allocates nothing but ONNX Runtime's output.
    """

    def __init__(self, path: Path, sha256: str, session: ort.InferenceSession,
                 meta: dict[str, Any], batch_one: bool) -> None:
        self.path = path
        self.sha256 = sha256
        self.meta = meta
        self._session = session
        self._batch_one = batch_one              # graph declares batch 1: run batches one by one
        self._one = np.zeros((1, *WINDOW_SHAPE), dtype=np.float32)
        self._feed = {io.INPUT_NAME: self._one}
        self._outputs = [io.OUTPUT_NAME]

    @property
    def kind(self) -> str:
        return str(self.meta["kind"])

    @property
    def sample_period_s(self) -> float:
        return float(self.meta["sample_period_s"])

    def run(self, window: np.ndarray) -> np.ndarray:
        """(5, 15) or (B, 5, 15) windows in raw units -> (B, 6) float32 counts."""
        w = np.asarray(window)
        if w.shape == WINDOW_SHAPE:
            self._one[0] = w
            return self._session.run(self._outputs, self._feed)[0]  # type: ignore[no-any-return]
        if w.ndim != 3 or w.shape[1:] != WINDOW_SHAPE:
            raise ValueError(f"window must be {WINDOW_SHAPE} or (B, {io.HISTORY}, "
                             f"{io.STEP_FEATURES}), got {w.shape}")
        if self._batch_one:
            return np.concatenate([self.run(x) for x in w])
        feed = {io.INPUT_NAME: np.ascontiguousarray(w, dtype=np.float32)}
        return self._session.run(self._outputs, feed)[0]  # type: ignore[no-any-return]


def session_options() -> ort.SessionOptions:
    """One thread, sequential: the step must not compete with the 250 Hz cycle for cores."""
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.log_severity_level = 3                    # errors only; problems surface as ModelError
    return so


def _open_session(path: Path, data: bytes) -> ort.InferenceSession:
    try:
        return ort.InferenceSession(data, sess_options=session_options(),
                                    providers=["CPUExecutionProvider"])
    except Exception as exc:                     # ORT raises several unrelated pybind types
        raise ModelError(f"{path}: not a usable ONNX model: {exc}") from None


def _read_metadata(path: Path, session: ort.InferenceSession) -> dict[str, Any]:
    raw = session.get_modelmeta().custom_metadata_map.get(io.METADATA_KEY)
    if raw is None:
        raise ModelError(f"{path}: no {io.METADATA_KEY!r} metadata")
    try:
        return io.check_metadata(json.loads(raw))
    except ValueError as exc:                    # JSONDecodeError is a ValueError
        raise ModelError(f"{path}: bad metadata: {exc}") from None


def _check_tensor(path: Path, arg: Any, role: str, name: str, dims: tuple[int, ...]) -> bool:
    """Check one graph input/output; True when its batch dimension is fixed at 1."""
    if arg.name != name:
        raise ModelError(f"{path}: {role} is named {arg.name!r}, expected {name!r}")
    if arg.type != "tensor(float)":
        raise ModelError(f"{path}: {role} {name!r} is {arg.type}, expected tensor(float)")
    shape = list(arg.shape)
    if len(shape) != len(dims) + 1 or any(isinstance(s, int) and s != d
                                          for s, d in zip(shape[1:], dims)):
        raise ModelError(f"{path}: {role} {name!r} has shape {shape}, expected [batch, "
                         + ", ".join(map(str, dims)) + "]")
    batch = shape[0]
    if isinstance(batch, int) and batch != 1:
        raise ModelError(f"{path}: {role} {name!r} has a fixed batch of {batch}; "
                         "expected a dynamic batch or 1")
    return isinstance(batch, int)                # an int batch here is 1


def _check_signature(path: Path, session: ort.InferenceSession, meta: dict[str, Any]) -> bool:
    """Names, dtypes and shapes of the graph; True when it only takes a batch of 1."""
    if (meta["input_name"], meta["output_name"]) != (io.INPUT_NAME, io.OUTPUT_NAME):
        raise ModelError(f"{path}: metadata names input/output {meta['input_name']!r}/"
                         f"{meta['output_name']!r}, expected {io.INPUT_NAME!r}/{io.OUTPUT_NAME!r}")
    inputs = session.get_inputs()
    if len(inputs) != 1:
        raise ModelError(f"{path}: {len(inputs)} graph inputs, expected only {io.INPUT_NAME!r}")
    outputs = [o for o in session.get_outputs() if o.name == io.OUTPUT_NAME]
    if not outputs:
        raise ModelError(f"{path}: no graph output named {io.OUTPUT_NAME!r}")
    batch_in = _check_tensor(path, inputs[0], "input", io.INPUT_NAME, WINDOW_SHAPE)
    batch_out = _check_tensor(path, outputs[0], "output", io.OUTPUT_NAME, (io.COUNT_FEATURES,))
    return batch_in or batch_out


def _check_scaling(path: Path, meta: dict[str, Any], ctx: ControlContext) -> None:
    """The model maps raw counts, so it is only valid for the robot's counts per unit."""
    cpu = np.asarray(meta["counts_per_unit"], dtype=float)
    if cpu.shape != (6,) or not np.allclose(cpu, ctx.counts_per_unit, rtol=1e-9, atol=0.0):
        raise ModelError(f"{path}: metadata counts_per_unit {meta['counts_per_unit']} do not "
                         f"match this robot's {ctx.counts_per_unit.tolist()}")


def _check_geometry(path: Path, meta: dict[str, Any], ctx: ControlContext) -> None:
    """The window's nominal counts come from this daemon's model: it must be the model's."""
    mine = ctx.geometry.to_dict()
    theirs = meta["geometry"]
    if set(theirs) != set(mine) or not all(
            np.isclose(float(theirs[k]), mine[k], rtol=1e-9, atol=1e-12) for k in mine):
        raise ModelError(f"{path}: trained with nominal geometry {theirs}, this robot's is {mine}")


def rest_window(counts: FloatArray, ctx: ControlContext) -> FloatArray:
    """The window of a robot at rest at ``counts`` asked to hold its own model pose (whose
    nominal counts are ``counts`` themselves)."""
    p, R = fk(counts_to_joints(counts, ctx.geometry, ctx.counts_per_unit.tolist()), ctx.geometry)
    w = np.empty(WINDOW_SHAPE)
    w[:, : io.POSE_FEATURES] = io.pose_features(p, R)
    w[:, io.NOMINAL] = counts
    w[:, io.PREVIOUS] = counts
    return w


def probe_counts(ctx: ControlContext) -> FloatArray:
    """Home plus a few fixed random rest states around it, where a model was trained (a
    model owes nothing to states far out near the limits)."""
    home = ctx.clip(np.zeros(6))
    rng = np.random.default_rng(PROBE_SEED)
    lo = home + PROBE_SPREAD * (ctx.min_counts - home)
    hi = home + PROBE_SPREAD * (ctx.max_counts - home)
    return np.vstack([home, np.round(rng.uniform(lo, hi, size=(PROBE_STATES, 6)))])


def _probe(path: Path, model: OnnxModel, ctx: ControlContext) -> None:
    """Outputs on realistic rest states must be finite, (B, 6) and near the soft limits."""
    states = probe_counts(ctx)
    try:
        out = model.run(np.stack([rest_window(u, ctx) for u in states]))
    except Exception as exc:                     # ORT runtime failures have no common base
        raise ModelError(f"{path}: fails on the probe inputs: {exc}") from None
    if out.shape != (len(states), io.COUNT_FEATURES):
        raise ModelError(f"{path}: output shape {out.shape} on {len(states)} probes, "
                         f"expected ({len(states)}, {io.COUNT_FEATURES})")
    if not np.all(np.isfinite(out)):
        raise ModelError(f"{path}: non-finite output on the probe inputs")
    margin = (ctx.max_counts - ctx.min_counts) * PROBE_MARGIN
    bad = np.argwhere((out < ctx.min_counts - margin) | (out > ctx.max_counts + margin))
    if len(bad):
        k, i = bad[0]
        raise ModelError(f"{path}: output {KINEMATIC_AXES[i]} = {out[k, i]:.0f} counts on probe "
                         f"state {states[k].tolist()} is outside the soft limits "
                         f"[{ctx.min_counts[i]:.0f}, {ctx.max_counts[i]:.0f}]")


def load_model(path: str | Path, ctx: ControlContext) -> OnnxModel:
    """Load and check a model file for this robot; ModelError naming the file and problem."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise ModelError(f"{p}: cannot read: {exc.strerror}") from None
    session = _open_session(p, data)
    meta = _read_metadata(p, session)
    batch_one = _check_signature(p, session, meta)
    _check_scaling(p, meta, ctx)
    _check_geometry(p, meta, ctx)
    model = OnnxModel(p, hashlib.sha256(data).hexdigest(), session, meta, batch_one)
    _probe(p, model, ctx)
    return model


#: A model may disagree with the command it takes over from by this many periods' worth of
#: travel at the velocity limit (it is blended in); more means it is wrong here: refused.
TAKEOVER_STEPS = 2

#: A learned step up to this many times what the velocity limit allows per period is scaled
#: back to it, as the Jacobian controller's steps are; a larger one is a model wrong here.
#: Measured (docs/evaluate.md): on task B's cone, where one distal tendon pair carries a
#: bending at the limit, the shipped models ask 1.4x offline and 1.5-1.8x on the twin.
STEP_MARGIN = 2.0

#: A learned output this far past the bending limit is scaled back to it, as inverse kinematics
#: saturates the Jacobian controller at the same limit (a pose at the edge of the reach costs
#: accuracy there, not the run); further past it the model is wrong here: refused.
BENDING_MARGIN_DEG = 10.0
#: Scaled back to this far inside the limit, so that rounding to counts and the cycle's
#: interpolation never land a hair past it (the cycle's own bending check would count that).
BENDING_INSET_DEG = 0.05
#: A change of the drives' lag estimate by more than this rebuilds the window's pose rows
#: with the new lead (smaller changes keep the lead, so the rows stay one period apart).
LEAD_REBUILD_S = 0.002


class LearnedController:
    """A learned model as a :class:`~controllers.base.Controller`.

    Window row i (i = 0..4) holds the reference pose at ``t + period - (4 - i)·period``, its
    nominal counts and the command at ``t - (4 - i)·period``, so the last row pairs the
    target pose with the command now executing, as in training (:mod:`controllers.learned_io`).
    After a reset every row is solved (inverse kinematics, each row warm-started at the one
    before); a step shifts the rows and solves only the new target.

    ``lead_max_s``: the reference is read ahead by the drives' measured lag
    (``ControlInput.drive_lag_s``), up to this much; 0 reads it as it is. A command takes
    effect only as fast as the drives follow it, which costs the turning paths what the
    lead gives back (:mod:`controllers.drive_lag`). All rows are read with one lead; when
    the estimate moves by more than ``LEAD_REBUILD_S`` the window is rebuilt with the new one.
    """

    def __init__(self, model: OnnxModel, ctx: ControlContext, *, name: str | None = None,
                 max_step_fraction: float = 1.0, blend_s: float = 1.0,
                 lead_max_s: float = 0.0) -> None:
        if not max_step_fraction > 0:
            raise ValueError(f"max_step_fraction must be > 0, got {max_step_fraction!r}")
        if not lead_max_s >= 0:
            raise ValueError(f"lead_max_s must be >= 0, got {lead_max_s!r}")
        self.name = name or model.path.stem
        self.kind = model.kind
        self.period_s = model.sample_period_s
        self.model = model
        self.timer = StepTimer()
        self.guard_trips = 0
        self.limited_steps = 0          # outputs scaled back to the velocity or bending limit
        self.last_step_limited = False  # the last output was (for a feedback's anti-windup)
        self._ctx = ctx
        self._max_step_fraction = max_step_fraction
        self._max_step = max_step_fraction * ctx.max_counts_per_s * self.period_s
        self._bending = BendingLimit(ctx.geometry, ctx.counts_per_unit,
                                     ctx.joint_limits.theta_max_deg - BENDING_INSET_DEG)
        self._bending_refused = BendingLimit(ctx.geometry, ctx.counts_per_unit,
                                             ctx.joint_limits.theta_max_deg + BENDING_MARGIN_DEG)
        self._pose_dt = [self.period_s * i for i in range(2 - io.HISTORY, 2)]    # -3P .. +P
        self._window = np.zeros(WINDOW_SHAPE)
        self._bias = np.zeros(io.COUNT_FEATURES)            # bumpless-transfer offset
        self._primed = False                                # the window's rows are built
        self._fade = math.exp(-self.period_s / blend_s) if blend_s > 0 else 0.0
        self._lead_max_s = lead_max_s
        self.lead_s = 0.0                                   # the lead of the last window

    @property
    def window(self) -> FloatArray:
        """A copy of the window of the last reset or step (raw units)."""
        return self._window.copy()

    def _build_window(self, inp: ControlInput, fresh: bool = False) -> FloatArray:
        """The window for this step. After a reset (``fresh``) every row is built from the
        reference; on a step the pose and nominal rows move up by one (they were the
        targets of the last steps, as the samples of a recording are) and only the new
        target row is solved: one inverse kinematics per step instead of five."""
        w = self._window
        ctx = self._ctx
        lead = min(inp.drive_lag_s or 0.0, self._lead_max_s)
        if fresh or abs(lead - self.lead_s) > LEAD_REBUILD_S:
            fresh, self.lead_s = True, lead         # every row read with the same lead
        if fresh:
            poses = [inp.reference.pose(inp.t + self.lead_s + dt) for dt in self._pose_dt]
            start = inp.commanded_counts
        else:
            w[:-1, : io.NOMINAL.stop] = w[1:, : io.NOMINAL.stop]
            poses = [inp.reference.pose(inp.t + self.lead_s + self.period_s)]
            start = w[-2, io.NOMINAL]
        rows = slice(io.HISTORY - len(poses), io.HISTORY)
        w[rows, : io.POSE_FEATURES] = io.pose_features(np.array([p for p, _ in poses]),
                                                    np.array([R for _, R in poses]))
        w[rows, io.NOMINAL] = io.nominal_counts([p for p, _ in poses], [R for _, R in poses],
                                                ctx.geometry, ctx.counts_per_unit,
                                                ctx.joint_limits, start)
        w[:, io.PREVIOUS] = inp.history_at(self.period_s, io.HISTORY)
        return w

    def _trip(self, problem: str) -> ControllerError:
        self.guard_trips += 1
        return ControllerError(f"{self.name}: {problem}")

    def _guard(self, out: np.ndarray, start: FloatArray) -> FloatArray:
        """The model's counts if finite, a feasible step from ``start`` and inside the limits.
        A step up to ``STEP_MARGIN`` times the velocity limit, or an output past the bending
        limit by up to ``BENDING_MARGIN_DEG``, is scaled back to the limit (counted in
        ``limited_steps``); further, refused and the runner falls back, rather than clipped
        by the cycle until it latches FAULT."""
        u = out.astype(float)
        ctx = self._ctx
        self.last_step_limited = False
        ratio = np.abs(u - start) / self._max_step
        worst = float(np.max(ratio))                # NaN in the output or start: NaN
        if not worst <= 1.0:
            if not np.all(np.isfinite(u)):
                raise self._trip("non-finite output")
            if not worst <= STEP_MARGIN:
                i = int(np.argmax(ratio))
                raise self._trip(f"step of {u[i] - start[i]:.0f} counts on {KINEMATIC_AXES[i]} "
                                 f"exceeds {self._max_step[i]:.0f} per period by more than "
                                 f"{STEP_MARGIN:g}×")
            u = start + (u - start) / worst
            self.last_step_limited = True
        outside = (u < ctx.min_counts) | (u > ctx.max_counts)
        if np.any(outside):
            i = int(np.nonzero(outside)[0][0])
            raise self._trip(f"{KINEMATIC_AXES[i]} target {u[i]:.0f} is outside the soft limits "
                             f"[{ctx.min_counts[i]:.0f}, {ctx.max_counts[i]:.0f}]")
        limited, bent = self._bending.clip(u, start)
        if bent is not None:
            _, too_far = self._bending_refused.clip(u, start)
            if too_far is not None:
                raise self._trip(f"{too_far} (bending limit + {BENDING_MARGIN_DEG:.0f}° margin)")
            u = np.array(limited)
            self.last_step_limited = True
        self.limited_steps += int(self.last_step_limited)
        return u

    def reset(self, inp: ControlInput) -> None:
        """Warm up on the window of the present state (the first run of a session is slow;
        a model whose output is not finite or leaves the limits is refused here, before the
        runner swaps to it) and start the bumpless transfer: the difference between the
        model's answer and the command now executing (what the previous controller, or the
        nominal model, did differently) is subtracted and fades out with ``blend_s``, so a
        swap or the start of a motion never jumps."""
        out = self.model.run(self._build_window(inp, fresh=True))[0].astype(float)
        self._primed = True
        self._bias = np.zeros(io.COUNT_FEATURES)
        self._guard(out, out)                   # finite and within the limits
        gap = out - inp.commanded_counts
        i = int(np.argmax(np.abs(gap) / self._max_step))
        if abs(gap[i]) > TAKEOVER_STEPS * self._max_step[i]:
            raise self._trip(f"step of {gap[i]:.0f} counts on {KINEMATIC_AXES[i]} from the present "
                             f"command: more than {TAKEOVER_STEPS} periods at the velocity limit")
        self._bias = gap

    def step(self, inp: ControlInput) -> FloatArray:
        t0 = time.perf_counter()
        try:
            self._bias *= self._fade
            out = self.model.run(self._build_window(inp, fresh=not self._primed))[0] - self._bias
            self._primed = True
            return self._guard(out, inp.commanded_counts)
        finally:
            self.timer.add(time.perf_counter() - t0)

    def describe(self) -> dict[str, Any]:
        meta = self.model.meta
        return {
            "name": self.name, "kind": self.kind, "path": str(self.model.path),
            "sha256": self.model.sha256, "sample_period_s": self.period_s,
            "max_step_fraction": self._max_step_fraction,
            "lead_max_s": self._lead_max_s, "lead_s": round(self.lead_s, 4),
            "model": {"validation": meta["validation"], "dataset_sha256": meta["dataset_sha256"],
                      "trained_at": meta.get("trained_at"), "code_version": meta["code_version"]},
            "timing": self.timer.summary(), "guard_trips": self.guard_trips,
            "limited_steps": self.limited_steps,
        }
