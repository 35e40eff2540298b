"""tools/evaluate's parts without a daemon: the task geometry (paper section IV), that the
daemon would accept every task at the default speed, the reference as the daemon builds it,
and the metrics on synthetic samples with known errors."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from controllers.base import ControlContext
from controllers.kinematics import counts_to_joints, ik, joints_to_counts, so3_exp, so3_log
from controllers.preflight import check_reference
from controllers.trajectory import Waypoints
from daemon.config import load_config
from safety.workspace import Dome
from tools.lib.evaluation import paper, report, tasks
from tools.lib.evaluation.metrics import result_entry, summarize, leg_errors
from tools.lib.evaluation.runner import LegRecord, RunRecord

SPEED = tasks.DEFAULT_SPEED_MM_S
CONTRACT = {"controller": str, "task": str, "runs": int, "rmse_pos_mm": float,
            "rmse_ori_deg": float, "mae_pos_mm": list, "std_pos_mm": list,
            "mae_ori_deg": list, "std_ori_deg": list}


# ------------------------------------------------------------------------------ task A

def test_the_rectangle_task_rises_15_mm_then_laps_rectangles_up_to_40_by_30() -> None:
    leg, = tasks.build("rectangle", SPEED).legs
    pts = leg.positions
    assert np.allclose(pts[0], 0) and np.allclose(pts[-1], [20, 15, 0])
    rising = pts[:, 1] < 15.0 - 1e-9
    assert np.allclose(pts[rising][:, [0, 2]], 0)               # straight up along +Y first
    assert np.all(np.flatnonzero(rising) < np.flatnonzero(~rising)[0])
    assert np.allclose(pts[~rising][:, 1], 15.0)                 # then in the plane y = 15
    for a, b in [(10, 5), (15, 10), (20, 15)]:                   # 20x10, 30x20, 40x30: each
        for corner in ([a, 15, b], [-a, 15, b], [-a, 15, -b], [a, 15, -b]):   # corner passed
            assert np.min(np.linalg.norm(pts - corner, axis=1)) < SPEED * tasks.POINT_DT_S / 2
    assert np.max(np.abs(pts[:, 0])) <= 20 + 1e-9 and np.max(np.abs(pts[:, 2])) <= 15 + 1e-9
    assert np.allclose(leg.rotations, np.eye(3))                 # orientation held along +Y
    step = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    assert np.median(step) == pytest.approx(SPEED * tasks.POINT_DT_S, rel=0.01)  # evenly spaced
    assert leg.times[0] == tasks.HOLD_S
    assert np.allclose(np.diff(leg.times), tasks.POINT_DT_S, rtol=0.01)


def test_quick_rectangle_is_the_first_lap_only() -> None:
    pts = tasks.build("rectangle", SPEED, quick=True).legs[0].positions
    assert np.max(np.abs(pts[:, 0])) == pytest.approx(10) and np.max(np.abs(pts[:, 2])) == 5.0


def test_lissajous_starts_6_mm_up_and_draws_a_vertical_then_a_horizontal_loop() -> None:
    leg, = tasks.build("lissajous", SPEED).legs
    pts, centre = leg.positions, np.array(tasks.LISSAJOUS_CENTER)
    assert np.allclose(pts[0], [0, 6, 0]) and np.allclose(pts[-1], [0, 6, 0])
    assert np.allclose(pts[:, 1], 6.0)
    through_centre = np.flatnonzero(np.linalg.norm(pts - centre, axis=1) < 1e-6)
    half = len(pts) // 2
    first, second = pts[:half] - centre, pts[half:] - centre
    assert np.max(np.abs(first[:, 2])) == pytest.approx(15, abs=0.05)       # vertical: along Z
    assert np.max(np.abs(first[:, 0])) == pytest.approx(7.5, abs=0.05)
    assert np.max(np.abs(second[:, 0])) == pytest.approx(15, abs=0.05)      # then along X
    assert np.max(np.abs(second[:, 2])) == pytest.approx(7.5, abs=0.05)
    assert len(through_centre) >= 2
    step = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    assert step[len(step) // 4] == pytest.approx(SPEED * tasks.POINT_DT_S, rel=0.01)  # chord
    assert step[0] < 0.01 and step[-1] < 0.01                                      # at rest


def test_the_two_loops_meet_with_the_same_tangent() -> None:
    curve = tasks.lissajous_polyline()
    n = len(curve) // 2
    before, after = curve[n] - curve[n - 1], curve[n + 1] - curve[n]
    assert np.allclose(curve[n], tasks.LISSAJOUS_CENTER)
    assert np.allclose(before / np.linalg.norm(before), after / np.linalg.norm(after), atol=1e-3)


def test_quick_lissajous_is_the_vertical_loop_only() -> None:
    pts = tasks.build("lissajous", SPEED, quick=True).legs[0].positions
    assert np.max(np.abs(pts[:, 0])) < 7.6 and np.max(np.abs(pts[:, 2])) > 14.9


# ------------------------------------------------------------------------------ task B

def test_task_b_holds_each_point_while_the_tool_axis_sweeps_a_30_degree_cone() -> None:
    legs = tasks.build("orientation", SPEED).legs
    assert [leg.label for leg in legs] == ["P1", "P2", "P3", "P4"]
    for leg, point in zip(legs, [(-6, 8, 0), (0, 8, -6), (6, 8, 0), (0, 8, 6)]):
        assert np.allclose(leg.positions, point)
    distinct = tasks.cone_rotations()
    assert len(distinct) == 12
    axes = tasks.tool_axis(distinct)
    assert np.allclose(np.degrees(np.arccos(axes[:, 1])), 30.0)          # 30° from +Y, each
    azimuth = np.degrees(np.arctan2(axes[:, 0], axes[:, 2]))
    assert np.allclose(np.diff(np.unwrap(np.radians(azimuth))), math.radians(30))
    for R in distinct:                                                   # no roll: a swing
        assert abs(so3_log(R)[1]) < 1e-12 and np.allclose(R.T @ R, np.eye(3))
    kept = legs[0].rotations                         # each orientation reached, then held
    assert np.allclose(kept[0], distinct[0])
    assert np.allclose(kept[1::2], distinct[1:]) and np.allclose(kept[2::2], distinct[1:])


def test_quick_task_b_is_p1_with_4_orientations() -> None:
    legs = tasks.build("orientation", SPEED, quick=True).legs
    assert [leg.label for leg in legs] == ["P1"] and len(legs[0].times) == 1 + 2 * 3


def test_peg_transfer_is_not_a_path_task_and_unknown_tasks_are_named() -> None:
    with pytest.raises(ValueError, match="teleoperated, not a path"):
        tasks.build("peg_transfer")
    with pytest.raises(ValueError, match="unknown task"):
        tasks.build("circle")


@pytest.mark.parametrize("name", list(tasks.BUILDERS))
def test_the_daemon_accepts_every_task_at_the_default_speed(name: str) -> None:
    """Its preflight (dome, reach, velocity) from the leg's start, where move_to puts it."""
    ctx = ControlContext.from_config(load_config("config/sim.toml"))
    for leg in tasks.build(name, SPEED).legs:
        q0 = counts_to_joints(np.zeros(6), ctx.geometry, ctx.counts_per_unit)
        q, _ = ik(leg.positions[0], leg.rotations[0], q0, ctx.geometry, limits=ctx.joint_limits,
                  rot_scale_mm=ctx.rot_scale_mm, max_iter=200)
        start = joints_to_counts(q, ctx.geometry, ctx.counts_per_unit)
        pre = check_reference(leg.reference(0.0), 0.0, start, ctx, Dome())
        assert pre.peak_speed_fraction < 0.85, (leg.label, pre.peak_speed_fraction)


