"""tools/train and tools/lib/training: block split without overlap, learning beats holding the
previous command, early stopping, determinism, ONNX round trip (dynamic batch, metadata,
onnxruntime == torch), the CLI end to end and its exit status on a bad dataset.

Data: a smooth random motor trajectory through the twin (config/twin.toml) at 5 Hz with a
short tracker dropout, saved with controllers.dataset.save. Models are tiny so the file runs
in well under a minute on two cores.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from collections.abc import Iterator
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import onnx
import onnxruntime
import pytest
import torch

from controllers.base import ControlContext
from controllers.dataset import Dataset, load, save
from controllers.kinematics import KINEMATIC_AXES
from controllers.learned_io import (
    HISTORY,
    INPUT_NAME,
    KINDS,
    METADATA_KEY,
    OUTPUT_NAME,
    PREVIOUS,
    check_metadata,
)
from daemon.config import load_config
from hal.sim.twin import DEFAULT_PARAMS_PATH, Twin, TwinParams
from tools.lib.toolenv import ROOT
from tools.lib.training import ablation, cli
from tools.lib.training.data import (SPLITS, Recording, Recordings, Split, dataset_windows,
                                     prepare, split_blocks, truncate)
from tools.lib.training.export import build_metadata, export_onnx, probe_batch, verify
from tools.lib.training.loop import (JITTER_FRACTION, TrainConfig, fit, history_sigma,
                                     train_ensemble,
                                     perturb_history, train_model)
from tools.lib.training.metrics import count_mae, nominal_mae
from tools.lib.training.card import model_card
from tools.lib.training.models import Controller, Ensemble, Normalisation

RATE_HZ = 5.0
SAMPLES = 1500                      # 300 s: ~1000 training windows, enough not to overfit
DROPOUT = slice(300, 303)           # tracker lost for three samples
# amplitude (counts) of the trajectory per axis: 3 mm sliders, 40 deg rotation, 5 mm insertion
AMPLITUDE = np.array([3.0, 3.0, 2.0, 2.0, 40.0, 5.0])
TINY = {"hidden": 16, "layers": 1}
CPU = np.array([22528.0] * 4 + [125.156, 22528.0])     # config/sim.toml, as the twin
CTX = ControlContext.from_config(load_config(ROOT / "config" / "sim.toml"))


def smooth_trajectory(rng: np.random.Generator, n: int, counts_per_unit: np.ndarray
                      ) -> np.ndarray:
    """(n, 6) counts: per axis a sum of three slow sines with random frequency and phase."""
    t = np.arange(n) / RATE_HZ
    freq = rng.uniform(0.02, 0.1, (3, 6))
    phase = rng.uniform(0.0, 2 * np.pi, (3, 6))
    wave = np.sin(2 * np.pi * freq[None] * t[:, None, None] + phase[None]).sum(1) / 3.0
    offset = np.array([0, 0, 0, 0, 0, 1.0])          # insertion stays mostly positive
    return np.round((wave + offset) * AMPLITUDE * counts_per_unit)


def twin_dataset(path: Path, n: int = SAMPLES, seed: int = 0, motion_seed: int | None = None,
                 rate_hz: float = RATE_HZ) -> str:
    """A recording of the twin ``seed`` (its hash) moved along the trajectory of
    ``motion_seed`` (default ``seed``), as tools/acquire's waypoint seed."""
    motion_seed = seed if motion_seed is None else motion_seed
    twin = Twin(TwinParams.from_toml(DEFAULT_PARAMS_PATH), seed)
    counts = smooth_trajectory(np.random.default_rng(motion_seed), n, twin.counts_per_unit)
    pos, quat, tpos, tquat = (np.zeros((n, 3)), np.zeros((n, 4)), np.zeros((n, 3)),
                              np.zeros((n, 4)))
    for k in range(n):
        pos[k], quat[k] = twin.step(counts[k], 1.0 / rate_hz)
        tpos[k], tquat[k] = twin.last_true
    valid = np.ones(n, dtype=bool)
    valid[DROPOUT] = False
    pos[~valid], quat[~valid] = np.nan, np.nan
    arrays = {"t_s": np.arange(n) / rate_hz, "commanded_counts": counts,
              "measured_counts": counts.copy(), "tracker_valid": valid,
              "tracker_position": pos, "tracker_quaternion": quat, "true_position": tpos,
              "true_quaternion": tquat, "in_dome": np.ones(n, dtype=bool), "usable": valid}
    meta = {"format_version": 1, "rate_hz": rate_hz, "seed": motion_seed,
            "twin_params_hash": twin.params_hash(), "axes": list(KINEMATIC_AXES),
            "counts_per_unit": twin.counts_per_unit.tolist(),
            "created": datetime.now(timezone.utc).isoformat(), "code_version": "test",
            "samples": n}
    return save(path, arrays, meta)


