"""Unestimated sensor errors carried into the covariances (backend/consider.py)."""

from __future__ import annotations

import dataclasses

import gtsam
import numpy as np
import pytest

from posegraph_map.backend import consider
from posegraph_map.backend import variance as vce
from posegraph_map.backend.config import BackendConfig
from posegraph_map.backend.graph import refine_graph
from posegraph_map.geometry import make_T
from posegraph_map.testing.graph_scene import make_scene, read_with_depth_scale

FAST = dict(variance_components=False, outlier_refit_rounds=0, camera_model=False)  # the considered errors, none estimated


def _scene():
    return make_scene(seed=3, n_stations=1, captures_per_station=12, n_landmarks=6, icp_neighbours=2)


def _solve(scene, qr, edges, **kw):
    return refine_graph(scene.captures, scene.stations, scene.T_hand_camera_nominal, qr, edges, BackendConfig(**{**FAST, **kw}))


def test_columns_of_the_sparse_system_are_the_sorted_keys():
    """The layout ``key_columns`` assumes: (A^T A)^-1 has GTSAM's marginal covariances on its diagonal blocks."""
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    rng = np.random.default_rng(1)
    keys = [gtsam.symbol("l", 0), gtsam.symbol("c", 2), gtsam.symbol("c", 1), gtsam.symbol("h", 0)]
    for k in keys:
        if gtsam.Symbol(k).chr() == ord("l"):
            values.insert(k, rng.normal(size=3))
            graph.add(gtsam.PriorFactorPoint3(k, rng.normal(size=3), gtsam.noiseModel.Isotropic.Sigma(3, 0.3)))
        else:
            values.insert(k, gtsam.Pose3.Expmap(rng.normal(size=6)))
            graph.add(gtsam.PriorFactorPose3(k, gtsam.Pose3.Expmap(rng.normal(size=6)), gtsam.noiseModel.Diagonal.Sigmas(rng.uniform(0.1, 1, 6))))
    graph.add(gtsam.BetweenFactorPose3(keys[1], keys[2], gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, 0.05)))
    A, _ = vce.whitened_system(graph, values)
    cov = np.linalg.inv((A.T @ A).toarray())
    marginals = gtsam.Marginals(graph, values)
    for key, cols in consider.key_columns(values).items():
        np.testing.assert_allclose(cov[cols, cols], marginals.marginalCovariance(key), rtol=1e-6, atol=1e-12)


def test_measurement_columns_are_the_first_order_sensor_models():
    p = np.array([0.05, -0.03, 0.6])
    cols = consider.qr_point_columns(p)
    s = 1e-4  # the depth image reads (1 - s) of the truth: the point shrinks towards the camera
    np.testing.assert_allclose(p + cols[:, 0] * s, (1 - s) * p, atol=1e-15)
    # principal point: the ray through the pixel turns by dc / f; at depth z the point moves by z dc / f
    np.testing.assert_allclose(cols[:, 3], [0.6, 0, 0])
    T = make_T(gtsam.Rot3.RzRyRx(0.1, -0.2, 0.3).matrix(), [0.1, 0.02, -0.05])
    icp = consider.icp_columns(T)
    shrunk = T.copy()
    shrunk[:3, 3] *= 1 - s
    xi = gtsam.Pose3.Logmap(gtsam.Pose3(T).between(gtsam.Pose3(shrunk)))
    np.testing.assert_allclose(xi, icp[:, 0] * s, atol=1e-12)
    # registration: clouds seen from Exp(xi) make an edge measure Exp(-xi) T Exp(xi)
    x = np.array([1e-5, -2e-5, 3e-5, 1e-5, 2e-5, -1e-5])
    conj = gtsam.Pose3.Expmap(-x).compose(gtsam.Pose3(T)).compose(gtsam.Pose3.Expmap(x))
    np.testing.assert_allclose(gtsam.Pose3.Logmap(gtsam.Pose3(T).between(conj)), icp[:, 6:12] @ x, atol=1e-9)


