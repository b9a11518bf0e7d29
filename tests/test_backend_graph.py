"""refine_graph on seeded synthetic scenes: accuracy, gauge, outliers, observability, association."""

from __future__ import annotations

import numpy as np
import pytest

from posegraph_map.backend.association import associate, triangulate_rays
from posegraph_map.backend.config import BackendConfig
from posegraph_map.backend.graph import CaptureInput, refine_graph
from posegraph_map.datatypes import Station
from posegraph_map.testing.graph_scene import make_scene
from posegraph_map.errors import InputError
from posegraph_map.geometry import invert, pose_error, se3_exp, se3_log


def _refine(scene, config: BackendConfig | None = None):
    return refine_graph(scene.captures, scene.stations, scene.T_hand_camera_nominal, scene.qr, scene.edges, config or BackendConfig())


def _nominal_T_world_camera(scene):
    stations = {s.id: s for s in scene.stations}
    return {c.id: stations[c.station].T_world_base @ c.T_base_hand @ scene.T_hand_camera_nominal for c in scene.captures}


def _landmark_errors_m(scene, landmarks) -> np.ndarray:
    return np.array([np.linalg.norm(lm.p_world - scene.truth_landmarks[lm.text]) for lm in landmarks])


@pytest.fixture(scope="module")
def scene():
    # 2 stations x 40 captures with varied rotations, 10 codes, arm noise 2 mm / 0.2 deg,
    # nominal hand-eye 5 mm / 1 deg off, station 1 about 3 cm / 0.6 deg off its nominal.
    return make_scene(seed=3, n_stations=2, captures_per_station=40, n_landmarks=10)


@pytest.fixture(scope="module")
def result(scene):
    return _refine(scene)


def test_recovers_hand_eye_and_beats_nominal_landmarks(scene, result):
    t_nominal, r_nominal = pose_error(scene.T_hand_camera_nominal, scene.truth_T_hand_camera)
    assert t_nominal == pytest.approx(0.005, abs=1e-6) and np.degrees(r_nominal) == pytest.approx(1.0, abs=1e-6)
    t_err, r_err = pose_error(result.T_hand_camera, scene.truth_T_hand_camera)
    assert t_err < 0.002
    assert np.degrees(r_err) < 0.2
    # The reported covariance is honest: the error is within ~3 sigma (6-dof Mahalanobis).
    xi = se3_log(invert(result.T_hand_camera) @ scene.truth_T_hand_camera)
    assert xi @ np.linalg.solve(result.cov_hand_eye, xi) < 22.5  # chi2(6) 99.9 %
    groups, _ = associate(scene.qr, _nominal_T_world_camera(scene), BackendConfig())
    nominal = np.array([np.linalg.norm(g.p_world_init - scene.truth_landmarks[g.text]) for g in groups])
    refined = _landmark_errors_m(scene, result.landmarks)
    assert len(result.landmarks) == len(groups) >= 8
    assert np.mean(refined) < 0.4 * np.mean(nominal)
    assert np.max(refined) < 0.006
    for lm in result.landmarks:
        assert lm.views >= 1 and lm.size_m == pytest.approx(0.05)
        assert np.all(np.linalg.eigvalsh(lm.cov_world) > 0)


def test_gauge_station_is_exactly_fixed_and_cost_decreases(scene, result):
    np.testing.assert_array_equal(result.T_world_base[0], scene.stations[0].T_world_base)
    t_err, _ = pose_error(result.T_world_base[1], scene.truth_T_world_base[1])
    t_nom, _ = pose_error(scene.stations[1].T_world_base, scene.truth_T_world_base[1])
    assert t_err < 0.3 * t_nom
    np.testing.assert_array_equal(result.cov_world_base[0], np.zeros((6, 6)))
    sigma_t = np.sqrt(np.diag(result.cov_world_base[1])[3:])
    assert np.all(sigma_t < 0.2 * scene.stations[1].sigma_translation_m)
    assert t_err < 4 * np.linalg.norm(sigma_t)
    costs = result.cost_per_iteration
    assert len(costs) >= 2 and costs[-1] < 0.1 * costs[0]
    assert all(b <= a + 1e-9 for a, b in zip(costs, costs[1:]))
    assert result.outliers == [] and result.flagged_captures == []
    for kind in ("arm", "qr_point", "icp", "station", "hand_eye"):
        assert kind in result.residuals
    assert 0.2 < result.residuals["arm"]["chi2_per_dof"] < 2.0  # arm noise is what the covariance says
    assert result.hand_eye_observability["unobservable"] == []
    cams = np.array([pose_error(result.T_world_camera[i], scene.truth_T_world_camera[i])[0] for i in result.T_world_camera])
    assert np.median(cams) < 0.003