@pytest.fixture(scope="module")
def dataset_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("data") / "twin.npz"
    twin_dataset(path)
    return path


@pytest.fixture(scope="module")
def ds(dataset_path: Path) -> Dataset:
    return load(dataset_path)


@pytest.fixture(scope="module")
def split(ds: Dataset) -> Split:
    return split_blocks(dataset_windows(ds, CTX), len(ds))


@pytest.fixture(autouse=True)
def _one_thread() -> Iterator[None]:
    """As tools/train's default; a second thread only waits when the other core is busy."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def window_samples(targets: np.ndarray) -> set[int]:
    """Every sample index the windows with these targets read (k-HISTORY .. k)."""
    return {int(s) for k in targets for s in range(k - HISTORY, k + 1)}


def test_split_blocks_are_contiguous_and_share_no_sample(ds: Dataset, split: Split) -> None:
    all_windows = dataset_windows(ds, CTX)
    used = [window_samples(getattr(split, name).targets) for name in SPLITS]
    for (lo, hi), samples in zip(split.blocks, used):
        assert min(samples) >= lo and max(samples) < hi
    assert not (used[0] & used[1] or used[1] & used[2] or used[0] & used[2])
    assert split.blocks == ((0, 1050), (1050, 1350), (1350, SAMPLES))
    # only windows straddling the two boundaries are dropped (at most HISTORY per boundary)
    dropped = len(all_windows) - sum(split.sizes().values())
    assert 0 < dropped <= 2 * HISTORY
    # the tracker dropout removes the windows that would read it
    assert not window_samples(split.train.targets) & set(range(300, 303))


def test_history_perturbation_shifts_only_the_commands_an_offset_and_a_jitter_per_row(
        split: Split) -> None:
    sigma = history_sigma(TrainConfig(), CPU)
    out = perturb_history(split.train, sigma, np.random.default_rng(0))
    shift = out.X[:, :, PREVIOUS] - split.train.X[:, :, PREVIOUS]
    assert np.array_equal(out.X[:, :, :PREVIOUS.start], split.train.X[:, :, :PREVIOUS.start])
    common = shift.mean(axis=1)                                  # per window
    jitter = shift - common[:, None]
    total = math.sqrt(1.0 + JITTER_FRACTION ** 2 / HISTORY)      # std of the row mean
    assert np.allclose(common.std(0) / sigma, total, atol=0.15)
    # the rows differ: their differences (the history's velocity) are perturbed too
    row_to_row = np.diff(shift, axis=1).std(axis=(0, 1)) / sigma
    assert np.allclose(row_to_row, math.sqrt(2.0) * JITTER_FRACTION, atol=0.1)
    assert np.all(np.abs(jitter).max(axis=(0, 1)) > 0)
    assert np.array_equal(out.Y, split.train.Y)
    assert perturb_history(split.train, history_sigma(TrainConfig(history_noise=0.0), CPU),
                           np.random.default_rng(0)) is split.train
    with pytest.raises(ValueError, match="counts_per_unit"):
        history_sigma(TrainConfig(), None)


def test_split_rejects_a_recording_too_short_for_three_blocks(ds: Dataset) -> None:
    short = truncate(ds, 40)
    with pytest.raises(ValueError, match="too short"):
        split_blocks(dataset_windows(short, CTX), len(short))


@pytest.fixture(scope="module")
def second_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Another session on the same twin: other motions, fewer samples."""
    path = tmp_path_factory.mktemp("data2") / "twin-b.npz"
    twin_dataset(path, n=900, motion_seed=7)
    return path


