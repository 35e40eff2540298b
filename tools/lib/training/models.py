"""The FNN, LSTM and GRU controllers, wrapped so the module maps raw windows to raw counts.

Why the wrapper conditions inputs and outputs (all constants from the training split, held
as buffers, so they are part of the exported graph and the ONNX takes raw units):

* output as a correction of the nominal model: commands are large (up to ~7e5 counts) while
  what the nominal model gets wrong is a few thousand, so regressing absolute counts would
  spend the network's precision on reproducing the kinematics. The module returns
  ``u_k = m_k + delta_std * net(.) + delta_mean`` with m_k the nominal counts of the desired
  pose (controllers.learned_io), so the output stays anchored to the pose even when the
  command history (its own outputs, in closed loop) is off.
* input per feature: each window row normalised by the training mean/std of that feature,
  plus the row-to-row differences normalised the same way (``diff_mean``/``diff_std``; zero
  in the first row). What sets the next command is mostly a *change* (desired pose vs the
  last measured one, the last command step), which in absolute normalised units is a small
  difference of two numbers near 1; given explicitly, the 4x128 GRU reached a ~5x lower
  validation MAE after 12 epochs on twin data, and tiny models stop overfitting absolute
  positions. The network's input per row is thus ``2 * STEP_FEATURES`` wide.
"""

from __future__ import annotations

from dataclasses import astuple, dataclass, fields

import numpy as np
import torch
from torch import nn

from controllers.learned_io import COUNT_FEATURES, HISTORY, NOMINAL, PREVIOUS, STEP_FEATURES

STD_FLOOR = 1e-6        # a feature constant in the training split is left unscaled (std 1)
NET_FEATURES = 2 * STEP_FEATURES


def previous_counts(X: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
    """u_{k-1} of each window: the command columns of its last row."""
    return X[..., -1, PREVIOUS]


def nominal_of_target(X: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
    """m_k of each window: the nominal counts of the desired pose (the output's anchor)."""
    return X[..., -1, NOMINAL]


@dataclass(frozen=True)
class Normalisation:
    input_mean: np.ndarray      # (STEP_FEATURES,) window rows
    input_std: np.ndarray
    diff_mean: np.ndarray       # (STEP_FEATURES,) differences of consecutive rows
    diff_std: np.ndarray
    delta_mean: np.ndarray      # (COUNT_FEATURES,) u_k - m_k
    delta_std: np.ndarray

    @classmethod
    def fit(cls, X: np.ndarray, Y: np.ndarray) -> Normalisation:
        """Per-feature statistics of training windows X and targets Y."""
        rows = X.reshape(-1, STEP_FEATURES)
        diffs = np.diff(X, axis=1).reshape(-1, STEP_FEATURES)
        delta = Y - nominal_of_target(X)
        return cls(rows.mean(0), _std(rows), diffs.mean(0), _std(diffs),
                   delta.mean(0), _std(delta))

    def delta_target(self, X: np.ndarray, Y: np.ndarray) -> np.ndarray:
        """The normalised delta the network is trained to output (float64)."""
        return (Y - nominal_of_target(X) - self.delta_mean) / self.delta_std

    def to_dict(self) -> dict[str, list[float]]:
        return {f.name: [float(v) for v in value]
                for f, value in zip(fields(self), astuple(self))}


def _std(a: np.ndarray) -> np.ndarray:
    s = a.std(0)
    return np.where(s < STD_FLOOR, 1.0, s)


class FNN(nn.Module):
    """Memoryless: ``layers`` Linear+ReLU blocks of ``hidden`` on the flattened window."""

    def __init__(self, hidden: int, layers: int) -> None:
        super().__init__()
        blocks: list[nn.Module] = [nn.Flatten()]
        width = HISTORY * NET_FEATURES
        for _ in range(layers):
            blocks += [nn.Linear(width, hidden), nn.ReLU()]
            width = hidden
        blocks.append(nn.Linear(width, COUNT_FEATURES))
        self.net = nn.Sequential(*blocks)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class Recurrent(nn.Module):
    """Stacked GRU or LSTM over the window's rows; a Linear head on the last step."""

    def __init__(self, kind: str, hidden: int, layers: int) -> None:
        super().__init__()
        cell = {"gru": nn.GRU, "lstm": nn.LSTM}[kind]
        self.rnn = cell(NET_FEATURES, hidden, num_layers=layers, batch_first=True)
        self.head = nn.Linear(hidden, COUNT_FEATURES)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out, _ = self.rnn(x)
        return self.head(out[:, -1])


class Controller(nn.Module):
    """Raw window (batch, HISTORY, 15) in, raw counts (batch, 6) out."""

    def __init__(self, kind: str, hidden: int, layers: int, norm: Normalisation) -> None:
        super().__init__()
        self.kind, self.hidden, self.layers, self.norm = kind, hidden, layers, norm
        self.net = FNN(hidden, layers) if kind == "fnn" else Recurrent(kind, hidden, layers)
        for name, value in norm.to_dict().items():
            self.register_buffer(name, torch.tensor(value, dtype=torch.float32))

    def normalised_delta(self, x: torch.Tensor) -> torch.Tensor:
        """The network's output before de-normalisation: what the loss sees."""
        rows = (x - self.input_mean) / self.input_std
        diffs = (x[:, 1:] - x[:, :-1] - self.diff_mean) / self.diff_std
        diffs = torch.cat([torch.zeros_like(diffs[:, :1]), diffs], dim=1)
        return self.net(torch.cat([rows, diffs], dim=-1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (nominal_of_target(x) + self.normalised_delta(x) * self.delta_std
                + self.delta_mean)


class Ensemble(nn.Module):
    """The mean of controllers of one kind and size trained alike but for the seed.

    Why: trainings that differ only in their seed land ~0.1-0.2 mm apart in closed loop on the
    same task (docs/controllers.md), each wrong in its own way; their mean cancels part of
    that. The exported graph holds every member (each with its own normalisation, fitted on
    its own perturbed training split), so the runner sees one model of the usual interface;
    inference costs a member's time per member.
    """

    def __init__(self, members: list[Controller]) -> None:
        super().__init__()
        if len(members) < 2 or len({(m.kind, m.hidden, m.layers) for m in members}) != 1:
            raise ValueError("an ensemble needs two or more members of one kind and size")
        self.members = nn.ModuleList(members)
        first = members[0]
        # the first member's constants stand for the ensemble where one set is needed (the
        # export's tolerance, the metadata's record); the graph uses each member's own
        self.kind, self.hidden, self.layers = first.kind, first.hidden, first.layers
        self.norm = first.norm

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.stack([m(x) for m in self.members]).mean(0)