def test_glitched_arm_pose_and_wrong_qr_are_flagged():
    scene = make_scene(seed=3, n_stations=2, captures_per_station=40, n_landmarks=10)
    glitch = 7  # 5 cm and 5 deg off
    scene.captures[glitch].T_base_hand = scene.captures[glitch].T_base_hand @ se3_exp(
        np.concatenate([np.full(3, np.radians(5) / np.sqrt(3)), np.full(3, 0.05 / np.sqrt(3))])
    )
    counts = np.bincount([o.capture_id for o in scene.qr])
    victim = int(np.argmax(counts))  # a capture that sees many codes, so the wrong one is identifiable
    wrong = next(k for k, o in enumerate(scene.qr) if o.capture_id == victim)
    scene.qr[wrong].p_camera = scene.qr[wrong].p_camera + np.array([0.05, 0.0, 0.0])
    result = _refine(scene)
    assert result.flagged_captures == [glitch]
    flagged_qr = [o for o in result.outliers if o["type"] == "qr_point"]
    assert [o["observation"] for o in flagged_qr] == [wrong]
    assert len(result.outliers) == 2 and all(o["whitened_error"] > 10 for o in result.outliers)
    # Robust kernels keep the rest of the solution intact.
    t_err, r_err = pose_error(result.T_hand_camera, scene.truth_T_hand_camera)
    assert t_err < 0.003 and np.degrees(r_err) < 0.2
    assert np.max(_landmark_errors_m(scene, result.landmarks)) < 0.008
    assert pose_error(result.T_world_camera[glitch], scene.truth_T_world_camera[glitch])[0] < 0.006
    # Both were down-weighted (noise x outlier_inflation) and the graph re-solved.
    assert all(o["down_weighted"] for o in result.outliers)
    assert [s["stage"] for s in result.solve_stages] == ["solve", "refit 1", "variance components"]
    assert result.solve_stages[1]["down_weighted"] == 2
    assert any("capture(s) [7]" in w for w in result.warnings)


def test_pure_translation_leaves_hand_eye_translation_at_nominal():
    scene = make_scene(seed=1, n_stations=1, captures_per_station=40, n_landmarks=10, max_tilt_rad=0.0, max_roll_rad=0.0)
    result = _refine(scene)
    obs = result.hand_eye_observability
    assert obs["unobservable"] == ["translation along camera x", "translation along camera y", "translation along camera z"]
    assert obs["locked_to_nominal"]
    for axis in "xyz":
        assert obs["directions"][f"translation along camera {axis}"]["ratio"] > 0.9
        assert obs["directions"][f"rotation about camera {axis}"]["ratio"] < 0.1
    xi = se3_log(invert(scene.T_hand_camera_nominal) @ result.T_hand_camera)
    xi_true = se3_log(invert(scene.T_hand_camera_nominal) @ scene.truth_T_hand_camera)
    assert np.max(np.abs(xi[3:])) < 1e-4  # translation kept at the nominal (not noise)
    assert np.max(np.abs(xi[:3] - xi_true[:3])) < np.radians(0.2)  # rotation still estimated
    # Reported covariance stays honest: the prior in the unobservable directions.
    assert np.sqrt(result.cov_hand_eye[3, 3]) == pytest.approx(BackendConfig().hand_eye_sigma_translation_m, rel=0.05)
    assert any("not observable" in w and "translation along camera z" in w for w in result.warnings)


def test_rotation_about_one_axis_names_translation_along_it():
    scene = make_scene(seed=2, n_stations=1, captures_per_station=40, n_landmarks=10, max_tilt_rad=0.0, max_roll_rad=1.5)
    result = _refine(scene)
    assert result.hand_eye_observability["unobservable"] == ["translation along camera z"]


def test_repeated_text_is_split_into_two_landmarks():
    scene = make_scene(seed=4, n_stations=2, captures_per_station=30, n_landmarks=10)
    a, b = "QR-001", "QR-002"
    assert np.linalg.norm(scene.truth_landmarks[a] - scene.truth_landmarks[b]) > 0.2
    for obs in scene.qr:
        if obs.text == b:
            obs.text = a  # a labelling mistake: two codes carry the same text
    result = _refine(scene)
    keys = sorted(lm.key for lm in result.landmarks if lm.text == a)
    assert keys == [a, f"{a}#2"]
    truths = [scene.truth_landmarks[a], scene.truth_landmarks[b]]
    for lm in (lm for lm in result.landmarks if lm.text == a):
        assert min(np.linalg.norm(lm.p_world - t) for t in truths) < 0.006
    assert any("split" in w and repr(a) in w for w in result.warnings)