def test_the_reference_is_the_daemons_from_the_first_sent_point_on() -> None:
    """The daemon prepends the present tip at time 0 (daemon/motion_api.py track); from
    times[0] on that pose no longer matters."""
    leg = tasks.build("orientation", SPEED, quick=True).legs[0]
    params = leg.track_params()
    sent_R = [so3_exp(so3_log(R)) for R in leg.rotations]
    daemon = Waypoints(100.0, [0.0, *params["times"]], [[1.0, 9.0, -1.0], *params["points"]],
                       [so3_exp([0.1, 0.0, 0.0]), *sent_R])
    ours = leg.reference(100.0)
    for t in np.linspace(100.0 + leg.times[0], 100.0 + leg.times[-1], 57):
        (p1, R1), (p2, R2) = daemon.pose(t), ours.pose(t)
        assert np.allclose(p1, p2) and np.allclose(R1, R2, atol=1e-9)
    assert np.allclose(np.linalg.norm(params["quaternions"], axis=1), 1.0)


# ------------------------------------------------------------------------------ metrics

def _record(leg: tasks.Leg, offset_mm, rot_deg, t0: float = 50.0, n: int = 200,
            controller: str = "jacobian") -> LegRecord:
    """Samples before, during and after the leg's window, measured = reference with a known
    error: position p_ref - offset, orientation exp(-w) R_ref (so log(R_ref R^T) = w)."""
    t = t0 + np.linspace(0.0, leg.times[-1] + 1.0, n)
    ref = leg.reference(t0)
    offsets = np.broadcast_to(np.asarray(offset_mm, dtype=float), (n, 3))
    ws = np.radians(np.broadcast_to(np.asarray(rot_deg, dtype=float), (n, 3)))
    p = np.array([ref.pose(x)[0] - o for x, o in zip(t, offsets)])
    R = np.array([so3_exp(-w) @ ref.pose(x)[1] for x, w in zip(t, ws)])
    return LegRecord(leg, t0, t, p, R, p.copy(), R.copy(), controller)


