"""Errors of a controller on a set of windows.

Two scales: the normalised delta (what the loss and early stopping see; scale-free, so the
rotation axis at ~125 counts/deg is not drowned by the sliders at 22528 counts/mm) and counts
per axis (what the robot gets; also converted to mm / deg for the model card).
"""

from __future__ import annotations

import numpy as np
import torch

from tools.lib.training.data import Windows
from tools.lib.training.models import Controller, nominal_of_target, previous_counts

EVAL_BATCH = 1024


def as_tensor(a: np.ndarray) -> torch.Tensor:
    return torch.as_tensor(np.ascontiguousarray(a, dtype=np.float32))


@torch.no_grad()
def predict(model: torch.nn.Module, X: torch.Tensor) -> torch.Tensor:
    """Raw counts for every window, in eval mode and in batches."""
    model.eval()
    return torch.cat([model(X[i:i + EVAL_BATCH]) for i in range(0, len(X), EVAL_BATCH)])


@torch.no_grad()
def normalised_errors(model: Controller, X: torch.Tensor, D: torch.Tensor) -> tuple[float, float]:
    """(MSE, MAE) of the normalised delta, averaged over windows and axes."""
    model.eval()
    err = torch.cat([model.normalised_delta(X[i:i + EVAL_BATCH]) - D[i:i + EVAL_BATCH]
                     for i in range(0, len(X), EVAL_BATCH)])
    return float(err.square().mean()), float(err.abs().mean())


def count_mae(model: torch.nn.Module, w: Windows) -> np.ndarray:
    """Per-axis mean absolute error in counts."""
    out = predict(model, as_tensor(w.X)).double().numpy()
    return np.abs(out - w.Y).mean(0)


def nominal_mae(w: Windows) -> np.ndarray:
    """Per-axis MAE of the nominal model alone (the open-loop Jacobian controller's counts):
    what a learned model must improve on."""
    return np.abs(w.Y - nominal_of_target(w.X)).mean(0)


def hold_previous_mae(w: Windows) -> np.ndarray:
    """Per-axis MAE of the baseline that repeats u_{k-1}: a model must beat this."""
    return np.abs(w.Y - previous_counts(w.X)).mean(0)
