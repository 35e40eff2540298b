"""The training loop: Adam, MSE on normalised deltas, early stopping on validation MAE.

Batches are drawn by index slicing of tensors held in memory (no DataLoader): the windows
are tiny, and DataLoader's per-sample collation would cost more than the GRU step itself.
Seeded weights and shuffling make a CPU run repeat bit for bit.
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass, field, replace

import numpy as np
import torch
from tqdm import tqdm

from tools.lib.training.data import Split, Windows
from tools.lib.training.metrics import as_tensor, normalised_errors
from controllers.learned_io import COUNT_FEATURES, PREVIOUS
from tools.lib.training.models import Controller, Ensemble, Normalisation


#: History perturbation per axis, in axis units (mm, mm, mm, mm, deg, mm): see TrainConfig.
HISTORY_NOISE_UNITS = np.array([0.3, 0.3, 0.3, 0.3, 2.0, 0.5])
#: Independent noise on every history row, as a fraction of the offset's std: see TrainConfig.
JITTER_FRACTION = 0.5


@dataclass(frozen=True)
class TrainConfig:
    """Paper Table II defaults; weight decay is its "L2".

    ``history_noise``: scale of a random offset added to the whole command history of each
    training window every epoch (std ``history_noise * HISTORY_NOISE_UNITS``), the target
    unchanged. Trained on clean windows only (teacher forcing, 0), a model learns to continue
    the previous commands and, run in closed loop on its own outputs, drifts away (measured:
    180 counts MAE teacher-forced, ~7e4 in closed loop on the same data); with the offset it
    must take the absolute command from the pose and the history only for its shape (the
    direction of motion that selects the hysteresis branch). The offset alone leaves the
    rows' differences exact, and the model learned to continue the history's velocity: run
    on its own outputs the GRU and LSTM then oscillated, ±1 mm on translation with a ~0.9 s
    period even while holding a pose (the steps stayed just inside the runner's guard, so
    the bench counted no refusal). So every row also gets its own noise, std
    ``JITTER_FRACTION`` of the offset's: the direction of motion must come from the desired
    poses, and the oscillation is gone (translation step-to-step wobble 21 000 → ~300 counts
    at rest). Validation uses the same perturbation with a fixed seed, so early stopping
    selects for closed-loop robustness.
    """

    epochs: int = 1500
    patience: int = 10
    batch: int = 64
    lr: float = 1e-3
    weight_decay: float = 1e-5
    seed: int = 0
    history_noise: float = 1.0


@dataclass
class TrainResult:
    """Per-epoch curves (1-based epochs) and where the restored weights came from."""

    train_loss: list[float] = field(default_factory=list)
    val_loss: list[float] = field(default_factory=list)
    val_mae: list[float] = field(default_factory=list)
    best_epoch: int = 0
    epoch_seconds: list[float] = field(default_factory=list)    # wall time of each epoch

    @property
    def epochs(self) -> int:
        return len(self.train_loss)

    @property
    def seconds_per_epoch(self) -> float:
        return float(np.mean(self.epoch_seconds)) if self.epoch_seconds else 0.0

    @property
    def best_val_loss(self) -> float:
        return self.val_loss[self.best_epoch - 1]

    @property
    def best_val_mae(self) -> float:
        return self.val_mae[self.best_epoch - 1]


def train_model(kind: str, hidden: int, layers: int, split: Split, cfg: TrainConfig,
                counts_per_unit: np.ndarray | None = None, progress: bool = True
                ) -> tuple[Controller, TrainResult]:
    """A fresh controller normalised on ``split.train`` (as perturbed) and fitted; the best
    weights. ``counts_per_unit`` scales the history perturbation (needed when it is on)."""
    torch.manual_seed(cfg.seed)
    sigma = history_sigma(cfg, counts_per_unit)
    rng = np.random.default_rng(cfg.seed)
    train = perturb_history(split.train, sigma, rng)
    norm = Normalisation.fit(train.X, train.Y)
    model = Controller(kind, hidden, layers, norm)
    val = perturb_history(split.val, sigma, np.random.default_rng(cfg.seed + 1))
    return model, fit(model, split.train, val, cfg, progress, desc=f"{kind} {layers}x{hidden}",
                      sigma=sigma)


def train_ensemble(kind: str, hidden: int, layers: int, split: Split, cfg: TrainConfig,
                   members: int, counts_per_unit: np.ndarray | None = None,
                   progress: bool = True) -> tuple[Controller | Ensemble, list[TrainResult]]:
    """``members`` controllers trained as :func:`train_model` with seeds ``cfg.seed``,
    ``cfg.seed + 1``, ...; each stops early on its own. One member is returned as it is."""
    trained = [train_model(kind, hidden, layers, split, replace(cfg, seed=seed),
                           counts_per_unit, progress)
               for seed in member_seeds(cfg, members)]
    models, results = [m for m, _ in trained], [r for _, r in trained]
    return (models[0] if members == 1 else Ensemble(models)), results


def member_seeds(cfg: TrainConfig, members: int) -> list[int]:
    return [cfg.seed + i for i in range(members)]


def history_sigma(cfg: TrainConfig, counts_per_unit: np.ndarray | None) -> np.ndarray:
    if cfg.history_noise == 0.0:
        return np.zeros(COUNT_FEATURES)
    if counts_per_unit is None:
        raise ValueError("history_noise needs the dataset's counts_per_unit")
    return cfg.history_noise * HISTORY_NOISE_UNITS * np.abs(np.asarray(counts_per_unit, float))


def perturb_history(w: Windows, sigma: np.ndarray, rng: np.random.Generator) -> Windows:
    """The windows with one random offset (std ``sigma`` per axis) added to all their
    command rows and a smaller one (``JITTER_FRACTION``) to each row; targets unchanged. A
    zero sigma returns them as they are."""
    if not np.any(sigma):
        return w
    X = w.X.copy()
    X[:, :, PREVIOUS] += rng.normal(size=(len(X), 1, COUNT_FEATURES)) * sigma
    X[:, :, PREVIOUS] += rng.normal(size=X[:, :, PREVIOUS].shape) * (sigma * JITTER_FRACTION)
    return Windows(X, w.Y, w.targets)


def _tensors(norm: Normalisation, w: Windows) -> tuple[torch.Tensor, torch.Tensor]:
    return as_tensor(w.X), as_tensor(norm.delta_target(w.X, w.Y))


def fit(model: Controller, train: Windows, val: Windows, cfg: TrainConfig,
        progress: bool = True, desc: str = "", sigma: np.ndarray | None = None) -> TrainResult:
    """Train until ``cfg.epochs`` or ``cfg.patience`` epochs without a lower validation MAE,
    then load the weights of the best epoch. With ``sigma``, the training windows' histories
    are perturbed afresh every epoch (see TrainConfig)."""
    sigma = np.zeros(COUNT_FEATURES) if sigma is None else sigma
    rng = np.random.default_rng(cfg.seed + 2)
    Xv, Dv = _tensors(model.norm, val)
    # fused: one kernel for all parameters (0.4 vs 1.6 ms a step for the 4x128 GRU on 2 cores)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay,
                           fused=True)
    gen = torch.Generator().manual_seed(cfg.seed)
    result = TrainResult()
    best_mae, best_state, stale = np.inf, copy.deepcopy(model.state_dict()), 0
    bar = tqdm(range(cfg.epochs), desc=desc, unit="epoch", disable=not progress,
               dynamic_ncols=True)
    for epoch in bar:
        start = time.perf_counter()
        X, D = _tensors(model.norm, perturb_history(train, sigma, rng))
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
        result.epoch_seconds.append(time.perf_counter() - start)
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
    model.load_state_dict(best_state)
    model.eval()
    return result
