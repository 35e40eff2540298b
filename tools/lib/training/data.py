"""Training windows of a recorded dataset, split into contiguous blocks in time.

Why blocks and not a random split: neighbouring samples of a smooth trajectory are nearly
equal, so a shuffled split would put near-copies of every validation window into the
training set and report a generalisation the controller does not have. A window is assigned
to the block of its target sample; one that also reads samples of the block before (it
straddles the boundary) is dropped, so no split shares a sample with another.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from controllers.dataset import Dataset, load
from controllers.kinematics import KINEMATIC_AXES
from controllers.base import ControlContext
from controllers.learned_io import HISTORY, nominal_counts, training_windows
from daemon.config import load_config
from tools.lib.training.latency import estimate_pose_delay, with_pose_delay
from tools.lib.toolenv import ROOT

SPLITS = ("train", "val", "test")
FRACTIONS = (0.7, 0.2, 0.1)                  # paper: 14280 / 4080 / 2040 of 20400 samples
#: The daemon config whose nominal kinematics and limits a model is trained for.
DEFAULT_CONFIG = ROOT / "config" / "sim.toml"
#: Units of counts_per_unit per axis (config/sim.toml: rotation in degrees, the rest in mm).
AXIS_UNITS = tuple("deg" if axis == "rotation" else "mm" for axis in KINEMATIC_AXES)


@dataclass(frozen=True)
class Windows:
    """Model inputs X (M, HISTORY, 15), targets Y (M, 6) in counts, target sample index (M,)."""

    X: np.ndarray
    Y: np.ndarray
    targets: np.ndarray

    def __len__(self) -> int:
        return len(self.targets)

    def subset(self, mask: np.ndarray) -> Windows:
        return Windows(self.X[mask], self.Y[mask], self.targets[mask])

    def first_samples(self) -> np.ndarray:
        """The earliest sample each window reads (the command u_{k-HISTORY})."""
        return self.targets - HISTORY


@dataclass(frozen=True)
class Split:
    train: Windows
    val: Windows
    test: Windows
    blocks: tuple[tuple[int, int], ...]      # [start, end) sample ranges of train, val, test

    def sizes(self) -> dict[str, int]:
        return {name: len(getattr(self, name)) for name in SPLITS}


def truncate(ds: Dataset, max_samples: int | None) -> Dataset:
    """The first ``max_samples`` samples (for quick runs); the sha stays the file's."""
    if max_samples is None or max_samples >= len(ds):
        return ds
    return Dataset({k: v[:max_samples] for k, v in ds.arrays.items()}, ds.meta, ds.sha256)


def dataset_windows(ds: Dataset, ctx: ControlContext) -> Windows:
    """Every window the dataset's usable rows allow (commanded counts are the targets), with
    the nominal counts of each measured pose from ``ctx``'s model (the daemon's)."""
    p, R = ds.poses()
    nominal = nominal_counts(p, R, ctx.geometry, ctx.counts_per_unit, ctx.joint_limits)
    X, Y, targets = training_windows(ds.pose_features(), nominal, ds.arrays["commanded_counts"],
                                     ds.arrays["usable"])
    return Windows(X, Y, targets)


def split_blocks(windows: Windows, n_samples: int,
                 fractions: tuple[float, float, float] = FRACTIONS) -> Split:
    """Train/val/test blocks of the sample index; ValueError when a split gets no window."""
    b1 = round(fractions[0] * n_samples)
    b2 = round((fractions[0] + fractions[1]) * n_samples)
    blocks = ((0, b1), (b1, b2), (b2, n_samples))
    first = windows.first_samples()
    parts = [windows.subset((first >= lo) & (windows.targets < hi)) for lo, hi in blocks]
    for name, part in zip(SPLITS, parts):
        if len(part) == 0:
            raise ValueError(f"dataset too short or too gappy: no {name} window "
                             f"({n_samples} samples, {len(windows)} windows)")
    return Split(*parts, blocks=blocks)


def prepare(data: str | Path, config: str | Path, max_samples: int | None = None,
            pose_delay_s: float | None = None
            ) -> tuple[Dataset, ControlContext, Split, dict[str, float | bool]]:
    """The dataset, the config's control context, the split windows and the pose pairing
    (``pose_delay_s`` None: estimated from the data). ValueError on an unusable dataset."""
    ds = truncate(load(data), max_samples)
    ctx = ControlContext.from_config(load_config(config))
    estimated = pose_delay_s is None
    delay = estimate_pose_delay(ds, ctx) if estimated else pose_delay_s
    split = split_blocks(dataset_windows(with_pose_delay(ds, delay), ctx), len(ds))
    return ds, ctx, split, {"seconds": delay, "estimated": estimated}
