"""The colour camera's hand-eye from the graph's depth-camera one (backend/colour_frame.py)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from posegraph_map.backend import colour_frame as cf
from posegraph_map.backend.config import BackendConfig
from posegraph_map.backend.factors import camera_model_columns
from posegraph_map.backend.graph import refine_graph
from posegraph_map.geometry import invert, matrix_from_rotvec, rotvec_from_matrix, se3_exp, se3_log
from posegraph_map.stages.outputs import qr_map_csv_text
from posegraph_map.testing.graph_scene import make_scene

NAMES = ("focal_scale_error", "principal_point_x_rad", "principal_point_y_rad", "registration_roll_rad")


def _read_through_colour(p_depth: np.ndarray, R_depth_colour: np.ndarray) -> np.ndarray:
    """The point a colour ray gives when cut with the depth surface (a wall facing the camera at the point's depth)."""
    d = R_depth_colour.T @ p_depth  # the colour ray's direction in colour axes, read as camera (depth) axes
    return d * p_depth[2] / d[2]


def test_camera_model_columns_and_registration_map_agree_on_the_turn_both_ways():
    """A turned colour camera moves QR points as the columns say, and the map gives the turn back (w = 1)."""
    rng = np.random.default_rng(4)
    turn = np.array([0.0012, -0.0008, 0.0015])  # (a, b, rho) of T_depth_colour, radians
    R = matrix_from_rotvec(turn)
    k_true = np.array([0.0, -turn[1], turn[0], turn[2]])  # c_x = -b, c_y = a, roll = rho
    # near the optical axis (rays within 0.15 rad): a turn about x or y is a principal-point shift up to the
    # field angle squared (the rest is a keystone no column models), the roll up to the turn squared
    P = np.column_stack([rng.uniform(-0.1, 0.1, 40), rng.uniform(-0.1, 0.1, 40), rng.uniform(0.7, 1.0, 40)])
    A = np.vstack([camera_model_columns(p, NAMES) for p in P])
    b = np.concatenate([_read_through_colour(p, R) - p for p in P])
    k = np.linalg.lstsq(A, b, rcond=None)[0]
    np.testing.assert_allclose(k, k_true, atol=5e-5)
    np.testing.assert_allclose(cf.registration_map(NAMES, 1.0) @ k, turn, atol=5e-5)
    assert abs(k[3] - turn[2]) < 0.02 * turn[2]
    # and back: the composition undoes the turn of the colour rays
    colour = cf.colour_hand_eye(NAMES, k, sigma_principal_point_rad=1e-9, sigma_registration_rad=1.0)
    np.testing.assert_allclose(colour.T_depth_colour[:3, :3], R, atol=3e-5)


def test_split_weight_is_the_prior_share_of_the_registration():
    assert cf.split_weight(0.0025, 0.001) == pytest.approx(1.0 / 7.25)
    assert cf.split_weight(1.0, 1.0) == pytest.approx(0.5)
    G = cf.registration_map(NAMES, 0.25)
    np.testing.assert_allclose(G @ np.array([0.1, 0.004, 0.008, 0.002]), [0.002, -0.001, 0.002])


def test_colour_covariance_matches_monte_carlo_of_the_exact_composition():
    """The linear map of the joint (hand-eye, camera model) covariance, checked against sampled exact compositions."""
    rng = np.random.default_rng(11)
    n_k = len(NAMES)
    L = rng.normal(size=(6 + n_k, 6 + n_k)) * np.concatenate([[2e-3] * 3, [2e-3] * 3, [1e-3] * n_k])[:, None]
    cov = L @ L.T
    X_hat = se3_exp(np.array([0.1, -3.0, 0.2, 0.01, 0.05, -0.07]))
    k_hat = np.array([0.002, 0.003, -0.004, 0.002])
    colour = cf.colour_hand_eye(NAMES, k_hat, 0.0025, 0.001)
    C_hat = colour.hand_eye(X_hat)
    samples = rng.multivariate_normal(np.zeros(6 + n_k), cov, size=20000)
    errs = []
    for s in samples:
        X = X_hat @ se3_exp(s[:6])
        R = matrix_from_rotvec(colour.G @ (k_hat + s[6:]))
        T = X.copy()
        T[:3, :3] = X[:3, :3] @ R
        errs.append(se3_log(invert(C_hat) @ T))
    sampled = np.cov(np.array(errs).T)
    predicted = colour.covariance(cov[:6, :6], cov[:6, 6:], cov[6:, 6:]) - np.diag(np.r_[colour.split_variance_rad2, 0, 0, 0])
    np.testing.assert_allclose(predicted, sampled, atol=0.05 * np.max(np.abs(sampled)))
    # the split's own variance: the principal point's share about x and y, none about the optical axis
    w = cf.split_weight(0.0025, 0.001)
    np.testing.assert_allclose(colour.split_variance_rad2, [(w * 0.0025) ** 2] * 2 + [0.0])


def _rolled_scene(rho: float):
    scene = make_scene(seed=3, n_stations=1, captures_per_station=25, n_landmarks=12, arm_sigma_rotation_rad=np.radians(0.03),
                       arm_sigma_translation_m=0.0005, qr_sigma_at_half_metre_m=0.0003)
    R = matrix_from_rotvec(np.array([0.0, 0.0, rho]))
    qr = [replace(o, p_camera=_read_through_colour(np.asarray(o.p_camera, float), R)) if o.p_camera is not None else o
          for o in scene.qr]
    return scene, qr


def test_a_planted_colour_roll_is_found_and_the_colour_hand_eye_carries_it():
    """QR points read by a colour camera rolled 6 mrad against the depth camera the ICP edges see."""
    rho = 0.006
    scene, qr = _rolled_scene(rho)
    args = (scene.captures, scene.stations, scene.T_hand_camera_nominal, qr, scene.edges)
    est = refine_graph(*args, BackendConfig(camera_model_parameters=NAMES))
    depth = refine_graph(*args, BackendConfig(camera_model_parameters=NAMES, colour_hand_eye=False))
    cm = est.camera_model
    j = cm["names"].index("registration_roll_rad")
    sig = float(np.sqrt(cm["cov"][j, j]))
    assert sig < rho / 2 and abs(cm["values"][j] - rho) < 3 * sig, (cm["values"][j], sig)
    X_colour_true = scene.truth_T_hand_camera.copy()
    X_colour_true[:3, :3] = X_colour_true[:3, :3] @ matrix_from_rotvec(np.array([0.0, 0.0, rho]))
    err_colour = rotvec_from_matrix(invert(est.T_hand_camera)[:3, :3] @ X_colour_true[:3, :3])
    err_depth = rotvec_from_matrix(invert(depth.T_hand_camera)[:3, :3] @ X_colour_true[:3, :3])
    # the depth-camera hand-eye misses the roll, the colour one has it (within 3 sigma of its own covariance)
    assert abs(err_depth[2]) > 0.7 * rho
    assert abs(err_colour[2]) < 3 * np.sqrt(est.cov_hand_eye[2, 2]) < rho
    # the translation is not touched, the report says what was composed
    np.testing.assert_allclose(est.T_hand_camera[:3, 3], depth.T_hand_camera[:3, 3])
    reg = est.hand_eye_observability["colour_depth_registration"]
    assert reg["rotation_rad"][2] == pytest.approx(cm["values"][j])
    assert "colour_depth_registration" not in depth.hand_eye_observability
    # cameras.csv's poses: the colour camera's, composed with the same registration as the hand-eye, so that
    # T_world_camera == T_world_base @ T_base_hand @ T_hand_camera holds up to the graph's arm-prior residual
    np.testing.assert_allclose(est.T_depth_colour[:3, :3], matrix_from_rotvec(np.asarray(reg["rotation_rad"])))
    colour_cams = est.T_world_colour_camera()
    T_hand_depth = est.T_hand_camera @ invert(est.T_depth_colour)
    arm = {c.id: est.T_world_base[c.station] @ c.T_base_hand for c in scene.captures}

    def miss_rad(T_a, T_b):
        return np.array([np.linalg.norm(rotvec_from_matrix(invert(T_a[i])[:3, :3] @ T_b[i][:3, :3])) for i in sorted(T_b)])

    via_colour = miss_rad({i: T @ est.T_hand_camera for i, T in arm.items()}, colour_cams)
    via_depth = miss_rad({i: T @ T_hand_depth for i, T in arm.items()}, est.T_world_camera)
    mixed = miss_rad({i: T @ est.T_hand_camera for i, T in arm.items()}, est.T_world_camera)
    np.testing.assert_allclose(via_colour, via_depth, atol=1e-9)  # the arm-prior residual, in either camera
    assert np.median(via_colour) < 0.3 * rho < 0.7 * rho < np.median(mixed)  # depth poses beside a colour hand-eye
    # against the true colour cameras (the depth camera's turned by the planted roll) the colour poses win
    true_colour = {i: T @ _turn(rho) for i, T in scene.truth_T_world_camera.items()}
    assert np.median(miss_rad(true_colour, colour_cams)) < 0.3 * rho < 0.7 * rho < np.median(miss_rad(true_colour, est.T_world_camera))
    # what uses the depth clouds keeps the graph's poses: the depth poses and the codes are those of the run without
    # the colour hand-eye (so qr_map.csv and the fused map.ply do not change); without it cameras.csv is the graph's
    for i, T in depth.T_world_camera.items():
        np.testing.assert_array_equal(est.T_world_camera[i], T)
    assert qr_map_csv_text(est.landmarks) == qr_map_csv_text(depth.landmarks)
    np.testing.assert_array_equal(depth.T_depth_colour, np.eye(4))
    for i, T in depth.T_world_colour_camera().items():
        np.testing.assert_array_equal(T, depth.T_world_camera[i])


def _turn(rho: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = matrix_from_rotvec(np.array([0.0, 0.0, rho]))
    return T


def test_colour_camera_poses_round_trip_and_their_covariance_turns_by_the_adjoint():
    """colour -> depth -> colour with a planted T_depth_colour, and the covariance against the exact composition."""
    rng = np.random.default_rng(21)
    D = se3_exp(np.array([0.002, -0.001, 0.0015, 0.01, -0.004, 0.002]))  # a registration with a translation too
    T_world_depth = {i: se3_exp(rng.normal(size=6)) for i in range(5)}
    T_world_colour = cf.colour_camera_poses(T_world_depth, D)
    for i, T in T_world_depth.items():
        np.testing.assert_allclose(T_world_colour[i], T @ D, atol=1e-12)
        assert not np.allclose(T_world_colour[i], T, atol=1e-4)
    back = cf.depth_camera_poses(T_world_colour, D)
    for i, T in T_world_depth.items():
        np.testing.assert_allclose(back[i], T, atol=1e-12)
    np.testing.assert_allclose(cf.colour_camera_poses(cf.depth_camera_poses(T_world_colour, D), D)[3], T_world_colour[3], atol=1e-12)
    # covariance: T_world_depth Exp(xi) D = T_world_colour Exp(xi_colour), sampled
    L = rng.normal(size=(6, 6)) * 1e-3
    cov_depth = L @ L.T
    T_d, T_c = T_world_depth[0], T_world_colour[0]
    xi = rng.multivariate_normal(np.zeros(6), cov_depth, size=4000)
    xi_c = np.array([se3_log(invert(T_c) @ T_d @ se3_exp(x) @ D) for x in xi])
    predicted = cf.colour_camera_covariance(cov_depth, D)
    np.testing.assert_allclose(predicted, np.cov(xi_c.T), atol=0.05 * np.max(np.abs(predicted)))
    assert not np.allclose(predicted, cov_depth, atol=1e-3 * np.max(np.abs(cov_depth)))
    # the registration's own variance goes onto the rotation block only; the responses turn by the same adjoint
    cov_reg = np.diag([1e-8, 2e-8, 3e-8])
    with_reg = cf.colour_camera_covariance(cov_depth, D, cov_reg)
    np.testing.assert_allclose(with_reg - predicted, np.block([[cov_reg, np.zeros((3, 3))], [np.zeros((3, 6))]]), atol=1e-18)
    B = rng.normal(size=(6, 2))
    np.testing.assert_allclose(cf.colour_camera_responses({0: B}, D)[0] @ np.ones(2),
                               se3_log(invert(T_c) @ T_d @ se3_exp(1e-6 * B @ np.ones(2)) @ D) / 1e-6, atol=1e-5)


def test_the_roll_is_dropped_where_the_hand_never_turns():
    """Without hand turns the ICP edges cannot hold the depth camera's roll: the colour roll is left to the prior."""
    scene = make_scene(seed=2, n_stations=1, captures_per_station=12, n_landmarks=6, max_tilt_rad=0.0, max_roll_rad=0.0)
    est = refine_graph(scene.captures, scene.stations, scene.T_hand_camera_nominal, scene.qr, scene.edges,
                       BackendConfig(camera_model_parameters=NAMES))
    assert "registration_roll_rad" not in est.camera_model["names"]
    assert any(w.startswith("camera model: dropped registration_roll_rad") for w in est.warnings), est.warnings
    reg = est.hand_eye_observability["colour_depth_registration"]
    assert reg["rotation_rad"][2] == 0.0  # no roll column: the colour camera's roll is the depth camera's


def test_colour_pose_covariance_with_cross_terms_matches_monte_carlo_of_the_exact_composition():
    """``ColourCameraTerms``: a depth pose correlated with the camera model, composed exactly, sampled."""
    rng = np.random.default_rng(12)
    n_k = len(NAMES)
    L = rng.normal(size=(6 + n_k, 6 + n_k)) * np.concatenate([[2e-3] * 6, [1e-3] * n_k])[:, None]
    cov = L @ L.T
    T_world_depth = se3_exp(np.array([0.3, -1.0, 0.2, 0.4, 0.1, 0.9]))
    k_hat = np.array([0.002, 0.003, -0.004, 0.002])
    colour = cf.colour_hand_eye(NAMES, k_hat, 0.0025, 0.001)
    T_world_colour = T_world_depth @ colour.T_depth_colour
    terms = cf.ColourCameraTerms(colour.G, colour.split_variance_rad2, cov[6:, 6:], {0: cov[:6, 6:]})
    errs = []
    for s in rng.multivariate_normal(np.zeros(6 + n_k), cov, size=20000):
        D = np.eye(4)
        D[:3, :3] = matrix_from_rotvec(colour.G @ (k_hat + s[6:]))
        errs.append(se3_log(invert(T_world_colour) @ T_world_depth @ se3_exp(s[:6]) @ D))
    sampled = np.cov(np.array(errs).T)
    predicted = terms.covariance(0, cov[:6, :6], colour.T_depth_colour) - np.diag(np.r_[colour.split_variance_rad2, 0, 0, 0])
    np.testing.assert_allclose(predicted, sampled, atol=0.05 * np.max(np.abs(sampled)))
    # without the cross terms it is the old sum (a camera missing from ``cross``)
    own = colour.G @ cov[6:, 6:] @ colour.G.T + np.diag(colour.split_variance_rad2)
    np.testing.assert_allclose(terms.covariances({1: cov[:6, :6]}, colour.T_depth_colour)[1],
                               cf.colour_camera_covariance(cov[:6, :6], colour.T_depth_colour, own), atol=1e-15)


def test_colour_poses_roll_is_not_the_depth_roll_plus_the_registrations():
    """The colour rays fix the colour camera's roll: its sigma is well below the depth pose's and the registration's
    summed (they are anti-correlated), and the colour poses' roll errors are within it on a planted 6 mrad roll."""
    rho = 0.006
    scene, qr = _rolled_scene(rho)
    est = refine_graph(scene.captures, scene.stations, scene.T_hand_camera_nominal, qr, scene.edges,
                       BackendConfig(camera_model_parameters=NAMES))
    assert est.colour_camera_terms is not None and set(est.colour_camera_terms.cross) == set(est.cov_world_camera)
    per_unit = est.sensor_consider["hand_eye_error_per_unit"]  # what benchmarks.consider_check multiplies
    assert set(per_unit) == set(est.sensor_consider["parameters"]) and all(len(v) == 6 for v in per_unit.values())
    new = est.cov_world_colour_camera()
    summed = cf.colour_camera_covariances(est.cov_world_camera, est.T_depth_colour, est.cov_depth_colour_rad2)
    ratio = [np.sqrt(new[i][2, 2] / summed[i][2, 2]) for i in new]
    assert np.median(ratio) < 0.7, np.median(ratio)
    assert min(np.linalg.eigvalsh(c).min() for c in new.values()) > 0
    cams = est.T_world_colour_camera()
    z2 = [se3_log(invert(T) @ scene.truth_T_world_camera[i] @ _turn(rho))[2] ** 2 / new[i][2, 2] for i, T in cams.items()]
    assert 0.1 < np.mean(z2) < 3.0, np.mean(z2)


def test_hand_eye_error_per_unit_is_the_considered_share_of_the_colour_hand_eye_covariance():
    """sum_k sigma_k^2 r_k r_k^T of the reported responses is what the consider step adds to hand_eye.yaml's covariance."""
    scene, qr = _rolled_scene(0.006)
    args = (scene.captures, scene.stations, scene.T_hand_camera_nominal, qr, scene.edges)
    on = refine_graph(*args, BackendConfig(camera_model_parameters=NAMES))
    off = refine_graph(*args, BackendConfig(camera_model_parameters=NAMES, consider_sensor_errors=False))
    np.testing.assert_allclose(on.T_hand_camera, off.T_hand_camera, atol=1e-12)
    sigmas = on.sensor_consider["parameters"]
    R = np.column_stack([np.asarray(on.sensor_consider["hand_eye_error_per_unit"][n]) * s for n, s in sigmas.items()])
    added = on.cov_hand_eye - off.cov_hand_eye
    np.testing.assert_allclose(added, R @ R.T, atol=1e-3 * np.max(np.abs(added)))
    assert np.trace(added) > 0.1 * np.trace(off.cov_hand_eye)


def test_scale_free_frame_keeps_the_colour_rotation_covariances():
    """A scale turns nothing: the scale-free frame's colour hand-eye and colour cameras have exactly the reported
    rotation covariances (both composed with the registration, cross terms included), only the translations change."""
    from posegraph_map.stages.report import colour_camera_frame

    scene, qr = _rolled_scene(0.006)
    est = refine_graph(scene.captures, scene.stations, scene.T_hand_camera_nominal, qr, scene.edges,
                       BackendConfig(camera_model_parameters=NAMES))
    sf = est.scale_free
    assert sf is not None and sf.colour_camera_terms is not None
    scale = np.max(np.abs(est.cov_hand_eye[:3, :3]))
    np.testing.assert_allclose(sf.cov_hand_eye[:3, :3], est.cov_hand_eye[:3, :3], atol=1e-9 * scale)
    assert not np.allclose(sf.cov_hand_eye[3:, 3:], est.cov_hand_eye[3:, 3:], rtol=1e-3)
    reported = est.cov_world_colour_camera()
    free = colour_camera_frame(sf, est).cov_world_camera
    for i, c in reported.items():
        np.testing.assert_allclose(free[i][:3, :3], c[:3, :3], atol=1e-9 * np.max(np.abs(c[:3, :3])))
