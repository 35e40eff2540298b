"""Which controllers the daemon offers: the built-ins from the config, and ONNX models.

Built-ins: ``jacobian`` (open-loop IK on the nominal model, the paper's baseline),
``jacobian_cl`` (the same closed on the tracker), ``mpc``. Every loaded model ``NAME``
brings two: ``NAME`` (the learned controller alone, kind fnn/lstm/gru) and ``NAME_hybrid``
(its output corrected by tracker feedback, the paper's future work).
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import structlog

from controllers.base import ControlContext, Controller
from controllers.feedback import TrackerFeedback
from controllers.jacobian import JacobianController
from controllers.mpc import MpcController
from controllers.onnx_policy import LearnedController, OnnxModel, load_model
from daemon.config import ControllersConfig
from daemon.control import ControllerRunner

log = structlog.get_logger(__name__)

FEEDBACK_KINDS = {"jacobian_cl", "hybrid"}


def _with_feedback(inner: Controller, ctx: ControlContext, kind: str, name: str,
                   cfg: ControllersConfig,
                   saturated: Callable[[], bool] | None = None) -> TrackerFeedback:
    return TrackerFeedback(inner, ctx, kind=kind, name=name, gain=cfg.feedback_gain,
                           max_offset_mm=cfg.feedback_max_offset_mm,
                           max_offset_deg=cfg.feedback_max_offset_deg,
                           max_rate_mm_s=cfg.feedback_max_rate_mm_s,
                           max_rate_deg_s=cfg.feedback_max_rate_deg_s,
                           error="model" if kind == "jacobian_cl" else "tracking",
                           max_ref_speed_mm_s=cfg.feedback_max_ref_speed_mm_s,
                           max_ref_rate_deg_s=cfg.feedback_max_ref_rate_deg_s,
                           saturated=saturated)


def builtin_controllers(ctx: ControlContext, cfg: ControllersConfig) -> list[Controller]:
    jac_period = 1.0 / cfg.jacobian_hz
    return [
        JacobianController(ctx, period_s=jac_period),
        _with_feedback(JacobianController(ctx, period_s=jac_period), ctx, "jacobian_cl",
                       "jacobian_cl", cfg),
        MpcController(ctx, period_s=1.0 / cfg.mpc_hz, horizon=cfg.mpc_horizon),
    ]


def learned_hybrid(model: OnnxModel, ctx: ControlContext, cfg: ControllersConfig,
                   name: str) -> TrackerFeedback:
    """``NAME_hybrid``: a feed-forward of its own (its window and blend apart from ``NAME``'s)
    corrected by tracker feedback; held from growing while the model is at a limit."""
    feedforward = LearnedController(model, ctx, name=name, lead_max_s=cfg.learned_lead_max_s)
    return _with_feedback(feedforward, ctx, "hybrid", f"{name}_hybrid", cfg,
                          saturated=lambda: feedforward.last_step_limited)


def load_learned(runner: ControllerRunner, ctx: ControlContext, path: Path,
                 name: str | None = None) -> tuple[str, str]:
    """Validate ``path`` and add its controller and hybrid; nothing is added on error."""
    model = load_model(path, ctx)
    name = name or path.stem
    for taken in (name, f"{name}_hybrid"):
        if taken in runner.controllers:
            raise ValueError(f"a controller named {taken!r} is already loaded")
    learned = LearnedController(model, ctx, name=name, lead_max_s=runner.cfg.learned_lead_max_s)
    hybrid = learned_hybrid(model, ctx, runner.cfg, name)
    runner.add(learned)
    runner.add(hybrid)
    log.info("controller.loaded", name=name, kind=model.kind, path=str(path), sha256=model.sha256)
    return name, hybrid.name


def load_models_dir(runner: ControllerRunner, ctx: ControlContext, folder: Path) -> list[str]:
    """Every ``*.onnx`` in ``folder``; a model that fails validation is logged and skipped."""
    if not folder.is_dir():
        log.warning("controller.models_dir_missing", path=str(folder))
        return []
    loaded = []
    for path in sorted(folder.glob("*.onnx")):
        try:
            loaded.append(load_learned(runner, ctx, path)[0])
        except Exception as exc:          # one bad file must not keep the daemon from starting
            log.error("controller.load_failed", path=str(path), error=str(exc))
    return loaded