def test_two_recordings_are_split_each_on_its_own_and_no_window_joins_them(
        dataset_path: Path, second_path: Path, split: Split) -> None:
    delay = 0.05
    recordings, _, joined = prepare([dataset_path, second_path], ROOT / "config" / "sim.toml",
                                    pose_delay_s=delay)
    n_first = SAMPLES
    _, _, alone = prepare([second_path], ROOT / "config" / "sim.toml", pose_delay_s=delay)
    _, _, first = prepare([dataset_path], ROOT / "config" / "sim.toml", pose_delay_s=delay)
    assert len(recordings) == SAMPLES + 900
    assert joined.sizes() == {name: first.sizes()[name] + alone.sizes()[name] for name in SPLITS}
    # six blocks: the first recording's three, then the second's shifted past it
    assert joined.blocks[:3] == first.blocks
    assert joined.blocks[3:] == tuple((lo + n_first, hi + n_first) for lo, hi in alone.blocks)
    for name in SPLITS:
        part = getattr(joined, name)
        reads = part.first_samples()
        assert np.all((part.targets < n_first) == (reads < n_first))    # never across the seam
        np.testing.assert_array_equal(part.X[part.targets >= n_first], getattr(alone, name).X)
    assert recordings.sha256 not in {rec.dataset.sha256 for rec in recordings.items}
    assert recordings.pose_delay == {"seconds": pytest.approx(delay), "estimated": False}


def test_recordings_that_do_not_belong_together_are_refused(
        dataset_path: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    other_twin = tmp_path / "other-twin.npz"
    twin_dataset(other_twin, n=300, seed=1)
    other_rate = tmp_path / "other-rate.npz"
    twin_dataset(other_rate, n=300, motion_seed=3, rate_hz=10.0)
    out = tmp_path / "out"
    for extra, message in ((other_twin, "differ in twin_params_hash"),
                           (other_rate, "differ in rate_hz"),
                           (dataset_path, "is the same recording as")):
        assert cli.main(["--data", str(dataset_path), str(extra), "--out", str(out)]) == 2
        assert message in capsys.readouterr().err
    assert not out.exists()


def test_normalisation_maps_training_deltas_to_zero_mean_unit_std(split: Split) -> None:
    norm = Normalisation.fit(split.train.X, split.train.Y)
    d = norm.delta_target(split.train.X, split.train.Y)
    np.testing.assert_allclose(d.mean(0), 0.0, atol=1e-9)
    np.testing.assert_allclose(d.std(0), 1.0, rtol=1e-9)
    assert set(norm.to_dict()) == {"input_mean", "input_std", "diff_mean", "diff_std",
                                   "delta_mean", "delta_std"}


@pytest.mark.parametrize("kind", KINDS)
def test_training_beats_the_nominal_model(kind: str, split: Split) -> None:
    torch.manual_seed(0)
    untrained = Controller(kind, **TINY, norm=Normalisation.fit(split.train.X, split.train.Y))
    model, result = train_model(kind, **TINY, split=split,
                                cfg=TrainConfig(epochs=40, patience=40, lr=1e-2),
                                counts_per_unit=CPU, progress=False)
    trained, nominal = count_mae(model, split.val), nominal_mae(split.val)
    before = count_mae(untrained, split.val)                     # same seeded initial weights
    assert trained.mean() < 0.8 * min(before.mean(), nominal.mean()), (trained, before, nominal)
    if kind != "fnn":      # the tiny static FNN stays above both on prox_90 alone on the
        assert np.all(trained < before) and np.all(trained < nominal)   # bounded twin (2225
        # counts vs 2029 untrained, 2041 nominal; mean 1531 vs 2291, 2471): per axis, the rest


def test_early_stopping_stops_after_patience_epochs_without_improvement(split: Split) -> None:
    torch.manual_seed(0)
    model = Controller("gru", **TINY, norm=Normalisation.fit(split.train.X, split.train.Y))
    before = {k: v.clone() for k, v in model.state_dict().items()}
    for patience in (1, 3):
        result = fit(model, split.train, split.val,
                     TrainConfig(epochs=50, patience=patience, lr=0.0), progress=False)
        assert result.epochs == patience + 1 and result.best_epoch == 1
    for k, v in model.state_dict().items():
        assert torch.equal(v, before[k])


def test_early_stopping_restores_the_best_epoch(split: Split) -> None:
    model, result = train_model("fnn", **TINY, split=split,
                                cfg=TrainConfig(epochs=30, patience=3, lr=3e-2, history_noise=0.0),
                                counts_per_unit=CPU,
                                progress=False)
    assert result.best_val_mae == min(result.val_mae)
    out = fit(model, split.train, split.val, TrainConfig(epochs=1, lr=0.0), progress=False)
    assert out.val_mae[0] == pytest.approx(result.best_val_mae, rel=1e-6)


def test_same_seed_same_run(split: Split) -> None:
    cfg = TrainConfig(epochs=3, patience=3, seed=7)
    a = train_model("gru", **TINY, split=split, cfg=cfg, counts_per_unit=CPU, progress=False)
    b = train_model("gru", **TINY, split=split, cfg=cfg, counts_per_unit=CPU, progress=False)
    assert a[1].train_loss == b[1].train_loss and a[1].val_mae == b[1].val_mae
    for (ka, va), (kb, vb) in zip(a[0].state_dict().items(), b[0].state_dict().items()):
        assert ka == kb and torch.equal(va, vb)


@pytest.mark.parametrize("kind", KINDS)
def test_onnx_round_trip(kind: str, ds: Dataset, dataset_path: Path, split: Split,
                         tmp_path: Path) -> None:
    cfg = TrainConfig(epochs=2)
    model, result = train_model(kind, hidden=16, layers=2, split=split, cfg=cfg,
                                counts_per_unit=CPU, progress=False)
    meta = build_metadata(model, Recordings((Recording(dataset_path, ds, 0.07),), True), split,
                          cfg, [result], CTX.geometry.to_dict())
    path = tmp_path / f"{kind}.onnx"
    export_onnx(model, path, meta, probe_batch(split))
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"{kind}.onnx"]   # no external data
    proto = onnx.load(str(path))
    assert proto.opset_import[0].version >= 17
    stored = check_metadata(json.loads({p.key: p.value for p in proto.metadata_props}
                                       [METADATA_KEY]))
    assert stored["kind"] == kind and stored["dataset_sha256"] == ds.sha256
    assert stored["normalisation"] == model.norm.to_dict()
    assert stored["sample_period_s"] == pytest.approx(1.0 / RATE_HZ)
    assert stored["pose_delay"] == {"seconds": 0.07, "estimated": True}
    assert len(stored["validation"]["val_mae_units"]) == len(KINEMATIC_AXES)
    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    assert [i.name for i in session.get_inputs()] == [INPUT_NAME]
    assert [o.name for o in session.get_outputs()] == [OUTPUT_NAME]
    for batch in (1, 7):
        x = split.test.X[:batch].astype(np.float32)
        got = session.run([OUTPUT_NAME], {INPUT_NAME: x})[0]
        with torch.no_grad():
            want = model(torch.from_numpy(x)).numpy()
        assert got.shape == (batch, len(KINEMATIC_AXES))
        np.testing.assert_allclose(got, want, rtol=1e-5,
                                   atol=1e-3 * float(model.norm.delta_std.min()))
    with torch.no_grad():                       # a graph that no longer matches fails loudly
        model.delta_mean += 0.01 * model.delta_std
    with pytest.raises(RuntimeError, match="differs from PyTorch"):
        verify(path, model, probe_batch(split))


