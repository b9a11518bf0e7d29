"""Covariances in the identifiable frame (backend/identifiable.py) and station covariances with the consider share."""

from __future__ import annotations


import numpy as np

from posegraph_map.backend.config import BackendConfig
from posegraph_map.backend.graph import refine_graph
from posegraph_map.backend.identifiable import IdentifiableFrame
from posegraph_map.evaluation import MappedCode, _Estimate, _held_fixed, _z2_axes
from posegraph_map.geometry import invert, make_T, se3_exp, se3_log
from posegraph_map.testing.graph_scene import make_scene, read_with_depth_scale

FAST = dict(variance_components=False, outlier_refit_rounds=0, camera_model=False)  # every sensor error considered


def _solve(scene, qr=None, edges=None, **kw):
    return refine_graph(scene.captures, scene.stations, scene.T_hand_camera_nominal, scene.qr if qr is None else qr,
                        scene.edges if edges is None else edges, BackendConfig(**{**FAST, **kw}))


def _pure_translation_scene():
    # every capture with the same camera orientation: the hand-eye translation is a rigid shift of the whole map
    return make_scene(seed=1, n_stations=1, captures_per_station=14, n_landmarks=6, max_tilt_rad=0.0, max_roll_rad=0.0)


def test_a_hand_that_never_turns_gets_covariances_with_the_hand_eye_translation_held_and_its_response_is_a_rigid_shift():
    scene = _pure_translation_scene()
    result = _solve(scene)
    frame = result.identifiable
    assert isinstance(frame, IdentifiableFrame)
    assert frame.directions == ["translation along camera x", "translation along camera y", "translation along camera z"]
    # a hand-eye error xi (tangent of T_hand_camera) moves every camera by R_world_camera xi_t and every code with it
    xi = np.array([0.0, 0.0, 0.0, 1e-3, -2e-3, 0.5e-3])
    c = frame.functionals.T @ xi
    R_wc = next(iter(result.T_world_camera.values()))[:3, :3]
    for key, B in frame.response_landmarks.items():
        np.testing.assert_allclose(B @ c, R_wc @ xi[3:], atol=2e-5)
    for cid, B in frame.response_cameras.items():
        np.testing.assert_allclose(B @ c, np.concatenate([np.zeros(3), xi[3:]]), atol=2e-5)
    np.testing.assert_allclose(frame.functionals.T @ frame.response_hand_eye, np.eye(3), atol=1e-9)
    # the full covariances carry the 20 mm prior of that shift; held, what the scan determined is left
    for lm in result.landmarks:
        full = np.sqrt(np.diag(lm.cov_world))
        held = np.sqrt(np.diag(frame.cov_landmarks[lm.key]))
        assert np.all(full > 0.015) and np.all(held < 0.005)
    # the held hand-eye axes keep next to nothing of their variance; its rotation keeps what the data say
    assert np.all(np.diag(frame.cov_hand_eye)[3:] < 1e-6 * np.diag(result.cov_hand_eye)[3:])
    np.testing.assert_allclose(frame.cov_hand_eye[:3, :3], result.cov_hand_eye[:3, :3], rtol=0.05)


def test_held_covariances_are_those_of_the_graph_solved_with_that_translation_known():
    """Schur complement and held consider share against the same graph given a 1 um hand-eye translation prior."""
    scene = _pure_translation_scene()
    frame = _solve(scene).identifiable
    known = _solve(scene, hand_eye_sigma_translation_m=1e-6)
    def close(a, b):  # every element within 2 % of the scale sqrt(b_ii b_jj)
        d = 1.0 / np.sqrt(np.diag(b))
        return np.max(np.abs((a - b) * np.outer(d, d))) < 0.02

    assert all(close(frame.cov_landmarks[lm.key], lm.cov_world) for lm in known.landmarks)
    assert all(close(frame.cov_world_camera[cid], cov) for cid, cov in known.cov_world_camera.items())
    # without the consider share the two differ: the test sees the held sensitivities, not only the marginals
    plain = _solve(scene, hand_eye_sigma_translation_m=1e-6, consider_sensor_errors=False)
    lm = plain.landmarks[0]
    assert np.trace(frame.cov_landmarks[lm.key]) > 1.5 * np.trace(lm.cov_world)


def test_a_hand_that_turns_has_no_identifiable_frame():
    result = _solve(make_scene(seed=3, n_stations=1, captures_per_station=12, n_landmarks=6))
    assert result.hand_eye_observability["unobservable"] == []
    assert result.identifiable is None


