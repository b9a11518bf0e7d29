"""The depth scale as one graph variable (backend/depth_scale.py): conversions, factors, recovery, default off."""

from __future__ import annotations

from dataclasses import replace

import gtsam
import numpy as np
import pytest

from posegraph_map.backend import depth_scale as ds
from posegraph_map.backend.config import BackendConfig
from posegraph_map.backend.factors import linear_combination_prior_factor, scaled_station_prior_factor
from posegraph_map.backend.graph import refine_graph
from posegraph_map.clouds import CloudConfig, PreparedCloud
from posegraph_map.clouds.prepare import estimate_normals
from posegraph_map.clouds.registration import icp_gauss_newton
from posegraph_map.geometry import invert, make_T, se3_exp, se3_log, transform_points
from posegraph_map.testing import look_at
from posegraph_map.testing.graph_scene import make_scene


def _random_pose(rng) -> np.ndarray:
    return se3_exp(np.concatenate([rng.normal(scale=0.5, size=3), rng.normal(scale=1.0, size=3)]))


def test_scale_pose_both_ways_and_relative_poses_scale_their_translation():
    rng = np.random.default_rng(0)
    o = np.array([0.3, -0.2, 0.1])
    A, B = _random_pose(rng), _random_pose(rng)
    lam = 0.9969
    As, Bs = ds.scale_pose(A, lam, o), ds.scale_pose(B, lam, o)
    np.testing.assert_allclose(ds.scale_pose(As, 1 / lam, o), A, atol=1e-12)  # metric -> sensor -> metric
    np.testing.assert_allclose(As[:3, :3], A[:3, :3])  # rotations are untouched
    # a relative pose in the scaled world is the metric one with its translation times lam, and back
    np.testing.assert_allclose(invert(As) @ Bs, ds.scale_relative(invert(A) @ B, lam), atol=1e-12)
    np.testing.assert_allclose(ds.scale_relative(invert(As) @ Bs, 1 / lam), invert(A) @ B, atol=1e-12)
    p = rng.normal(size=3)
    np.testing.assert_allclose(ds.scale_point(ds.scale_point(p, lam, o), 1 / lam, o), p, atol=1e-12)
    # the scale column is the right-tangent derivative of scale_pose at lam = 1
    h = 1e-6
    numeric = (se3_log(invert(A) @ ds.scale_pose(A, 1 + h, o)) - se3_log(invert(A) @ ds.scale_pose(A, 1 - h, o))) / (2 * h)
    np.testing.assert_allclose(ds.translation_column(A, o), numeric, atol=1e-7)
    # and exact: P Exp((0, x R^T (t - o))) is P scaled by 1 + x
    x = 0.003
    np.testing.assert_allclose(A @ se3_exp(x * ds.translation_column(A, o)), ds.scale_pose(A, 1 + x, o), atol=1e-12)


def _bumpy_cloud(points_world: np.ndarray, T_world_camera: np.ndarray, lam: float) -> PreparedCloud:
    p = lam * transform_points(invert(T_world_camera), points_world)  # what a depth camera lam off reads
    n, ok = estimate_normals(p, 12, 0.05)
    return PreparedCloud(points=p[ok].astype(np.float32), normals=n[ok].astype(np.float32))


def test_rigid_icp_between_clouds_read_with_a_depth_scale_measures_the_scaled_translation():
    """Clouds scaled by lam about their cameras: the registered T_i_j is (R, lam t); scaled back it is the truth."""
    g = np.linspace(-0.4, 0.4, 90)
    X, Z = np.meshgrid(g, g)
    Y = 0.9 + 0.04 * np.sin(7 * X) * np.cos(6 * Z) + 0.1 * X**2
    wall = np.column_stack([X.ravel(), Y.ravel(), Z.ravel()])
    Ti = look_at(np.array([-0.15, 0.3, 0.05]), np.array([0.0, 0.9, 0.0]))
    Tj = look_at(np.array([0.2, 0.45, -0.05]), np.array([0.05, 0.9, 0.02]))
    T_i_j = invert(Ti) @ Tj
    lam = 1.004
    ci, cj = _bumpy_cloud(wall, Ti, lam), _bumpy_cloud(wall, Tj, lam)
    start = ds.scale_relative(T_i_j, lam) @ se3_exp(np.array([0.002, -0.001, 0.001, 0.003, -0.002, 0.002]))
    measured = icp_gauss_newton(cj, ci, start, CloudConfig()).T_i_j
    np.testing.assert_allclose(measured[:3, 3], lam * T_i_j[:3, 3], atol=1e-4)  # 0.1 mm, the scale is 1.5 mm here
    assert np.linalg.norm(measured[:3, 3] - T_i_j[:3, 3]) > 1e-3  # ... and the unscaled truth is clearly not it
    np.testing.assert_allclose(ds.scale_relative(measured, 1 / lam)[:3, 3], T_i_j[:3, 3], atol=1e-4)
    np.testing.assert_allclose(se3_log(invert(measured) @ ds.scale_relative(T_i_j, lam))[:3], 0, atol=2e-4)


