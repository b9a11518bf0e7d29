"""Accuracy against truth: the unobservable base-z gauge is removed exactly, and only it."""

from __future__ import annotations

import numpy as np

from posegraph_map.evaluation import MappedCode, qr_accuracy, without_base_z_gauge
from posegraph_map.geometry import Rz, invert, make_T, transform_points
from posegraph_map.session import QRTruth


def _scene(rng, n_codes=12, n_cams=20):
    T_world_base = make_T(Rz(0.4), np.array([1.0, -0.5, 0.0]))  # a fixed station that is not the world origin
    codes = [QRTruth(f"C{k}", 0.05, p, np.array([0.0, -1.0, 0.0]))
             for k, p in enumerate(np.c_[rng.uniform(-1, 1, n_codes), np.full(n_codes, 0.8), rng.uniform(0, 1.5, n_codes)])]
    cams = {i: make_T(np.eye(3), np.array([rng.uniform(-1, 1), 0.3, rng.uniform(0.2, 1.3)])) for i in range(n_cams)}
    return T_world_base, codes, cams


def test_removes_a_planted_base_z_rotation_and_shift_and_keeps_the_rest():
    rng = np.random.default_rng(8)
    T_wb, codes, cams = _scene(rng)
    # the planted gauge error: about the fixed base's z axis, in the base frame
    G_base = make_T(Rz(np.radians(0.25)), np.array([0.0, 0.0, 0.002]))
    G = T_wb @ G_base @ np.linalg.inv(T_wb)
    noise = 0.0005
    est = [MappedCode(c.text, transform_points(G, c.center_world) + rng.normal(0, noise, 3)) for c in codes]
    T_est = {i: G @ T for i, T in cams.items()}
    before = qr_accuracy(est, codes)["rmse_mm"]
    out = without_base_z_gauge(est, codes, T_est, cams, T_wb)
    assert before > 3.0  # the planted error dominates ...
    assert out["qr_rmse_mm"] < 1.5 * noise * np.sqrt(3) * 1e3  # ... and is all that is removed
    assert out["camera_position_median_mm"] < 0.3
    assert abs(out["removed_rotation_about_base_z_deg"] + 0.25) < 0.02
    assert abs(out["removed_shift_along_base_z_mm"] + 2.0) < 0.3


def test_a_tilt_of_the_map_is_not_removed():
    from posegraph_map.geometry import Rx

    rng = np.random.default_rng(9)
    T_wb, codes, cams = _scene(rng)
    # 0.3 deg about the base's x axis: a scan can see this (the arm model constrains it), so it must stay
    G = T_wb @ make_T(Rx(np.radians(0.3)), np.zeros(3)) @ np.linalg.inv(T_wb)
    est = [MappedCode(c.text, transform_points(G, c.center_world)) for c in codes]
    T_est = {i: G @ T for i, T in cams.items()}
    before = np.median([np.linalg.norm(T_est[i][:3, 3] - cams[i][:3, 3]) for i in cams]) * 1e3
    out = without_base_z_gauge(est, codes, T_est, cams, T_wb)
    assert before > 2.0
    assert out["camera_position_median_mm"] > 0.5 * before  # only the mean height change is a gauge
    assert abs(out["removed_rotation_about_base_z_deg"]) < 0.1  # (the tilt leaks a little into it)