def _window(rec: LegRecord) -> np.ndarray:
    tau = rec.t - rec.reference_t0
    return (tau >= rec.leg.times[0]) & (tau <= rec.leg.times[-1])


def test_a_constant_error_gives_its_mae_no_spread_and_its_norm_as_rmse() -> None:
    leg = tasks.build("rectangle", SPEED, quick=True).legs[0]
    m = summarize(leg_errors(_record(leg, [0.3, -0.4, 1.2], [1.0, -2.0, 2.0]), "tracker"))
    assert m["mae_pos_mm"] == pytest.approx([0.3, 0.4, 1.2]) and m["std_pos_mm"] == [0, 0, 0]
    assert m["rmse_pos_mm"] == pytest.approx(1.3)
    assert m["mae_ori_deg"] == pytest.approx([1.0, 2.0, 2.0], abs=1e-4)
    assert m["std_ori_deg"] == pytest.approx([0, 0, 0], abs=1e-4)
    assert m["rmse_ori_deg"] == pytest.approx(3.0, abs=1e-4)


def test_std_is_the_spread_of_the_absolute_error_and_only_the_window_counts() -> None:
    leg = tasks.build("rectangle", SPEED, quick=True).legs[0]
    rec = _record(leg, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
    inside = np.flatnonzero(_window(rec))
    rec.tracker_p[~_window(rec)] += 100.0                  # outside the window: ignored
    rec.tracker_p[inside[::2], 0] -= 2.0                   # half the samples 2 mm off in X
    rec.tracker_p[inside[:6], :] = np.nan                  # tracker invalid: skipped
    m = summarize(leg_errors(rec, "tracker"))
    k = len(inside[6:])
    off = int(np.count_nonzero(inside[6:] % 2 == inside[0] % 2))
    assert m["samples"] == k
    assert m["mae_pos_mm"][0] == pytest.approx(2.0 * off / k, abs=1e-4)       # rounded
    assert m["std_pos_mm"][0] == pytest.approx(2.0 * math.sqrt(off / k * (1 - off / k)), abs=1e-4)
    assert m["mae_pos_mm"][1:] == [0, 0]


def test_the_result_entry_has_the_contract_keys_and_leaves_out_failed_runs() -> None:
    task = tasks.build("orientation", SPEED, quick=True)
    leg = task.legs[0]
    good = RunRecord("mpc", task, 0, [_record(leg, [0.1, 0, 0], [0, 0, 0.5], controller="mpc")])
    broken = RunRecord("mpc", task, 1, [_record(leg, [9.0, 0, 0], [0, 0, 0], controller="mpc")],
                       failure="track ended: a stop")
    fell_back = RunRecord("mpc", task, 2, [_record(leg, [9.0, 0, 0], [0, 0, 0])])   # jacobian
    fell_back.fallbacks.append("mpc → jacobian: QP infeasible")
    entry = result_entry("mpc", "mpc", [good, broken, fell_back])
    for key, kind in CONTRACT.items():
        assert isinstance(entry[key], kind), key
    for key in ("mae_pos_mm", "std_pos_mm", "mae_ori_deg", "std_ori_deg"):
        assert len(entry[key]) == 3 and all(isinstance(v, float) for v in entry[key])
    assert entry["runs"] == 1 and entry["attempts"] == 3
    assert entry["rmse_pos_mm"] == pytest.approx(0.1)
    assert entry["truth"]["rmse_ori_deg"] == pytest.approx(0.5)
    assert entry["points"]["P1"]["rmse_pos_mm"] == pytest.approx(0.1)
    assert len(entry["failures"]) == 2 and entry["failures"][0].startswith("run 2: track ended")
    assert "fell back to jacobian (mpc → jacobian: QP infeasible)" in entry["failures"][1]


def test_the_report_puts_the_papers_row_beside_ours() -> None:
    task = tasks.build("rectangle", SPEED, quick=True)
    run = RunRecord("jacobian", task, 0, [_record(task.legs[0], [0.1, 0.2, 0.2], [0, 0, 1])])
    doc = {"results": [result_entry("jacobian", "jacobian", [run])], "machine": "m",
           "commit": "abc", "command": "tools/evaluate --quick", "created": "now",
           "source": "sim", "speed_mm_s": SPEED, "quick": True, "sample_hz": 20.0}
    text = report.render(doc, [task], {}, Path("."))
    ref = paper.row("rectangle", "jacobian")
    assert ref is not None and f"{ref.rmse_pos_mm:.2f}" in text and "0.93 \\| 0.73" in text
    assert "| jacobian | tracker |" in text and "0.30" in text and "`abc`" in text


def test_the_papers_rmse_as_its_mae_and_std_cells_imply() -> None:
    # P1 Jacobian: MAE | STD 0.79|0.16, 0.68|0.35, 1.40|0.29 mm; printed RMSE 0.54 mm.
    p1 = paper.implied_rmse("orientation", "jacobian", ["P1"])
    assert p1 is not None
    assert p1[0] == pytest.approx(math.sqrt(0.79**2 + 0.16**2 + 0.68**2 + 0.35**2
                                            + 1.40**2 + 0.29**2))
    mean = paper.implied_rmse("orientation", "gru", ["P1", "P2", "P3", "P4"])
    printed = paper.rmse("orientation", "gru", ["P1", "P2", "P3", "P4"])
    assert mean is not None and printed is not None
    assert mean[0] > 3 * printed[0] and mean[1] > 3 * printed[1]     # 0.45 vs 0.14 mm
    assert paper.implied_rmse("orientation", "gru_hybrid", ["P1"]) is None
    assert paper.implied_rmse("rectangle", "jacobian")[0] == pytest.approx(2.38, abs=0.01)
    task = tasks.build("orientation", SPEED, quick=True)
    run = RunRecord("gru", task, 0, [_record(task.legs[0], [0.1, 0, 0], [0, 0, 0.5])])
    doc = {"results": [result_entry("gru", "gru", [run])], "machine": "m", "commit": "abc",
           "command": "tools/evaluate --quick", "created": "now", "source": "sim",
           "speed_mm_s": SPEED, "quick": True, "sample_hz": 20.0}
    text = report.render(doc, [task], {}, Path("."))
    p1 = paper.implied_rmse("orientation", "gru", ["P1"])
    assert "from its MAE" in text and f"| 0.14 / 0.92 | {p1[0]:.2f} / {p1[1]:.2f} |" in text


def test_the_other_tables_table_i_run_now_and_table_iii_read(tmp_path) -> None:
    from tools.lib.evaluation import tables
    res = tables.hysteresis()                                  # the real cyclic test, ~3 s
    for m in (0, 50, 100):                                     # docs/twin.md: within ±15 %
        for metric in ("drift_mm", "hn", "stroke_mm"):
            assert abs(res[f"table1_load{m}_{metric}_rel_dev"]) < 0.15
    text = "\n".join(tables.report_lines({"hysteresis": res}))
    assert "| 50 g |" in text and "0.0134" in text
    path = tmp_path / "ablation.json"
    path.write_text('{"settings": {"epochs": 8}, "configs": [{"kind": "gru", "hidden": 64, '
                    '"layers": 3, "best_val_loss": 0.01, "val_mae": 0.05, '
                    '"seconds_per_epoch": 1.5, "epochs": 8, "best_epoch": 7}]}')
    lines = "\n".join(tables.report_lines({"ablation": tables.ablation(path)}))
    assert "Table III" in lines and "| 3 / GRU | 64 |" in lines and "epochs 8" in lines
    (tmp_path / "bad.json").write_text('{"rows": []}')
    with pytest.raises(ValueError, match="not an ablation file"):
        tables.ablation(tmp_path / "bad.json")


def _doc(entries: list, commit: str, **protocol) -> dict:
    return {"results": entries, "machine": "m", "commit": commit, "created": f"at {commit}",
            "command": f"tools/evaluate ({commit})", "source": "sim", "speed_mm_s": SPEED,
            "quick": True, "sample_hz": 20.0, **protocol}


def test_merge_carries_only_the_missing_pairs_marked_and_refuses_another_protocol(tmp_path) -> None:
    from tools.lib.evaluation import merging, tables
    task = tasks.build("rectangle", SPEED, quick=True)
    runs = {name: RunRecord(name, task, 0, [_record(task.legs[0], [off, 0, 0], [0, 0, 0],
                                                    controller=name)])
            for name, off in (("jacobian", 0.5), ("gru", 0.2))}
    old_gru = dict(result_entry("gru", "gru", [runs["jacobian"]]))       # superseded below
    earlier = _doc([result_entry("jacobian", "jacobian", [runs["jacobian"]]), old_gru], "old",
                   tables={"ablation": {"path": "a.json", "settings": {"epochs": 8},
                                        "configs": []}})
    path = tmp_path / "earlier.json"
    path.write_text(__import__("json").dumps(earlier))
    now = _doc([result_entry("gru", "gru", [runs["gru"]])], "new")
    merged = merging.merge(now, merging.load(path), path)
    assert [(e["controller"], e.get("carried_from", {}).get("commit")) for e in merged["results"]] \
        == [("jacobian", "old"), ("gru", None)]
    assert merged["tables"]["ablation"]["carried_from"]["commit"] == "old"
    mine = {"path": "b.json", "settings": {}, "configs": []}             # made now: not carried
    assert merging.merge(_doc([], "x", tables={"ablation": mine}), earlier, path)["tables"] \
        == {"ablation": mine}
    assert merged["results"][1]["rmse_pos_mm"] == pytest.approx(0.2)     # this run's gru
    again = merging.merge(_doc([], "newer"), merged, "merged.json")      # provenance kept
    assert again["results"][0]["carried_from"]["commit"] == "old"
    assert again["tables"]["ablation"]["carried_from"]["commit"] == "old"
    ablation = "\n".join(tables.report_lines({"ablation": merged["tables"]["ablation"]}))
    assert ablation.startswith("## Table III") and \
        "† carried (`--merge`) from `tools/evaluate (old)` on at old, commit `old`." in ablation
    text = report.render(merged, [task], {}, Path("."))
    assert "| 1/1 † |" in text and "† jacobian: carried (`--merge`) from `tools/evaluate (old)`" in text
    with pytest.raises(merging.MergeError, match="speed_mm_s"):
        merging.merge(_doc([], "fast", speed_mm_s=8.0), earlier, path)
    (tmp_path / "bad.json").write_text('{"results": 3}')
    with pytest.raises(merging.MergeError, match="not the JSON of tools/evaluate"):
        merging.load(tmp_path / "bad.json")


def test_the_report_says_the_run_in_and_which_carried_rows_lacked_it() -> None:
    task = tasks.build("rectangle", SPEED, quick=True)
    run = RunRecord("gru", task, 0, [_record(task.legs[0], [0.2, 0, 0], [0, 0, 0])])
    ran_in = {"seconds": 121.0, "slider_travel_mm": 140.0}
    now = _doc([dict(result_entry("gru", "gru", [run]), run_in=ran_in)], "new", run_in_s=120.0)
    old = dict(result_entry("mpc", "mpc", [run]), run_in=None,
               carried_from={"command": "tools/evaluate (old)", "created": "then",
                             "commit": "old"})
    text = report.render(dict(now, results=[old, *now["results"]]), [task], {}, Path("."))
    assert "each controller had a 120 s tendon run-in" in text
    assert "† mpc: carried (`--merge`) from `tools/evaluate (old)` on then, commit `old`, " \
        "same protocol but without the tendon run-in" in text
    text = report.render(_doc(now["results"], "new", run_in_s=0.0), [task], {}, Path("."))
    assert "No tendon run-in" in text


def test_figures_outside_the_reports_folder_are_told_apart(tmp_path: Path) -> None:
    report_file = tmp_path / "docs" / "results.md"
    assert not report.figures_outside(report_file, tmp_path / "docs" / "results" / "gru")
    assert not report.figures_outside(report_file, tmp_path / "docs")
    assert report.figures_outside(report_file, tmp_path / "exp" / "fig")
    assert report.figures_outside(report_file, tmp_path)
    assert not report.figures_outside(report_file, tmp_path / "docs" / "..results")
