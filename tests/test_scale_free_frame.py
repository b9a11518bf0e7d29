"""The scale-free identifiable frame: the invariance it rests on, and the fit that removes a common length scale."""

from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest

from posegraph_map import evaluation as ev
from posegraph_map.backend import identifiable as ident
from posegraph_map.clouds.prepare import backproject
from posegraph_map.datatypes import CameraIntrinsics
from posegraph_map.geometry import Rz, make_T, transform_points
from posegraph_map.kinematics import load_arm
from posegraph_map.session import QRTruth


# --------------------------------------------------------------------------- the invariance


def test_an_arm_scaled_by_s_with_its_hand_eye_moves_the_camera_by_s_and_turns_it_not_at_all():
    arm = load_arm("kinova-j2n6s300")
    s = 1.004
    scaled = replace(arm, joints=tuple(replace(j, a_m=s * j.a_m, d_m=s * j.d_m) for j in arm.joints))
    X = make_T(Rz(0.3), [0.004, 0.056, -0.068])  # T_hand_camera
    X_s = X.copy()
    X_s[:3, 3] *= s
    rng = np.random.default_rng(3)
    for q in rng.uniform(-2.0, 2.0, size=(5, arm.dof)):
        T, T_s = arm.forward(q) @ X, scaled.forward(q) @ X_s
        np.testing.assert_allclose(T_s[:3, 3], s * T[:3, 3], atol=1e-12)
        np.testing.assert_allclose(T_s[:3, :3], T[:3, :3], atol=1e-12)
        assert np.linalg.norm(T_s[:3, 3] - T[:3, 3]) > 1e-4  # the scale does move it: the test can see a mistake


def test_a_pinhole_camera_sees_s_scaled_points_at_the_same_pixels():
    cam = CameraIntrinsics(64, 48, 50.0, 51.0, 31.7, 23.2)
    P = np.random.default_rng(4).uniform([-0.3, -0.2, 0.5], [0.3, 0.2, 1.5], size=(20, 3))
    np.testing.assert_allclose(cam.project(1.003 * P), cam.project(P), atol=1e-12)


def test_a_depth_camera_whose_scale_is_off_by_1_over_s_reads_s_scaled_depths_as_the_same_image():
    """Depth units of an s-scaled world read by a camera of scale s k equal the true world's at k: the same image;
    back-projected with the stated k they give the unscaled points."""
    k, s = 0.001, 1.004
    cam = CameraIntrinsics(16, 12, 20.0, 20.0, 7.5, 5.5, depth_scale=k)
    z = np.random.default_rng(5).uniform(0.6, 1.2, size=(12, 16))  # metres, the true world's depth
    units = np.round(z / k)
    units_scaled_world = np.round((s * z) / (s * k))
    np.testing.assert_array_equal(units_scaled_world, units)
    P = backproject(units.astype(np.uint16), cam)
    P_scaled = backproject(units.astype(np.uint16), replace(cam, depth_scale=s * k))
    np.testing.assert_allclose(P_scaled, s * P, rtol=1e-12)


# --------------------------------------------------------------------------- the fit


@pytest.fixture
def scene():
    """A fixed base off the world origin, cameras in front of a wall 10 m long, codes on it (world frame)."""
    rng = np.random.default_rng(7)
    T_world_base = make_T(Rz(0.4), [2.0, -1.0, 0.3])
    C_base = rng.uniform([-5.0, 0.3, 0.2], [5.0, 0.8, 1.5], size=(60, 3))
    P_base = rng.uniform([-5.5, 1.0, 0.1], [5.5, 1.1, 2.0], size=(20, 3))
    return T_world_base, C_base, P_base