def test_bearing_only_landmarks_triangulated_or_reported_weak():
    scene = make_scene(seed=5, n_stations=1, captures_per_station=40, n_landmarks=10)
    counts = {t: sum(o.text == t for o in scene.qr) for t in scene.truth_landmarks}
    many = max(counts, key=counts.get)
    for obs in scene.qr:
        if obs.text == many:
            obs.bearing_only, obs.p_camera, obs.cov_p_camera = True, None, None
    # A code seen once, bearing-only: its depth along the ray cannot be known.
    lonely = scene.qr[0]
    lonely_obs = type(lonely)(lonely.capture_id, "LONELY", lonely.corners_px, lonely.center_px, lonely.ray_camera, True)
    scene.qr.append(lonely_obs)
    result = _refine(scene)
    by_key = {lm.key: lm for lm in result.landmarks}
    good = by_key[many]
    assert good.bearing_only and not good.weakly_determined and good.views == counts[many]
    assert np.linalg.norm(good.p_world - scene.truth_landmarks[many]) < 0.005
    weak = by_key["LONELY"]
    assert weak.weakly_determined and np.sqrt(np.max(np.linalg.eigvalsh(weak.cov_world))) > 0.02
    assert any("LONELY" in w and "weakly determined" in w for w in result.warnings)
    # ...but the plane of its neighbours (the wall) puts it where the code really is.
    assert np.linalg.norm(weak.p_world - scene.truth_landmarks[lonely.text]) < 0.01
    assert any("LONELY" in w and "placed on the plane" in w for w in result.warnings)
    assert result.residuals["qr_bearing"]["count"] == counts[many] + 1


def test_triangulate_rays_exact():
    p = np.array([0.3, 0.8, 0.2])
    origins = np.array([[0.0, 0.0, 0.0], [0.4, 0.1, 0.3], [-0.2, 0.2, 0.1]])
    point, parallax = triangulate_rays(origins, p - origins)
    np.testing.assert_allclose(point, p, atol=1e-12)
    assert parallax > 0.3


def test_no_fixed_station_is_an_input_error():
    cap = CaptureInput(0, 0, np.eye(4), np.eye(6) * 1e-6)
    with pytest.raises(InputError, match="fixes the map frame"):
        refine_graph([cap], [Station(0, np.eye(4), 0.05, 0.02)], np.eye(4), [], [], BackendConfig())
    with pytest.raises(InputError, match="unknown station"):
        refine_graph([CaptureInput(0, 3, np.eye(4), np.eye(6) * 1e-6)], [Station(0, np.eye(4), 0, 0)], np.eye(4), [], [])


@pytest.mark.slow
def test_scale_300_captures_converges_without_stalling():
    scene = make_scene(seed=7, n_stations=3, captures_per_station=100, n_landmarks=40, icp_neighbours=1,
                       bearing_only_fraction=0.2)
    assert len(scene.qr) > 1000 and len(scene.edges) > 250
    result = _refine(scene)
    assert len(result.cost_per_iteration) - 1 <= 10
    t_err, r_err = pose_error(result.T_hand_camera, scene.truth_T_hand_camera)
    assert t_err < 0.0015 and np.degrees(r_err) < 0.1
    assert np.mean(_landmark_errors_m(scene, result.landmarks)) < 0.003
    assert result.residuals["qr_bearing"]["count"] > 100
    assert len(result.outliers) <= 0.003 * len(scene.qr) + 3  # only chance exceedances of the 99.9 % gate


def test_lonely_ray_without_neighbours_keeps_the_weak_default_prior():
    scene = make_scene(seed=5, n_stations=1, captures_per_station=5, n_landmarks=3)
    o = scene.qr[0]
    lonely = type(o)(o.capture_id, "LONELY", o.corners_px, o.center_px, o.ray_camera, True)
    config = BackendConfig()
    groups, warnings = associate([lonely], _nominal_T_world_camera(scene), config)
    assert len(groups) == 1 and groups[0].bearing_only and groups[0].prior_sigma_m is None
    T = _nominal_T_world_camera(scene)[o.capture_id]
    depth = np.linalg.norm(groups[0].p_world_init - T[:3, 3])
    assert depth == pytest.approx(config.bearing_default_depth_m)
    assert any("weakly determined" in w for w in warnings)


