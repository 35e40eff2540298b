"""Single-sample controller step times, and onnxruntime vs PyTorch eager on one model.

Every controller steps along a moving reference (a 5 mm circle at 10 mm depth) with its
own output fed back as the next command, as in the daemon; the time is the controller's
``step`` alone (what the runner's inference deadline sees). The PyTorch comparison exports
the paper's GRU (4 x 128) with the training code's exporter and runs both on one thread.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from controllers.base import ControlContext, ControlInput, Controller
from controllers.onnx_policy import LearnedController, load_model
from controllers.trajectory import builtin
from daemon.config import load_config
from daemon.controllers import builtin_controllers
from tools.lib.toolenv import ROOT

PERIOD_S = 0.02


def _percentiles(samples_s: list[float], prefix: str) -> dict[str, float]:
    a = np.asarray(samples_s) * 1e6
    return {f"{prefix}_p50_us": float(np.percentile(a, 50)),
            f"{prefix}_p99_us": float(np.percentile(a, 99)),
            f"{prefix}_max_us": float(a.max())}


def time_controller(controller: Controller, ctx: ControlContext, steps: int) -> list[float]:
    ref = builtin("circle", np.array([0.0, 10.0, 0.0]), np.eye(3), 0.0, size_mm=5.0,
                  period_s=steps * PERIOD_S)
    history = np.zeros((256, 6))
    times = []
    for k in range(steps + 1):
        inp = ControlInput(t=k * PERIOD_S, reference=ref, measured_counts=history[-1],
                           history=history, history_period_s=PERIOD_S)
        if k == 0:
            controller.reset(inp)
        t0 = time.perf_counter()
        out = controller.step(inp)
        times.append(time.perf_counter() - t0)
        history = np.vstack([history[1:], out])
    return times[1:]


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
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = opts.inter_op_num_threads = 1
        session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    feed = {INPUT_NAME: X[:1].astype(np.float32)}
    t_torch, t_ort = [], []
    with torch.inference_mode():
        for _ in range(50):
            model(x)
            session.run(None, feed)
        for _ in range(steps):
            t0 = time.perf_counter()
            model(x)
            t1 = time.perf_counter()
            session.run(None, feed)
            t_ort.append(time.perf_counter() - t1)
            t_torch.append(t1 - t0)
    out = {**_percentiles(t_torch, "gru_torch_eager"), **_percentiles(t_ort, "gru_onnxruntime")}
    out["gru_onnxruntime_speedup_p50"] = out["gru_torch_eager_p50_us"] / out["gru_onnxruntime_p50_us"]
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
        results.update(_percentiles(time_controller(c, ctx, steps), f"step_{c.name}"))
    if with_torch:
        results.update(torch_vs_onnxruntime(steps))
    return results
