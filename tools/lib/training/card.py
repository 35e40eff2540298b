"""The model card: a Markdown page next to each .onnx saying what it was trained on, how,
and how well, so a model file found later can be judged without re-running anything."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from controllers.learned_io import METADATA_KEY

KIND_NAMES = {"fnn": "FNN (flattened window)", "lstm": "LSTM", "gru": "GRU"}


def _row(cells: list[Any]) -> str:
    return "| " + " | ".join(str(c) for c in cells) + " |"


def model_card(meta: dict[str, Any], onnx_name: str, dataset_paths: list[str],
               command_line: str) -> str:
    v, t, axes = meta["validation"], meta["training"], meta["axes"]
    metrics = [_row(["axis", "unit", "val MAE (counts)", "test MAE (counts)",
                     "val MAE (unit)", "test MAE (unit)", "hold-previous val MAE (counts)"]),
               _row(["---"] * 7)]
    for i, axis in enumerate(axes):
        metrics.append(_row([axis, meta["units"][i], f"{v['val_mae_counts'][i]:.1f}",
                             f"{v['test_mae_counts'][i]:.1f}", f"{v['val_mae_units'][i]:.4f}",
                             f"{v['test_mae_units'][i]:.4f}",
                             f"{v['val_hold_mae_counts'][i]:.1f}"]))
    metrics.append(_row(["mean", "", f"{v['val_mae_counts_mean']:.1f}",
                         f"{v['test_mae_counts_mean']:.1f}", "", "",
                         f"{v['val_hold_mae_counts_mean']:.1f}"]))
    return "\n".join([
        f"# {onnx_name}",
        "",
        f"Learned controller, {KIND_NAMES[meta['kind']]}: desired pose and the previous "
        f"{meta['history']} commands in, motor counts out (metadata key `{METADATA_KEY}`).",
        "",
        "## Data",
        "",
        *_dataset_lines(meta, dataset_paths),
        f"- samples: {meta['dataset_samples']} at {1.0 / meta['sample_period_s']:g} Hz "
        f"(period {meta['sample_period_s']:g} s)",
        f"- twin params hash: `{meta['twin_params_hash'] or 'n/a'}`",
        _pose_delay_line(meta.get("pose_delay"), len(dataset_paths) > 1),
        f"- split (contiguous sample blocks, train/val/test{_per_recording(dataset_paths)}): "
        f"{meta['split_blocks']}; windows {v['train_samples']} / {v['val_samples']} / "
        f"{v['test_samples']}",
        "",
        "## Architecture",
        "",
        f"- {KIND_NAMES[meta['kind']]}, {meta['layers']} layers x {meta['hidden']} hidden"
        + (f"; an ensemble: the mean output of {len(v['members'])} such networks trained "
           "alike, seeds below" if "members" in v else ""),
        f"- input `{meta['input_name']}` (batch, {meta['history']}, "
        f"{len(meta['input_features'])}) float32, raw units; output `{meta['output_name']}` "
        f"(batch, {len(meta['output_features'])}) float32 counts",
        "- network input per row: the row and its difference to the row before, each "
        "normalised per feature (training split)",
        "- window rows: pose, its nominal counts m (the daemon's constant-curvature IK), the "
        "previous command; output u_k = m_k + delta_std * net(.) + delta_mean; constants in "
        "metadata `normalisation`",
        "",
        "## Training",
        "",
        f"- {t['optimizer']}, lr {t['lr']:g}, batch {t['batch']}, weight decay "
        f"{t['weight_decay']:g}, up to {t['epochs_max']} epochs, seed {t['seed']}, "
        f"command-history perturbation x{t.get('history_noise', 0):g} (docs/controllers.md), "
        f"torch threads {t['threads']}",
        f"- loss: {t['loss']}; early stopping: {t['early_stopping']}, patience {t['patience']}",
        *_run_lines(v),
        "",
        "## Metrics",
        "",
        *metrics,
        "",
        "## Provenance",
        "",
        f"- trained at {meta['trained_at']} with torch {meta['torch_version']}, "
        f"code {meta['code_version']}",
        f"- command: `{command_line}`",
        "",
    ])


def write_model_card(path: str | Path, meta: dict[str, Any], onnx_name: str,
                     dataset_paths: list[str], command_line: str) -> None:
    Path(path).write_text(model_card(meta, onnx_name, dataset_paths, command_line))


def _dataset_lines(meta: dict[str, Any], paths: list[str]) -> list[str]:
    """The file and its sha256, or each recording with its own and the sha256 of them all."""
    if len(paths) == 1:
        return [f"- dataset: `{paths[0]}`", f"- sha256: `{meta['dataset_sha256']}`"]
    lines = [f"- datasets ({len(paths)} recordings, each split on its own):"]
    for path, rec in zip(paths, meta["recordings"]):
        lines.append(f"  - `{path}`: sha256 `{rec['sha256']}`, {rec['samples']} samples, "
                     f"pose delay {1000 * rec['pose_delay_s']:.0f} ms")
    lines.append(f"- sha256 of the recordings' sha256s in order: `{meta['dataset_sha256']}`")
    return lines


def _per_recording(paths: list[str]) -> str:
    return ", per recording in the joined sample index" if len(paths) > 1 else ""


def _run_lines(v: dict[str, Any]) -> list[str]:
    """How training went: the one run, or each member's (seed ...)."""
    def run(r: dict[str, Any]) -> str:
        return (f"ran {r['epochs']} epochs, best (restored) epoch {r['best_epoch']}, "
                f"{r['seconds_per_epoch']:.3f} s/epoch; validation loss {r['val_loss']:.5f}, "
                f"validation MAE {r['val_mae_normalised']:.5f} (normalised delta)")
    if "members" not in v:
        return [f"- {run(v)}"]
    return [f"- member seed {r['seed']}: {run(r)}" for r in v["members"]]


def _pose_delay_line(delay: dict[str, Any] | None, several: bool) -> str:
    if not delay or not delay["seconds"]:
        return "- each command paired with the pose of its own sample (no pose delay)"
    how = "estimated from the data" if delay["estimated"] else "given (--pose-delay-s)"
    mean = " (sample-weighted mean of the recordings')" if several else ""
    return (f"- each command paired with the pose {1000 * delay['seconds']:.0f} ms later{mean}, "
            f"the tracked pose's lag behind the commands ({how}; tools/lib/training/latency.py)")