def _numeric_jacobians(factor, values, keys):
    out = []
    for n_key, key in enumerate(keys):
        if gtsam.Symbol(key).chr() == ord("a"):
            x0 = values.atVector(key)
            J = np.zeros((factor.dim(), len(x0)))
            for k in range(len(x0)):
                h = 1e-7
                vp, vm = gtsam.Values(values), gtsam.Values(values)
                d = np.zeros(len(x0))
                d[k] = h
                vp.update(key, x0 + d)
                vm.update(key, x0 - d)
                J[:, k] = (factor.unwhitenedError(vp) - factor.unwhitenedError(vm)) / (2 * h)
        else:
            P = values.atPose3(key)
            J = np.zeros((factor.dim(), 6))
            for k in range(6):
                h = 1e-7
                d = np.zeros(6)
                d[k] = h
                vp, vm = gtsam.Values(values), gtsam.Values(values)
                vp.update(key, P.compose(gtsam.Pose3.Expmap(d)))
                vm.update(key, P.compose(gtsam.Pose3.Expmap(-d)))
                J[:, k] = (factor.unwhitenedError(vp) - factor.unwhitenedError(vm)) / (2 * h)
        out.append(J)
    return out


def test_scaled_station_prior_is_zero_at_the_scaled_prior_and_its_jacobians_are_exact():
    rng = np.random.default_rng(1)
    P, o = _random_pose(rng), np.array([0.1, 0.2, 0.0])
    S_key, A_key = gtsam.symbol("s", 1), gtsam.symbol("a", 0)
    factor = scaled_station_prior_factor(gtsam.noiseModel.Unit.Create(6), S_key, A_key, P, o)
    x = np.array([0.2, -0.1, 0.003])  # two arm entries, the scale last
    values = gtsam.Values()
    values.insert(S_key, gtsam.Pose3(ds.scale_pose(P, 1 + x[-1], o)))
    values.insert(A_key, x)
    np.testing.assert_allclose(factor.unwhitenedError(values), 0, atol=1e-12)
    values.update(S_key, gtsam.Pose3(ds.scale_pose(P, 1 + x[-1], o) @ se3_exp(rng.normal(scale=0.05, size=6))))
    analytic = factor.linearize(values).jacobian()[0]
    numeric = np.hstack(_numeric_jacobians(factor, values, [S_key, A_key]))
    np.testing.assert_allclose(analytic, numeric, atol=1e-6)
    lin = linear_combination_prior_factor(gtsam.noiseModel.Isotropic.Sigma(1, 0.5), A_key, np.array([1.0, 2.0, 0.0]), 0.1)
    assert lin.unwhitenedError(values)[0] == pytest.approx(0.2 - 0.2 + 0.1)


@pytest.fixture(scope="module")
def scaled_scene():
    """The graph tests' scene as a depth camera 0.4 % short reads it: QR points and ICP translations times lam."""
    scene = make_scene(seed=3, n_stations=2, captures_per_station=40, n_landmarks=10)
    lam = 1 - 0.004
    qr = [replace(o, p_camera=o.p_camera * lam) if o.p_camera is not None else o for o in scene.qr]
    edges = [replace(e, T_i_j=ds.scale_relative(e.T_i_j, lam)) for e in scene.edges]
    return scene, qr, edges, lam


def _rms_landmark_error(scene, landmarks) -> float:
    return float(np.sqrt(np.mean([np.sum((lm.p_world - scene.truth_landmarks[lm.text]) ** 2) for lm in landmarks])))


def test_planted_depth_scale_is_recovered_within_its_sigma_and_the_map_is_metric(scaled_scene):
    scene, qr, edges, lam = scaled_scene
    plain = refine_graph(scene.captures, scene.stations, scene.T_hand_camera_nominal, qr, edges,
                         BackendConfig(camera_model=False))
    est = refine_graph(scene.captures, scene.stations, scene.T_hand_camera_nominal, qr, edges,
                       BackendConfig(depth_scale=True, camera_model=False))
    assert not plain.depth_scale  # off by default
    d = est.depth_scale
    planted = ds.depth_scale_error(lam)  # +0.40 %: the true depth is the stated one times 1.004
    assert d["sigma"] < 0.002 and d["determined"], d
    assert abs(d["depth_scale_error"] - planted) < 3 * d["sigma"], (d, planted)
    assert _rms_landmark_error(scene, est.landmarks) < 0.7 * _rms_landmark_error(scene, plain.landmarks)
    # the reported covariances still cover the (metric) errors: landmark NEES not far above 3
    nees = [float((lm.p_world - scene.truth_landmarks[lm.text]) @ np.linalg.solve(lm.cov_world, lm.p_world - scene.truth_landmarks[lm.text]))
            for lm in est.landmarks]
    assert np.mean(nees) < 9.0
    # the fixed station (the scaling centre) stays exactly where it was
    np.testing.assert_allclose(est.T_world_base[0], scene.stations[0].T_world_base)


