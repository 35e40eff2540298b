"""Training speed: wall seconds per epoch of a learned controller (default the paper's GRU,
4 x 128, batch 64) on a recorded dataset, with the training code's own loop.

Why a benchmark and not the model cards' mean: a card averages one whole training, and on a
shared 2-core VM that mean moved between 4.4 and 8.6 s for the same code, model and data with
the neighbours' load. This runs ``tools.lib.training.loop.fit`` as ``tools/train`` does (the
dataset prepared alike, the history perturbation drawn afresh every epoch, the validation
pass that early stopping needs), never stopping early, and reports the spread of the epochs,
so one run can be compared with another and with the target (<= 5 s on 2 cores).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

from tools.lib.training.data import DEFAULT_CONFIG, prepare
from tools.lib.training.loop import TrainConfig, train_model
from tools.lib.toolenv import ROOT

DEFAULT_DATA = ROOT / "datasets" / "twin-10hz-20k-bounded.npz"   # the shipped models' data


def run_train_bench(data: Path = DEFAULT_DATA, epochs: int = 5, kind: str = "gru",
                    hidden: int = 128, layers: int = 4, threads: int = 1,
                    max_samples: int | None = None) -> dict[str, float | int | str]:
    """Train ``epochs`` epochs (patience never reached) and time each. ValueError on an
    unusable dataset."""
    recordings, _, split = prepare([data], DEFAULT_CONFIG, max_samples)
    cfg = TrainConfig(epochs=epochs, patience=epochs)
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        _, result = train_model(kind, hidden, layers, split, cfg,
                                np.asarray(recordings.meta["counts_per_unit"]), progress=False)
    finally:
        torch.set_num_threads(before)
    seconds = np.asarray(result.epoch_seconds)
    name = f"train_{kind}_{layers}x{hidden}_epoch_s"
    return {"train_dataset": str(data), f"{name}_p50": float(np.median(seconds)),
            f"{name}_min": float(seconds.min()), f"{name}_max": float(seconds.max()),
            "train_epochs": result.epochs, "train_windows": len(split.train),
            "train_val_windows": len(split.val),
            "train_batches_per_epoch": math.ceil(len(split.train) / cfg.batch),
            "train_threads": threads}
