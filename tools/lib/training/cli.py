"""Command line of ``tools/train`` (kept here so tests can call :func:`main` in-process)."""

from __future__ import annotations

import argparse
import dataclasses
import os
import shlex
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from controllers.base import ControlContext
from controllers.learned_io import KINDS
from tools.lib.argtypes import positive_int
from tools.lib.training.ablation import markdown_table, run_ablation, write_ablation
from tools.lib.training.card import write_model_card
from tools.lib.training.data import DEFAULT_CONFIG, Recordings, Split, prepare
from tools.lib.training.export import build_metadata, export_onnx, probe_batch
from tools.lib.training.latency import MAX_DELAY_S
from tools.lib.training.loop import TrainConfig, member_seeds, train_ensemble
from tools.lib.training.plotting import loss_curve

PROG = "tools/train"
USAGE_ERROR = 2
#: Batch-64 steps of a 128-wide GRU are too small to split: on 2 cores a second thread gained
#: nothing idle and made epochs ~4x slower when another process used the other core.
DEFAULT_THREADS = 1


def _float_at_least(low: float, strict: bool) -> Callable[[str], float]:
    def parse(text: str) -> float:
        value = float(text)
        if not (value > low if strict else value >= low):
            raise argparse.ArgumentTypeError(f"must be {'>' if strict else '>='} {low:g}")
        return value
    return parse


def _pose_delay(text: str) -> float:
    value = float(text)
    if not 0.0 <= value <= MAX_DELAY_S:
        raise argparse.ArgumentTypeError(f"must be in [0, {MAX_DELAY_S:g}] s")
    return value


def _name(text: str) -> str:
    if not text or os.sep in text or text.startswith("."):
        raise argparse.ArgumentTypeError("a file name stem without directories")
    return text


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG, description="Train the learned controllers (FNN/LSTM/GRU) on a recorded "
        "dataset and export them as ONNX with metadata, model card and loss plot.",
        epilog="Threads: one by default; batch-64 steps are too small to gain from more on a "
               "small machine, and a shared core makes extra threads wait. "
               "Exit status: 0 ok, 2 bad arguments or unreadable dataset (nothing written).")
    p.add_argument("--data", required=True, nargs="+", metavar="DATA",
                   help="dataset .npz written by tools/acquire; several recordings of the "
                        "same robot and rate train one model, each split on its own")
    p.add_argument("--kind", default="gru", choices=[*KINDS, "all"], help="default: gru")
    p.add_argument("--out", default="models_onnx", help="output folder (default: models_onnx)")
    p.add_argument("--name", type=_name,
                   help="file stem (default <kind>-<layers>x<hidden>; with --kind all, "
                        "<name>-<kind>)")
    p.add_argument("--hidden", type=positive_int, default=128)
    p.add_argument("--layers", type=positive_int, default=4)
    p.add_argument("--epochs", type=positive_int, default=1500, help="upper bound")
    p.add_argument("--patience", type=positive_int, default=10,
                   help="epochs without a lower validation MAE before stopping")
    p.add_argument("--batch", type=positive_int, default=64)
    p.add_argument("--lr", type=_float_at_least(0.0, strict=True), default=1e-3)
    p.add_argument("--config", default=str(DEFAULT_CONFIG),
                   help="daemon config whose nominal kinematics and limits the model is for "
                        "(default config/sim.toml)")
    p.add_argument("--history-noise", type=_float_at_least(0.0, strict=False), default=1.0,
                   help="scale of the command-history perturbation for closed-loop robustness "
                        "(0 = the paper's plain teacher forcing; see docs/controllers.md)")
    p.add_argument("--pose-delay-s", type=_pose_delay, default=None,
                   help="pair each command with the tracked pose this much later (default: "
                        "the lag estimated from the data; 0 = the pose of the same sample, as "
                        "the paper; see tools/lib/training/latency.py)")
    p.add_argument("--weight-decay", type=_float_at_least(0.0, strict=False), default=1e-5,
                   help="Adam L2 penalty")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--ensemble", type=positive_int, default=1, metavar="N",
                   help="train N models with seeds --seed, --seed + 1, ... and export their "
                        "mean as one model (default 1: a single model; docs/controllers.md)")
    p.add_argument("--threads", type=positive_int, default=DEFAULT_THREADS,
                   help=f"torch CPU threads (default {DEFAULT_THREADS}; see below)")
    p.add_argument("--max-samples", type=positive_int,
                   help="use only the first N samples of each recording (quick runs)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--ablation", action="store_true",
                   help="instead of --kind: the Table III grid, GRU/LSTM x hidden 64/128/256 "
                        "x layers 3/4/5")
    p.add_argument("--ablation-json", help="ablation results (default <out>/ablation.json; "
                                           "the Markdown table goes beside it as .md)")
    p.add_argument("--ablation-epochs", type=positive_int,
                   help="epoch cap for each ablation run (default --epochs)")
    return p