def test_station_linked_only_by_wall_icp_is_reported_not_invented():
    # Seed 9: station 1 shares no QR code with station 0; ICP on the flat wall constrains only
    # the tilts and the offset along the normal, so its in-plane position stays at the prior.
    scene = make_scene(seed=9, n_stations=2, captures_per_station=40, n_landmarks=10, icp_neighbours=2)
    result = _refine(scene)
    [warning] = [w for w in result.warnings if w.startswith("station 1")]
    for direction in ("rotation about base y", "translation along base x", "translation along base z"):
        assert direction in warning
    assert "translation along base y" not in warning  # the wall normal is constrained by ICP
    station1 = {lm.key for lm in result.landmarks if set(lm.capture_ids) <= {c.id for c in scene.captures if c.station == 1}}
    assert station1
    for lm in result.landmarks:
        error = lm.p_world - scene.truth_landmarks[lm.text]
        assert error @ np.linalg.solve(lm.cov_world, error) < 16.3  # chi2(3) 99.9 %: the sigma is honest
        assert lm.weakly_determined == (lm.key in station1)


def test_variance_factor_is_near_one_when_the_sigmas_match_and_falls_when_they_are_inflated(scene, result):
    from dataclasses import replace

    v = result.variance
    assert v["redundancy"] > 0 and 0.6 < v["variance_factor"] < 1.6, v
    # the same data with every arm prior claimed 3x too loose: the residuals look smaller
    loose = [replace(c, cov_hand=9.0 * c.cov_hand) for c in scene.captures]
    fixed = BackendConfig(variance_components=False)
    r = refine_graph(loose, scene.stations, scene.T_hand_camera_nominal, scene.qr, scene.edges, fixed)
    assert r.variance["redundancy"] == v["redundancy"]
    assert r.variance["variance_factor"] < 0.75 * v["variance_factor"]


def test_variance_components_recover_misstated_arm_and_qr_noise(scene, result):
    """Arm priors claimed 3x too loose and QR sigmas 2x too tight: the components find 1/9 and 4 again."""
    from dataclasses import replace

    loose = [replace(c, cov_hand=9.0 * c.cov_hand) for c in scene.captures]
    tight_qr = [replace(o, cov_p_camera=o.cov_p_camera / 4.0) for o in scene.qr]
    r = refine_graph(loose, scene.stations, scene.T_hand_camera_nominal, tight_qr, scene.edges, BackendConfig())
    scales = r.variance_components["scales"]
    # the truth is 1/9 of the stated arm variance and 4x the stated QR variance (the scene's own draw)
    assert 0.07 < scales["arm_rotation"] < 0.16 and 0.07 < scales["arm_translation"] < 0.16, scales
    assert 2.5 < scales["qr_point"] < 5.5, scales
    assert 0.8 < r.variance["variance_factor"] < 1.25
    # the re-estimated graph is the one with the true noise: same landmarks to a small fraction of their sigma
    for a, b in zip(r.landmarks, result.landmarks):
        assert np.linalg.norm(a.p_world - b.p_world) < 0.3 * np.sqrt(np.max(np.linalg.eigvalsh(b.cov_world)))
    # ...and without re-estimation the too-loose arm prior leaves the landmark sigmas inflated
    plain = refine_graph(loose, scene.stations, scene.T_hand_camera_nominal, tight_qr, scene.edges,
                         BackendConfig(variance_components=False))
    ratio = [np.trace(p.cov_world) / np.trace(q.cov_world) for p, q in zip(plain.landmarks, r.landmarks)]
    assert np.median(ratio) > 1.5


def test_camera_model_recovers_a_depth_scale_error_the_arm_poses_reveal(scene, result):
    """QR points read 0.4 % short (a depth scale error): with the camera model on, the graph finds it."""
    from dataclasses import replace

    short = [replace(o, p_camera=o.p_camera * (1 - 0.004)) if o.p_camera is not None else o for o in scene.qr]
    plain = refine_graph(scene.captures, scene.stations, scene.T_hand_camera_nominal, short, scene.edges,
                         BackendConfig(camera_model=False))
    modelled = refine_graph(scene.captures, scene.stations, scene.T_hand_camera_nominal, short, scene.edges,
                            BackendConfig(camera_model_parameters=("depth_scale_error", "focal_scale_error", "radial_k1")))
    cm = modelled.camera_model
    k = cm["names"].index("depth_scale_error")
    sigma = np.sqrt(cm["cov"][k, k])
    assert abs(cm["values"][k] - 0.004) < max(3 * sigma, 5e-4) and sigma < 0.002, (cm["values"], sigma)
    err_plain = np.sqrt(np.mean(_landmark_errors_m(scene, plain.landmarks) ** 2))
    err_modelled = np.sqrt(np.mean(_landmark_errors_m(scene, modelled.landmarks) ** 2))
    assert err_modelled < 0.8 * err_plain
    assert not plain.camera_model  # switched off
    assert "depth_scale_error" not in BackendConfig().camera_model_parameters  # on by default, without the depth scale