def test_a_planted_depth_scale_error_moves_the_landmarks_as_the_sensitivity_predicts_and_the_sigma_covers_it():
    scene = _scene()
    s = 0.004  # one prior sigma
    qr_bad, edges_bad = read_with_depth_scale(scene, s)
    clean = _solve(scene, scene.qr, scene.edges)
    bad = _solve(scene, qr_bad, edges_bad)
    plain = _solve(scene, scene.qr, scene.edges, consider_sensor_errors=False)
    only_depth = _solve(scene, scene.qr, scene.edges, consider_sigma_focal_scale=1e-12, consider_sigma_principal_point_rad=1e-12,
                        consider_sigma_k1=1e-12, consider_sigma_registration_rad=1e-12, consider_sigma_registration_m=1e-12)
    shifts, z2 = [], []
    for lc, lb, lp, ld in zip(clean.landmarks, bad.landmarks, plain.landmarks, only_depth.landmarks):
        d = lb.p_world - lc.p_world
        added = ld.cov_world - lp.cov_world  # sigma^2 s s^T: rank one along the predicted shift
        lam, V = np.linalg.eigh(added)
        predicted = V[:, -1] * np.sqrt(lam[-1])
        shifts.append(np.linalg.norm(d))
        # the planted error is exactly one prior sigma: the shift is +-the predicted one
        assert min(np.linalg.norm(d - predicted), np.linalg.norm(d + predicted)) < 0.1 * np.linalg.norm(d) + 2e-5
        z2.append(d @ np.linalg.solve(lc.cov_world, d))
    assert np.median(shifts) > 5e-4  # the error matters (mm) ...
    assert np.all(np.diag(clean.landmarks[0].cov_world) > np.diag(plain.landmarks[0].cov_world))
    assert np.max(z2) < 3.0  # ... and the reported covariance covers it
    assert clean.sensor_consider["parameters"]["depth_scale_error"] == 0.004