def test_unscaled_scene_estimates_no_scale(scaled_scene):
    scene = scaled_scene[0]
    est = refine_graph(scene.captures, scene.stations, scene.T_hand_camera_nominal, scene.qr, scene.edges,
                       BackendConfig(depth_scale=True, camera_model=False))
    assert abs(est.depth_scale["depth_scale_error"]) < 3 * est.depth_scale["sigma"]


def test_corrected_camera_and_sensor_world_poses():
    from posegraph_map.testing import D435_640

    d = {"lambda": 0.997, "origin_m": [0.0, 0.0, 0.0]}
    assert ds.corrected_camera(D435_640, d).depth_scale == pytest.approx(D435_640.depth_scale / 0.997)
    assert ds.corrected_camera(D435_640, {}) is D435_640
    T = make_T(None, [1.0, 2.0, 3.0])
    np.testing.assert_allclose(ds.sensor_world_poses({1: T}, d)[1][:3, 3], [0.997, 1.994, 2.991])
    assert ds.sensor_world_poses({1: T}, {})[1] is T


def test_camera_model_principal_point_is_told_from_the_hand_eye_by_the_icp_edges():
    """QR points cut with colour rays turned by a principal-point error: the ICP edges hold the camera, the model finds it."""
    scene = make_scene(seed=3, n_stations=2, captures_per_station=40, n_landmarks=10)
    c_x = 0.003  # 2.8 px at 918 px focal length
    qr = [replace(o, p_camera=o.p_camera + c_x * np.array([o.p_camera[2], 0.0, 0.0])) if o.p_camera is not None else o
          for o in scene.qr]
    names = ("focal_scale_error", "principal_point_x_rad", "principal_point_y_rad")
    est = refine_graph(scene.captures, scene.stations, scene.T_hand_camera_nominal, qr, scene.edges,
                       BackendConfig(camera_model=True, camera_model_parameters=names))
    cm = est.camera_model
    assert cm["names"] == list(names)
    sig = np.sqrt(np.diag(cm["cov"]))
    k = names.index("principal_point_x_rad")
    # weakly determined on this small scene (1 mm ICP edges hold the hand-eye rotation): within 3 sigma, sigma < c_x
    assert sig[k] < c_x and abs(cm["values"][k] - c_x) < 3 * sig[k], (cm["values"], sig)
    assert abs(cm["values"][names.index("principal_point_y_rad")]) < 3 * sig[names.index("principal_point_y_rad")]
    # the principal point is no longer a considered error, the depth scale still is
    assert "principal_point_x_rad" not in est.sensor_consider["parameters"]
    assert "depth_scale_error" in est.sensor_consider["parameters"]


def test_a_station_pair_factor_carries_the_considered_depth_scale_into_the_station_covariance():
    """A pair registration is a rigid fit of scaled clouds: its translation carries the depth scale like an ICP edge."""
    from posegraph_map.backend.stations import StationEdge

    scene = make_scene(seed=5, n_stations=2, captures_per_station=15, n_landmarks=6, station_spacing_m=1.6)
    # the pair factor at the true relative pose, tight in all but one direction
    T_a_b = invert(scene.truth_T_world_base[0]) @ scene.truth_T_world_base[1]
    info = np.diag([1e6, 1e6, 1e6, 1e6, 1e6, 1e-6])
    edge = StationEdge(0, 1, T_a_b, info, 5, 1.0, 0.9, 0.002, False, np.eye(6)[:, 5:], np.zeros(3), 0.5)
    cfg_off = BackendConfig(consider_sensor_errors=False, camera_model=False)
    cfg_on = BackendConfig(camera_model=False)
    args = (scene.captures, scene.stations, scene.T_hand_camera_nominal, scene.qr, scene.edges)
    plain = refine_graph(*args, cfg_off, station_edges=[edge])
    considered = refine_graph(*args, cfg_on, station_edges=[edge])
    added = considered.cov_world_base[1] - plain.cov_world_base[1]
    # 0.4 % of the 1.6 m between the stations along the wall: about 6 mm of sigma added in base x
    assert np.sqrt(added[3, 3]) > 0.5 * 0.004 * 1.6
    assert np.all(np.linalg.eigvalsh(added) > -1e-12)
