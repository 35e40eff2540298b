"""Single-sample controller step times, and onnxruntime vs PyTorch eager on one model.

Every controller steps along a moving reference (a 5 mm circle at 10 mm depth) with its
own output fed back as the next command, as in the daemon; ``step_*`` is the controller's
``step`` (what the runner's inference deadline sees: for a learned model the window with its
five nominal-IK rows, the network and the guards), ``infer_*`` the network alone. The PyTorch comparison exports
the paper's GRU (4 x 128) with the training code's exporter and runs both on one thread.
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from controllers.base import ControlContext, ControlInput, Controller, ControllerError, Reference
from controllers.kinematics import FloatArray
from controllers.learned_io import nominal_counts
from controllers.onnx_policy import LearnedController, load_model, session_options
from controllers.trajectory import builtin
from daemon.config import load_config
from daemon.controllers import builtin_controllers
from tools.lib.toolenv import ROOT

def _percentiles(samples_s: list[float], prefix: str) -> dict[str, float]:
    a = np.asarray(samples_s) * 1e6
    return {f"{prefix}_p50_us": float(np.percentile(a, 50)),
            f"{prefix}_p99_us": float(np.percentile(a, 99)),
            f"{prefix}_max_us": float(a.max())}


def closed_loop(controller: Controller, ctx: ControlContext, reference: Reference,
                start: FloatArray, steps: int, step: Callable[[ControlInput], FloatArray]) -> None:
    """Reset ``controller`` at rest at ``start`` (nominal counts), then ``steps`` inputs one
    controller period apart whose command history is what ``step`` returned: the controller
    run on its own outputs, as in the daemon."""
    period = controller.period_s
    at_start = nominal_counts([start], [np.eye(3)], ctx.geometry, ctx.counts_per_unit,
                              ctx.joint_limits)[0]
    history = np.tile(at_start, (64, 1))
    for k in range(steps + 1):
        inp = ControlInput(t=k * period, reference=reference, measured_counts=history[-1],
                           history=history, history_period_s=period)
        if k == 0:
            controller.reset(inp)
            continue
        history = np.vstack([history[1:], step(inp)])


def time_controller(controller: Controller, ctx: ControlContext, steps: int
                    ) -> tuple[list[float], int]:
    """Step times along the circle (one step per controller period), and how many steps
    the controller's guards refused (the runner would have fallen back: the previous
    command is then kept, so the run goes on)."""
    start = np.array([0.0, 10.0, 0.0])
    ref = builtin("circle", start, np.eye(3), 0.0, size_mm=5.0,
                  period_s=steps * controller.period_s)
    times: list[float] = []
    refused = 0

    def timed(inp: ControlInput) -> FloatArray:
        nonlocal refused
        t0 = time.perf_counter()
        try:
            out = controller.step(inp)
        except ControllerError:
            out, refused = inp.commanded_counts, refused + 1
        times.append(time.perf_counter() - t0)
        return out

    closed_loop(controller, ctx, ref, start, steps, timed)
    return times, refused


BLOCK = 50                     # calls per block in the blocked comparison


def torch_vs_onnxruntime(steps: int) -> dict[str, float]:
    """The paper's GRU, eager PyTorch and onnxruntime, one thread each, batch 1."""
    import onnxruntime as ort
    import torch

    from tools.lib.training.export import _to_onnx
    from tools.lib.training.models import Controller as TorchController, Normalisation
    from controllers.learned_io import HISTORY, INPUT_NAME, STEP_FEATURES

    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    X = rng.normal(size=(256, HISTORY, STEP_FEATURES))
    norm = Normalisation.fit(X, rng.normal(size=(256, 6)))
    model = TorchController("gru", 128, 4, norm).eval()
    x = torch.tensor(X[:1], dtype=torch.float32)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "gru.onnx"
        import onnx
        onnx.save_model(_to_onnx(model, torch.tensor(X[:8], dtype=torch.float32)), path)
        session = ort.InferenceSession(str(path), session_options(),    # the daemon's settings
                                       providers=["CPUExecutionProvider"])
    feed = {INPUT_NAME: X[:1].astype(np.float32)}
    runs = {"torch": lambda: model(x), "ort": lambda: session.run(None, feed)}
    blocked: dict[str, list[float]] = {"torch": [], "ort": []}
    mixed: dict[str, list[float]] = {"torch": [], "ort": []}
    with torch.inference_mode():
        for _ in range(50):
            model(x)
            session.run(None, feed)
        # Blocks of BLOCK calls each, alternating: each framework warm in its own caches,
        # as a controller thread that runs only its model; both share the same minutes.
        for _ in range(max(1, steps // BLOCK)):
            for name, call in runs.items():
                for _ in range(BLOCK):
                    t0 = time.perf_counter()
                    call()
                    blocked[name].append(time.perf_counter() - t0)
        # One call each in turn: every call finds the other's weights in the caches.
        for _ in range(steps):
            for name, call in runs.items():
                t0 = time.perf_counter()
                call()
                mixed[name].append(time.perf_counter() - t0)
    out = {**_percentiles(blocked["torch"], "gru_torch_eager"),
           **_percentiles(blocked["ort"], "gru_onnxruntime"),
           **_percentiles(mixed["torch"], "gru_torch_eager_interleaved"),
           **_percentiles(mixed["ort"], "gru_onnxruntime_interleaved")}
    for suffix in ("", "_interleaved"):
        out[f"gru_onnxruntime_speedup_p50{suffix}"] = (out[f"gru_torch_eager{suffix}_p50_us"]
                                                       / out[f"gru_onnxruntime{suffix}_p50_us"])
    return out


def run_inference_bench(steps: int, models_dir: Path | None = None,
                        with_torch: bool = True) -> dict[str, Any]:
    config = load_config(ROOT / "config" / "sim.toml")
    ctx = ControlContext.from_config(config)
    results: dict[str, Any] = {"steps": steps}
    controllers: list[Controller] = list(builtin_controllers(ctx, config.controllers))
    for path in sorted((models_dir or ROOT / "models_onnx").glob("*.onnx")):
        controllers.append(LearnedController(load_model(path, ctx), ctx))
    for c in controllers:
        times, refused = time_controller(c, ctx, steps)
        results.update(_percentiles(times, f"step_{c.name}"))
        results[f"step_{c.name}_refused"] = refused
        if isinstance(c, LearnedController):          # the network alone, on its last window
            window = c.window
            c.model.run(window)
            times = []
            for _ in range(steps):
                t0 = time.perf_counter()
                c.model.run(window)
                times.append(time.perf_counter() - t0)
            results.update(_percentiles(times, f"infer_{c.name}"))
    if with_torch:
        results.update(torch_vs_onnxruntime(steps))
    return results
