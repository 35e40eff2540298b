"""The peg transfer's board, trial draw, scripted surgeon and scoring (no daemon)."""

from __future__ import annotations

import numpy as np
import pytest

from controllers.teleop import DEVICE_TO_TASK
from hal.haptic.base import HapticSample
from safety.workspace import Dome
from tools.lib.evaluation import peg


def test_the_board_is_the_papers() -> None:
    pegs = peg.peg_positions()
    rows = sorted(set(pegs[:, 2]))
    assert rows == [-10.0, 0.0, 10.0]                          # three rows 10 mm apart in Z
    xs = np.sort(pegs[pegs[:, 2] == 0.0][:, 0])
    assert set(np.round(np.diff(xs)[::2], 6)) == {7.5} and set(np.round(np.diff(xs)[1::2], 6)) == {10.0}
    assert xs[-1] - xs[0] <= peg.BOARD_MM[0] and abs(xs[0] + xs[-1]) < 1e-9   # centred, fits
    assert np.all(pegs[:, 1] == peg.BOARD_Y)


def test_only_reachable_pegs_are_used_and_a_trial_moves_between_distinct_pegs() -> None:
    dome = Dome(30.0, 45.0)
    pegs = peg.reachable_pegs(dome)
    assert 6 <= len(pegs) < len(peg.peg_positions())
    assert all(dome.contains(p) for p in pegs)
    seq = peg.trial_sequence(pegs, np.random.default_rng(3))
    assert len(seq) == peg.TRANSFERS_PER_TRIAL + 1
    assert all(np.linalg.norm(pegs[a] - pegs[b]) >= 7.5 for a, b in zip(seq, seq[1:]))
    assert seq == peg.trial_sequence(pegs, np.random.default_rng(3))   # seeded


def test_the_surgeon_reaches_the_peg_by_eye_through_a_scaled_imperfect_robot(monkeypatch) -> None:
    clock = [100.0]
    monkeypatch.setattr(peg.time, "monotonic", lambda: clock[0])
    surgeon = peg.ScriptedSurgeon(scale=0.3)
    start_tip = np.array([0.0, 12.0, 0.0])
    hand = np.zeros(3)

    def robot(hand_p: np.ndarray) -> np.ndarray:                # 8 % gain error, 0.4 mm bias
        return start_tip + 0.92 * 0.3 * (DEVICE_TO_TASK @ hand_p) + [0.4, 0.0, -0.2]

    target = np.array([10.0, 12.0, -7.5])
    surgeon.cue(target)
    sample = HapticSample(0.0, hand, [1, 0, 0, 0], 1.0, 0, True, False, True)
    for _ in range(1200):                                     # 12 s at 100 Hz
        clock[0] += 0.01
        surgeon.see(clock[0], robot(hand))
        out = surgeon(clock[0], sample)
        hand = np.asarray(out.position, dtype=float)
        sample = HapticSample(clock[0], hand, [1, 0, 0, 0], 1.0, 0, True, False, True)
    assert np.linalg.norm(robot(hand) - target) < 0.5 * peg.TOLERANCE_MM


def test_the_entry_has_the_contract_keys_and_scores_only_successes() -> None:
    ok = peg.Transfer(0, 0, [0, 12, 0], True, 3.0, [0.3, 0.0, -0.4], [1.0, 0.0, 0.0])
    ok2 = peg.Transfer(0, 1, [7.5, 12, 0], True, 5.0, [0.0, 0.1, 0.0], [0.0, 2.0, 0.0])
    bad = peg.Transfer(0, 2, [17.5, 12, 0], False, None, None, None)
    e = peg.entry("gru", "gru", [ok, ok2, bad], [])
    assert (e["success"], e["attempts"]) == (2, 3)
    assert e["mean_transfer_s"] == pytest.approx(4.0) and e["std_transfer_s"] == pytest.approx(1.0)
    assert e["rmse_pos_mm"] == pytest.approx(np.sqrt((0.25 + 0.01) / 2), abs=1e-4)
    assert e["mae_pos_mm"] == pytest.approx([0.15, 0.05, 0.2])
    lines = "\n".join(peg.report_lines([e]))
    assert "2/3" in lines and "66.7 %" in lines and "11.8" in lines
