"""JACO2 forward kinematics, its Jacobian and the joint-noise hand covariance."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.utils.numerical_derivative import numericalDerivative11

from posegraph_map.errors import InputError
from posegraph_map.geometry import T_from_xyz_euler, adjoint, invert, pose_error, se3_exp, se3_log
from posegraph_map.kinematics import CALIB_DIR, DHArm, load_arm

MOVEIT_HOME_Q_RAD = [4.8046852, 2.92482, 1.002, 4.2031852, 1.4458, 1.3233]
KINOVA_HOME_XYZ_M = [0.2123, -0.2572, 0.5096]
KINOVA_HOME_ANGLES_RAD = [1.6377, 1.1132, 0.1341]  # kinova-euler-xyz (SDK ThetaX, ThetaY, ThetaZ)
SEED = 7


@pytest.fixture(scope="module")
def arm() -> DHArm:
    return load_arm("kinova-j2n6s300")


def random_joint_sets(n: int, seed: int = SEED) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-np.pi, np.pi, (n, 6))


def spatial_jacobian_from_axes(arm: DHArm, q: np.ndarray) -> np.ndarray:
    """Geometric Jacobian from the joint axes: column k is the twist of joint k in the base frame.

    Joint k turns about the z axis of DH frame k-1 (origin o, direction z). In GTSAM's
    (rotation, translation) order that twist is (z, o x z); theta = sign q + offset scales it
    by sign. Left perturbation: T(q + dq) ~= Exp(J_s dq) T(q).
    """
    J = np.zeros((6, arm.dof))
    T = np.eye(4)
    for k, (joint, Tk) in enumerate(zip(arm.joints, arm.joint_transforms(q))):
        z, o = T[:3, 2], T[:3, 3]
        J[:3, k] = joint.theta_sign * z
        J[3:, k] = joint.theta_sign * np.cross(o, z)
        T = T @ Tk
    return J


def test_model_loads_six_joints(arm):
    assert arm.dof == 6
    assert arm.name == "kinova-j2n6s300"
    assert load_arm(CALIB_DIR / "jaco2_j2n6s300.yaml").joints == arm.joints


def test_zero_joints_put_the_tool_at_the_documented_point(arm):
    T = arm.forward(np.zeros(6))
    np.testing.assert_allclose(T[:3, 3], [0.0, 0.0643, 0.3611], atol=1e-4)


def test_moveit_home_lands_on_kinova_home(arm):
    T_fk = arm.forward(MOVEIT_HOME_Q_RAD)
    T_home = T_from_xyz_euler(KINOVA_HOME_XYZ_M, KINOVA_HOME_ANGLES_RAD, "kinova-euler-xyz")
    dt_m, dr_rad = pose_error(T_fk, T_home)
    assert dt_m < 0.005
    assert np.degrees(dr_rad) < 0.5


def test_forward_is_a_proper_pose(arm):
    for q in random_joint_sets(20):
        T = arm.forward(q)
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
        assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0, abs=1e-12)
        np.testing.assert_array_equal(T[3], [0, 0, 0, 1])
        assert np.linalg.norm(T[:3, 3]) < 1.3  # the arm reaches about 0.9 m from its shoulder


def test_wrong_joint_count_is_an_error(arm):
    with pytest.raises(ValueError, match="expected 6 joint angles"):
        arm.forward(np.zeros(5))


def test_jacobian_matches_the_geometric_jacobian_from_joint_axes(arm):
    for q in random_joint_sets(25):
        T = arm.forward(q)
        J_body_from_axes = adjoint(invert(T)) @ spatial_jacobian_from_axes(arm, q)
        np.testing.assert_allclose(arm.jacobian(q), J_body_from_axes, atol=1e-8)


def test_jacobian_matches_gtsam_numerical_derivative(arm):
    for q in random_joint_sets(5, seed=11):
        numeric = numericalDerivative11(lambda qq: gtsam.Pose3(arm.forward(qq)), q, 1e-5)
        np.testing.assert_allclose(arm.jacobian(q), numeric, atol=1e-7)


def test_jacobian_is_a_right_perturbation(arm):
    # T(q + dq) ~= T(q) Exp(J dq) to second order
    rng = np.random.default_rng(SEED)
    q = random_joint_sets(1)[0]
    dq = rng.normal(0, 1e-4, 6)
    predicted = arm.forward(q) @ se3_exp(arm.jacobian(q) @ dq)
    actual = arm.forward(q + dq)
    assert np.abs(se3_log(invert(predicted) @ actual)).max() < 1e-7


def test_hand_covariance_matches_monte_carlo(arm):
    rng = np.random.default_rng(SEED)
    q = np.array(MOVEIT_HOME_Q_RAD)
    sigma = np.array([1.0, 1.0, 1.0, 2.0, 2.0, 2.0]) * 1e-3  # rad
    cov = arm.hand_covariance(q, sigma)
    np.testing.assert_allclose(cov, cov.T, atol=1e-18)
    assert np.all(np.linalg.eigvalsh(cov) > -1e-15)
    T0_inv = invert(arm.forward(q))
    samples = np.array([se3_log(T0_inv @ arm.forward(q + rng.normal(0, sigma))) for _ in range(6000)])
    cov_mc = np.cov(samples.T)
    # sampling error of a 6000-sample covariance: a few per cent of its scale
    scale = np.sqrt(np.outer(np.diag(cov), np.diag(cov)))
    assert np.max(np.abs(cov_mc - cov) / scale) < 0.06
    np.testing.assert_allclose(np.sqrt(np.diag(cov_mc)), np.sqrt(np.diag(cov)), rtol=0.03)


def test_hand_covariance_scalar_sigma(arm):
    q = random_joint_sets(1)[0]
    J = arm.jacobian(q)
    np.testing.assert_allclose(arm.hand_covariance(q, 0.002), 4e-6 * J @ J.T, rtol=1e-12, atol=1e-20)


def test_with_errors_changes_the_pose(arm):
    q = np.array(MOVEIT_HOME_Q_RAD)
    bent = arm.with_errors(d_offset_rad=[0.0, 0.01, 0.0, 0.0, 0.0, 0.0])
    dt_m, _ = pose_error(arm.forward(q), bent.forward(q))
    assert 0.002 < dt_m < 0.02  # 10 mrad at the shoulder moves the hand by about (0.41..0.9 m) x 0.01
    longer = arm.with_errors(d_a_m=[0, 0.003, 0, 0, 0, 0])
    assert pose_error(arm.forward(q), longer.forward(q))[0] == pytest.approx(0.003, abs=1e-9)
    assert bent.joints != arm.joints and arm.with_errors().joints == arm.joints


# --------------------------------------------------------------------------- load_arm errors


def test_load_arm_unknown_model(tmp_path):
    with pytest.raises(InputError, match="unknown arm model 'kinova-j9'"):
        load_arm("kinova-j9")


@pytest.mark.parametrize(
    "text, words",
    [
        ("model: x\n", "not a DH arm file"),  # no joints key
        ("", "not a DH arm file"),  # empty file
        ("joints:\n  - {a_m: 0.0, d_m: abc, alpha_rad: 0}\n", "not a DH arm file"),
        ("joints:\n  - {a_m: 0.0, alpha_rad: 0}\n", "d_m"),  # missing key
        ("joints: [1, 2]\n", "not a DH arm file"),
        ("joints: []\n", "no joints"),
        ("joints: [\n", "not a DH arm file"),  # YAML syntax error
    ],
)
def test_load_arm_rejects_a_bad_file(tmp_path, text, words):
    path = tmp_path / "my_arm.yaml"
    path.write_text(text)
    with pytest.raises(InputError) as info:
        load_arm(path)
    message = str(info.value)
    assert "my_arm.yaml" in message
    assert words in message
    assert "\n" not in message


def test_load_arm_from_a_custom_file(tmp_path):
    path = tmp_path / "planar.yaml"
    path.write_text("model: planar-2r\njoints:\n  - {a_m: 1.0, d_m: 0.0, alpha_rad: 0.0}\n  - {a_m: 0.5, d_m: 0.0, alpha_rad: 0.0}\n")
    planar = load_arm(path)
    assert planar.name == "planar-2r" and planar.dof == 2
    np.testing.assert_allclose(planar.forward([np.pi / 2, -np.pi / 2])[:3, 3], [0.5, 1.0, 0.0], atol=1e-12)


def test_load_arm_rejects_non_finite_parameters(tmp_path):
    path = tmp_path / "nan_arm.yaml"
    path.write_text("joints:\n  - {a_m: 0.0, d_m: .nan, alpha_rad: 0}\n")
    with pytest.raises(InputError, match=r"nan_arm.yaml: joints\[0\]: has a NaN or infinite parameter"):
        load_arm(path)