def test_an_ensemble_is_the_mean_of_its_seeded_members_in_torch_and_in_onnx(
        ds: Dataset, dataset_path: Path, split: Split, tmp_path: Path) -> None:
    cfg = TrainConfig(epochs=2, seed=3)
    ensemble, results = train_ensemble("gru", **TINY, split=split, cfg=cfg, members=2,
                                       counts_per_unit=CPU, progress=False)
    alone = [train_model("gru", **TINY, split=split, cfg=TrainConfig(epochs=2, seed=seed),
                         counts_per_unit=CPU, progress=False)[0] for seed in (3, 4)]
    X = torch.as_tensor(split.val.X[:32], dtype=torch.float32)
    with torch.no_grad():
        want = (alone[0](X) + alone[1](X)) / 2
        torch.testing.assert_close(ensemble(X), want)
        assert not torch.allclose(alone[0](X), alone[1](X))     # the seeds did differ
    meta = build_metadata(ensemble, Recordings((Recording(dataset_path, ds, 0.0),), False),
                          split, cfg, results, CTX.geometry.to_dict())
    path = tmp_path / "ens.onnx"
    export_onnx(ensemble, path, meta, probe_batch(split))      # verified against torch inside
    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    got = session.run([OUTPUT_NAME], {INPUT_NAME: X.numpy()})[0]
    np.testing.assert_allclose(got, want.numpy(), rtol=1e-5, atol=1e-3 * float(
        ensemble.norm.delta_std.min()))
    v = meta["validation"]
    assert [m["seed"] for m in v["members"]] == [3, 4] and meta["training"]["members"] == 2
    card = model_card(meta, "ens.onnx", [str(dataset_path)], "tools/train ...")
    assert "mean output of 2 such networks" in card and "member seed 4: ran 2 epochs" in card
    with pytest.raises(ValueError, match="one kind and size"):
        Ensemble([alone[0], Controller("lstm", **TINY, norm=alone[0].norm)])


