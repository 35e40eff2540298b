"""hal.sim.twin: determinism, home pose, history dependence, the parameter file, and the
calibration as behaviour (Table I within 15 %, open-loop rectangle and task B's orientation
within 25 % of the paper)."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from controllers.kinematics import (
    RobotGeometry,
    counts_to_joints,
    fk,
    joints_to_counts,
    quaternion_to_matrix,
    so3_log,
)
from hal.sim.twin import DEFAULT_PARAMS_PATH, Twin, TwinParams
from tools.lib.hysteresisbench import (
    PAPER_RECT_JACOBIAN,
    PAPER_TABLE1,
    nested_rectangle_waypoints,
    open_loop_orientation,
    open_loop_rectangle,
    table1,
)

ROOT = Path(__file__).resolve().parents[2]
PARAMS = TwinParams.from_toml()
CPU = PARAMS.axes.counts_per_unit


def random_counts(rng: np.random.Generator, n: int) -> np.ndarray:
    """A bounded random walk of the 6 motors (counts), well inside the axis limits."""
    q = np.cumsum(rng.normal(0.0, 1.0, (n, 6)) * [0.04, 0.04, 0.04, 0.04, 0.05, 0.5], axis=0)
    q[:, :4] = np.clip(q[:, :4], -1.0, 1.0)
    return joints_to_counts(q, RobotGeometry(), CPU)


def rotate2(v: list[float], angle: float) -> list[float]:
    c, s = math.cos(angle), math.sin(angle)
    return [c * v[0] - s * v[1], s * v[0] + c * v[1]]


def run(twin: Twin, counts: np.ndarray, load_g: float = 0.0) -> np.ndarray:
    return np.array([np.concatenate(twin.step(c, 0.2, load_g)) for c in counts])


def ideal_params() -> TwinParams:
    """Every mismatch off: the twin must then be the nominal model."""
    return PARAMS.replace(
        tendon={"play_mm": 0.0, "play_mm_per_g": 0.0, "gain": 1.0, "gain_heavy": 1.0,
                "drift_mm": 0.0, "drift_mm_load": 0.0},
        sliders={"zero_sd_mm": 0.0}, rotation={"play_deg": 0.0, "zero_sd_deg": 0.0},
        translation={"play_mm": 0.0, "zero_sd_mm": 0.0},
        geometry={k: 0.0 for k in PARAMS.to_dict()["geometry"]},
        coupling={"distal_from_proximal": 0.0},
        twist={"proximal_rad_per_rad2": 0.0, "distal_rad_per_rad2": 0.0},
        gravity={"proximal_sag_deg": 0.0, "distal_sag_deg": 0.0},
        registration={"rotation_deg": [0, 0, 0], "translation_mm": [0, 0, 0]},
        sensor={"mount_rotation_deg": [0, 0, 0]})


def test_deterministic_for_a_seed() -> None:
    counts = random_counts(np.random.default_rng(3), 150)
    a = run(Twin(PARAMS, seed=7), counts, 20.0)
    b = run(Twin(PARAMS, seed=7), counts, 20.0)
    assert np.array_equal(a, b)
    c = run(Twin(PARAMS, seed=8), counts, 20.0)
    assert not np.allclose(a, c)
    # reset replays the same trajectory on the same object
    twin = Twin(PARAMS, seed=7)
    first = run(twin, counts, 20.0)
    twin.reset()
    assert np.array_equal(run(twin, counts, 20.0), first)


def test_zero_input_after_reset_is_home_within_the_registration_error() -> None:
    reg = PARAMS.registration
    t_max = float(np.linalg.norm(reg.translation_mm))
    r_max = math.radians(float(np.linalg.norm(reg.rotation_deg)))
    for seed in (0, 1, 2):
        twin = Twin(PARAMS, seed)
        run(twin, random_counts(np.random.default_rng(seed), 60))   # some history first
        twin.reset()
        for _ in range(5):
            p, quat = twin.step(np.zeros(6), 0.2)
            assert float(np.linalg.norm(p)) <= t_max + 1e-9
            assert float(np.linalg.norm(so3_log(quaternion_to_matrix(quat)))) <= r_max + 1e-9
    # and the home pose really is the registration transform, nothing else
    np.testing.assert_allclose(p, reg.translation_mm, atol=1e-9)


def test_same_final_counts_from_two_directions_give_different_tips() -> None:
    final = joints_to_counts(np.array([0.3, 0.0, -0.2, 0.1, 0.0, 5.0]), RobotGeometry(), CPU)
    approach = joints_to_counts(np.array([0.15, 0.15, 0.15, 0.15, 0.0, 0.0]), RobotGeometry(),
                                CPU)
    tips = []
    for sign in (+1.0, -1.0):
        twin = Twin(PARAMS, seed=0)
        for f in np.linspace(0.0, 1.0, 20):                  # go past the target ...
            twin.step(final + sign * f * approach, 0.2)
        for f in np.linspace(1.0, 0.0, 20):                  # ... and come back to it
            p, _ = twin.step(final + sign * f * approach, 0.2)
        tips.append(p)
    gap = float(np.linalg.norm(tips[0] - tips[1]))
    assert gap > 0.5, gap                  # backlash of ~2 b per slider, at a ~10x lever


def test_without_mismatch_the_twin_is_the_nominal_model() -> None:
    twin = Twin(ideal_params(), seed=0)
    geom = RobotGeometry()
    for c in random_counts(np.random.default_rng(5), 50):
        p, quat = twin.step(c, 0.2)
        p_n, R_n = fk(counts_to_joints(c, geom, CPU), geom)
        np.testing.assert_allclose(p, p_n, atol=1e-9)
        np.testing.assert_allclose(quaternion_to_matrix(quat), R_n, atol=1e-9)


def test_coupling_reduces_the_tip_tilt_by_c() -> None:
    c = 0.05
    twin = Twin(ideal_params().replace(coupling={"distal_from_proximal": c}), seed=0)
    theta = 0.6
    counts = joints_to_counts(np.array([theta, 0, 0, 0, 0, 0]), RobotGeometry(), CPU)
    _, quat = twin.step(counts, 0.2)
    tilt = float(np.linalg.norm(so3_log(quaternion_to_matrix(quat))))
    assert tilt == pytest.approx(theta * (1.0 - c), rel=1e-9)


def test_the_distal_twist_rolls_the_tool_as_k_theta_a_theta_b_bounded_by_its_maximum() -> None:
    k, bound = 2.0, 10.5
    twin = Twin(ideal_params().replace(twist={"distal_rad_per_rad2": k,
                                              "distal_max_deg": bound}), seed=0)
    geom = RobotGeometry()
    rolls = []
    for bend in np.radians([2.0, 20.0, 45.0, 85.0]):
        a = b = bend / math.sqrt(2.0)                  # along the diagonal of the slot axes
        joints = np.array([0.0, 0.0, *rotate2([a, b], math.radians(45.0)), 0.0, 0.0])
        counts = joints_to_counts(joints, geom, CPU)
        _, quat = twin.step(counts, 0.2)
        _, R_n = fk(counts_to_joints(counts, geom, CPU), geom)
        rolls.append(math.degrees(np.linalg.norm(so3_log(R_n.T @ quaternion_to_matrix(quat)))))
    assert rolls[0] == pytest.approx(math.degrees(k * math.radians(1.0) * math.radians(1.0)
                                                  * 2.0), rel=1e-3)   # small: k θa θb
    assert rolls == sorted(rolls) and rolls[-1] < bound                # grows, never past it
    assert rolls[-1] == pytest.approx(bound, rel=1e-3)                 # and saturates there


def test_params_file_rejects_unknown_and_missing_keys(tmp_path: Path) -> None:
    text = DEFAULT_PARAMS_PATH.read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace("[coupling]\n", "[coupling]\nsurprise = 1.0\n"))
    with pytest.raises(ValueError, match=r"unknown key 'coupling\.surprise'"):
        TwinParams.from_toml(bad)
    bad.write_text(text + "\n[extra]\nx = 1\n")
    with pytest.raises(ValueError, match=r"unknown section '\[extra\]'"):
        TwinParams.from_toml(bad)
    bad.write_text(text.replace("play_deg = ", "# play_deg = "))
    with pytest.raises(ValueError, match=r"missing key 'rotation\.play_deg'"):
        TwinParams.from_toml(bad)
    bad.write_text(text.replace("zero_sd_mm = 0.03", 'zero_sd_mm = "0.03"'))
    with pytest.raises(ValueError, match=r"sliders\.zero_sd_mm"):
        TwinParams.from_toml(bad)
    with pytest.raises(ValueError, match="unknown key 'twist.nope'"):
        PARAMS.replace(twist={"nope": 1.0})


def test_params_roundtrip_and_hash() -> None:
    assert TwinParams.from_dict(PARAMS.to_dict()) == PARAMS
    h = Twin(PARAMS, 0).params_hash()
    assert len(h) == 64 and h == Twin(TwinParams.from_toml(), 0).params_hash()
    assert h != Twin(PARAMS, 1).params_hash()
    assert h != Twin(PARAMS.replace(coupling={"distal_from_proximal": 0.02}), 0).params_hash()
    assert len(PARAMS.sha256()) == 64


def test_axes_match_config_sim_toml() -> None:
    with open(ROOT / "config" / "sim.toml", "rb") as f:
        axes = tomllib.load(f)["axes"]
    names = [a["name"] for a in axes][:6]
    assert names == ["prox_0", "prox_90", "dist_45", "dist_135", "rotation", "translation"]
    assert list(CPU) == [a["counts_per_unit"] for a in axes[:6]]


def test_step_validates_its_input() -> None:
    twin = Twin(PARAMS)
    with pytest.raises(ValueError):
        twin.step(np.zeros(7), 0.2)
    with pytest.raises(ValueError):
        twin.step(np.zeros(6), -1.0)
    with pytest.raises(ValueError):
        twin.step(np.zeros(6), 0.2, load_g=-5.0)


# ------------------------------------------------------------------------------------------
# Calibration as behaviour (docs/twin.md; full runs: tools/hysteresis)
# ------------------------------------------------------------------------------------------

def test_table1_metrics_within_15_percent_of_the_paper() -> None:
    res = table1(PARAMS, seed=0, step_mm=0.2)   # coarser sampling than the tool, same protocol
    for m, ref in PAPER_TABLE1.items():
        for name, r in zip(("drift_mm", "hn", "stroke_mm"), ref):
            got = res[f"table1_load{m}_{name}"]
            assert abs(got - r) <= 0.15 * r, (m, name, got, r)


def test_open_loop_rectangle_within_25_percent_of_the_paper_jacobian() -> None:
    res = open_loop_rectangle(PARAMS, seed=0)
    assert res["rect_ik_not_converged"] == 0
    assert abs(res["rect_pos_rmse_mm"] - PAPER_RECT_JACOBIAN[0]) <= 0.25 * PAPER_RECT_JACOBIAN[0]
    assert abs(res["rect_ori_rmse_deg"] - PAPER_RECT_JACOBIAN[1]) <= 0.25 * PAPER_RECT_JACOBIAN[1]


#: docs/twin.md, experiment 3: the distal twist before its bound was calibrated.
UNBOUNDED_TWIST = {"distal_rad_per_rad2": 0.75, "distal_max_deg": 0.0}


def test_open_loop_task_b_orientation_within_25_percent_of_the_papers_implied_value() -> None:
    res = open_loop_orientation(PARAMS, seed=0)
    assert res["task_b_ik_not_converged"] == 0 and res["task_b_samples"] == 48
    assert abs(res["task_b_ori_rmse_deg_rel_dev"]) <= 0.25
    paper_pos = res["task_b_pos_rmse_mm_paper"]              # position: not calibrated there
    assert paper_pos < res["task_b_pos_rmse_mm"] < 2 * paper_pos
    unbounded = open_loop_orientation(PARAMS.replace(twist=UNBOUNDED_TWIST), seed=0)
    assert unbounded["task_b_ori_rmse_deg"] > 1.5 * res["task_b_ori_rmse_deg"]


def test_rectangle_path_is_the_papers() -> None:
    w = nested_rectangle_waypoints()
    np.testing.assert_allclose(w[1], [0.0, 15.0, 0.0])               # 15 mm along +Y first
    assert np.all(w[1:, 1] == 15.0)                                    # then in one X-Z plane
    assert float(np.ptp(w[:, 0])) == 40.0 and float(np.ptp(w[:, 2])) == 30.0
    half_x = sorted({abs(x) for x in w[2:, 0]})
    assert half_x == [10.0, 15.0, 20.0]                                # +5 mm per side per lap