def test_outlier_gates_are_the_chi_square_quantiles():
    """_gates computes chi2.ppf without importing scipy.stats (about a second at start-up): the same numbers."""
    from types import SimpleNamespace

    from scipy.stats import chi2

    from posegraph_map.backend.graph import _gates

    config = BackendConfig()
    gates = _gates([SimpleNamespace(dof=d) for d in (1, 2, 3, 6, 6, 12)], config)
    assert sorted(gates) == [1, 2, 3, 6, 12]
    for dof, gate in gates.items():
        assert gate == float(chi2.ppf(config.outlier_probability, dof))


def test_a_solve_without_covariances_has_the_same_estimates_and_no_map_covariances(scene, result):
    """refine_graph(covariances=False): what the arm calibration's first pass and pre-station-pair solves read."""
    cheap = refine_graph(scene.captures, scene.stations, scene.T_hand_camera_nominal, scene.qr, scene.edges, BackendConfig(),
                         covariances=False)
    assert result.covariances and not cheap.covariances
    for cid, T in result.T_world_camera.items():
        assert np.array_equal(cheap.T_world_camera[cid], T)
    assert np.array_equal(cheap.T_hand_camera, result.T_hand_camera)
    assert cheap.hand_eye_observability == result.hand_eye_observability  # its marginal covariance is there
    assert np.all(np.linalg.eigvalsh(result.cov_hand_eye - cheap.cov_hand_eye) > -1e-15)  # without the consider share
    assert cheap.variance_components == result.variance_components
    assert cheap.cov_world_camera == {} and result.cov_world_camera
    assert all(np.isnan(lm.cov_world).all() for lm in cheap.landmarks)
    assert all(np.isfinite(lm.cov_world).all() for lm in result.landmarks)
    assert cheap.scale_free is None and result.scale_free is not None


def test_a_code_seen_from_two_stations_carries_each_stations_own_error_into_the_station_link():
    """Each station's views of a shared code share that station's within-station error (arm, hand-eye and camera
    model remainders), which no number of views averages away. Planted as one 2 mm offset per code and station
    (the same for all of station 1's views of it): on one landmark the codes claim station 1's pose to a fraction
    of that and its NEES is far beyond chi2(6); with each station placing the code separately, tied to the
    landmark with 2 mm (``shared_code_station_sigma_m``), the reported covariance covers the error."""
    import dataclasses

    fast = dict(variance_components=False, outlier_refit_rounds=0, camera_model=False, consider_sensor_errors=False)
    nees = {0.0: [], 0.002: []}
    for seed in (1, 2, 3, 4):
        scene = make_scene(seed=seed, n_stations=2, captures_per_station=12, n_landmarks=8, icp_neighbours=0,
                           arm_sigma_translation_m=2e-4, arm_sigma_rotation_rad=np.radians(0.02), qr_sigma_at_half_metre_m=1e-4)
        rng = np.random.default_rng(100 + seed)
        station_of = {c.id: c.station for c in scene.captures}
        offset = {text: rng.normal(0.0, 0.002, 3) for text in scene.truth_landmarks}  # world, per code, station 1
        qr = [o if station_of[o.capture_id] == 0 else dataclasses.replace(
            o, p_camera=o.p_camera + invert(scene.truth_T_world_camera[o.capture_id])[:3, :3] @ offset[o.text])
            for o in scene.qr]
        shared = {o.text for o in qr if station_of[o.capture_id] == 0} & {o.text for o in qr if station_of[o.capture_id] == 1}
        assert shared
        for sigma in nees:
            result = refine_graph(scene.captures, scene.stations, scene.T_hand_camera_nominal, qr, [],
                                  BackendConfig(**fast, shared_code_station_sigma_m=sigma))
            xi = se3_log(invert(scene.truth_T_world_base[1]) @ result.T_world_base[1])
            nees[sigma].append(float(xi @ np.linalg.solve(result.cov_world_base[1], xi)))
            assert ("shared_code_station" in result.residuals) == (sigma > 0)
            if sigma > 0:
                assert result.residuals["shared_code_station"]["count"] == 2 * len(shared)
                assert sorted(lm.text for lm in result.landmarks) == sorted(scene.truth_landmarks.keys() & {o.text for o in qr})
    assert min(nees[0.0]) > 16.8  # the 99 % quantile of chi2(6): overconfident on every seed
    assert np.mean(nees[0.002]) < 8.0 and max(nees[0.002]) < 16.8