def test_the_evaluation_moves_the_estimate_by_its_response_to_the_true_hand_eye_and_uses_the_held_covariances():
    R = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])  # camera looking along +y world
    X_est = make_T(np.diag([-1.0, -1.0, 1.0]), [0.0, 0.055, -0.065])
    X_true = X_est @ se3_exp(np.array([0.002, -0.001, 0.0, 0.004, -0.003, 0.002]))
    xi = se3_log(invert(X_est) @ X_true)
    shift = R @ xi[3:]  # where the map would be had the translation been known
    F = np.vstack([np.zeros((3, 3)), np.eye(3) / 0.02])
    B_shift = R @ np.eye(3) * 0.02  # metres per unit of c = F^T xi
    frame = IdentifiableFrame(["translation along camera x", "translation along camera y", "translation along camera z"], F,
                              np.diag([1e-8, 1e-8, 1e-8, 0.0, 0.0, 0.0]), np.vstack([np.zeros((3, 3)), 0.02 * np.eye(3)]))
    p_true, W_true = np.array([0.1, 0.7, 0.3]), make_T(R, [0.1, 0.2, 0.3])
    p_est, W_est = p_true - shift, make_T(R, W_true[:3, 3] - shift)
    frame.cov_landmarks["A"] = 1e-6 * np.eye(3)
    frame.response_landmarks["A"] = B_shift
    frame.p_landmarks["A"] = p_est
    frame.cov_world_camera[0] = 1e-6 * np.eye(6)
    frame.response_cameras[0] = np.vstack([np.zeros((3, 3)), 0.02 * np.eye(3)])
    est = _Estimate([MappedCode("A", p_est, 1.0 * np.eye(3), "A"), MappedCode("B", p_est, np.eye(3), "B")], {0: W_est},
                    {0: np.eye(6)}, {}, {}, None, np.diag([2e-8, 2e-8, 2e-8, 4e-4, 4e-4, 4e-4]))
    held = _held_fixed(est, frame, X_est, X_true)
    assert [c.text for c in held.codes] == ["A"]  # a code the frame does not know is left out, not compared wrongly
    np.testing.assert_allclose(held.codes[0].p_world, p_true, atol=1e-12)
    np.testing.assert_allclose(held.codes[0].cov_world, 1e-6 * np.eye(3))
    np.testing.assert_allclose(held.T_world_camera[0], W_true, atol=1e-12)
    np.testing.assert_allclose(held.xi_hand_eye[3:], 0.0, atol=1e-12)  # the held part of the hand-eye error is gone ...
    np.testing.assert_allclose(held.xi_hand_eye[:3], xi[:3], atol=1e-12)  # ... its rotation error is kept
    z2 = _z2_axes(held.xi_hand_eye[None, :], np.diag(held.cov_hand_eye)[None, :], np.diag(held.cov_hand_eye_reported)[None, :])
    assert z2[3:] == [None, None, None] and None not in z2[:3] and z2[0] > 0


def test_station_covariances_carry_the_sensor_errors_and_cover_a_planted_one():
    scene = make_scene(seed=4, n_stations=2, captures_per_station=10, n_landmarks=8, icp_neighbours=2)
    s = 0.004  # one prior sigma of the depth scale
    qr_bad, edges_bad = read_with_depth_scale(scene, s)
    only_depth = dict(consider_sigma_focal_scale=1e-12, consider_sigma_principal_point_rad=1e-12, consider_sigma_k1=1e-12,
                      consider_sigma_registration_rad=1e-12, consider_sigma_registration_m=1e-12)
    clean = _solve(scene, **only_depth)
    bad = _solve(scene, qr_bad, edges_bad, **only_depth)
    plain = _solve(scene, consider_sensor_errors=False)
    xi = se3_log(invert(clean.T_world_base[1]) @ bad.T_world_base[1])
    added = clean.cov_world_base[1] - plain.cov_world_base[1]
    lam, V = np.linalg.eigh(added)
    predicted = V[:, -1] * np.sqrt(lam[-1])  # rank one: sigma^2 s s^T
    assert np.linalg.norm(xi[3:]) > 2e-4  # the planted error moves the station (sub-mm on this small wall) ...
    assert min(np.linalg.norm(xi - predicted), np.linalg.norm(xi + predicted)) < 0.1 * np.linalg.norm(xi) + 2e-5
    assert xi @ np.linalg.solve(clean.cov_world_base[1], xi) < 3.0  # ... and the station's covariance covers it
    assert np.all(np.diag(clean.cov_world_base[1]) > np.diag(plain.cov_world_base[1]))
    assert clean.sensor_consider["station_added_sigma_median_m"] > 0
    assert not np.any(clean.cov_world_base[0])  # the fixed station stays exact


def test_report_json_gives_the_held_sigmas_of_each_code_in_millimetres():
    from posegraph_map.stages.report import identifiable_summary

    assert identifiable_summary(None) is None
    scene = _pure_translation_scene()
    result = _solve(scene)
    summary = identifiable_summary(result.identifiable)
    assert summary["held_fixed"] == result.identifiable.directions
    lm = result.landmarks[0]
    np.testing.assert_allclose(summary["code_sigma_mm_xyz"][lm.key], np.sqrt(np.diag(result.identifiable.cov_landmarks[lm.key])) * 1e3)
    assert max(summary["code_sigma_mm_xyz"][lm.key]) < min(np.sqrt(np.diag(lm.cov_world))) * 1e3  # held: smaller than as reported


def test_the_scale_free_frame_removes_the_common_scale_share_and_keeps_the_held_hand_eye_held():
    from posegraph_map.backend.identifiable import ScaleFreeFrame

    for scene in (make_scene(seed=3, n_stations=1, captures_per_station=12, n_landmarks=6), _pure_translation_scene()):
        result = _solve(scene)
        sf = result.scale_free
        assert isinstance(sf, ScaleFreeFrame) and sf.scale_sigma > 0
        base = result.identifiable
        o = sf.origin_m
        for lm in result.landmarks:
            ref = lm.cov_world if base is None else base.cov_landmarks[lm.key]
            g = (lm.p_world - o) / np.linalg.norm(lm.p_world - o)
            # less variance along the scale's direction, and no more in total, than before the scale was removed
            assert g @ sf.cov_landmarks[lm.key] @ g < g @ ref @ g
            assert np.trace(sf.cov_landmarks[lm.key]) <= np.trace(ref) * (1 + 1e-9)
        if base is not None:  # the held hand-eye translation stays held
            assert np.all(np.diag(sf.cov_hand_eye)[3:] < 1e-6 * np.diag(result.cov_hand_eye)[3:])