def _estimate(T_world_base, C_base, P_base, scale, angle_rad, shift_m, noise_m, seed):
    """Truth and an estimate that is the truth moved by ``scale Rz(angle) p + shift`` in the base frame, plus noise."""
    rng = np.random.default_rng(seed)

    def moved(A):
        return scale * (A @ Rz(angle_rad).T) + np.array([0.0, 0.0, shift_m]) + rng.normal(0, noise_m, A.shape)

    T_true = {i: make_T(np.eye(3), transform_points(T_world_base, c)) for i, c in enumerate(C_base)}
    T_est = {i: make_T(np.eye(3), transform_points(T_world_base, c)) for i, c in enumerate(moved(C_base))}
    truth = [QRTruth(f"code{j}", 0.05, transform_points(T_world_base, p), np.array([0.0, -1.0, 0.0])) for j, p in enumerate(P_base)]
    codes = [ev.MappedCode(t.text, transform_points(T_world_base, p)) for t, p in zip(truth, moved(P_base))]
    return codes, truth, T_est, T_true


def test_a_planted_common_scale_is_removed_and_reported_with_its_sign(scene):
    T_wb, C, P = scene
    codes, truth, T_est, T_true = _estimate(T_wb, C, P, 1.003, 0.0, 0.0, 0.0005, seed=1)  # map 0.3 % too large
    rigid = ev.without_base_z_gauge(codes, truth, T_est, T_true, T_wb)
    free = ev.without_unobservable_scale(codes, truth, T_est, T_true, T_wb)
    assert free["removed_scale_percent"] == pytest.approx(0.3, abs=0.01)
    assert free["qr_rmse_mm"] < 1.5 < 5.0 < rigid["qr_rmse_mm"]  # 0.3 % of metres is left without the scale
    assert "removed_scale_percent" not in rigid


def test_a_planted_rotation_and_shift_are_still_recovered_beside_a_scale(scene):
    T_wb, C, P = scene
    codes, truth, T_est, T_true = _estimate(T_wb, C, P, 0.998, np.radians(0.2), 0.004, 0.0, seed=2)
    free = ev.without_unobservable_scale(codes, truth, T_est, T_true, T_wb)
    assert free["removed_scale_percent"] == pytest.approx(-0.2, abs=1e-6)
    assert free["removed_rotation_about_base_z_deg"] == pytest.approx(-0.2, abs=1e-6)
    # the fit undoes p -> 0.998 Rz p + 4 mm: its shift is -4 mm / 0.998... applied after its own scale
    assert free["removed_shift_along_base_z_mm"] == pytest.approx(-4.0 / 0.998, abs=1e-4)
    assert free["qr_rmse_mm"] < 1e-6 and free["camera_position_median_mm"] < 1e-6


def test_without_a_scale_error_the_two_fits_agree(scene):
    T_wb, C, P = scene
    codes, truth, T_est, T_true = _estimate(T_wb, C, P, 1.0, -0.001, 0.0, 0.002, seed=8)
    rigid = ev.without_base_z_gauge(codes, truth, T_est, T_true, T_wb)
    free = ev.without_unobservable_scale(codes, truth, T_est, T_true, T_wb)
    assert abs(free["removed_scale_percent"]) < 0.02
    assert free["qr_rmse_mm"] == pytest.approx(rigid["qr_rmse_mm"], rel=0.1)


def test_each_method_gets_its_own_fit(scene):
    """identifiable_accuracy (called once per method by the report) fits each method's own cameras."""
    T_wb, C, P = scene
    session = SimpleNamespace(stations={0: SimpleNamespace(fixed=True, T_world_base=T_wb)}, has_joints=False)
    out = {}
    for name, scale in (("posegraph_map", 1.003), ("paper_method", 0.998)):
        codes, truth_codes, T_est, T_true = _estimate(T_wb, C, P, scale, 0.0, 0.0, 0.0, seed=3)
        truth = SimpleNamespace(qr_codes=truth_codes, T_world_camera=T_true, wall_ply=SimpleNamespace(is_file=lambda: False),
                                arm_yaml=None)
        out[name] = ev.identifiable_accuracy(session, truth, codes, T_est, np.eye(4))
    assert out["posegraph_map"]["without_unobservable_scale"]["removed_scale_percent"] == pytest.approx(0.3, abs=1e-6)
    assert out["paper_method"]["without_unobservable_scale"]["removed_scale_percent"] == pytest.approx(-0.2, abs=1e-6)