def test_qr_point_columns_cut_with_an_oblique_surface_both_ways():
    """With the code's normal the QR point is the colour ray cut with the surface: a pixel-side error moves it along
    the surface (factors.surface_cut), the colour-depth registration moves the surface under a fixed ray. Checked by
    cutting the perturbed ray / the moved plane exactly; facing the camera the columns are the old ones."""
    p = np.array([0.4, -0.1, 0.8])
    r = p / np.linalg.norm(p)
    u = np.cross(r, [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    n = -(np.cos(np.radians(55.0)) * r + np.sin(np.radians(55.0)) * u)  # towards the camera, 55 degrees from the ray
    cols = consider.qr_point_columns(p, n)
    eps = 1e-6
    # principal point x: the ray (at z = 1) turns by eps; cut with the same plane
    ray = p / p[2] + np.array([eps, 0.0, 0.0])
    moved = ray * (n @ p) / (n @ ray)
    np.testing.assert_allclose((moved - p) / eps, cols[:, 3], rtol=1e-4, atol=1e-9)
    assert abs(n @ cols[:, 3]) < 1e-9  # along the surface
    # registration: depth seen from T_camera_depth = Exp(xi) but registered as if from the colour camera shows the
    # surface moved by Exp(xi)^-1 (to first order p -> p - omega x p - t); the colour ray through p stays
    for k in range(6):
        xi = np.zeros(6)
        xi[k] = eps
        T = gtsam.Pose3.Expmap(-xi).matrix()
        n_moved, p_moved = T[:3, :3] @ n, T[:3, :3] @ p + T[:3, 3]
        cut = r * (n_moved @ p_moved) / (n_moved @ r)
        np.testing.assert_allclose((cut - p) / eps, cols[:, 6 + k], rtol=1e-4, atol=1e-8)
    # the depth scale is never cut; a code facing the camera keeps the same-depth columns
    np.testing.assert_allclose(cols[:, 0], -p)
    np.testing.assert_allclose(consider.qr_point_columns(p, np.array([0.0, 0.0, -1.0])), consider.qr_point_columns(p), atol=1e-15)


def test_focal_aspect_column_is_the_focal_lengths_half_difference():
    """True f_x = (1 + d) and f_y = (1 - d) times the stated one, the pixel read back through the stated focal length:
    the point moves by d (x, -y, 0), i.e. the f_x column minus the f_y column; cut with an oblique surface as they are."""
    p = np.array([0.12, -0.07, 0.7])
    d, f = 3e-3, 918.0
    u, v = (1 + d) * f * p[0] / p[2], (1 - d) * f * p[1] / p[2]  # pixels about the principal point
    measured = np.array([u / f * p[2], v / f * p[2], p[2]])
    k = consider.PARAMETERS.index("focal_aspect_error")
    cols = consider.qr_point_columns(p)
    np.testing.assert_allclose(p + d * cols[:, k], measured, atol=1e-15)
    n = -np.array([0.3, 0.1, 1.0]) / np.linalg.norm([0.3, 0.1, 1.0])
    oblique = consider.qr_point_columns(p, n)
    np.testing.assert_allclose(oblique[:, k], oblique[:, 1] - oblique[:, 2], atol=1e-15)
    assert abs(n @ oblique[:, k]) < 1e-12  # along the surface
    assert np.all(consider.icp_columns(make_T(np.eye(3), [0.1, 0.0, 0.0]))[:, k] == 0)  # depth clouds do not see it


def test_the_focal_aspect_is_considered_where_the_camera_model_estimates_one_focal_scale():
    with_common = consider.considered_names(("focal_scale_error", "radial_k1", "registration_roll_rad"))
    assert "focal_aspect_error" in with_common
    assert not {"focal_x_scale_error", "focal_y_scale_error", "radial_k1"} & set(with_common)
    # without a camera model (or one without the focal scale) f_x and f_y are considered themselves, the aspect not
    for names in ((), ("radial_k1",)):
        got = consider.considered_names(names)
        assert {"focal_x_scale_error", "focal_y_scale_error"} <= set(got) and "focal_aspect_error" not in got
    assert "depth_scale_error" not in consider.considered_names((), depth_scale_estimated=True)
    sig = consider.ConsiderSigmas(0.004, 0.004, 0.0025, 0.01, 0.001, 0.0005)
    assert sig.of("focal_aspect_error") == pytest.approx(0.004 / np.sqrt(2))  # (f_x - f_y) / 2, each of sigma 0.004
    assert sig.of("focal_x_scale_error") == 0.004


# the camera model with one focal scale and no aspect column: the aspect is then considered
_WITHOUT_ASPECT = ("focal_scale_error", "radial_k1", "principal_point_x_rad", "principal_point_y_rad", "registration_roll_rad")


def test_a_planted_focal_aspect_error_moves_the_hand_eye_as_the_sensitivity_predicts():
    """The camera model's one focal scale cannot take f_x != f_y: what that leaves is considered, and the reported
    response per unit (sensor_consider.hand_eye_error_per_unit) predicts what a planted one does to the hand-eye."""
    scene = _scene()
    d = 0.004
    qr_bad = [dataclasses.replace(o, p_camera=np.asarray(o.p_camera) * np.array([1 + d, 1 - d, 1.0]))
              if o.p_camera is not None else o for o in scene.qr]
    cfg = dict(camera_model=True, consider_sensor_errors=True, camera_model_parameters=_WITHOUT_ASPECT)
    clean = _solve(scene, scene.qr, scene.edges, **cfg)
    bad = _solve(scene, qr_bad, scene.edges, **cfg)
    assert "focal_aspect_error" in clean.sensor_consider["parameters"]
    per_unit = np.asarray(clean.sensor_consider["hand_eye_error_per_unit"]["focal_aspect_error"])
    moved = gtsam.Pose3.Logmap(gtsam.Pose3(bad.T_hand_camera).between(gtsam.Pose3(clean.T_hand_camera)))
    assert np.linalg.norm(moved) > 1e-4  # it matters (0.1 mrad / mm) ...
    np.testing.assert_allclose(moved, per_unit * d, atol=0.1 * np.linalg.norm(moved))  # ... as predicted, first order


def _oblique(p, degrees=50.0):
    """A unit normal towards the camera, ``degrees`` from the ray through ``p``."""
    r = p / np.linalg.norm(p)
    u = np.cross(r, [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    return -(np.cos(np.radians(degrees)) * r + np.sin(np.radians(degrees)) * u)


def test_a_planted_focal_aspect_error_cut_with_oblique_codes_moves_the_hand_eye_as_predicted():
    """As above with codes seen obliquely (50 degrees): the strained colour ray is cut with the code's plane exactly, so
    the point moves along the surface, which the consider columns predict only through factors.surface_cut (the
    same-depth columns miss it by more than the tolerance)."""
    scene = _scene()
    d = 0.004
    qr_oblique, qr_bad = [], []
    for o in scene.qr:
        if o.p_camera is None:
            qr_oblique.append(o)
            qr_bad.append(o)
            continue
        p = np.asarray(o.p_camera, float)
        n = _oblique(p)
        ray = np.array([(1 + d) * p[0] / p[2], (1 - d) * p[1] / p[2], 1.0])  # the pixel read through the stated focals
        qr_oblique.append(dataclasses.replace(o, normal_camera=n))
        qr_bad.append(dataclasses.replace(o, normal_camera=n, p_camera=ray * (n @ p) / (n @ ray)))
    cfg = dict(camera_model=True, consider_sensor_errors=True, camera_model_parameters=_WITHOUT_ASPECT)
    clean = _solve(scene, qr_oblique, scene.edges, **cfg)
    bad = _solve(scene, qr_bad, scene.edges, **cfg)
    per_unit = np.asarray(clean.sensor_consider["hand_eye_error_per_unit"]["focal_aspect_error"])
    moved = gtsam.Pose3.Logmap(gtsam.Pose3(bad.T_hand_camera).between(gtsam.Pose3(clean.T_hand_camera)))
    assert np.linalg.norm(moved) > 1e-4
    np.testing.assert_allclose(moved, per_unit * d, atol=0.1 * np.linalg.norm(moved))


def test_the_colour_depth_roll_the_camera_model_estimates_is_not_considered_again():
    """The camera model's registration_roll_rad and the considered registration_rotation_z_rad are one angle (the colour
    camera's turn about its optical axis against the depth camera, from either side): estimated, it is not considered;
    without it (no camera model, or the roll dropped as undetermined) it is, and the turns about x and y always are."""
    default = BackendConfig().camera_model_parameters
    assert "registration_roll_rad" in default  # the default camera model estimates it
    names = consider.considered_names(default)
    assert "registration_rotation_z_rad" not in names
    assert {"registration_rotation_x_rad", "registration_rotation_y_rad"} <= set(names)
    without = consider.considered_names(tuple(n for n in default if n != "registration_roll_rad"))
    assert "registration_rotation_z_rad" in without
    assert "registration_rotation_z_rad" in consider.considered_names(())
    # the camera model's roll column is the colour ray turned by Rz(rho)^T (T_depth_colour = Rz(rho)): the point in the
    # graph's depth camera read from the colour camera, i.e. T_colour_depth = Exp(-rho e_z), the consider model's
    # registration with omega_z = -rho
    from posegraph_map.backend.factors import camera_model_columns

    p, rho = np.array([0.12, -0.07, 0.7]), 1e-7
    k_rho = camera_model_columns(p, ("registration_roll_rad",))[:, 0]
    np.testing.assert_allclose(p + rho * k_rho, gtsam.Rot3.Rz(-rho).matrix() @ p, atol=1e-15)


def test_dense_block_is_scipys_slice_bit_for_bit():
    """consider.dense_block reads A[r0:r0 + h, cols].toarray() from the CSR arrays: the same numbers, exactly,
    also where a row repeats a column (summed, as toarray sums them) and where a block is empty."""
    import scipy.sparse as sp

    from posegraph_map.backend.consider import dense_block

    rng = np.random.default_rng(12)
    m, n, nnz = 60, 40, 700
    rows, cols = rng.integers(0, m, nnz), rng.integers(0, n, nnz)
    A = sp.csr_matrix((rng.normal(size=nnz), (rows, cols)), shape=(m, n))
    at = A.indptr[11]  # the end of row 10: two more entries there, both in column 3
    dup = sp.csr_matrix((np.insert(A.data, at, [0.25, -1.5]), np.insert(A.indices, at, [3, 3]),
                         np.r_[A.indptr[:11], A.indptr[11:] + 2]), shape=(m, n))
    assert dup[10, 3] == A[10, 3] - 1.25  # the repeats are there and summed
    for M in (A, dup):
        for r0, h, c in [(0, 3, slice(0, 6)), (8, 6, slice(2, 8)), (57, 3, slice(34, 40)), (20, 6, slice(39, 40))]:
            np.testing.assert_array_equal(dense_block(M, r0, h, c), M[r0:r0 + h, c].toarray())
    empty = sp.csr_matrix((m, n))
    np.testing.assert_array_equal(dense_block(empty, 5, 3, slice(0, 6)), np.zeros((3, 6)))


def test_the_focal_aspect_the_camera_model_estimates_is_not_considered_again():
    """focal_aspect_error estimated by the camera model (its a-priori sigma the consider model's, consider_sigma_focal_scale
    / sqrt 2) leaves the considered set; without it in the camera model it is considered (with the common focal scale)."""
    from posegraph_map.backend.graph import camera_model_prior_sigmas

    with_aspect = ("focal_scale_error", "radial_k1", "focal_aspect_error")
    assert "focal_aspect_error" in consider.estimated_by_camera_model(with_aspect)
    assert "focal_aspect_error" not in consider.considered_names(with_aspect)
    assert "focal_aspect_error" in consider.considered_names(with_aspect[:2])
    assert "focal_aspect_error" not in consider.considered_names(())  # f_x, f_y themselves are
    cfg = BackendConfig()
    sig = camera_model_prior_sigmas(cfg, with_aspect)
    assert sig[2] == pytest.approx(consider.ConsiderSigmas(0, cfg.consider_sigma_focal_scale, 0, 0, 0, 0).of("focal_aspect_error"))
    assert sig[2] == pytest.approx(cfg.consider_sigma_focal_scale / np.sqrt(2.0))
    looser = BackendConfig(camera_model_sigma_focal_aspect=0.01)
    assert camera_model_prior_sigmas(looser, with_aspect)[2] == 0.01


def test_a_planted_focal_aspect_error_is_estimated_by_the_camera_model_with_its_column():
    """With focal_aspect_error among camera_model_parameters, a planted d = 0.4 % on the synthetic scene is found (within
    3 sigma of it, its sigma about half the prior) and moves the hand-eye far less than it does
    when only considered."""
    scene = _scene()
    d = 0.004
    qr_bad = [dataclasses.replace(o, p_camera=np.asarray(o.p_camera) * np.array([1 + d, 1 - d, 1.0]))
              if o.p_camera is not None else o for o in scene.qr]
    names = _WITHOUT_ASPECT + ("focal_aspect_error",)
    on = dict(camera_model=True, consider_sensor_errors=True, camera_model_parameters=names)
    off = dict(camera_model=True, consider_sensor_errors=True, camera_model_parameters=_WITHOUT_ASPECT)
    bad = _solve(scene, qr_bad, scene.edges, **on)
    cm = bad.camera_model
    j = list(cm["names"]).index("focal_aspect_error")
    value, sigma = cm["values"][j], np.sqrt(cm["cov"][j, j])
    assert sigma < 0.7 * cm["prior_sigma"][j]  # 0.53 of it on this small scene
    assert abs(value - d) < 3 * sigma, (value, sigma)
    assert "focal_aspect_error" not in bad.sensor_consider["parameters"]

    def moved(cfg):
        clean = _solve(scene, scene.qr, scene.edges, **cfg)
        b = bad if cfg is on else _solve(scene, qr_bad, scene.edges, **cfg)
        return np.linalg.norm(gtsam.Pose3.Logmap(gtsam.Pose3(b.T_hand_camera).between(gtsam.Pose3(clean.T_hand_camera))))

    assert moved(on) < 0.5 * moved(off)
