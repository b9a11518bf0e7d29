"""Each factor type of the back-end graph, one at a time, on tiny hand-made values."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.utils.numerical_derivative import numericalDerivative31, numericalDerivative32, numericalDerivative33
from gtsam.utils.numerical_derivative import numericalDerivative21, numericalDerivative22

from posegraph_map.backend.config import BackendConfig
from posegraph_map.backend.factors import arm_prior_factor, icp_noise, qr_point_factors
from posegraph_map.backend.graph import CaptureInput, refine_graph
from posegraph_map.datatypes import Station
from posegraph_map.testing.graph_scene import PAPER_T_HAND_CAMERA, plane_information
from posegraph_map.datatypes import IcpEdge, QRObservation
from posegraph_map.geometry import invert, make_T, matrix_from_rotvec, se3_exp, se3_log

UNIT6 = gtsam.noiseModel.Unit.Create(6)


def _random_pose(rng: np.random.Generator) -> np.ndarray:
    return se3_exp(np.concatenate([rng.normal(0, 1.0, 3), rng.normal(0, 0.5, 3)]))


def _values(**poses: tuple[int, np.ndarray]) -> gtsam.Values:
    values = gtsam.Values()
    for key, T in poses.values():
        values.insert(key, gtsam.Pose3(T))
    return values


def test_arm_prior_moving_station_jacobians_match_numerical():
    rng = np.random.default_rng(1)
    S, W, Y, M = (_random_pose(rng) for _ in range(4))
    factor = arm_prior_factor(UNIT6, camera_key=1, hand_eye_key=2, T_base_hand=M, station_key=0)
    values = _values(s=(0, S), w=(1, W), y=(2, Y))
    A, _ = factor.linearize(values).jacobian()

    def error(s: gtsam.Pose3, w: gtsam.Pose3, y: gtsam.Pose3) -> np.ndarray:
        v = gtsam.Values()
        v.insert(0, s), v.insert(1, w), v.insert(2, y)
        return factor.unwhitenedError(v)

    args = (gtsam.Pose3(S), gtsam.Pose3(W), gtsam.Pose3(Y))
    numerical = np.hstack([numericalDerivative31(error, *args), numericalDerivative32(error, *args), numericalDerivative33(error, *args)])
    np.testing.assert_allclose(A, numerical, atol=1e-6)
    # The error is the hand-pose discrepancy: zero when the arm reading is consistent.
    M_consistent = invert(S) @ W @ invert(Y)
    exact = arm_prior_factor(UNIT6, 1, 2, M_consistent, station_key=0)
    assert np.linalg.norm(exact.unwhitenedError(values)) < 1e-12
    # ...and the hand-tangent perturbation of the reading (M Exp(xi)) comes back as -xi.
    xi = np.array([0.01, -0.02, 0.005, 0.003, 0.001, -0.004])
    shifted = arm_prior_factor(UNIT6, 1, 2, M_consistent @ se3_exp(xi), station_key=0)
    np.testing.assert_allclose(shifted.unwhitenedError(values), -xi, atol=1e-9)


def test_arm_prior_fixed_station_jacobians_and_equivalence():
    rng = np.random.default_rng(2)
    S, W, Y, M = (_random_pose(rng) for _ in range(4))
    fixed = arm_prior_factor(UNIT6, 1, 2, M, T_world_base_fixed=S)
    moving = arm_prior_factor(UNIT6, 1, 2, M, station_key=0)
    values = _values(s=(0, S), w=(1, W), y=(2, Y))
    np.testing.assert_allclose(fixed.unwhitenedError(values), moving.unwhitenedError(values), atol=1e-12)
    A, _ = fixed.linearize(values).jacobian()

    def error(w: gtsam.Pose3, y: gtsam.Pose3) -> np.ndarray:
        v = gtsam.Values()
        v.insert(1, w), v.insert(2, y)
        return fixed.unwhitenedError(v)

    numerical = np.hstack([numericalDerivative21(error, gtsam.Pose3(W), gtsam.Pose3(Y)), numericalDerivative22(error, gtsam.Pose3(W), gtsam.Pose3(Y))])
    np.testing.assert_allclose(A, numerical, atol=1e-6)


def test_qr_point_factors_equal_point_mahalanobis_after_eliminating_aux():
    rng = np.random.default_rng(3)
    p_camera = np.array([0.08, -0.05, 0.45])
    A = rng.normal(size=(3, 3))
    cov = A @ A.T * 1e-6 + 1e-7 * np.eye(3)
    tie_sigma = 1e-5
    tie, prior, base = qr_point_factors(9, 1, 2, p_camera, cov, tie_sigma, "none", 1.0)
    T_world_camera = _random_pose(rng)
    for _ in range(3):
        d_camera = rng.normal(size=3) * 1e-3
        L = T_world_camera[:3, :3] @ (p_camera + d_camera) + T_world_camera[:3, 3]
        graph = gtsam.NonlinearFactorGraph()
        graph.add(tie), graph.add(prior)
        graph.add(gtsam.PriorFactorPose3(1, gtsam.Pose3(T_world_camera), gtsam.noiseModel.Isotropic.Sigma(6, 1e-9)))
        graph.add(gtsam.PriorFactorPoint3(2, L, gtsam.noiseModel.Isotropic.Sigma(3, 1e-9)))
        values = _values(w=(1, T_world_camera))
        values.insert(2, L), values.insert(9, p_camera)
        solved = gtsam.LevenbergMarquardtOptimizer(graph, values, gtsam.LevenbergMarquardtParams()).optimize()
        # tie is zero exactly when q = W^-1 L
        q = solved.atPoint3(9)
        np.testing.assert_allclose(q, p_camera + d_camera, atol=2e-5)
        mahalanobis = d_camera @ np.linalg.solve(cov + tie_sigma**2 * np.eye(3), d_camera)
        assert 2.0 * (tie.error(solved) + prior.error(solved)) == pytest.approx(mahalanobis, rel=1e-3)
    # Exact Jacobians: the tie against numerical derivatives at a point with a large error.
    values = _values(w=(1, T_world_camera))
    values.insert(2, np.array([0.3, 0.2, 0.9])), values.insert(9, p_camera)
    H, _ = tie.linearize(values).jacobian()

    def tie_error(q, w, landmark):
        v = gtsam.Values()
        v.insert(9, q), v.insert(1, w), v.insert(2, landmark)
        return tie.unwhitenedError(v) / tie_sigma

    args = (p_camera, gtsam.Pose3(T_world_camera), np.array([0.3, 0.2, 0.9]))
    numerical = np.hstack([numericalDerivative31(tie_error, *args), numericalDerivative32(tie_error, *args), numericalDerivative33(tie_error, *args)])
    np.testing.assert_allclose(H, numerical, rtol=1e-5, atol=1e-2)


def test_bearing_factor_penalises_angle_not_range():
    T_world_camera = make_T(matrix_from_rotvec([0.1, -0.2, 0.3]), [0.2, 0.1, -0.3])
    ray = np.array([0.1, 0.0, 1.0]) / np.linalg.norm([0.1, 0.0, 1.0])
    sigma = 0.002
    noise = gtsam.noiseModel.Isotropic.Sigma(2, sigma)
    factor = gtsam.BearingFactor3D(1, 2, gtsam.Unit3(ray), noise)

    def whitened(p_camera):
        values = _values(w=(1, T_world_camera))
        values.insert(2, T_world_camera[:3, :3] @ p_camera + T_world_camera[:3, 3])
        return np.linalg.norm(noise.whiten(factor.unwhitenedError(values)))

    assert whitened(0.5 * ray) < 1e-9 and whitened(1.7 * ray) < 1e-9  # any range along the ray
    off = 0.5 * ray + np.array([0.0, 0.5 * 0.004, 0.0])  # 4 mrad sideways (ray has no y component)
    assert whitened(off) == pytest.approx(0.004 / sigma, rel=0.02)


def test_icp_edge_sliding_along_wall_costs_nothing():
    rng = np.random.default_rng(4)
    # Camera j looks straight at the wall y = 0.8 from 0.4 m: wall normal = camera z.
    R = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
    W_i = make_T(R, [0.0, 0.4, 0.3])
    W_j = make_T(R, [0.05, 0.4, 0.3])
    info = plane_information(R, W_j[:3, 3], 0.8, 0.001, 200, rng)
    assert np.linalg.matrix_rank(info, tol=1e-6 * np.abs(info).max()) == 3
    noise = icp_noise(info, BackendConfig().icp_information_epsilon)
    factor = gtsam.BetweenFactorPose3(1, 2, gtsam.Pose3(invert(W_i) @ W_j), noise)

    def cost(W_j_moved):
        return factor.error(_values(i=(1, W_i), j=(2, W_j_moved)))

    slide = cost(W_j @ make_T(None, [0.10, -0.07, 0.0]))  # 12 cm in the wall plane (camera x, y)
    spin = cost(W_j @ make_T(matrix_from_rotvec([0.0, 0.0, 0.3]), None))  # about the wall normal
    push = cost(W_j @ make_T(None, [0.0, 0.0, 0.002]))  # 2 mm along the normal
    tilt = cost(W_j @ make_T(matrix_from_rotvec([0.01, 0.0, 0.0]), None))
    assert slide < 1e-6 and spin < 1e-4
    assert push > 10.0 and tilt > 10.0


def _one_capture(T_hand_camera, station=0):
    return CaptureInput(0, station, make_T(None, [0.3, 0.1, 0.4]), np.diag([1e-6] * 3 + [4e-6] * 3))


def test_priors_alone_return_nominal_and_prior_covariance():
    """Only arm, station and hand-eye priors: the solution is the nominal; marginals equal the priors."""
    config = BackendConfig()
    T_hc = PAPER_T_HAND_CAMERA
    stations = [Station(0, np.eye(4), 0.0, 0.0), Station(1, make_T(None, [1.0, 0, 0]), 0.05, 0.02)]
    captures = [_one_capture(T_hc), CaptureInput(1, 1, make_T(None, [0.2, 0.0, 0.5]), np.diag([1e-6] * 3 + [4e-6] * 3))]
    result = refine_graph(captures, stations, T_hc, [], [], config)
    np.testing.assert_allclose(result.T_hand_camera, T_hc, atol=1e-9)
    np.testing.assert_allclose(result.T_world_base[1], stations[1].T_world_base, atol=1e-9)
    np.testing.assert_array_equal(result.T_world_base[0], np.eye(4))  # the gauge: exactly fixed
    np.testing.assert_allclose(result.T_world_camera[0], captures[0].T_base_hand @ T_hc, atol=1e-9)
    prior_sigmas = [config.hand_eye_sigma_rotation_rad] * 3 + [config.hand_eye_sigma_translation_m] * 3
    np.testing.assert_allclose(np.sqrt(np.diag(result.cov_hand_eye)), prior_sigmas, rtol=1e-6)
    # No data at all: every direction is reported unobservable and named.
    assert len(result.hand_eye_observability["unobservable"]) == 6


def test_station_prior_pulls_against_its_sigma():
    """A moving station with two ICP-free, QR-only constraints: its update weighs data vs prior."""
    rng = np.random.default_rng(5)
    T_hc = PAPER_T_HAND_CAMERA
    true_base1 = make_T(matrix_from_rotvec([0.0, 0.0, 0.01]), [1.02, 0.0, 0.0])
    stations = [Station(0, np.eye(4), 0.0, 0.0), Station(1, make_T(None, [1.0, 0, 0]), 0.05, 0.02)]
    cov = np.diag([1e-8] * 3 + [1e-8] * 3)
    captures, qr = [], []
    landmarks = [np.array([0.5 + 0.1 * k, 0.8, 0.2 + 0.05 * (k % 3)]) for k in range(6)]
    for cid, (station, T_wb) in enumerate([(0, np.eye(4)), (1, true_base1)]):
        W = make_T(np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]]), [0.75, 0.3, 0.25])
        captures.append(CaptureInput(cid, station, invert(T_wb) @ W @ invert(T_hc), cov))
        for k, L in enumerate(landmarks):
            p = invert(W)[:3, :3] @ L + invert(W)[:3, 3]
            qr.append(QRObservation(cid, f"T{k}", np.zeros((4, 2)), np.zeros(2), p / np.linalg.norm(p), False, p, 1e-8 * np.eye(3)))
    result = refine_graph(captures, stations, T_hc, qr, [], BackendConfig())
    t_err = np.linalg.norm(result.T_world_base[1][:3, 3] - true_base1[:3, 3])
    assert t_err < 1e-3  # data are far stronger than the 5 cm prior
    assert result.residuals["station"]["count"] == 1
    assert result.residuals["station"]["max_whitened"] > 0.3  # the station moved ~2 cm / 0.6 deg off its nominal
    del rng


def test_camera_model_point_factor_jacobians_and_the_first_order_sensor_model():
    from posegraph_map.backend.factors import camera_model_columns, camera_model_point_factor

    rng = np.random.default_rng(8)
    p_true = np.array([0.12, -0.08, 0.55])
    # a point measured through a sensor 0.3 % short in depth, 0.4 % long in focal length, k1 = 0.01
    s, f, k1 = 0.003, 0.004, 0.01
    x, y, z = p_true
    r2 = (x * x + y * y) / (z * z)
    z_m = (1 - s) * z
    p_measured = np.array([(1 + f) * (1 + k1 * r2) * x / z * z_m, (1 + f) * (1 + k1 * r2) * y / z * z_m, z_m])
    K = camera_model_columns(p_measured)
    np.testing.assert_allclose(p_true + K @ np.array([s, f, k1]), p_measured, atol=1e-5)  # second order: ~5 um
    assert np.linalg.norm(p_measured - p_true) > 1e-3
    factor = camera_model_point_factor(gtsam.noiseModel.Unit.Create(3), 1, 2, p_measured)
    values = gtsam.Values()
    values.insert(1, p_true + rng.normal(0, 1e-3, 3))
    values.insert(2, np.array([s, f, k1]) + rng.normal(0, 1e-3, 3))
    A, _ = factor.linearize(values).jacobian()

    def error(q: np.ndarray, k: np.ndarray) -> np.ndarray:
        v = gtsam.Values()
        v.insert(1, q), v.insert(2, k)
        return factor.unwhitenedError(v)

    numerical = np.hstack([numericalDerivative21(error, values.atPoint3(1), values.atVector(2)),
                           numericalDerivative22(error, values.atPoint3(1), values.atVector(2))])
    np.testing.assert_allclose(A, numerical, atol=1e-6)
    exact = gtsam.Values()
    exact.insert(1, p_true), exact.insert(2, np.array([s, f, k1]))
    assert np.linalg.norm(factor.unwhitenedError(exact)) < 1e-5


def _cut_with_plane(ray: np.ndarray, n: np.ndarray, p_on_plane: np.ndarray) -> np.ndarray:
    """The point where the ray through the camera centre along ``ray`` meets the plane through p with normal n."""
    return ray * float(n @ p_on_plane) / float(n @ ray)


def test_a_colour_pixel_error_moves_a_code_seen_obliquely_along_its_surface_as_the_cut_columns_predict():
    """The QR point is the colour ray cut with the depth surface (qr.locate): a focal, distortion or principal-point
    error moves it along the surface. At 60 degrees incidence the same-depth columns miss half of that move; the
    columns cut with the code's normal (factors.surface_cut) predict it to second order, both ways round."""
    from posegraph_map.backend.factors import camera_model_columns, surface_cut

    names = ("focal_scale_error", "radial_k1", "principal_point_x_rad", "principal_point_y_rad", "registration_roll_rad")
    p_true = np.array([0.55, -0.12, 0.9])  # a far code off to the side
    tilt = np.radians(60.0)
    r = p_true / np.linalg.norm(p_true)
    u = np.cross(r, [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    n = -(np.cos(tilt) * r + np.sin(tilt) * u)  # towards the camera, 60 degrees from the ray
    np.testing.assert_allclose(np.degrees(np.arccos(abs(n @ r))), 60.0)
    k = np.array([0.004, 0.01, 0.0025, -0.002, 0.001])
    # the measured ray: the true direction (at z = 1) moved as the same-depth columns move the point at z = 1
    ray_m = p_true / p_true[2] + camera_model_columns(p_true / p_true[2], names) @ k
    p_measured = _cut_with_plane(ray_m, n, p_true)
    moved = np.linalg.norm(p_measured - p_true)
    assert moved > 4e-3
    same_depth = p_true + camera_model_columns(p_measured, names) @ k
    cut = p_true + camera_model_columns(p_measured, names, normal_camera=n) @ k
    assert np.linalg.norm(same_depth - p_measured) > 0.4 * moved  # misses about half of it
    assert np.linalg.norm(cut - p_measured) < 0.05 * moved  # second order
    assert abs(n @ (cut - p_true)) < 1e-4  # on the surface
    # a code facing the camera: the cut is the identity on sideways moves, and the normal's sign does not matter
    facing = np.array([0.0, 0.0, -1.0])
    np.testing.assert_allclose(surface_cut(p_true, facing) @ [1.0, 0.0, 0.0], [1.0, 0.0, 0.0] - p_true * 0.0, atol=1e-15)
    np.testing.assert_allclose(camera_model_columns(p_true, names, facing), camera_model_columns(p_true, names), atol=1e-15)
    np.testing.assert_allclose(surface_cut(p_true, n), surface_cut(p_true, -n), atol=1e-15)
    # the depth scale moves the surface, not the ray: its column is never cut
    all_names = ("depth_scale_error",) + names
    np.testing.assert_allclose(camera_model_columns(p_true, all_names, n)[:, 0], -p_true, atol=1e-15)
    # grazing views are cut as at the floor's angle, not blown up
    grazing = np.cross(p_true, [0.0, 1.0, 0.0])
    grazing /= np.linalg.norm(grazing)
    assert np.linalg.norm(surface_cut(p_true, grazing), 2) < 1.5 / 0.2


def test_the_focal_aspect_column_is_the_half_difference_of_two_focal_errors_with_jacobians_checked_numerically():
    """focal_aspect_error d = (f_x - f_y) / 2 beside the common scale f: a pixel read through f_x = (1 + f + d) and
    f_y = (1 + f - d) x stated moves the point by f (x, y, 0) + d (x, -y, 0) to first order; the factor's Jacobians
    are the numerical ones; cut with an oblique surface it is the consider model's column (one model of one error)."""
    from posegraph_map.backend import consider
    from posegraph_map.backend.factors import CAMERA_MODEL_CHOICES, camera_model_columns, camera_model_point_factor

    assert "focal_aspect_error" in CAMERA_MODEL_CHOICES
    names = ("focal_scale_error", "focal_aspect_error")
    p_true = np.array([0.21, -0.13, 0.6])
    f, d = 0.003, -0.0025  # f_x = +0.05 %, f_y = +0.55 %
    x, y, z = p_true
    p_measured = np.array([(1 + f + d) * x, (1 + f - d) * y, z])
    K = camera_model_columns(p_measured, names)
    np.testing.assert_allclose(p_true + K @ np.array([f, d]), p_measured, atol=1e-5)  # second order: ~3 um
    # without the aspect the common scale alone leaves d (x, -y, 0)
    left = p_measured - (p_true + camera_model_columns(p_measured, names[:1]) @ np.array([f]))
    np.testing.assert_allclose(left, d * np.array([x, -y, 0.0]), atol=1e-5)
    assert np.linalg.norm(left) > 5e-4
    rng = np.random.default_rng(15)
    n = np.array([0.5, -0.3, -0.81])
    factor = camera_model_point_factor(gtsam.noiseModel.Unit.Create(3), 1, 2, p_measured, names, normal_camera=n)
    values = gtsam.Values()
    values.insert(1, p_true + rng.normal(0, 1e-3, 3))
    values.insert(2, np.array([f, d]) + rng.normal(0, 1e-3, 2))
    A, _ = factor.linearize(values).jacobian()

    def error(q: np.ndarray, k: np.ndarray) -> np.ndarray:
        v = gtsam.Values()
        v.insert(1, q), v.insert(2, k)
        return factor.unwhitenedError(v)

    numerical = np.hstack([numericalDerivative21(error, values.atPoint3(1), values.atVector(2)),
                           numericalDerivative22(error, values.atPoint3(1), values.atVector(2))])
    np.testing.assert_allclose(A, numerical, atol=1e-6)
    assert np.linalg.norm(A[:, 4]) > 0.1  # the aspect column is there, not zero
    cut = camera_model_columns(p_measured, names, normal_camera=n)
    theirs = consider.qr_point_columns(p_measured, n)[:, consider.PARAMETERS.index("focal_aspect_error")]
    np.testing.assert_allclose(cut[:, 1], theirs, atol=1e-15)
    assert np.linalg.norm(cut[:, 1] - camera_model_columns(p_measured, names)[:, 1]) > 1e-3  # the cut matters here