def test_a_station_scaled_with_the_map_has_no_error_in_the_scale_free_frame(scene):
    T_wb, _, _ = scene
    T_true = {1: make_T(Rz(0.1), transform_points(T_wb, [3.0, 0.5, 0.0]))}
    T_est = {1: T_true[1].copy()}
    T_est[1][:3, 3] = T_wb[:3, 3] + 1.003 * (T_true[1][:3, 3] - T_wb[:3, 3])
    cov = {1: np.diag([1e-4] * 3 + [1e-4] * 3)}
    rigid = ev.station_accuracy(T_est, cov, T_true, T_wb)
    free = ev.station_accuracy(T_est, cov, T_true, T_wb, removed_scale_percent=0.3)
    assert rigid["per_station"]["1"]["translation_mm"] > 5.0
    assert free["per_station"]["1"]["translation_mm"] < 1e-6


# --------------------------------------------------------------------------- the covariances with the fit removed


def test_the_scale_functional_is_the_fit_to_first_order_and_the_projection_is_its_covariance():
    """f^T e is the log scale the evaluation's closed-form fit removes; the projected covariance is what is left of
    a landmark's error after that fit (Monte Carlo over a random joint covariance)."""
    rng = np.random.default_rng(11)
    origin = np.array([0.5, -0.2, 0.1])
    T_cam = {i: make_T(Rz(rng.uniform(-1, 1)), origin + rng.uniform([-2, 0.3, 0], [2, 0.8, 1.5])) for i in range(6)}
    cols = {i: slice(6 * i, 6 * i + 6) for i in T_cam}
    n = 6 * len(T_cam) + 3
    f = ident.scale_functional(n, cols, T_cam, origin)
    g = np.zeros(n)
    for i, T in T_cam.items():
        g[cols[i]] = ident.scale_generator_pose(T, origin)
    p_l = origin + np.array([0.3, 1.0, 0.8])
    g[-3:] = p_l - origin
    # first order: a small pure scale of the state is read back as its log scale
    np.testing.assert_allclose(f @ (0.002 * g), 0.002, rtol=1e-12)
    L = rng.normal(size=(n, n)) * 2e-4
    Sigma = L @ L.T + 0.002**2 * np.outer(g, g)  # some of it a common scale
    e = rng.multivariate_normal(np.zeros(n), Sigma, size=40_000)
    left = e[:, -3:] - np.outer(e @ f, g[-3:])
    u = Sigma @ f
    predicted = ident.without_scale(Sigma[-3:, -3:], g[-3:], u[-3:], float(f @ u))
    np.testing.assert_allclose(np.cov(left.T), predicted, rtol=0.05, atol=0.02 * np.max(np.abs(predicted)))
    assert np.trace(predicted) < 0.5 * np.trace(Sigma[-3:, -3:])  # the scale's share is gone
    # a pure common-scale uncertainty is removed entirely
    pure = 0.002**2 * np.outer(g, g)
    u = pure @ f
    np.testing.assert_allclose(ident.without_scale(pure[-3:, -3:], g[-3:], u[-3:], float(f @ u)), 0.0, atol=1e-15)
    # a consider error that is a pure scale leaves nothing; one that is not keeps its non-scale part
    S = np.column_stack([g, np.eye(n)[:, -1]])
    S_free = ident.sensitivities_without_scale(S, f, g)
    np.testing.assert_allclose(S_free[:, 0], 0.0, atol=1e-15)
    np.testing.assert_allclose(S_free[-3:, 1], [0.0, 0.0, 1.0])
