"""The report's figures, like the paper's (headless: Agg backend): task A, the measured 3D
trajectories of every run per controller over the reference and the training dome (its
Fig. "Trajectory experiment"); task B, the tool-axis cones per point, reference and measured
(its Fig. "Reconstruction of orientation control"). Axes drawn with the instrument axis +Y up."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from safety.workspace import Dome  # noqa: E402
from tools.lib.evaluation.metrics import counted, in_window  # noqa: E402
from tools.lib.evaluation.runner import RunRecord  # noqa: E402
from tools.lib.evaluation.tasks import Task, tool_axis  # noqa: E402

AXIS_MM = 10.0                 # length of the drawn tool axes (task B)
REFERENCE = dict(color="red", linewidth=1.6, label="reference")


def _xzy(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Plot order (X, Z, Y): the instrument axis vertical, as in the paper's figures."""
    return points[:, 0], points[:, 2], points[:, 1]


def _reference(task: Task, per_point: int = 20) -> list[tuple[np.ndarray, np.ndarray]]:
    """Each leg's reference densely sampled: (positions (n, 3), rotations (n, 3, 3))."""
    out = []
    for leg in task.legs:
        ref = leg.reference(0.0)
        poses = [ref.pose(float(t))
                 for t in np.linspace(leg.times[0], leg.times[-1], per_point * len(leg.times))]
        out.append((np.array([p for p, _ in poses]), np.array([R for _, R in poses])))
    return out


def _dome(ax: plt.Axes, dome: Dome) -> None:
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, 25), np.linspace(0, np.pi / 2, 8))
    x = dome.radius_mm * np.cos(u) * np.cos(v)
    z = dome.radius_mm * np.sin(u) * np.cos(v)
    y = dome.base_y_mm + dome.height_mm * np.sin(v)
    ax.plot_wireframe(x, z, y, color="gold", alpha=0.25, linewidth=0.5)


def _label(ax: plt.Axes, title: str) -> None:
    ax.set_title(title, fontsize=9)
    ax.set_xlabel("X (mm)", fontsize=7)
    ax.set_ylabel("Z (mm)", fontsize=7)
    ax.set_zlabel("Y (mm)", fontsize=7)
    ax.tick_params(labelsize=6)
    ax.set_box_aspect(None, zoom=0.85)          # room for the vertical axis's label


def _save(fig: Any, path: Path) -> Path:
    """Legends on every panel, then the file."""
    for ax in fig.axes:
        ax.legend(fontsize=6, loc="upper left")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def trajectories(path: Path, task: Task, by_controller: dict[str, list[RunRecord]],
                 dome: Dome = Dome()) -> Path:
    """One 3D panel per controller: the tracked tip of each counted run over the reference."""
    names = list(by_controller)
    fig = plt.figure(figsize=(4.2 * len(names), 4.4), dpi=110)
    for i, name in enumerate(names):
        ax = fig.add_subplot(1, len(names), i + 1, projection="3d")
        _dome(ax, dome)
        for k, (positions, _) in enumerate(_reference(task)):
            ax.plot(*_xzy(positions), **{**REFERENCE, "label": "reference" if k == 0 else None})
        for run in counted(by_controller[name]):
            for rec in run.legs:
                ax.plot(*_xzy(rec.tracker_p[in_window(rec)]), linewidth=0.7,
                        label=f"run {run.index + 1}" if rec is run.legs[0] else None)
        _label(ax, f"{task.title}: {name}")
    return _save(fig, path)


def cones(path: Path, task: Task, by_controller: dict[str, list[RunRecord]]) -> Path:
    """One 3D panel per point: the reference tool axes (the cone) and the tracked tool axis of
    every counted run, drawn from the point (the position error is in the tables), a colour
    per controller."""
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    fig = plt.figure(figsize=(4.2 * min(2, len(task.legs)), 4.2 * ((len(task.legs) + 1) // 2)),
                     dpi=110)
    for i, (leg, (positions, rotations)) in enumerate(zip(task.legs, _reference(task))):
        ax = fig.add_subplot((len(task.legs) + 1) // 2, min(2, len(task.legs)), i + 1,
                             projection="3d")
        p = leg.positions[0]
        for tip in p + AXIS_MM * tool_axis(leg.rotations):
            ax.plot(*_xzy(np.array([p, tip])), color="pink", linewidth=0.8)
        ax.plot(*_xzy(positions + AXIS_MM * tool_axis(rotations)), **REFERENCE)
        for c, (name, runs) in enumerate(by_controller.items()):
            first = True
            for run in counted(runs):
                for rec in (r for r in run.legs if r.leg.label == leg.label):
                    keep = in_window(rec) & np.all(np.isfinite(rec.tracker_p), axis=1)
                    seen = p + AXIS_MM * tool_axis(rec.tracker_R[keep])   # orientation only
                    ax.plot(*_xzy(seen), color=colours[c % len(colours)], linewidth=0.7,
                            label=name if first else None)
                    first = False
        _label(ax, f"{leg.label} ({p[0]:g}, {p[1]:g}, {p[2]:g}) mm: tool axis")
    return _save(fig, path)


def write_all(folder: str | Path, runs: dict[tuple[str, str], list[RunRecord]]
              ) -> dict[str, Path]:
    """A figure per task into ``folder``; task name -> file."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    by_task: dict[str, dict[str, list[RunRecord]]] = {}
    for (controller, task_name), records in runs.items():
        by_task.setdefault(task_name, {})[controller] = records
    out = {}
    for task_name, by_controller in by_task.items():
        task = next(iter(by_controller.values()))[0].task
        draw = cones if task.name == "orientation" else trajectories
        out[task_name] = draw(folder / f"{task_name}.png", task, by_controller)
    return out
