"""controllers.kinematics: frames, analytic Jacobian vs finite differences, log map, DLS IK,
tendon/count maps. Property tests draw from fixed numpy seeds, so every run is identical."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controllers.kinematics import (
    R_TASK_MODEL,
    JointLimits,
    RobotGeometry,
    backbone,
    counts_matrix,
    counts_to_joints,
    fk,
    home_tip_model,
    ik,
    jacobian,
    joints_to_counts,
    joints_to_strokes,
    matrix_to_quaternion,
    pose_error,
    quaternion_to_matrix,
    so3_exp,
    so3_log,
    stroke_matrix,
    strokes_to_joints,
    vee,
)

GEOM = RobotGeometry()
# config/sim.toml: four sliders 22528 counts/mm, rotation 125.156 counts/deg, translation 22528/mm
COUNTS_PER_UNIT = (22528.0, 22528.0, 22528.0, 22528.0, 125.156, 22528.0)


def random_q(rng: np.random.Generator, theta_max: float = 1.4, phi_max: float = 2.0) -> np.ndarray:
    """A joint vector inside the default limits: bending uniform in angle and direction."""
    th = rng.uniform(0.0, theta_max, 2)
    de = rng.uniform(-math.pi, math.pi, 2)
    return np.array([th[0] * math.cos(de[0]), th[0] * math.sin(de[0]),
                     th[1] * math.cos(de[1]), th[1] * math.sin(de[1]),
                     rng.uniform(-phi_max, phi_max), rng.uniform(-10.0, 30.0)])


def fd_jacobian(q: np.ndarray, geom: RobotGeometry = GEOM, h: float = 1e-6) -> np.ndarray:
    """Central differences; angular rows from vee(dR/dq R^T) (spatial angular velocity)."""
    _, R0 = fk(q, geom)
    J = np.zeros((6, 6))
    for i in range(6):
        dq = np.zeros(6)
        dq[i] = h
        pp, Rp = fk(q + dq, geom)
        pm, Rm = fk(q - dq, geom)
        J[:3, i] = (pp - pm) / (2 * h)
        J[3:, i] = vee((Rp - Rm) / (2 * h) @ R0.T)
    return J


def rel_err(A: np.ndarray, B: np.ndarray) -> float:
    return float(np.max(np.abs(A - B)) / max(np.max(np.abs(B)), 1e-300))


# ---------------------------------------------------------------- frames and forward kinematics

def test_home_pose_is_task_origin_with_identity_and_tool_along_plus_y() -> None:
    p, R = fk(np.zeros(6), GEOM)
    assert np.allclose(p, 0.0, atol=1e-12)
    assert np.allclose(R, np.eye(3), atol=1e-15)
    assert np.allclose(R[:, 1], [0.0, 1.0, 0.0])
    # the model's backbone axis (+z) is the task's +Y, and the relabelling is a proper rotation
    assert np.allclose(R_TASK_MODEL @ [0.0, 0.0, 1.0], [0.0, 1.0, 0.0])
    assert np.allclose(R_TASK_MODEL @ R_TASK_MODEL.T, np.eye(3))
    assert np.linalg.det(R_TASK_MODEL) == pytest.approx(1.0)
    assert home_tip_model(GEOM)[2] == pytest.approx(18 + 5 + 18 + 20)


def test_translation_advances_along_plus_y_and_rotation_turns_about_y() -> None:
    p, R = fk(np.array([0, 0, 0, 0, 0, 7.5]), GEOM)
    assert np.allclose(p, [0, 7.5, 0]) and np.allclose(R, np.eye(3))
    phi = 0.4
    q = np.array([0.3, -0.2, 0.5, 0.1, 0.0, 3.0])
    p0, R0 = fk(q, GEOM)
    q[4] = phi
    p1, R1 = fk(q, GEOM)
    Ry = so3_exp([0.0, phi, 0.0])
    assert np.allclose(p1, Ry @ (p0 - [0, 3.0, 0]) + [0, 3.0, 0], atol=1e-12)  # axis through X=Z=0
    assert np.allclose(R1, Ry @ R0, atol=1e-12)


def test_pure_theta_x1_bend_moves_tip_towards_plus_x() -> None:
    """theta_x1 > 0 bends towards model +x = task +X; the tip also drops back along -Y, stays
    at Z = 0, and the tool axis tilts by theta towards +X. theta_y1 > 0 goes to task -Z."""
    t = 0.3
    p, R = fk(np.array([t, 0, 0, 0, 0, 0]), GEOM)
    assert p[0] > 5.0 and p[1] < 0.0 and abs(p[2]) < 1e-12
    assert np.allclose(R[:, 1], [math.sin(t), math.cos(t), 0.0])
    p, _ = fk(np.array([0, t, 0, 0, 0, 0]), GEOM)
    assert p[2] < -5.0 and abs(p[0]) < 1e-12
    # a coplanar C-bend tilts the tool by theta1 + theta2; an equal-and-opposite S-bend keeps R = I
    _, R = fk(np.array([0.2, 0, 0.5, 0, 0, 0]), GEOM)
    assert math.acos(np.clip(R[1, 1], -1, 1)) == pytest.approx(0.7)
    _, R = fk(np.array([0.4, -0.3, -0.4, 0.3, 0, 0]), GEOM)
    assert np.allclose(R, np.eye(3), atol=1e-14)


def test_single_segment_matches_webster_jones_closed_form() -> None:
    g = RobotGeometry(L1=18.0, L2=18.0, Lm=0.0, d_t=0.0)
    rng = np.random.default_rng(11)
    for _ in range(20):
        th, de = rng.uniform(0.01, 2.0), rng.uniform(-math.pi, math.pi)
        q = np.array([th * math.cos(de), th * math.sin(de), 0, 0, 0, 0])
        p, R = fk(q, g)
        cd, sd, ct, st = math.cos(de), math.sin(de), math.cos(th), math.sin(th)
        R_wj = np.array([[cd * cd * (ct - 1) + 1, sd * cd * (ct - 1), cd * st],
                         [sd * cd * (ct - 1), sd * sd * (ct - 1) + 1, sd * st],
                         [-cd * st, -sd * st, ct]])
        # segment 1 end, then the straight distal segment continues along its tangent
        p_wj = (18.0 / th) * np.array([cd * (1 - ct), sd * (1 - ct), st]) + 18.0 * R_wj[:, 2]
        assert np.allclose(p, R_TASK_MODEL @ (p_wj - home_tip_model(g)), atol=1e-12)
        assert np.allclose(R, R_TASK_MODEL @ R_wj @ R_TASK_MODEL.T, atol=1e-14)


def test_rotation_stays_orthonormal() -> None:
    rng = np.random.default_rng(1)
    for _ in range(200):
        _, R = fk(random_q(rng, theta_max=3.0, phi_max=math.pi), GEOM)
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-13)
        assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-13)


def test_fk_is_smooth_across_the_series_threshold() -> None:
    for t in (1e-2 * (1 - 1e-9), 1e-2, 1e-2 * (1 + 1e-9)):
        p, R = fk(np.array([t * 0.6, t * 0.8, t, 0, 0, 0]), GEOM)
        p_ref, R_ref = fk(np.array([1e-2 * 0.6, 1e-2 * 0.8, 1e-2, 0, 0, 0]), GEOM)
        assert np.allclose(p, p_ref, atol=1e-8) and np.allclose(R, R_ref, atol=1e-9)


def test_backbone_runs_base_to_tip() -> None:
    q = np.array([0.5, -0.2, -0.7, 0.4, 0.3, 4.0])
    pts = backbone(q, GEOM, n=10)
    assert pts.shape == (23, 3)
    assert np.allclose(pts[-1], fk(q, GEOM)[0], atol=1e-12)
    assert np.allclose(pts[0], R_TASK_MODEL @ ([0, 0, 4.0] - home_tip_model(GEOM)))
    seg1 = np.linalg.norm(np.diff(pts[:11], axis=0), axis=1)   # chords of equal arcs are equal
    assert np.allclose(seg1, seg1[0])
    assert np.linalg.norm(pts[11] - pts[10]) == pytest.approx(GEOM.Lm)
    straight = backbone(np.zeros(6), GEOM, n=4)
    assert np.allclose(straight[:, [0, 2]], 0.0) and np.all(np.diff(straight[:, 1]) > 0)


# ---------------------------------------------------------------- Jacobian

def test_jacobian_matches_central_differences_at_random_configurations() -> None:
    rng = np.random.default_rng(2)
    for _ in range(100):
        q = random_q(rng, theta_max=2.5, phi_max=math.pi)
        assert rel_err(jacobian(q, GEOM), fd_jacobian(q)) < 1e-6


@pytest.mark.parametrize("q", [
    np.zeros(6),
    np.array([0, 0, 0, 0, 1.2, -3.0]),
    np.array([1e-9, -1e-9, 1e-9, 1e-9, 0, 0]),
    np.array([1e-9, 0, 0, 0, 0, 0]),
    np.array([0, 0, 0, -1e-9, 0.5, 10.0]),
    np.array([1e-2, 0, -1e-2, 0, 0, 0]),       # at the series/closed-form switch
    np.array([0.8, 0.3, 0, 0, 0, 0]),          # one segment exactly straight
])
def test_jacobian_matches_central_differences_at_straight_and_tiny_angles(q: np.ndarray) -> None:
    assert rel_err(jacobian(q, GEOM), fd_jacobian(q)) < 1e-6


def test_jacobian_is_full_rank_at_straight() -> None:
    scale = np.array([1 / 20] * 5 + [1.0])
    s = np.linalg.svd(jacobian(np.zeros(6), GEOM) * scale, compute_uv=False)
    assert s[-1] > 1e-3


def test_jacobian_predicts_pose_error_change() -> None:
    rng = np.random.default_rng(3)
    q = random_q(rng)
    p, R = fk(q, GEOM)
    dq = 1e-6 * rng.normal(size=6)
    p1, R1 = fk(q + dq, GEOM)
    de = pose_error(p1, R1, p, R)            # first order: e(q + dq) - e(q) = J dq
    assert rel_err(de, jacobian(q, GEOM) @ dq) < 1e-4


# ---------------------------------------------------------------- pose error / SO(3)

def test_pose_error_zero_for_equal_poses() -> None:
    rng = np.random.default_rng(4)
    for _ in range(20):
        p, R = fk(random_q(rng), GEOM)
        assert np.allclose(pose_error(p, R, p, R), 0.0, atol=1e-14)


def test_pose_error_recovers_known_rotations() -> None:
    rng = np.random.default_rng(5)
    _, R = fk(random_q(rng), GEOM)
    for ang in (1e-12, 1e-7, 1e-4, 0.01, 0.3, 2.0, math.pi - 1e-2, math.pi - 1e-6):
        a = rng.normal(size=3)
        w = ang * a / np.linalg.norm(a)
        e = pose_error([1, 2, 3], so3_exp(w) @ R, [1, 2, 0], R)
        assert np.allclose(e[:3], [0, 0, 3])
        assert np.allclose(e[3:], w, atol=1e-12 + 1e-10 * ang)
    e = pose_error(np.zeros(3), so3_exp([0, 0, math.pi]), np.zeros(3), np.eye(3))
    assert np.linalg.norm(e[3:]) == pytest.approx(math.pi)
    assert np.allclose(np.abs(e[3:]), [0, 0, math.pi])


def test_so3_log_exp_round_trip_and_quaternions() -> None:
    rng = np.random.default_rng(6)
    for _ in range(100):
        a = rng.normal(size=3)
        w = rng.uniform(0, math.pi - 1e-6) * a / np.linalg.norm(a)
        R = so3_exp(w)
        assert np.allclose(so3_log(R), w, atol=1e-11)
        qt = matrix_to_quaternion(R)
        assert qt[0] >= 0 and np.linalg.norm(qt) == pytest.approx(1.0)
        assert np.allclose(quaternion_to_matrix(qt), R, atol=1e-14)
    assert np.allclose(matrix_to_quaternion(np.eye(3)), [1, 0, 0, 0])
    R_pi = so3_exp([0, math.pi, 0])                       # w = 0 branch
    assert np.allclose(quaternion_to_matrix(matrix_to_quaternion(R_pi)), R_pi, atol=1e-14)
    with pytest.raises(ValueError):
        quaternion_to_matrix([0, 0, 0, 0])


# ---------------------------------------------------------------- inverse kinematics

def test_ik_round_trip_from_home() -> None:
    rng = np.random.default_rng(7)
    for _ in range(25):
        q = random_q(rng)
        p, R = fk(q, GEOM)
        qs, info = ik(p, R, np.zeros(6), GEOM)
        assert info.converged, info
        e = pose_error(p, R, *fk(qs, GEOM))
        assert np.linalg.norm(e[:3]) < 1e-6 and np.linalg.norm(e[3:]) < 1e-6
        assert JointLimits().contains(qs)


def test_ik_round_trip_from_perturbed_start() -> None:
    rng = np.random.default_rng(8)
    for _ in range(25):
        q = random_q(rng)
        p, R = fk(q, GEOM)
        q0 = q + np.concatenate((rng.uniform(-0.3, 0.3, 5), rng.uniform(-5, 5, 1)))
        qs, info = ik(p, R, q0, GEOM)
        assert info.converged, info
        e = pose_error(p, R, *fk(qs, GEOM))
        assert np.linalg.norm(e[:3]) < 1e-6 and np.linalg.norm(e[3:]) < 1e-6


def test_ik_is_deterministic() -> None:
    q = np.array([0.4, -0.6, 0.9, 0.2, 0.7, 12.0])
    p, R = fk(q, GEOM)
    a, ia = ik(p, R, np.zeros(6), GEOM)
    b, ib = ik(p, R, np.zeros(6), GEOM)
    assert np.array_equal(a, b) and ia == ib


@pytest.mark.parametrize("p_d, R_d", [
    (np.array([0.0, 200.0, 0.0]), np.eye(3)),           # far beyond the translation stroke
    (np.array([80.0, 0.0, 0.0]), np.eye(3)),            # far outside laterally
    (np.zeros(3), so3_exp([math.pi, 0.0, 0.0])),        # tool pointing backwards
])
def test_ik_unreachable_targets_stay_finite_bounded_and_in_limits(p_d: np.ndarray,
                                                                  R_d: np.ndarray) -> None:
    steps = np.array([0.2, 0.2, 0.2, 0.2, 0.3, 5.0])
    q1, _ = ik(p_d, R_d, np.zeros(6), GEOM, max_iter=1, max_step=steps)
    assert np.all(np.abs(q1) <= steps * (1 + 1e-12))       # one iteration moves at most a step
    q, info = ik(p_d, R_d, np.zeros(6), GEOM, max_iter=100, max_step=steps)
    assert not info.converged and info.reason in ("stalled", "max_iter")
    assert np.all(np.isfinite(q)) and JointLimits().contains(q)
    assert info.max_step <= 1 + 1e-12
    w = np.array([1, 1, 1, 20, 20, 20])                   # IK's default weighting, 1 rad ~ 20 mm
    e_start = np.linalg.norm(pose_error(p_d, R_d, *fk(np.zeros(6), GEOM)) * w)
    e_end = np.linalg.norm(pose_error(p_d, R_d, *fk(q, GEOM)) * w)
    assert e_end <= e_start                                # only error-reducing steps are taken


def test_ik_near_a_singular_configuration_takes_bounded_steps() -> None:
    # A configuration whose scaled Jacobian has a ~1e-6 singular value (found by search).
    q_s = np.array([-1.16554645, 1.08698408, -1.35410391, 0.55161923, 0.0, 0.0])
    J = jacobian(q_s, GEOM) * np.array([1 / 20] * 5 + [1.0])
    U, s, _ = np.linalg.svd(J)
    assert s[-1] < 1e-4
    p, R = fk(q_s, GEOM)
    # ask for motion along the (nearly) lost task direction: a plain pseudo-inverse step would be
    # ~0.5 / 1e-6 long
    e_bad = 0.5 * U[:, -1]
    p_d = p + e_bad[:3]
    R_d = so3_exp(e_bad[3:] / 20.0) @ R
    steps = np.array([0.2, 0.2, 0.2, 0.2, 0.3, 5.0])
    q1, _ = ik(p_d, R_d, q_s, GEOM, max_iter=1, max_step=steps)
    assert np.all(np.isfinite(q1)) and np.all(np.abs(q1 - q_s) <= steps * (1 + 1e-12))
    q, info = ik(p_d, R_d, q_s, GEOM, max_iter=60)
    assert np.all(np.isfinite(q)) and JointLimits().contains(q)
    e0 = np.linalg.norm(pose_error(p_d, R_d, p, R) * [1, 1, 1, 20, 20, 20])
    e1 = np.linalg.norm(pose_error(p_d, R_d, *fk(q, GEOM)) * [1, 1, 1, 20, 20, 20])
    assert e1 <= e0


def test_ik_respects_joint_limits() -> None:
    lim = JointLimits(theta_max_deg=30.0, d_min_mm=0.0, d_max_mm=5.0)
    p, R = fk(np.array([1.2, 0.0, 0.0, 0.0, 0.0, 20.0]), GEOM)
    q, info = ik(p, R, np.zeros(6), GEOM, limits=lim, max_iter=50)
    assert lim.contains(q) and not info.converged
    assert math.hypot(q[0], q[1]) <= math.radians(30.0) + 1e-12 and 0.0 <= q[5] <= 5.0


def test_ik_rejects_bad_input() -> None:
    with pytest.raises(ValueError):
        ik(np.array([np.nan, 0, 0]), np.eye(3), np.zeros(6), GEOM)
    with pytest.raises(ValueError):
        ik(np.zeros(3), np.eye(3), np.zeros(5), GEOM)


# ---------------------------------------------------------------- tendons and counts

def test_stroke_formulas_of_continuum_md() -> None:
    r1, r2, c = GEOM.r1, GEOM.r2, math.sqrt(0.5)
    q = np.array([0.3, -0.2, 0.5, 0.7, 1.0, 2.0])
    s = joints_to_strokes(q, GEOM)
    assert np.allclose(s, [r1 * 0.3, r1 * -0.2, r2 * (0.5 * c + 0.7 * c), r2 * (-0.5 * c + 0.7 * c)])
    # stroke = r theta cos(delta - beta): pulling the 0-deg tendon alone bends towards +x
    th, de = math.hypot(0.5, 0.7), math.atan2(0.7, 0.5)
    assert s[2] == pytest.approx(r2 * th * math.cos(de - math.radians(45)))
    assert s[3] == pytest.approx(r2 * th * math.cos(de - math.radians(135)))
    bend = strokes_to_joints([1.0, 0.0, 0.0, 0.0], GEOM)
    assert bend[0] > 0 and np.allclose(bend[1:], 0)


def test_strokes_decouple_the_segments() -> None:
    rng = np.random.default_rng(9)
    M = stroke_matrix(GEOM)
    assert np.all(M[:2, 2:] == 0) and np.all(M[2:, :2] == 0)
    for _ in range(20):
        q = random_q(rng)
        q2 = q.copy()
        q2[2:4] = rng.normal(size=2)      # change only segment 2
        assert np.array_equal(joints_to_strokes(q, GEOM)[:2], joints_to_strokes(q2, GEOM)[:2])
        q3 = q.copy()
        q3[0:2] = rng.normal(size=2)      # change only segment 1
        assert np.array_equal(joints_to_strokes(q, GEOM)[2:], joints_to_strokes(q3, GEOM)[2:])


def test_stroke_and_count_round_trips() -> None:
    rng = np.random.default_rng(10)
    qs = np.array([random_q(rng, theta_max=math.pi / 2, phi_max=math.pi) for _ in range(200)])
    assert np.allclose(strokes_to_joints(joints_to_strokes(qs, GEOM), GEOM), qs[:, :4],
                       rtol=0, atol=1e-14)
    u = joints_to_counts(qs, GEOM, COUNTS_PER_UNIT)
    assert u.shape == (200, 6)
    assert np.allclose(counts_to_joints(u, GEOM, COUNTS_PER_UNIT), qs, rtol=0, atol=1e-12)
    s = rng.uniform(-8, 8, (50, 4))
    assert np.allclose(joints_to_strokes(strokes_to_joints(s, GEOM), GEOM), s, atol=1e-14)
    C = counts_matrix(GEOM, COUNTS_PER_UNIT)
    assert np.allclose(u, qs @ C.T)


def test_counts_units_match_sim_axes() -> None:
    u = joints_to_counts(np.array([0.25, 0, 0, 0, math.radians(180.0), -10.0]), GEOM,
                         COUNTS_PER_UNIT)
    assert u[0] == pytest.approx(22528.0 * GEOM.r1 * 0.25)
    assert u[4] == pytest.approx(22528.0, rel=1e-5)           # +180 deg = max_counts
    assert u[5] == pytest.approx(-225280.0)                  # -10 mm = min_counts
    assert np.allclose(joints_to_counts(np.zeros(6), GEOM, COUNTS_PER_UNIT), 0)
    # a negative counts_per_unit describes a reversed drive and still round-trips
    cpu = (-22528.0,) + COUNTS_PER_UNIT[1:]
    q = np.array([0.1, 0.2, 0.3, 0.4, 0.5, 6.0])
    assert np.allclose(counts_to_joints(joints_to_counts(q, GEOM, cpu), GEOM, cpu), q)


# ---------------------------------------------------------------- parameters

def test_geometry_from_dict_and_validation() -> None:
    g = RobotGeometry.from_dict({"Lm": 10, "d_t": 15.0})
    assert g.Lm == 10.0 and g.d_t == 15.0 and g.L1 == 18.0
    assert RobotGeometry.from_dict(g.to_dict()) == g
    with pytest.raises(ValueError, match="unknown"):
        RobotGeometry.from_dict({"l1": 18.0})
    with pytest.raises(ValueError):
        RobotGeometry.from_dict({"L1": "18"})
    with pytest.raises(ValueError):
        RobotGeometry(r1=0.0)
    with pytest.raises(ValueError):
        RobotGeometry(Lm=float("nan"))
    assert JointLimits.from_dict({"theta_max_deg": 60}).theta_max_deg == 60.0
    with pytest.raises(ValueError):
        JointLimits(d_min_mm=5.0, d_max_mm=0.0)


def test_other_geometry_changes_home_but_not_the_frame_contract() -> None:
    g = RobotGeometry(L1=20.0, L2=16.0, Lm=10.0, d_t=35.0, r1=3.0, r2=3.5)
    p, R = fk(np.zeros(6), g)
    assert np.allclose(p, 0) and np.allclose(R, np.eye(3))
    q = np.array([0.3, 0.2, -0.4, 0.9, -1.0, 5.0])
    assert rel_err(jacobian(q, g), fd_jacobian(q, g)) < 1e-6
