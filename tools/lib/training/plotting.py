"""The loss-curve figure of a training run (headless: Agg backend)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

from tools.lib.training.loop import TrainResult  # noqa: E402

_COLOUR_PAIRS = [("tab:blue", "tab:orange"), ("tab:green", "tab:red"),
                 ("tab:purple", "tab:brown"), ("tab:pink", "tab:olive")]


def loss_curve(path: str | Path, results: list[TrainResult], title: str,
               seeds: list[int]) -> None:
    """Train loss (MSE) and validation MAE of the normalised delta per epoch, log scale,
    with the restored epoch marked; one pair of curves per ensemble member."""
    fig, ax = plt.subplots(figsize=(7, 4), dpi=120)
    for seed, result, colours in zip(seeds, results, _COLOUR_PAIRS * len(results)):
        epochs = range(1, result.epochs + 1)
        who = f", seed {seed}" if len(results) > 1 else ""
        ax.plot(epochs, result.train_loss, color=colours[0],
                label=f"train loss (MSE, normalised){who}")
        ax.plot(epochs, result.val_mae, color=colours[1],
                label=f"validation MAE (normalised){who}")
        ax.axvline(result.best_epoch, color=colours[1], linestyle=":",
                   label=f"best epoch {result.best_epoch}{who}")
    ax.set_yscale("log")
    ax.set_xlabel("epoch")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize="small" if len(results) > 1 else None)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
