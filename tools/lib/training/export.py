"""Metadata and the ONNX file of a trained controller.

One self-contained file (no external data) with a dynamic batch axis and the learned_io
metadata JSON under ``METADATA_KEY``, so the runner needs nothing but the .onnx. The file is
written under a temporary name, checked in onnxruntime against the eager module, and only
then renamed: an export that does not reproduce the module never reaches ``--out``.
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import os
import warnings
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import onnxruntime
import torch

from controllers.kinematics import KINEMATIC_AXES
from controllers.learned_io import (
    FEATURE_NAMES,
    FORMAT_VERSION,
    HISTORY,
    INPUT_NAME,
    METADATA_KEY,
    OUTPUT_NAME,
    check_metadata,
    encode_metadata,
)
from daemon.version import code_version
from tools.lib.training.data import AXIS_UNITS, Recordings, Split
from tools.lib.training.loop import TrainConfig, TrainResult, member_seeds
from tools.lib.training.metrics import as_tensor, count_mae, hold_previous_mae, predict
from tools.lib.training.models import Controller, Ensemble

OPSET = 18
PROBE_WINDOWS = 64
RTOL = 1e-6             # float32 rounding of u_{k-1} + delta (counts reach ~7e5)
ATOL_STEPS = 1e-3       # plus 0.1 % of a typical step (delta_std) per axis


def validation_summary(model: Controller | Ensemble, split: Split, counts_per_unit: list[float],
                       results: list[TrainResult], seeds: list[int]) -> dict[str, Any]:
    """metadata["validation"]: errors per axis in counts and in mm / deg, and the run (of an
    ensemble: its members' runs, under ``members``)."""
    scale = np.abs(np.asarray(counts_per_unit, dtype=float))
    out: dict[str, Any] = {}
    for name in ("val", "test"):
        w = getattr(split, name)
        mae = count_mae(model, w)
        out[f"{name}_mae_counts"] = mae.tolist()
        out[f"{name}_mae_counts_mean"] = float(mae.mean())
        out[f"{name}_mae_units"] = (mae / scale).tolist()
        hold = hold_previous_mae(w)
        out[f"{name}_hold_mae_counts"] = hold.tolist()
        out[f"{name}_hold_mae_counts_mean"] = float(hold.mean())
        out[f"{name}_samples"] = len(w)
    runs = [{"seed": seed, "val_loss": r.best_val_loss, "val_mae_normalised": r.best_val_mae,
             "epochs": r.epochs, "best_epoch": r.best_epoch,
             "seconds_per_epoch": r.seconds_per_epoch} for seed, r in zip(seeds, results)]
    out["train_samples"] = len(split.train)
    if len(runs) == 1:
        out.update({k: v for k, v in runs[0].items() if k != "seed"})
    else:
        out["members"] = runs
    return out


def build_metadata(model: Controller | Ensemble, recordings: Recordings, split: Split,
                   cfg: TrainConfig, results: list[TrainResult],
                   geometry: dict[str, float]) -> dict[str, Any]:
    """Everything learned_io requires plus what the model card and a later audit need;
    ``results`` one per member (seeds from ``cfg.seed`` up). ``recordings`` lists each file
    with its sha256, samples and pose delay (:mod:`tools.lib.training.latency`)."""
    seeds = member_seeds(cfg, len(results))
    counts_per_unit = [float(c) for c in recordings.meta["counts_per_unit"]]
    meta = {
        "format_version": FORMAT_VERSION, "kind": model.kind,
        "input_name": INPUT_NAME, "output_name": OUTPUT_NAME, "history": HISTORY,
        "sample_period_s": float(recordings.sample_period_s),
        "input_features": list(FEATURE_NAMES),
        "output_features": [f"{a}_counts" for a in KINEMATIC_AXES],
        "axes": list(KINEMATIC_AXES), "counts_per_unit": counts_per_unit,
        "geometry": dict(geometry),
        "units": list(AXIS_UNITS), "normalisation": model.norm.to_dict(),
        "dataset_sha256": recordings.sha256,
        "dataset_file": ", ".join(rec.path.name for rec in recordings.items),
        "dataset_samples": len(recordings),
        "twin_params_hash": str(recordings.meta.get("twin_params_hash", "")),
        "recordings": [{"file": rec.path.name, "sha256": rec.dataset.sha256,
                        "samples": len(rec.dataset), "pose_delay_s": rec.pose_delay_s}
                       for rec in recordings.items],
        "split_blocks": [list(b) for b in split.blocks], "pose_delay": recordings.pose_delay,
        "code_version": code_version(), "hidden": model.hidden, "layers": model.layers,
        "training": {"epochs_max": cfg.epochs, "patience": cfg.patience, "batch": cfg.batch,
                     "lr": cfg.lr, "weight_decay": cfg.weight_decay, "seed": cfg.seed,
                     "history_noise": cfg.history_noise, "members": len(results),
                     "optimizer": "Adam", "loss": "MSE of normalised delta",
                     "early_stopping": "validation MAE of normalised delta",
                     "threads": torch.get_num_threads()},
        "validation": validation_summary(model, split, counts_per_unit, results, seeds),
        "trained_at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "torch_version": torch.__version__,
    }
    return check_metadata(meta)


def probe_batch(split: Split) -> np.ndarray:
    """Real windows for export and verification (at least 4, so no batch size is baked in)."""
    X = split.val.X
    return X[np.arange(max(4, min(PROBE_WINDOWS, len(X)))) % len(X)].astype(np.float32)


def export_onnx(model: Controller | Ensemble, path: str | Path, meta: dict[str, Any],
                probe: np.ndarray) -> None:
    """Write ``path`` (single file, dynamic batch, metadata) and verify it; RuntimeError if
    onnxruntime disagrees with the eager module."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    model.eval()
    try:
        proto = _to_onnx(model, as_tensor(probe))
        proto.metadata_props.add(key=METADATA_KEY, value=encode_metadata(meta))
        onnx.save_model(proto, tmp, save_as_external_data=False)
        onnx.checker.check_model(str(tmp))
        verify(tmp, model, probe)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def _to_onnx(model: Controller | Ensemble, example: torch.Tensor) -> onnx.ModelProto:
    """The exporter's graph, its progress chatter and deprecation warnings kept off the
    console (they are about torch internals, not about this model)."""
    log = logging.getLogger("torch.onnx")
    level = log.level
    log.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")
            program = torch.onnx.export(
                model, (example,), None, input_names=[INPUT_NAME], output_names=[OUTPUT_NAME],
                opset_version=OPSET, dynamo=True, external_data=False, verbose=False,
                dynamic_shapes=({0: torch.export.Dim("batch")},))
    finally:
        log.setLevel(level)
    return program.model_proto


def verify(path: str | Path, model: Controller | Ensemble, probe: np.ndarray) -> None:
    """onnxruntime == eager on the probe batch and on its first window alone (batch 1), and
    the stored metadata passes check_metadata."""
    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    check_metadata(json.loads(session.get_modelmeta().custom_metadata_map[METADATA_KEY]))
    atol = ATOL_STEPS * model.norm.delta_std
    for batch in (probe, probe[:1]):
        got = session.run([OUTPUT_NAME], {INPUT_NAME: batch})[0]
        want = predict(model, as_tensor(batch)).numpy()
        if got.shape != want.shape or not np.all(np.abs(got - want)
                                                 <= atol + RTOL * np.abs(want)):
            worst = float(np.max(np.abs(got - want))) if got.shape == want.shape else np.nan
            raise RuntimeError(f"{path}: onnxruntime output differs from PyTorch "
                               f"(batch {len(batch)}, worst {worst:.4g} counts)")