def _fail(message: str) -> int:
    print(f"{PROG}: {message}", file=sys.stderr)
    return USAGE_ERROR


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = build_parser().parse_args(argv)
    if args.ablation and args.ensemble > 1:
        return _fail("--ensemble does not apply to --ablation (its rows are single models)")
    try:
        recordings, ctx, split = prepare(args.data, args.config, args.max_samples,
                                         args.pose_delay_s)
    except ValueError as exc:
        return _fail(str(exc))
    out = Path(args.out)
    folder = _ablation_json(args).parent if args.ablation else out
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        return _fail(f"cannot create {folder}: {exc}")
    torch.set_num_threads(args.threads)
    cfg = TrainConfig(epochs=args.epochs, patience=args.patience, batch=args.batch, lr=args.lr,
                      weight_decay=args.weight_decay, seed=args.seed,
                      history_noise=args.history_noise)
    sizes = split.sizes()
    estimated = " (estimated)" if recordings.delay_estimated else ""
    for rec in recordings.items:
        print(f"{rec.path}: {len(rec.dataset)} samples, pose delay "
              f"{1000 * rec.pose_delay_s:.0f} ms{estimated}")
    print(f"windows train/val/test {sizes['train']}/{sizes['val']}/{sizes['test']}, "
          f"torch threads {torch.get_num_threads()}")
    if args.ablation:
        return _ablation(args, recordings, split, cfg, argv)
    command = shlex.join([PROG, *argv])
    for kind in KINDS if args.kind == "all" else (args.kind,):
        _train_one(args, kind, recordings, split, cfg, out, command, ctx)
    return 0


def _stem(args: argparse.Namespace, kind: str) -> str:
    if args.name is None:
        return f"{kind}-{args.layers}x{args.hidden}"
    return f"{args.name}-{kind}" if args.kind == "all" else args.name


def _train_one(args: argparse.Namespace, kind: str, recordings: Recordings, split: Split,
               cfg: TrainConfig, out: Path, command: str, ctx: ControlContext) -> None:
    model, results = train_ensemble(kind, args.hidden, args.layers, split, cfg, args.ensemble,
                                    np.asarray(recordings.meta["counts_per_unit"]),
                                    progress=not args.no_progress)
    meta = build_metadata(model, recordings, split, cfg, results, ctx.geometry.to_dict())
    stem = _stem(args, kind)
    onnx_path = out / f"{stem}.onnx"
    export_onnx(model, onnx_path, meta, probe_batch(split))
    write_model_card(out / f"{stem}.md", meta, onnx_path.name, args.data, command)
    size = f"{kind.upper()} {args.layers}x{args.hidden}"
    if len(results) > 1:
        size = f"mean of {len(results)} {size}"
    loss_curve(out / f"{stem}-loss.png", results,
               f"{stem} ({size}, {sum(r.epochs for r in results)} epochs)",
               member_seeds(cfg, len(results)))
    v = meta["validation"]
    runs = ", ".join(f"{r.epochs} epochs (best {r.best_epoch}) at {r.seconds_per_epoch:.3f} "
                     "s/epoch" for r in results)
    print(f"{onnx_path}: {runs}, MAE val {v['val_mae_counts_mean']:.1f} / "
          f"test {v['test_mae_counts_mean']:.1f} counts (hold-previous val "
          f"{v['val_hold_mae_counts_mean']:.1f})")


def _ablation_json(args: argparse.Namespace) -> Path:
    return Path(args.ablation_json) if args.ablation_json else Path(args.out) / "ablation.json"


def _ablation(args: argparse.Namespace, recordings: Recordings, split: Split,
              cfg: TrainConfig, argv: list[str]) -> int:
    cfg = dataclasses.replace(cfg, epochs=args.ablation_epochs or cfg.epochs)
    rows = run_ablation(split, cfg, np.asarray(recordings.meta["counts_per_unit"]),
                        progress=not args.no_progress)
    json_path = _ablation_json(args)
    settings = {**dataclasses.asdict(cfg), "dataset": ", ".join(args.data),
                "dataset_sha256": recordings.sha256, "windows": split.sizes(),
                "threads": torch.get_num_threads(),
                "command": shlex.join([PROG, *argv])}
    md_path = write_ablation(rows, json_path, settings)
    print(markdown_table(rows), end="")
    print(f"wrote {json_path} and {md_path}")
    return 0
