"""The paper's numbers that the evaluation is compared with (shared/paper/desectbot-paper.tex).

Task A: Table V, "Data analysis of task A" (\\label{tab:data-analysis-task-a-vertical}), the
Nested Rectangle and Lissajous blocks. Task B: Table VI, "Data analysis of task B"
(\\label{tab:data-analysis-task-b}), rows P1-P4. (Numbered in the order of their captions in
the source: I hysteresis, II method comparison, III hyperparameter tuning, IV GRU & LSTM
hyperparameters, V task A, VI task B, VII peg transfer.) Each cell is "MAE | STD" per axis,
position mm and orientation degrees, then RMSE position mm and orientation degrees. Where a
cell carries extra digits in parentheses (MPC's "4.98(98)", LSTM's "4.98(76)", "2.51(03)",
GRU's "2.50(61)"), the value here is the full number the text gives (4.9898, 4.9876, ...).
The rows are keyed by controller kind (controller.list ``kind``); kinds without a row
(jacobian_cl, hybrid) are evaluated but have nothing to compare with.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

SOURCE = "shared/paper/desectbot-paper.tex"
MEASURED = ("Tables V (task A) and VI (task B): the real robot, tip pose from the NDI Aurora "
            "at 5 Hz, five runs per controller and task")
RUNS = 5
TABLES = {"rectangle": "Table V (task A), Nested Rectangle",
          "lissajous": "Table V (task A), Lissajous",
          "orientation": "Table VI (task B)"}
KIND_NAMES = {"jacobian": "Jacobian", "mpc": "MPC", "fnn": "FNN", "lstm": "LSTM", "gru": "GRU"}


@dataclass(frozen=True)
class Row:
    mae_pos_mm: tuple[float, float, float]
    std_pos_mm: tuple[float, float, float]
    mae_ori_deg: tuple[float, float, float]
    std_ori_deg: tuple[float, float, float]
    rmse_pos_mm: float
    rmse_ori_deg: float


def _row(cells: str, rmse_pos: float, rmse_ori: float) -> Row:
    """From the table's six "MAE | STD" cells, as printed, X Y Z position then orientation."""
    pairs = [tuple(float(v) for v in c.split("|")) for c in cells.split(";")]
    mae = [p[0] for p in pairs]
    std = [p[1] for p in pairs]
    return Row((mae[0], mae[1], mae[2]), (std[0], std[1], std[2]),
               (mae[3], mae[4], mae[5]), (std[3], std[4], std[5]), rmse_pos, rmse_ori)


