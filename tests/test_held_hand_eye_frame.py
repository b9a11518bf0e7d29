"""The identifiable frame with the held hand-eye directions removed (evaluation.HeldHandEye)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from posegraph_map.backend.identifiable import IdentifiableFrame
from posegraph_map.evaluation import (
    HeldHandEye, MappedCode, held_removed_hand_eye, qr_accuracy, rigid_follow, without_base_z_gauge,
    without_unobservable_scale,
)
from posegraph_map.geometry import Rx, Rz, adjoint, invert, make_T, se3_exp, se3_log, transform_points
from posegraph_map.session import QRTruth

R_LOOK = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])  # camera z along +y world, camera y down
SIGMA_PRIOR_M = 0.02
TRANSLATION_NAMES = ("translation along camera x", "translation along camera y", "translation along camera z")


def _translation_functionals(axes=(0, 1, 2)) -> np.ndarray:
    """As ``backend.identifiable.functionals`` gives them for held translations: ``c = xi_t / sigma_prior``."""
    return np.column_stack([np.eye(6)[:, 3 + a] / SIGMA_PRIOR_M for a in axes])


def _wall(rng, n_codes=12, n_cams=20, turn_rad=0.0):
    """A fixed base off the world origin, codes on a wall, cameras ``T_world_hand X``; ``turn_rad``: the hand's
    orientation varies by up to this much about the world x axis (0: one orientation, a pure-translation motion)."""
    T_wb = make_T(Rz(0.4), np.array([1.0, -0.5, 0.0]))
    codes = [QRTruth(f"C{k}", 0.05, p, np.array([0.0, -1.0, 0.0]))
             for k, p in enumerate(np.c_[rng.uniform(-1, 1, n_codes), np.full(n_codes, 0.8), rng.uniform(0, 1.5, n_codes)])]
    X = make_T(Rz(np.pi), [0.0, 0.055, -0.065])
    hands = {}
    for i in range(n_cams):
        R = Rx(rng.uniform(-turn_rad, turn_rad)) @ R_LOOK @ X[:3, :3].T
        hands[i] = make_T(R, np.array([rng.uniform(-1, 1), 0.3, rng.uniform(0.2, 1.3)]))
    return T_wb, codes, hands, X


def _estimate(rng, codes, hands, X_true, delta_t, noise_m=0.0003):
    """What an estimator holding the hand-eye at ``X_true exp(0, delta_t)`` (its held directions at a wrong nominal)
    reports: every camera ``T_world_hand X_est``, every code where those cameras put it (moved with them), noisy."""
    X_est = X_true @ se3_exp(np.concatenate([np.zeros(3), delta_t]))
    cams_true = {i: T @ X_true for i, T in hands.items()}
    cams_est = {i: T @ X_est for i, T in hands.items()}
    shift = np.mean([cams_est[i][:3, 3] - cams_true[i][:3, 3] for i in hands], axis=0)
    est = [MappedCode(c.text, c.center_world + shift + rng.normal(0, noise_m, 3)) for c in codes]
    return X_est, cams_true, cams_est, est


def test_a_planted_hand_eye_translation_on_a_hand_that_never_turns_is_removed_with_the_held_directions_and_only_then():
    rng = np.random.default_rng(21)
    T_wb, codes, hands, X = _wall(rng)
    delta = np.array([-0.0039, -0.0017, -0.0028])  # seed 0 of `degenerate`: the nominal's offset
    X_est, cams_true, cams_est, est = _estimate(rng, codes, hands, X, delta)
    held = HeldHandEye(TRANSLATION_NAMES, _translation_functionals())
    plain = without_base_z_gauge(est, codes, cams_est, cams_true, T_wb)
    out = without_base_z_gauge(est, codes, cams_est, cams_true, T_wb, held=held)
    assert plain["camera_position_median_mm"] > 1.5 and plain["qr_rmse_mm"] > 1.5  # the gauge alone cannot remove it
    assert out["camera_position_median_mm"] < 0.05
    assert out["qr_rmse_mm"] < 1.5 * 0.3 * np.sqrt(3)  # the codes' own noise is all that is left
    assert [d["name"] for d in out["held_hand_eye_directions"]] == list(TRANSLATION_NAMES)
    # what was removed is the planted offset, up to its share along the base's z axis, which the gauge's shift keeps
    R_wc = cams_est[0][:3, :3]  # every camera's, the hand never turns
    removed_world = R_wc @ np.array(out["removed_held_hand_eye_translation_mm"]) * 1e-3
    planted_world = R_wc @ delta
    z_base = T_wb[:3, 2]
    np.testing.assert_allclose(removed_world - z_base * (removed_world @ z_base),
                               -(planted_world - z_base * (planted_world @ z_base)), atol=2e-5)
    # the scale-free frame removes it too, and the scale it finds is none
    free = without_unobservable_scale(est, codes, cams_est, cams_true, T_wb, held=held)
    assert free["camera_position_median_mm"] < 0.05 and abs(free["removed_scale_percent"]) < 0.01
    # the hand-eye is scored with the held coordinates removed: nothing is left of a pure translation error
    X_left = held_removed_hand_eye(X_est, X, held)
    assert np.linalg.norm(X_left[:3, 3] - X[:3, 3]) < 1e-9
    np.testing.assert_allclose(X_left[:3, :3], X_est[:3, :3], atol=1e-12)


def test_only_the_held_directions_are_removed():
    rng = np.random.default_rng(22)
    T_wb, codes, hands, X = _wall(rng)
    delta = np.array([0.004, 0.0, 0.0])  # along camera x only
    _, cams_true, cams_est, est = _estimate(rng, codes, hands, X, delta)
    held_y = HeldHandEye(TRANSLATION_NAMES[1:2], _translation_functionals((1,)))  # camera y held, the error is along x
    out = without_base_z_gauge(est, codes, cams_est, cams_true, T_wb, held=held_y)
    assert out["camera_position_median_mm"] > 1.5  # an error along a direction the estimator did not hold stays
    assert abs(out["removed_held_hand_eye_translation_mm"][1]) < 0.05
    held_x = HeldHandEye(TRANSLATION_NAMES[:1], _translation_functionals((0,)))
    assert without_base_z_gauge(est, codes, cams_est, cams_true, T_wb, held=held_x)["camera_position_median_mm"] < 0.05


def test_without_held_directions_the_frame_is_the_gauge_alone():
    rng = np.random.default_rng(23)
    T_wb, codes, hands, X = _wall(rng)
    G = T_wb @ make_T(Rz(np.radians(0.2)), [0.0, 0.0, 0.002]) @ invert(T_wb)
    cams_true = {i: T @ X for i, T in hands.items()}
    cams_est = {i: G @ T for i, T in cams_true.items()}
    est = [MappedCode(c.text, transform_points(G, c.center_world) + rng.normal(0, 3e-4, 3)) for c in codes]
    a = without_base_z_gauge(est, codes, cams_est, cams_true, T_wb)
    b = without_base_z_gauge(est, codes, cams_est, cams_true, T_wb, held=None)
    assert a == b and "held_hand_eye_directions" not in a
    # with held directions and no hand-eye error, the gauge found is the same and nothing is removed
    c = without_base_z_gauge(est, codes, cams_est, cams_true, T_wb, held=HeldHandEye(TRANSLATION_NAMES, _translation_functionals()))
    assert abs(c["removed_rotation_about_base_z_deg"] - a["removed_rotation_about_base_z_deg"]) < 1e-4
    assert abs(c["removed_shift_along_base_z_mm"] - a["removed_shift_along_base_z_mm"]) < 1e-3
    assert np.max(np.abs(c["removed_held_hand_eye_translation_mm"])) < 1e-3


def test_a_hand_that_turns_moves_the_cameras_by_different_amounts_and_the_map_follows_them_rigidly():
    rng = np.random.default_rng(24)
    T_wb, codes, hands, X = _wall(rng, turn_rad=np.radians(20.0))
    held = HeldHandEye(TRANSLATION_NAMES, _translation_functionals())
    # first order: a camera at T_world_hand X exp(G c) moved by R_world_camera G_t c
    c = np.array([0.1, -0.2, 0.05])
    for T in hands.values():
        moved = T @ X @ se3_exp(held.generator @ c)
        np.testing.assert_allclose(moved[:3, 3] - (T @ X)[:3, 3], (T @ X)[:3, :3] @ (held.generator[3:] @ c), atol=1e-12)
    # rigid_follow: a planted small rigid motion of the cameras is found and moves any point as it should
    C = np.array([(T @ X)[:3, 3] for T in hands.values()])
    omega, v = np.array([1e-3, -2e-3, 0.5e-3]), np.array([2e-3, 0.0, -1e-3])
    D = np.cross(omega, C - C.mean(axis=0)) + v
    w, t, centre = rigid_follow(C, D)
    np.testing.assert_allclose(w, omega, atol=1e-12)
    np.testing.assert_allclose(t, v, atol=1e-12)


def test_conventions_round_trip_from_the_graphs_depth_hand_eye_to_the_colour_one():
    """``from_frame`` turns functionals of the depth hand-eye's tangent into the colour's: the same held coordinates
    for the same physical change, and removing them leaves none, in either tangent."""
    rng = np.random.default_rng(25)
    F_depth = _translation_functionals((0, 2))
    frame = IdentifiableFrame(["translation along camera x", "translation along camera z"], F_depth,
                              np.eye(6), np.zeros((6, 2)))
    D = make_T(Rz(0.01) @ Rx(-0.02), [0.015, -0.001, 0.002])  # T_depth_colour: registration off by mm and a degree
    held = HeldHandEye.from_frame(frame, D)
    assert held.names == ("translation along camera x", "translation along camera z")
    X_depth = make_T(Rz(np.pi), [0.0, 0.055, -0.065])
    xi_depth = np.concatenate([rng.normal(0, 0.01, 3), rng.normal(0, 0.005, 3)])
    # the same physical change seen as the colour hand-eye's: X_depth exp(xi_d) D = (X_depth D) exp(xi_c)
    xi_colour = se3_log(invert(X_depth @ D) @ X_depth @ se3_exp(xi_depth) @ D)
    np.testing.assert_allclose(xi_colour, adjoint(invert(D)) @ xi_depth, atol=1e-4)  # first order
    np.testing.assert_allclose(held.functionals.T @ (adjoint(invert(D)) @ xi_depth), F_depth.T @ xi_depth, atol=1e-12)
    np.testing.assert_allclose(held.functionals.T @ held.generator, np.eye(2), atol=1e-12)
    # a held translation of the depth hand-eye is a pure translation of the colour one: no turn is removed
    np.testing.assert_allclose(held.generator[:3], 0.0, atol=1e-15)
    moved = X_depth @ se3_exp(np.concatenate([np.zeros(3), F_depth[3:] @ np.linalg.inv(F_depth.T @ F_depth) @ [1.0, 0.5]])) @ D
    np.testing.assert_allclose(moved, X_depth @ D @ se3_exp(held.generator @ [1.0, 0.5]), atol=1e-12)
    np.testing.assert_allclose(held.functionals.T @ held.removed_from(xi_colour), 0.0, atol=1e-12)
    assert HeldHandEye.from_frame(None) is None


@pytest.mark.parametrize("seed", [1, 2])
def test_the_estimators_own_frame_on_a_pure_translation_scene_removes_the_planted_hand_eye_offset(seed):
    """The graph of a hand that never turns (``testing.graph_scene``, a 5 mm hand-eye offset planted in the nominal)
    holds the translation; the frame built from what it reports takes the offset out of cameras and codes."""
    from posegraph_map.backend.config import BackendConfig
    from posegraph_map.backend.graph import refine_graph
    from posegraph_map.testing.graph_scene import make_scene

    # a quiet arm (0.2 mm, 0.02 deg per hand pose), so that what is left is small against the held offset
    scene = make_scene(seed=seed, n_stations=1, captures_per_station=14, n_landmarks=6, max_tilt_rad=0.0, max_roll_rad=0.0,
                       arm_sigma_translation_m=2e-4, arm_sigma_rotation_rad=np.radians(0.02))
    result = refine_graph(scene.captures, scene.stations, scene.T_hand_camera_nominal, scene.qr, scene.edges,
                          BackendConfig(variance_components=False, outlier_refit_rounds=0, camera_model=False))
    held = HeldHandEye.from_graph(result)
    assert held is not None and len(held.names) == 3
    assert len(held.ratios) == 3 and min(held.ratios) >= 0.95 and held.kept == ()
    codes = [MappedCode(lm.text, lm.p_world, lm.cov_world, lm.key) for lm in result.landmarks]
    truth = [QRTruth(t, 0.05, p, np.array([0.0, -1.0, 0.0])) for t, p in scene.truth_landmarks.items()]
    T_wb = scene.stations[0].T_world_base
    plain = without_base_z_gauge(codes, truth, result.T_world_camera, scene.truth_T_world_camera, T_wb)
    out = without_base_z_gauge(codes, truth, result.T_world_camera, scene.truth_T_world_camera, T_wb, held=held)
    offset_mm = np.linalg.norm(scene.T_hand_camera_nominal[:3, 3] - scene.truth_T_hand_camera[:3, 3]) * 1e3
    assert qr_accuracy(codes, truth)["rmse_mm"] > 0.5 * offset_mm  # the held nominal's offset is in the map
    assert plain["camera_position_median_mm"] > 1.0
    assert out["camera_position_median_mm"] < 0.2 * plain["camera_position_median_mm"]
    assert out["qr_rmse_mm"] < 0.4 * plain["qr_rmse_mm"]
    # as good as knowing the held translation: every camera and code moved by the true one's error, then the gauge
    xi = se3_log(invert(result.T_hand_camera) @ scene.truth_T_hand_camera)
    R_wc = next(iter(result.T_world_camera.values()))[:3, :3]
    oracle_cams = {i: T @ se3_exp(np.concatenate([np.zeros(3), xi[3:]])) for i, T in result.T_world_camera.items()}
    oracle_codes = [MappedCode(c.text, c.p_world + R_wc @ xi[3:]) for c in codes]
    oracle = without_base_z_gauge(oracle_codes, truth, oracle_cams, scene.truth_T_world_camera, T_wb)
    assert abs(out["qr_rmse_mm"] - oracle["qr_rmse_mm"]) < 0.15
    assert abs(out["camera_position_median_mm"] - oracle["camera_position_median_mm"]) < 0.15


@pytest.mark.parametrize("turn_deg", [0.0, 1e-5 * 180 / np.pi, 1e-3 * 180 / np.pi, 0.05])
def test_a_held_direction_along_the_base_z_axis_is_left_to_the_gauge_and_not_fitted_to_the_cameras_noise(turn_deg):
    """Camera y is the base's z axis here: holding it alone gives the fit a direction the gauge's shift already has
    (up to the hand's small turns). The held coordinate must not be fitted to 0.3 mm camera noise (review item 1:
    the truncation was relative to the projected singular values alone, and this removed ~390 m)."""
    rng = np.random.default_rng(26)
    T_wb, codes, hands, X = _wall(rng, turn_rad=np.radians(turn_deg))
    cams_true = {i: T @ X for i, T in hands.items()}
    cams_est = {i: make_T(T[:3, :3], T[:3, 3] + rng.normal(0, 3e-4, 3)) for i, T in cams_true.items()}
    est = [MappedCode(c.text, c.center_world + rng.normal(0, 3e-4, 3)) for c in codes]
    held_y = HeldHandEye(TRANSLATION_NAMES[1:2], _translation_functionals((1,)))
    plain = without_base_z_gauge(est, codes, cams_est, cams_true, T_wb)
    for frame in (without_base_z_gauge, without_unobservable_scale):
        out = frame(est, codes, cams_est, cams_true, T_wb, held=held_y)
        assert np.linalg.norm(out["removed_held_hand_eye_translation_mm"]) < 1.0
        assert abs(out["removed_shift_along_base_z_mm"]) < 1.0
        # nothing fitted to the noise: the cameras' figure is the gauge's own, not below it
        assert out["camera_position_median_mm"] > 0.9 * plain["camera_position_median_mm"]


def test_only_held_directions_the_data_left_near_their_prior_are_removed_and_their_ratios_are_recorded():
    """The graph holds a direction once its posterior sigma is above half the prior's; the frame removes only those
    left at >= HELD_RATIO_MIN of it (review item 2): a held x at 0.6 (the data carry 1.8x the prior's information
    there) is scored, y and z at 0.99 are removed; report.json records each ratio."""
    from types import SimpleNamespace

    from posegraph_map.evaluation import HELD_RATIO_MIN

    rng = np.random.default_rng(27)
    T_wb, codes, hands, X = _wall(rng)
    _, cams_true, cams_est, est = _estimate(rng, codes, hands, X, np.array([0.004, 0.0, 0.003]))
    frame = IdentifiableFrame(list(TRANSLATION_NAMES), _translation_functionals(), np.eye(6), np.zeros((6, 3)))
    g = SimpleNamespace(identifiable=frame, T_depth_colour=np.eye(4),
                        hand_eye_observability={"eigen_ratios": [0.01, 0.02, 0.03, 0.6, 0.99, 0.995], "threshold_ratio": 0.5})
    held = HeldHandEye.from_graph(g)
    assert HELD_RATIO_MIN == 0.95
    assert held.names == TRANSLATION_NAMES[1:] and held.ratios == (0.99, 0.995)
    assert held.kept == ((TRANSLATION_NAMES[0], 0.6),)
    out = without_base_z_gauge(est, codes, cams_est, cams_true, T_wb, held=held)
    assert out["camera_position_median_mm"] > 1.5  # the 4 mm along x stays in the figures (the gauge takes a share)
    assert out["held_hand_eye_directions"] == [{"name": n, "posterior_over_prior_sigma": r}
                                               for n, r in zip(TRANSLATION_NAMES[1:], (0.99, 0.995))]
    assert out["held_hand_eye_kept"] == [{"name": TRANSLATION_NAMES[0], "posterior_over_prior_sigma": 0.6}]
    # all near 1: all removed; none near 1: nothing removed (the gauge alone)
    g.hand_eye_observability["eigen_ratios"] = [0.01, 0.02, 0.03, 0.97, 0.99, 0.995]
    every = HeldHandEye.from_graph(g)
    assert every.names == TRANSLATION_NAMES
    assert without_base_z_gauge(est, codes, cams_est, cams_true, T_wb, held=every)["camera_position_median_mm"] < 0.05
    g.hand_eye_observability["eigen_ratios"] = [0.01, 0.02, 0.03, 0.6, 0.7, 0.8]
    assert HeldHandEye.from_graph(g) is None


def test_a_held_translation_is_not_scored_and_the_row_gives_the_removed_translations_norm(monkeypatch):
    """Review items 3 and 4: with every translation held, ``hand_eye_identifiable.translation_mm`` is None ("held: not
    scored"), not a 0 that reads as a met target; the benchmark row has NaN there and the removed translation's norm."""
    from types import SimpleNamespace

    from benchmarks.metrics import _norm_mm, _number
    from posegraph_map.evaluation import identifiable_accuracy

    assert HeldHandEye(TRANSLATION_NAMES, _translation_functionals()).holds_translation
    assert not HeldHandEye(TRANSLATION_NAMES[:2], _translation_functionals((0, 1))).holds_translation
    X_id = make_T(Rz(np.pi), [0.0, 0.055, -0.065])
    X_est = X_id @ se3_exp(np.array([0.0, 0.0, 0.001, 0.004, -0.002, 0.003]))
    fake = SimpleNamespace(stations={}, has_joints=True)
    truth = SimpleNamespace(arm_yaml="arm.yaml", T_hand_camera=X_id)
    import posegraph_map.evaluation as ev
    import posegraph_map.kinematics as kin

    monkeypatch.setattr(ev, "identifiable_hand_eye", lambda X, arm_nominal, arm_true: X)  # no last-joint error
    monkeypatch.setattr(kin, "load_arm", lambda path: None)
    fake.load_arm = lambda: None
    every = identifiable_accuracy(fake, truth, [], {}, X_est, held=HeldHandEye(TRANSLATION_NAMES, _translation_functionals()))
    two = identifiable_accuracy(fake, truth, [], {}, X_est,
                                held=HeldHandEye(TRANSLATION_NAMES[:2], _translation_functionals((0, 1))))
    he = every["hand_eye_identifiable"]
    assert he["translation_mm"] is None and he["translation"] == "held: not scored"
    assert he["with_held_translation_mm"] > 5.0 and he["rotation_deg"] > 0.05  # the rotation is still scored
    assert np.isnan(_number(he["translation_mm"]))
    assert abs(two["hand_eye_identifiable"]["translation_mm"] - 3.0) < 0.05  # z's 3 mm is scored where z is not held
    assert _norm_mm([3.0, -4.0, 0.0]) == 5.0 and np.isnan(_norm_mm(None))


def test_the_report_scores_the_paper_method_in_the_same_held_frame_as_posegraph_map(monkeypatch):
    """Review item 12: ``stages.report.accuracy`` hands the graph's held directions (``HeldHandEye.from_graph``) to
    the identifiable frame of both methods, the same object for each."""
    from types import SimpleNamespace

    import posegraph_map.evaluation as ev
    import posegraph_map.paper_method as pm
    from posegraph_map.stages import report as stage

    frame = IdentifiableFrame(list(TRANSLATION_NAMES), _translation_functionals(), np.eye(6), np.zeros((6, 3)))
    g = SimpleNamespace(identifiable=frame, T_depth_colour=np.eye(4), landmarks=[], T_hand_camera=np.eye(4),
                        hand_eye_observability={"eigen_ratios": [0.01, 0.02, 0.03, 0.97, 0.99, 0.995], "threshold_ratio": 0.5},
                        T_world_colour_camera=lambda: {}, T_world_base={}, cov_world_base={}, scale_free=None)
    s = SimpleNamespace(T_hand_camera=np.eye(4), stations={})
    result = SimpleNamespace(graph=g, session=s, front_end={}, map_points=np.zeros((0, 3)),
                             config=SimpleNamespace(workers=1))  # both methods scored in this process
    truth = SimpleNamespace(wall_ply=__import__("pathlib").Path("/nonexistent.ply"), qr_codes=[], T_hand_camera=np.eye(4),
                            T_world_camera={})
    seen = []
    monkeypatch.setattr(pm, "paper_method", lambda session, fe: SimpleNamespace(qr_centres={}, T_world_camera={}))
    monkeypatch.setattr(pm, "merged_cloud", lambda fe, T, n: (np.zeros((0, 3)), None))
    for name in ("qr_accuracy", "pose_accuracy", "camera_accuracy"):
        monkeypatch.setattr(ev, name, lambda *a, **k: {})
    monkeypatch.setattr(ev, "identifiable_accuracy", lambda *a: seen.append(a[-1]) or {})
    monkeypatch.setattr(stage, "graph_sigma_consistency", lambda *a: {})
    monkeypatch.setattr(stage, "station_accuracy", lambda *a, **k: {})
    out = stage.accuracy(result, truth)
    assert set(out) == {"posegraph_map", "paper_method"} and len(seen) == 2
    assert seen[0].names == seen[1].names == TRANSLATION_NAMES
    np.testing.assert_array_equal(seen[0].functionals, seen[1].functionals)
    np.testing.assert_array_equal(seen[0].generator, seen[1].generator)
    # report.json carries the frame (review item 5): rebuilt from it, it removes the same
    again = HeldHandEye.from_json(json.loads(json.dumps(out["posegraph_map"]["held_hand_eye_frame"])))
    np.testing.assert_allclose(again.functionals, seen[0].functionals)
    np.testing.assert_allclose(again.generator, seen[0].generator)
    assert again.names == seen[0].names and again.ratios == seen[0].ratios
    g.identifiable = None  # nothing held: neither method's frame removes anything
    seen.clear()
    assert stage.accuracy(result, truth)["posegraph_map"]["held_hand_eye_frame"] is None
    assert seen == [None, None]


def test_a_run_that_holds_nothing_scores_exactly_as_the_gauge_alone():
    """Review item 12: nothing held (no frame, or every held direction too determined to remove) gives the figures of
    the frame as it was before held directions existed, key for key, in both frames."""
    from types import SimpleNamespace

    rng = np.random.default_rng(28)
    T_wb, codes, hands, X = _wall(rng, turn_rad=np.radians(10.0))
    _, cams_true, cams_est, est = _estimate(rng, codes, hands, X, np.array([0.002, -0.001, 0.001]))
    none = SimpleNamespace(identifiable=None, T_depth_colour=np.eye(4), hand_eye_observability={})
    frame = IdentifiableFrame(list(TRANSLATION_NAMES), _translation_functionals(), np.eye(6), np.zeros((6, 3)))
    weak = SimpleNamespace(identifiable=frame, T_depth_colour=np.eye(4),
                           hand_eye_observability={"eigen_ratios": [0.01, 0.02, 0.03, 0.6, 0.7, 0.8], "threshold_ratio": 0.5})
    for g in (none, weak):
        held = HeldHandEye.from_graph(g)
        assert held is None
        for fn in (without_base_z_gauge, without_unobservable_scale):
            before = fn(est, codes, cams_est, cams_true, T_wb)  # the call as it was before held directions
            after = fn(est, codes, cams_est, cams_true, T_wb, held=held)
            assert after == before and not any(k.startswith(("held", "with_held", "removed_held")) for k in after)
