"""The loss-curve figure of a training run (headless: Agg backend)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

from tools.lib.training.loop import TrainResult  # noqa: E402


def loss_curve(path: str | Path, result: TrainResult, title: str) -> None:
    """Train loss (MSE) and validation MAE of the normalised delta per epoch, log scale,
    with the restored epoch marked."""
    epochs = range(1, result.epochs + 1)
    fig, ax = plt.subplots(figsize=(7, 4), dpi=120)
    ax.plot(epochs, result.train_loss, label="train loss (MSE, normalised)")
    ax.plot(epochs, result.val_mae, label="validation MAE (normalised)")
    ax.axvline(result.best_epoch, color="grey", linestyle=":",
               label=f"best epoch {result.best_epoch}")
    ax.set_yscale("log")
    ax.set_xlabel("epoch")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