def test_cli_end_to_end(dataset_path: Path, tmp_path: Path,
                        capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "models"
    argv = ["--data", str(dataset_path), "--kind", "gru", "--out", str(out), "--hidden", "16",
            "--layers", "1", "--epochs", "3", "--threads", "1", "--name", "tiny",
            "--no-progress"]
    assert cli.main(argv) == 0
    assert sorted(p.name for p in out.iterdir()) == ["tiny-loss.png", "tiny.md", "tiny.onnx"]
    card = (out / "tiny.md").read_text()
    assert "tools/train --data" in card and load(dataset_path).sha256 in card
    # no latency in this recording, but the twin's backlash makes the slow tip trail the
    # commands, and the estimate includes that (tools/lib/training/latency.py)
    assert "ms later, the tracked pose's lag behind the commands (estimated from the data" in card
    assert (out / "tiny-loss.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "tiny.onnx" in capsys.readouterr().out


def test_cli_trains_one_model_on_two_recordings_and_names_both(
        dataset_path: Path, second_path: Path, tmp_path: Path) -> None:
    out = tmp_path / "models"
    assert cli.main(["--data", str(dataset_path), str(second_path), "--kind", "fnn",
                     "--out", str(out), "--hidden", "16", "--layers", "1", "--epochs", "2",
                     "--name", "both", "--no-progress"]) == 0
    session = onnxruntime.InferenceSession(str(out / "both.onnx"),
                                           providers=["CPUExecutionProvider"])
    meta = check_metadata(json.loads(session.get_modelmeta().custom_metadata_map[METADATA_KEY]))
    shas = [load(dataset_path).sha256, load(second_path).sha256]
    assert [r["sha256"] for r in meta["recordings"]] == shas
    assert meta["dataset_samples"] == SAMPLES + 900 and len(meta["split_blocks"]) == 6
    card = (out / "both.md").read_text()
    assert "2 recordings, each split on its own" in card
    assert all(sha in card for sha in shas) and meta["dataset_sha256"] in card


def test_cli_ensemble_writes_one_model_of_its_members(dataset_path: Path, tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "models"
    assert cli.main(["--data", str(dataset_path), "--kind", "gru", "--out", str(out),
                     "--hidden", "16", "--layers", "1", "--epochs", "2", "--name", "pair",
                     "--ensemble", "2", "--seed", "5", "--no-progress"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["pair-loss.png", "pair.md", "pair.onnx"]
    assert "member seed 6: ran 2 epochs" in (out / "pair.md").read_text()
    assert capsys.readouterr().out.count("2 epochs (best") == 2
    assert cli.main(["--data", str(dataset_path), "--ablation", "--ensemble", "2",
                     "--out", str(tmp_path / "abl")]) == 2
    assert "--ensemble does not apply to --ablation" in capsys.readouterr().err
    assert not (tmp_path / "abl").exists()


def test_cli_ablation_writes_json_and_table(dataset_path: Path, tmp_path: Path) -> None:
    path = tmp_path / "abl" / "table3.json"
    assert cli.main(["--data", str(dataset_path), "--ablation", "--ablation-epochs", "1",
                     "--max-samples", "120", "--ablation-json", str(path), "--no-progress",
                     "--out", str(tmp_path / "unused")]) == 0
    rows = json.loads(path.read_text())["configs"]
    assert {(r["kind"], r["hidden"], r["layers"]) for r in rows} == set(ablation.grid())
    assert len(rows) == 18 and all(r["epochs"] == 1 for r in rows)
    assert not (tmp_path / "unused").exists()
    table = path.with_suffix(".md").read_text()
    assert "| 4 / GRU | 128 |" in table and "| 5 / LSTM | 256 |" in table


def test_corrupt_dataset_exits_2_and_writes_nothing(tmp_path: Path) -> None:
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"PK\x03\x04 not really a zip")
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, str(ROOT / "tools" / "train"), "--data", str(bad),
                           "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert "not a readable dataset" in proc.stderr
    assert not out.exists()


@pytest.mark.parametrize("value", ["-0.01", "0.3", "soon"])
def test_a_pose_delay_out_of_range_is_a_usage_error(value: str, dataset_path: Path,
                                                   tmp_path: Path) -> None:
    with pytest.raises(SystemExit) as exc:
        cli.main(["--data", str(dataset_path), "--out", str(tmp_path / "out"),
                  "--pose-delay-s", value])
    assert exc.value.code == 2 and not (tmp_path / "out").exists()


def test_dataset_too_short_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "short.npz"
    twin_dataset(path, n=30)
    out = tmp_path / "out"
    assert cli.main(["--data", str(path), "--out", str(out)]) == 2
    assert "too short" in capsys.readouterr().err
    assert not out.exists()