#: (task, point label or "") -> kind -> Row
ROWS: dict[tuple[str, str], dict[str, Row]] = {
    ("rectangle", ""): {
        "jacobian": _row("0.93|0.73; 1.47|0.62; 1.23|0.43; 3.14|1.59; 5.87|1.68; 4.34|2.19", 2.38, 9.70),
        "mpc": _row("0.68|0.14; 0.60|0.17; 1.31|0.26; 1.43|1.18; 3.12|0.82; 2.50|1.96", 1.89, 4.9898),
        "fnn": _row("0.76|0.69; 0.60|0.63; 0.73|0.64; 2.85|2.05; 4.42|1.94; 2.77|2.97", 1.50, 6.80),
        "lstm": _row("0.60|0.34; 0.47|0.27; 0.61|0.33; 1.80|1.26; 3.25|1.36; 2.28|1.98", 1.13, 4.9876),
        "gru": _row("0.57|0.10; 0.45|0.11; 0.62|0.15; 1.59|1.15; 2.99|1.05; 2.12|1.17", 1.11, 4.62)},
    ("lissajous", ""): {
        "jacobian": _row("1.00|0.91; 1.22|0.53; 0.96|0.25; 4.74|1.94; 6.34|1.50; 3.81|2.02", 1.61, 6.86),
        "mpc": _row("0.87|0.53; 0.64|0.63; 0.84|0.47; 0.52|0.43; 3.21|0.96; 3.11|1.65", 1.19, 3.80),
        "fnn": _row("1.02|1.09; 0.78|0.83; 1.05|1.11; 2.39|2.15; 4.00|1.74; 2.68|2.21", 1.58, 4.52),
        "lstm": _row("0.60|0.20; 0.49|0.38; 1.00|0.55; 0.49|0.36; 2.58|0.38; 2.5103|0.48", 1.07, 2.65),
        "gru": _row("0.58|0.34; 0.38|0.07; 0.62|0.19; 0.42|0.17; 2.56|0.28; 2.5061|0.24", 0.81, 2.59)},
    ("orientation", "P1"): {
        "jacobian": _row("0.79|0.16; 0.68|0.35; 1.40|0.29; 5.98|1.52; 5.59|1.43; 6.57|1.49", 0.54, 3.12),
        "mpc": _row("0.45|0.08; 0.41|0.15; 0.55|0.13; 2.80|0.53; 3.05|0.69; 3.49|0.75", 0.28, 1.64),
        "fnn": _row("0.46|0.12; 0.58|0.17; 0.39|0.15; 3.35|1.03; 2.80|1.27; 3.52|1.18", 0.28, 1.86),
        "lstm": _row("0.24|0.06; 0.33|0.08; 0.21|0.06; 1.83|0.46; 1.40|0.39; 1.95|0.48", 0.15, 1.01),
        "gru": _row("0.23|0.04; 0.32|0.07; 0.18|0.08; 1.66|0.34; 1.26|0.30; 1.78|0.37", 0.14, 0.92)},
    ("orientation", "P2"): {
        "jacobian": _row("1.20|0.28; 0.82|0.34; 1.24|0.40; 6.31|1.61; 6.53|1.20; 6.75|1.65", 0.65, 3.32),
        "mpc": _row("0.41|0.09; 0.30|0.05; 0.46|0.09; 2.16|0.45; 2.12|0.63; 2.70|0.55", 0.17, 1.20),
        "fnn": _row("0.65|0.39; 0.60|0.45; 0.63|0.47; 2.06|0.69; 3.26|0.75; 2.08|0.71", 0.73, 1.21),
        "lstm": _row("0.31|0.05; 0.21|0.09; 0.25|0.20; 1.16|0.31; 1.24|0.52; 1.60|0.30", 0.15, 0.83),
        "gru": _row("0.27|0.03; 0.18|0.08; 0.22|0.02; 0.99|0.28; 1.07|0.30; 1.38|0.23", 0.13, 0.71)},
    ("orientation", "P3"): {
        "jacobian": _row("0.95|0.23; 0.85|0.28; 0.65|0.33; 6.64|1.29; 6.12|1.47; 6.79|1.36", 0.44, 3.43),
        "mpc": _row("0.52|0.17; 0.30|0.22; 0.51|0.25; 2.43|0.61; 2.77|0.68; 4.30|0.74", 0.26, 1.77),
        "fnn": _row("0.23|0.33; 1.04|0.25; 1.43|0.29; 1.80|0.79; 3.37|1.02; 5.24|1.03", 0.52, 2.12),
        "lstm": _row("0.20|0.11; 0.38|0.10; 0.45|0.07; 0.96|0.40; 1.75|0.65; 1.95|0.52", 0.18, 1.17),
        "gru": _row("0.17|0.07; 0.26|0.06; 0.26|0.02; 0.70|0.13; 0.78|0.32; 1.20|0.29", 0.12, 0.48)},
    ("orientation", "P4"): {
        "jacobian": _row("0.75|0.19; 0.39|0.23; 0.22|0.25; 5.15|1.08; 4.70|1.15; 5.01|1.19", 0.33, 2.68),
        "mpc": _row("0.50|0.28; 0.35|0.11; 0.47|0.12; 2.26|0.37; 2.25|0.53; 2.50|0.49", 0.25, 1.27),
        "fnn": _row("0.54|0.15; 0.28|0.12; 0.28|0.15; 1.42|0.49; 1.69|0.69; 2.01|0.65", 0.21, 1.01),
        "lstm": _row("0.49|0.07; 0.18|0.10; 0.25|0.05; 1.17|0.38; 1.39|0.57; 1.66|0.28", 0.18, 0.83),
        "gru": _row("0.45|0.09; 0.17|0.07; 0.23|0.06; 1.10|0.26; 1.29|0.44; 1.54|0.35", 0.17, 0.77)},
}


def row(task: str, kind: str, point: str = "") -> Row | None:
    """The paper's row for a controller kind on a task (task B: per point), if it has one."""
    return ROWS.get((task, point), {}).get(kind)


def rmse(task: str, kind: str, points: Sequence[str] = ("",)) -> tuple[float, float] | None:
    """The paper's RMSE (position mm, orientation °) of a kind: on task A its row; on task B
    averaged over ``points``, as its text summarises (GRU 0.14 mm / 0.72°, ..., Jacobian
    0.49 mm / 3.14°)."""
    rows = [row(task, kind, p) for p in points]
    found = [r for r in rows if r is not None]
    if not rows or len(found) < len(rows):
        return None
    return (sum(r.rmse_pos_mm for r in found) / len(found),
            sum(r.rmse_ori_deg for r in found) / len(found))


def implied_rmse(task: str, kind: str, points: Sequence[str] = ("",)
                 ) -> tuple[float, float] | None:
    """The RMSE (position mm, orientation °) the row's own "MAE | STD" cells imply,
    sqrt(Σ_axes MAE² + STD²) (the RMS of each axis's error is at least its MAE), averaged over
    ``points`` like :func:`rmse`. Task B's printed RMSEs are about a third of this (P1
    Jacobian: 0.54 mm printed, per-axis MAE 0.79/0.68/1.40 mm), so they cannot be RMSEs of
    the errors in its MAE columns; this is what our RMSEs are comparable with."""
    found = [r for r in (row(task, kind, p) for p in points) if r is not None]
    if not points or len(found) < len(points):
        return None

    def norm(mae: tuple[float, ...], std: tuple[float, ...]) -> float:
        return math.sqrt(sum(m * m + s * s for m, s in zip(mae, std)))
    return (sum(norm(r.mae_pos_mm, r.std_pos_mm) for r in found) / len(found),
            sum(norm(r.mae_ori_deg, r.std_ori_deg) for r in found) / len(found))