def test_identifiable_hand_eye_absorbs_the_last_joint_error_and_only_that():
    from posegraph_map.evaluation import identifiable_hand_eye
    from posegraph_map.geometry import pose_error
    from posegraph_map.kinematics import load_arm

    rng = np.random.default_rng(3)
    arm = load_arm("kinova-j2n6s300")
    X = make_T(Rz(0.3), np.array([0.0, 0.055, -0.065]))
    last = arm.with_errors(d_d_m=[0, 0, 0, 0, 0, -0.0025], d_offset_rad=[0, 0, 0, 0, 0, np.radians(-0.3)])
    X_id = identifiable_hand_eye(X, arm, last)
    # FK of the nominal arm with the identifiable mount equals the true camera pose at any joints
    for q in rng.uniform(-np.pi, np.pi, (5, 6)):
        t, r = pose_error(arm.forward(q) @ X_id, last.forward(q) @ X)
        assert t < 1e-12 and r < 1e-9
    t, r = pose_error(X_id, X)
    assert 0.0024 < t < 0.0027 and abs(np.degrees(r) - 0.3) < 1e-6
    # an error of an inner joint is not a mount change
    inner = arm.with_errors(d_offset_rad=[0, 0, 0.003, 0, 0, 0])
    assert identifiable_hand_eye(X, arm, inner) is not None  # D is identity for the last joint ...
    assert pose_error(identifiable_hand_eye(X, arm, inner), X)[0] < 1e-12  # ... so nothing is absorbed
    tilted = arm.with_errors(d_a_m=[0, 0, 0, 0, 0, 0.002])
    assert identifiable_hand_eye(X, arm, tilted) is not None  # a6 also rides with the flange


def test_map_distances_follow_the_removed_gauge(tmp_path):
    import open3d as o3d

    rng = np.random.default_rng(5)
    T_wb, codes, cams = _scene(rng)
    # a flat wall y = 0.8 (world) and map points on it, then the whole map turned about the base z axis
    mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.array([[-2.0, 0.8, -1.0], [2.0, 0.8, -1.0], [2.0, 0.8, 3.0], [-2.0, 0.8, 3.0]])),
        o3d.utility.Vector3iVector(np.array([[0, 1, 2], [0, 2, 3]])),
    )
    wall = tmp_path / "wall.ply"
    o3d.io.write_triangle_mesh(str(wall), mesh)
    pts = np.c_[rng.uniform(-1, 1, 5000), np.full(5000, 0.8), rng.uniform(0, 1.5, 5000)]
    G = T_wb @ make_T(Rz(np.radians(0.3)), np.zeros(3)) @ np.linalg.inv(T_wb)
    est = [MappedCode(c.text, transform_points(G, c.center_world)) for c in codes]
    out = without_base_z_gauge(est, codes, {i: G @ T for i, T in cams.items()}, cams, T_wb, transform_points(G, pts), wall)
    from posegraph_map.evaluation import map_accuracy

    assert map_accuracy(transform_points(G, pts), wall)["p95_mm"] > 2.0  # the turned map is off the wall ...
    assert out["map_p95_mm"] < 0.05  # ... and back on it once the gauge is removed


def test_the_planted_base_gauge_is_exactly_the_frame_change_of_a_joint_1_offset_and_d1_error():
    from posegraph_map.evaluation import base_gauge
    from posegraph_map.kinematics import load_arm

    arm = load_arm("kinova-j2n6s300")
    gauge_only = arm.with_errors(d_d_m=[0.0021, 0, 0, 0, 0, 0], d_offset_rad=[np.radians(0.15), 0, 0, 0, 0, 0])
    rot, shift = base_gauge(arm, gauge_only)
    assert abs(rot - np.radians(0.15)) < 1e-12 and abs(shift - 0.0021) < 1e-12
    G = make_T(Rz(rot), [0.0, 0.0, shift])
    for q in np.random.default_rng(5).uniform(-np.pi, np.pi, (4, 6)):
        np.testing.assert_allclose(G @ arm.forward(q), gauge_only.forward(q), atol=1e-12)  # the whole arm, any joints
    # other joint-1 errors are not the gauge: a1 bends the arm differently at each joint angle
    bent = gauge_only.with_errors(d_a_m=[0.002, 0, 0, 0, 0, 0])
    assert base_gauge(arm, bent) == (rot, shift)
    q0, q1 = np.zeros(6), np.full(6, 1.0)
    assert not np.allclose(invert(G) @ bent.forward(q0) @ invert(arm.forward(q0)),
                           invert(G) @ bent.forward(q1) @ invert(arm.forward(q1)), atol=1e-6)
