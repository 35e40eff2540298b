"""The paper's Table III ablation: GRU vs LSTM x hidden {64, 128, 256} x layers {3, 4, 5},
every configuration on the same split, seed and training settings, so differences come from
the architecture alone."""

from __future__ import annotations

import itertools
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

from tools.lib.training.data import Split

if TYPE_CHECKING:                    # torch only where training runs: the report reads tables
    from tools.lib.training.loop import TrainConfig

KINDS = ("gru", "lstm")
HIDDEN = (64, 128, 256)
LAYERS = (3, 4, 5)


def grid() -> list[tuple[str, int, int]]:
    """(kind, hidden, layers) in table order: by layers, then hidden, then kind."""
    return [(k, h, n) for n, h, k in itertools.product(LAYERS, HIDDEN, KINDS)]


def run_ablation(split: Split, cfg: TrainConfig, counts_per_unit: Any = None,
                 progress: bool = True, configs: list[tuple[str, int, int]] | None = None
                 ) -> list[dict[str, Any]]:
    from tools.lib.training.loop import train_model
    from tools.lib.training.metrics import count_mae

    rows = []
    for kind, hidden, layers in configs if configs is not None else grid():
        model, result = train_model(kind, hidden, layers, split, cfg, counts_per_unit, progress)
        rows.append({"kind": kind, "hidden": hidden, "layers": layers,
                     "best_val_loss": result.best_val_loss, "val_mae": result.best_val_mae,
                     "val_mae_counts": count_mae(model, split.val).tolist(),
                     "seconds_per_epoch": result.seconds_per_epoch,
                     "epochs": result.epochs, "best_epoch": result.best_epoch})
    return rows


def markdown_table(rows: list[dict[str, Any]]) -> str:
    """Table III's columns plus the MAE early stopping used and the epochs run."""
    lines = ["| Layers / model | Hidden | Validation loss | Validation MAE "
             "| Training time per epoch (s) | Epochs (best) |",
             "| --- | --- | --- | --- | --- | --- |"]
    lines += [f"| {r['layers']} / {r['kind'].upper()} | {r['hidden']} | {r['best_val_loss']:.4f} "
              f"| {r['val_mae']:.4f} | {r['seconds_per_epoch']:.4f} "
              f"| {r['epochs']} ({r['best_epoch']}) |" for r in rows]
    return "\n".join(lines) + "\n"


def write_ablation(rows: list[dict[str, Any]], json_path: str | Path, settings: dict[str, Any]
                   ) -> Path:
    """JSON (settings + one row per configuration) and the Markdown table beside it."""
    json_path = Path(json_path)
    json_path.write_text(json.dumps({"settings": settings, "configs": rows}, indent=2) + "\n")
    md_path = json_path.with_suffix(".md")
    md_path.write_text("# Ablation (paper Table III)\n\nLoss and MAE of the normalised "
                       "delta on the validation split.\n\n" + markdown_table(rows))
    return md_path
