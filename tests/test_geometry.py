"""Frames and conventions: every conversion both ways, against scipy and GTSAM."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from posegraph_map import geometry as g
from posegraph_map.errors import RotationError

SEED = 20260213
MIDDLE_NEAR_LOCK = [
    np.pi / 2, -np.pi / 2,
    np.pi / 2 - 1e-7, np.pi / 2 + 1e-7, -np.pi / 2 + 1e-7, -np.pi / 2 - 1e-7,
    np.pi / 2 - 1e-9, np.pi / 2 - 1e-4, -np.pi / 2 + 3e-8,
]
OUTER_PAIRS = [(0.3, -1.2), (2.5, 0.7), (-3.0, 3.0), (0.0, 0.0), (1.0, 1.0)]


def random_rotations(n: int, seed: int = SEED) -> np.ndarray:
    return Rotation.random(n, random_state=seed).as_matrix()


def random_poses(n: int, seed: int = SEED) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [g.make_T(R, rng.normal(0, 1.0, 3)) for R in random_rotations(n, seed)]


# --------------------------------------------------------------------------- elementary rotations


def test_elementary_rotations_match_scipy():
    for angle in (-2.0, 0.0, 0.4, np.pi):
        for axis, fn in (("x", g.Rx), ("y", g.Ry), ("z", g.Rz)):
            np.testing.assert_allclose(fn(angle), Rotation.from_euler(axis, angle).as_matrix(), atol=1e-15)


def test_skew_is_cross_product():
    rng = np.random.default_rng(SEED)
    a, b = rng.normal(size=3), rng.normal(size=3)
    np.testing.assert_allclose(g.skew(a) @ b, np.cross(a, b), atol=1e-15)


# --------------------------------------------------------------------------- proper-rotation check


def test_check_rotation_accepts_rotations_and_returns_float64():
    for R in random_rotations(20):
        out = g.check_rotation(R)
        assert out.dtype == np.float64
        np.testing.assert_array_equal(out, R)
    assert g.rotation_problem(np.eye(3)) is None


@pytest.mark.parametrize(
    "matrix, words",
    [
        (np.diag([-1.0, -1.0, -1.0]), "determinant -1"),  # the seed paper's printed T67
        (np.diag([1.0, 1.0, -1.0]), "determinant -1"),
        (np.eye(3) * 1.001, "not orthonormal"),
        (np.array([[1.0, 0.01, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]), "not orthonormal"),
        (np.full((3, 3), np.nan), "NaN"),
        (np.eye(4), "3x3"),
    ],
)
def test_check_rotation_rejects_with_the_offending_values(matrix, words):
    with pytest.raises(RotationError) as info:
        g.check_rotation(matrix)
    message = str(info.value)
    assert words in message
    if matrix.shape == (3, 3) and np.all(np.isfinite(matrix)):
        assert str(matrix.tolist()) in message  # the values themselves are in the message


def test_check_rotation_tolerance_is_1e_6():
    R = random_rotations(1)[0]
    assert g.rotation_problem(R + 1e-8) is None
    assert g.rotation_problem(R * (1 + 1e-5)) is not None


# --------------------------------------------------------------------------- quaternions


def test_quaternion_xyzw_both_ways_against_scipy():
    for R in random_rotations(200):
        q = g.quat_xyzw_from_matrix(R)
        assert q[3] >= 0.0
        assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-12)
        q_scipy = Rotation.from_matrix(R).as_quat()  # scipy: (x, y, z, w)
        assert min(np.abs(q - q_scipy).max(), np.abs(q + q_scipy).max()) < 1e-12
        np.testing.assert_allclose(g.matrix_from_quat_xyzw(q), R, atol=1e-12)


def test_quaternion_order_is_x_y_z_w():
    # 90 deg about z: (0, 0, sin 45, cos 45) in (x, y, z, w) order
    q = g.quat_xyzw_from_matrix(g.Rz(np.pi / 2))
    np.testing.assert_allclose(q, [0.0, 0.0, np.sqrt(0.5), np.sqrt(0.5)], atol=1e-15)
    np.testing.assert_allclose(g.matrix_from_quat_xyzw([0.0, 0.0, np.sqrt(0.5), np.sqrt(0.5)]), g.Rz(np.pi / 2), atol=1e-15)


def test_quaternion_against_gtsam_order():
    # GTSAM's Rot3.Quaternion(w, x, y, z) takes w first: check our x, y, z, w is the same rotation
    for R in random_rotations(20):
        x, y, z, w = g.quat_xyzw_from_matrix(R)
        np.testing.assert_allclose(gtsam.Rot3.Quaternion(w, x, y, z).matrix(), R, atol=1e-12)


def test_quaternion_is_normalised_and_zero_rejected():
    np.testing.assert_allclose(g.matrix_from_quat_xyzw([0.0, 0.0, 2.0, 2.0]), g.Rz(np.pi / 2), atol=1e-15)
    with pytest.raises(RotationError):
        g.matrix_from_quat_xyzw([0.0, 0.0, 0.0, 0.0])
    with pytest.raises(RotationError):
        g.matrix_from_quat_xyzw([np.nan, 0.0, 0.0, 1.0])


def test_quaternion_near_180_degrees():
    for axis in np.eye(3):
        R = g.matrix_from_rotvec(axis * (np.pi - 1e-9))
        np.testing.assert_allclose(g.matrix_from_quat_xyzw(g.quat_xyzw_from_matrix(R)), R, atol=1e-12)


# --------------------------------------------------------------------------- rotation vectors


def test_rotvec_both_ways_against_scipy_and_gtsam():
    for R in random_rotations(200):
        w = g.rotvec_from_matrix(R)
        assert np.linalg.norm(w) <= np.pi + 1e-12
        np.testing.assert_allclose(g.matrix_from_rotvec(w), R, atol=1e-12)
        np.testing.assert_allclose(w, gtsam.Rot3.Logmap(gtsam.Rot3(R)), atol=1e-9)
        np.testing.assert_allclose(g.matrix_from_rotvec(w), gtsam.Rot3.Expmap(w).matrix(), atol=1e-12)


def test_rotvec_small_and_zero():
    for theta in (0.0, 1e-12, 1e-8, 1e-4):
        w = np.array([theta, -2 * theta, 0.5 * theta])
        np.testing.assert_allclose(g.rotvec_from_matrix(g.matrix_from_rotvec(w)), w, atol=1e-15)


# --------------------------------------------------------------------------- Euler conventions


@pytest.mark.parametrize("convention, scipy_seq", [("kinova-euler-xyz", "XYZ"), ("rpy-zyx", "xyz")])
def test_euler_matches_scipy(convention, scipy_seq):
    rng = np.random.default_rng(SEED)
    for _ in range(200):
        angles = rng.uniform(-np.pi, np.pi, 3)
        angles[1] = rng.uniform(-np.pi / 2, np.pi / 2)
        R = g.matrix_from_euler(angles, convention)
        np.testing.assert_allclose(R, Rotation.from_euler(scipy_seq, angles).as_matrix(), atol=1e-14)
        back = g.euler_from_matrix(R, convention)
        np.testing.assert_allclose(back, angles, atol=1e-9)
        np.testing.assert_allclose(back, Rotation.from_matrix(R).as_euler(scipy_seq), atol=1e-9)


def test_euler_products_are_as_documented():
    a, b, c = 0.3, -0.7, 1.9
    np.testing.assert_allclose(g.matrix_from_euler([a, b, c], "kinova-euler-xyz"), g.Rx(a) @ g.Ry(b) @ g.Rz(c), atol=1e-15)
    np.testing.assert_allclose(g.matrix_from_euler([a, b, c], "rpy-zyx"), g.Rz(c) @ g.Ry(b) @ g.Rx(a), atol=1e-15)


def test_kinova_inverse_is_the_sdk_formula():
    # FACTS.md: theta_x = atan2(-r23, r33), theta_y = asin(r13), theta_z = atan2(-r12, r11)
    for R in random_rotations(50):
        a, b, c = g.euler_from_matrix(R, "kinova-euler-xyz")
        assert a == pytest.approx(np.arctan2(-R[1, 2], R[2, 2]), abs=1e-9)
        assert b == pytest.approx(np.arcsin(R[0, 2]), abs=1e-7)
        assert c == pytest.approx(np.arctan2(-R[0, 1], R[0, 0]), abs=1e-9)


@pytest.mark.parametrize("convention", g.EULER_CONVENTIONS)
def test_euler_random_rotations_round_trip(convention):
    for R in random_rotations(300):
        angles = g.euler_from_matrix(R, convention)
        assert np.all(np.abs(angles) <= np.pi + 1e-12)
        assert abs(angles[1]) <= np.pi / 2 + 1e-12
        np.testing.assert_allclose(g.matrix_from_euler(angles, convention), R, atol=1e-12)


@pytest.mark.parametrize("convention", g.EULER_CONVENTIONS)
@pytest.mark.parametrize("middle", MIDDLE_NEAR_LOCK)
def test_euler_near_gimbal_lock_reproduces_the_matrix(convention, middle):
    for first, third in OUTER_PAIRS:
        R = g.matrix_from_euler([first, middle, third], convention)
        angles = g.euler_from_matrix(R, convention)
        np.testing.assert_allclose(g.matrix_from_euler(angles, convention), R, atol=1e-13)
        # the middle angle itself is well determined, even within 1e-7 of the lock
        wrapped = np.arctan2(np.sin(middle), np.cos(middle))
        expected_middle = np.sign(wrapped) * (np.pi - abs(wrapped)) if abs(wrapped) > np.pi / 2 else wrapped
        assert angles[1] == pytest.approx(expected_middle, abs=1e-9)


@pytest.mark.parametrize("convention", g.EULER_CONVENTIONS)
def test_euler_exact_gimbal_lock_puts_the_free_angle_in_one_place(convention):
    R = g.matrix_from_euler([0.4, np.pi / 2, -0.2], convention)
    a, b, c = g.euler_from_matrix(R, convention)
    assert b == pytest.approx(np.pi / 2, abs=1e-12)
    free = c if convention == "kinova-euler-xyz" else a
    assert free == 0.0


def test_euler_unknown_convention():
    with pytest.raises(ValueError, match="unknown orientation convention"):
        g.matrix_from_euler([0, 0, 0], "zyx")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="unknown orientation convention"):
        g.euler_from_matrix(np.eye(3), "XYZ")  # type: ignore[arg-type]


def test_the_two_conventions_differ():
    angles = [0.3, 0.2, 0.1]
    assert g.angle_between_rad(g.matrix_from_euler(angles, "kinova-euler-xyz"), g.matrix_from_euler(angles, "rpy-zyx")) > 0.01


# --------------------------------------------------------------------------- SE(3)


def test_make_T_invert_transform_points():
    rng = np.random.default_rng(SEED)
    for T in random_poses(20):
        np.testing.assert_allclose(g.invert(T) @ T, np.eye(4), atol=1e-12)
        np.testing.assert_allclose(g.invert(T), np.linalg.inv(T), atol=1e-12)
        p = rng.normal(size=(5, 3))
        expected = (T @ np.c_[p, np.ones(5)].T).T[:, :3]
        np.testing.assert_allclose(g.transform_points(T, p), expected, atol=1e-12)
        np.testing.assert_allclose(g.transform_points(T, p[0]), expected[0], atol=1e-12)
    T = g.make_T(g.Rz(0.5), [1, 2, 3])
    np.testing.assert_array_equal(T[3], [0, 0, 0, 1])
    np.testing.assert_array_equal(g.make_T(), np.eye(4))


def test_xyz_quat_and_xyz_euler_round_trip():
    for T in random_poses(50):
        t, q = g.xyz_quat_from_T(T)
        np.testing.assert_allclose(g.T_from_xyz_quat(t, q), T, atol=1e-12)
        for convention in g.EULER_CONVENTIONS:
            angles = g.euler_from_matrix(T[:3, :3], convention)
            np.testing.assert_allclose(g.T_from_xyz_euler(T[:3, 3], angles, convention), T, atol=1e-12)


def _tangents(seed: int = SEED) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    out = []
    for theta in (0.0, 1e-12, 1e-9, 1e-8, 1e-6, 1e-3, 9.9e-3, 1.01e-2, 0.5, 2.0, 3.0, np.pi - 1e-6):
        axis = rng.normal(size=3)
        out.append(np.concatenate([axis / np.linalg.norm(axis) * theta, rng.normal(0, 1.0, 3)]))
    out += [np.concatenate([Rotation.random(random_state=k).as_rotvec(), rng.normal(0, 2.0, 3)]) for k in range(50)]
    return out


def test_se3_exp_matches_gtsam_expmap():
    for xi in _tangents():
        np.testing.assert_allclose(g.se3_exp(xi), gtsam.Pose3.Expmap(xi).matrix(), atol=1e-12)


def test_se3_log_matches_gtsam_logmap():
    for xi in _tangents():
        T = gtsam.Pose3.Expmap(xi).matrix()
        np.testing.assert_allclose(g.se3_log(T), gtsam.Pose3.Logmap(gtsam.Pose3(T)), atol=1e-9)


def test_se3_log_exp_round_trip_rotation_first():
    for xi in _tangents():
        if np.linalg.norm(xi[:3]) > np.pi - 1e-3:
            continue  # log is ambiguous at 180 deg
        np.testing.assert_allclose(g.se3_log(g.se3_exp(xi)), xi, atol=1e-9)
    # rotation first: a pure translation has its numbers in the last three slots
    np.testing.assert_allclose(g.se3_log(g.make_T(t=[1.0, 2.0, 3.0])), [0, 0, 0, 1, 2, 3], atol=1e-15)
    np.testing.assert_allclose(g.se3_log(g.make_T(g.Rz(0.3))), [0, 0, 0.3, 0, 0, 0], atol=1e-15)


def test_adjoint_matches_gtsam():
    for T in random_poses(30):
        np.testing.assert_allclose(g.adjoint(T), gtsam.Pose3(T).AdjointMap(), atol=1e-12)


def test_adjoint_moves_tangent_vectors():
    # T Exp(xi) T^-1 = Exp(Ad_T xi)
    rng = np.random.default_rng(SEED)
    for T in random_poses(20):
        xi = rng.normal(0, 0.3, 6)
        np.testing.assert_allclose(T @ g.se3_exp(xi) @ g.invert(T), g.se3_exp(g.adjoint(T) @ xi), atol=1e-12)


def test_pose_error_and_angle_between():
    T = g.make_T(g.Rx(0.25), [1.0, 0.0, 0.0])
    dt, dr = g.pose_error(T, g.make_T(t=[1.0, 0.003, 0.004]))
    assert dt == pytest.approx(0.005, abs=1e-15)
    assert dr == pytest.approx(0.25, abs=1e-12)
    assert g.angle_between_rad(np.eye(3), np.eye(3)) == 0.0


def test_perturb_has_the_requested_sigmas():
    rng = np.random.default_rng(SEED)
    T = random_poses(1)[0]
    xis = np.array([g.se3_log(g.invert(T) @ g.perturb(T, 0.002, 0.01, rng)) for _ in range(4000)])
    np.testing.assert_allclose(xis[:, :3].std(axis=0), 0.01, rtol=0.06)
    np.testing.assert_allclose(xis[:, 3:].std(axis=0), 0.002, rtol=0.06)


def test_rotvec_and_its_inverse_are_scipy_bit_for_bit():
    """The hand-written single-matrix paths give scipy's results exactly (small, large, near-pi, non-orthogonal)."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(7)
    for k in range(600):
        rv = rng.normal(size=3)
        rv *= [0.0, 1e-9, 1e-4, 1e-3, 1e-2, 1.0, np.pi - 1e-6, np.pi, 3.0, 7.0][k % 10] / np.linalg.norm(rv)
        R = Rotation.from_rotvec(rv).as_matrix()
        np.testing.assert_array_equal(g.matrix_from_rotvec(rv), R)
        noisy = R + rng.normal(size=(3, 3)) * (1e-9 if k % 2 else 1e-13)  # SVD-projected / accepted as is
        for M in (R, noisy):
            np.testing.assert_array_equal(g.rotvec_from_matrix(M), Rotation.from_matrix(M).as_rotvec())
    for M in (np.eye(3), np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0])):
        np.testing.assert_array_equal(g.rotvec_from_matrix(M), Rotation.from_matrix(M).as_rotvec())
    with pytest.raises(ValueError, match="determinant"):
        g.rotvec_from_matrix(-np.eye(3))
    stack = np.stack([np.eye(3), np.diag([1.0, -1.0, -1.0])])  # stacks still go to scipy
    np.testing.assert_array_equal(g.rotvec_from_matrix(stack), Rotation.from_matrix(stack).as_rotvec())
