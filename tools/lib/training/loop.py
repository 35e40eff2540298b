"""The training loop: Adam, MSE on normalised deltas, early stopping on validation MAE.

Batches are drawn by index slicing of tensors held in memory (no DataLoader): the windows
are tiny, and DataLoader's per-sample collation would cost more than the GRU step itself.
Seeded weights and shuffling make a CPU run repeat bit for bit.
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass, field

import numpy as np
import torch
from tqdm import tqdm

from tools.lib.training.data import Split, Windows
from tools.lib.training.metrics import as_tensor, normalised_errors
from tools.lib.training.models import Controller, Normalisation


@dataclass(frozen=True)
class TrainConfig:
    """Paper Table II defaults; weight decay is its "L2"."""

    epochs: int = 1500
    patience: int = 10
    batch: int = 64
    lr: float = 1e-3
    weight_decay: float = 1e-5
    seed: int = 0


@dataclass
class TrainResult:
    """Per-epoch curves (1-based epochs) and where the restored weights came from."""

    train_loss: list[float] = field(default_factory=list)
    val_loss: list[float] = field(default_factory=list)
    val_mae: list[float] = field(default_factory=list)
    best_epoch: int = 0
    seconds_per_epoch: float = 0.0

    @property
    def epochs(self) -> int:
        return len(self.train_loss)

    @property
    def best_val_loss(self) -> float:
        return self.val_loss[self.best_epoch - 1]

    @property
    def best_val_mae(self) -> float:
        return self.val_mae[self.best_epoch - 1]


def train_model(kind: str, hidden: int, layers: int, split: Split, cfg: TrainConfig,
                progress: bool = True) -> tuple[Controller, TrainResult]:
    """A fresh controller normalised on ``split.train`` and fitted; the best weights."""
    torch.manual_seed(cfg.seed)
    norm = Normalisation.fit(split.train.X, split.train.Y)
    model = Controller(kind, hidden, layers, norm)
    return model, fit(model, split.train, split.val, cfg, progress,
                      desc=f"{kind} {layers}x{hidden}")


def _tensors(norm: Normalisation, w: Windows) -> tuple[torch.Tensor, torch.Tensor]:
    return as_tensor(w.X), as_tensor(norm.delta_target(w.X, w.Y))


def fit(model: Controller, train: Windows, val: Windows, cfg: TrainConfig,
        progress: bool = True, desc: str = "") -> TrainResult:
    """Train until ``cfg.epochs`` or ``cfg.patience`` epochs without a lower validation MAE,
    then load the weights of the best epoch."""
    X, D = _tensors(model.norm, train)
    Xv, Dv = _tensors(model.norm, val)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    gen = torch.Generator().manual_seed(cfg.seed)
    result = TrainResult()
    best_mae, best_state, stale = np.inf, copy.deepcopy(model.state_dict()), 0
    start = time.perf_counter()
    bar = tqdm(range(cfg.epochs), desc=desc, unit="epoch", disable=not progress,
               dynamic_ncols=True)
    for epoch in bar:
        model.train()
        order = torch.randperm(len(X), generator=gen)
        total = 0.0
        for i in range(0, len(X), cfg.batch):
            idx = order[i:i + cfg.batch]
            loss = torch.nn.functional.mse_loss(model.normalised_delta(X[idx]), D[idx])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += loss.item() * len(idx)
        val_loss, val_mae = normalised_errors(model, Xv, Dv)
        result.train_loss.append(total / len(X))
        result.val_loss.append(val_loss)
        result.val_mae.append(val_mae)
        if val_mae < best_mae:
            best_mae, best_state, stale = val_mae, copy.deepcopy(model.state_dict()), 0
            result.best_epoch = epoch + 1
        else:
            stale += 1
        bar.set_postfix(loss=f"{result.train_loss[-1]:.4f}", val_mae=f"{val_mae:.4f}",
                        best=result.best_epoch, refresh=False)
        if stale >= cfg.patience:
            break
    bar.close()
    result.seconds_per_epoch = (time.perf_counter() - start) / result.epochs
    model.load_state_dict(best_state)
    model.eval()
    return result
