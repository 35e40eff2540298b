"""Training windows of recorded datasets, each split into contiguous blocks in time.

Why blocks and not a random split: neighbouring samples of a smooth trajectory are nearly
equal, so a shuffled split would put near-copies of every validation window into the
training set and report a generalisation the controller does not have. A window is assigned
to the block of its target sample; one that also reads samples of the block before (it
straddles the boundary) is dropped, so no split shares a sample with another.

Several recordings of the same robot (or twin) and rate train one model: each is split on
its own (so every session contributes to training, validation and test alike, and no window
joins the end of one session to the start of the next) and its commands are paired with its
own estimated pose delay.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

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
    #: [start, end) sample ranges of train, val, test; several recordings: theirs in turn, in
    #: the sample index of the recordings joined in order
    blocks: tuple[tuple[int, int], ...]

    def sizes(self) -> dict[str, int]:
        return {name: len(getattr(self, name)) for name in SPLITS}


@dataclass(frozen=True)
class Recording:
    """One dataset file as training used it: its samples and the pose delay it was paired with."""

    path: Path
    dataset: Dataset
    pose_delay_s: float


#: Metadata that must agree between recordings trained into one model.
MUST_AGREE = ("rate_hz", "counts_per_unit", "twin_params_hash")


def check_agree(loaded: Sequence[tuple[Path, Dataset]]) -> None:
    """ValueError unless there is a recording, none is given twice (its windows would count
    twice and sit in training and validation alike) and all agree on :data:`MUST_AGREE`."""
    if not loaded:
        raise ValueError("no recording given")
    seen: dict[str, Path] = {}
    for path, ds in loaded:
        if ds.sha256 in seen:
            raise ValueError(f"{path} is the same recording as {seen[ds.sha256]}")
        seen[ds.sha256] = path
    first_path, first = loaded[0]
    for path, ds in loaded[1:]:
        for key in MUST_AGREE:
            if ds.meta[key] != first.meta[key]:
                raise ValueError(f"{path} and {first_path} differ in {key} ({ds.meta[key]!r} "
                                 f"vs {first.meta[key]!r}): one model is trained on "
                                 "recordings of one robot at one rate")


@dataclass(frozen=True)
class Recordings:
    """The recordings one model is trained on, in the order given; ValueError at construction
    when they do not agree on rate, counts per unit or twin (hardware: ``"hardware"``)."""

    items: tuple[Recording, ...]
    delay_estimated: bool

    def __post_init__(self) -> None:
        check_agree([(rec.path, rec.dataset) for rec in self.items])

    def __len__(self) -> int:
        return sum(len(rec.dataset) for rec in self.items)

    @property
    def meta(self) -> dict[str, Any]:
        """What the recordings share (:data:`MUST_AGREE`, axes, ...): the first one's metadata."""
        return self.items[0].dataset.meta

    @property
    def sample_period_s(self) -> float:
        return self.items[0].dataset.sample_period_s

    @property
    def sha256(self) -> str:
        """The file's sha256 for one recording; for several, the sha256 of theirs in order."""
        if len(self.items) == 1:
            return self.items[0].dataset.sha256
        joined = "\n".join(rec.dataset.sha256 for rec in self.items)
        return hashlib.sha256(joined.encode()).hexdigest()

    @property
    def pose_delay(self) -> dict[str, float | bool]:
        """{"seconds", "estimated"}; with several recordings the sample-weighted mean delay."""
        seconds = sum(rec.pose_delay_s * len(rec.dataset) for rec in self.items) / len(self)
        return {"seconds": seconds, "estimated": self.delay_estimated}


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


def merge_splits(splits: Sequence[Split], sample_counts: Sequence[int]) -> Split:
    """One split of the recordings' splits (one: the same): windows joined per part, each
    recording's sample indices (targets, blocks) shifted past the recordings before it."""
    offsets = np.cumsum([0, *sample_counts[:-1]])
    parts = []
    for name in SPLITS:
        windows = [getattr(s, name) for s in splits]
        parts.append(Windows(np.concatenate([w.X for w in windows]),
                             np.concatenate([w.Y for w in windows]),
                             np.concatenate([w.targets + o for w, o in zip(windows, offsets)])))
    blocks = tuple((int(lo + o), int(hi + o)) for s, o in zip(splits, offsets)
                   for lo, hi in s.blocks)
    return Split(*parts, blocks=blocks)


def prepare(data: Sequence[str | Path], config: str | Path, max_samples: int | None = None,
            pose_delay_s: float | None = None
            ) -> tuple[Recordings, ControlContext, Split]:
    """The recordings (each truncated to ``max_samples``), the config's control context and
    the split windows of all; each recording paired at ``pose_delay_s`` or, None, at the
    delay estimated from it. ValueError on an unusable or mismatched recording."""
    loaded = [(Path(path), truncate(load(path), max_samples)) for path in data]
    check_agree(loaded)                         # before the minutes the estimates may take
    ctx = ControlContext.from_config(load_config(config))
    recordings = Recordings(tuple(
        Recording(path, ds, estimate_pose_delay(ds, ctx) if pose_delay_s is None
                  else pose_delay_s) for path, ds in loaded), pose_delay_s is None)
    splits = []
    for rec in recordings.items:
        try:
            splits.append(split_blocks(dataset_windows(
                with_pose_delay(rec.dataset, rec.pose_delay_s), ctx), len(rec.dataset)))
        except ValueError as exc:
            raise ValueError(f"{rec.path}: {exc}") from None
    return recordings, ctx, merge_splits(splits, [len(rec.dataset) for rec in recordings.items])
