"""Calibration boards: target strings, detection on rendered boards, the corner factor, the board graph."""

from __future__ import annotations

from functools import partial

import cv2
import gtsam
import numpy as np
import pytest

from board_render import apriltag_image, charuco_image, chessboard_image, look_at
from posegraph_map.boards.calibrate import resolve_half_turns
from posegraph_map.boards.detect import BoardDetection, board_pose_pnp, detect_board
from posegraph_map.boards.graph import BoardView, reprojection_error, refine_board_graph
from posegraph_map.boards.targets import parse_target, target_from_yaml
from posegraph_map.errors import InputError
from posegraph_map.geometry import angle_between_rad, invert, make_T, matrix_from_rotvec

K = np.array([[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1]])


def pose_error(A, B):
    return np.linalg.norm(A[:3, 3] - B[:3, 3]), np.degrees(angle_between_rad(A[:3, :3], B[:3, :3]))


# --------------------------------------------------------------------------- targets


@pytest.mark.parametrize("text", ["chessboard:9x6:0.0236", "charuco:7x5:0.04:0.03:DICT_4X4_50", "apriltag:3x2:0.04:0.01:36h11:5"])
def test_target_string_and_yaml_round_trip(text):
    t = parse_target(text)
    assert parse_target(t.spec) == t
    assert target_from_yaml("s.yaml", t.to_yaml()) == t


@pytest.mark.parametrize("text, needle", [
    ("chessboard:9x6:23.6", "millimetres"), ("chessboard:9by6:0.02", "COLSxROWS"), ("board:9x6:0.02", "unknown target type"),
    ("charuco:5x4:0.03:0.04", "smaller"), ("charuco:5x4:0.04:0.03:DICT_NOPE", "dictionary"), ("apriltag:2x2:0.04:0:99h1", "family"),
    ("chessboard:9x6", "needs"),
])
def test_bad_target_strings_name_the_problem(text, needle):
    with pytest.raises(InputError) as err:
        parse_target(text)
    assert needle in str(err.value) and "--target" in str(err.value)


def test_corner_geometry():
    cb = parse_target("chessboard:4x3:0.02").corner_points()
    assert len(cb) == 12 and np.allclose(cb[5], [0.02, 0.02, 0.0])
    tags = parse_target("apriltag:2x1:0.04:0.01:36h11:3").corner_points()
    assert sorted(tags) == list(range(12, 20))
    assert np.allclose(tags[4 * 4 + 2], [0.09, 0.04, 0.0])  # tag 4 (second), bottom-right corner
    b = cv2.aruco.CharucoBoard((6, 5), 0.03, 0.022, cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50))
    ch = parse_target("charuco:6x5:0.03:0.022:DICT_4X4_50").corner_points()
    assert np.allclose(np.array([ch[k] for k in sorted(ch)]), b.getChessboardCorners())


# --------------------------------------------------------------------------- detection


@pytest.mark.parametrize("kind", ["chessboard", "apriltag", "charuco"])
def test_detection_and_pnp_on_rendered_boards(kind):
    if kind == "chessboard":
        t = parse_target("chessboard:9x6:0.025")
        T = invert(look_at([0.14, 0.03, -0.42], [0.1, 0.0625, 0.0]))
        img = chessboard_image(9, 6, 0.025, K, T)
    elif kind == "apriltag":
        t = parse_target("apriltag:3x2:0.04:0.01:36h11:5")
        T = invert(look_at([0.05, 0.04, -0.4], [0.07, 0.05, 0.0]))
        img = apriltag_image(3, 2, 0.04, 0.01, K, T, first_id=5)
    else:
        t = parse_target("charuco:6x5:0.03:0.022:DICT_4X4_50")
        T = invert(look_at([0.05, 0.04, -0.4], [0.09, 0.075, 0.0]))
        img = charuco_image(6, 5, 0.03, 0.022, cv2.aruco.DICT_4X4_50, K, T)
    det = detect_board(img, t)
    assert det is not None and len(det) == {"chessboard": 54, "apriltag": 24, "charuco": 20}[kind]
    T_pnp, rms = board_pose_pnp(det, t, K)
    assert rms < 0.3
    mm, deg = pose_error(T_pnp, T)
    assert mm * 1e3 < 1.0 and deg < 0.2
    assert detect_board(np.full((480, 640), 200, np.uint8), t) is None


# --------------------------------------------------------------------------- the corner factor


def test_corner_factor_jacobians_match_numerical_derivatives():
    rng = np.random.default_rng(3)
    pts = np.column_stack([rng.uniform(0, 0.2, (5, 2)), np.zeros(5)])
    Tc = gtsam.Pose3(invert(look_at([0.1, 0.05, -0.5], [0.1, 0.05, 0.0])))
    Tc = gtsam.Pose3(invert(Tc.matrix()))  # T_world_camera with the world = board frame here
    Tb = gtsam.Pose3(make_T(matrix_from_rotvec([0.01, -0.02, 0.03]), [0.002, -0.001, 0.003]))
    uv = rng.uniform(100, 500, (5, 2))
    factor = gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(10), [1, 2], partial(reprojection_error, pts, uv, K))
    values = gtsam.Values()
    values.insert(1, Tc)
    values.insert(2, Tb)
    H = [np.zeros((10, 6), order="F"), np.zeros((10, 6), order="F")]
    e0 = reprojection_error(pts, uv, K, factor, values, H)
    for k, key in enumerate((1, 2)):
        num = np.zeros((10, 6))
        for j in range(6):
            d = np.zeros(6)
            d[j] = 1e-6
            v = gtsam.Values(values)
            v.update(key, values.atPose3(key).compose(gtsam.Pose3.Expmap(d)))
            num[:, j] = (reprojection_error(pts, uv, K, factor, v, None) - e0) / 1e-6
        assert np.allclose(H[k], num, atol=1e-3 * np.abs(num).max())


# --------------------------------------------------------------------------- the graph on synthetic views

X_TRUE = make_T(matrix_from_rotvec([0.0, 0.0, np.pi / 2]) @ matrix_from_rotvec([0.02, -0.01, 0.0]), [0.05, -0.03, -0.04])
B_TRUE = make_T(matrix_from_rotvec([np.pi, 0.0, 0.0]), [0.5, 0.1, 0.0])  # the board, printed face up, z into the table


def synthetic_views(n=10, sigma_px=0.3, sigma_arm_m=0.001, sigma_arm_rad=np.radians(0.1), rotate=True, seed=0):
    rng = np.random.default_rng(seed)
    t = parse_target("chessboard:9x6:0.025")
    pts = np.array(list(t.corner_points().values()))
    views, truth = [], {}
    for i in range(n):
        eye = np.array([0.1, 0.06, -0.35]) + rng.uniform(-0.12, 0.12, 3) * [1, 1, 0.3]
        T_board_camera = look_at(eye if rotate else np.array([0.1, 0.06, -0.35]) + [0.03 * i, 0.01 * i, 0], [0.1, 0.0625, 0.0])
        if rotate:
            T_board_camera = T_board_camera @ make_T(matrix_from_rotvec([0, 0, rng.uniform(-0.6, 0.6)]))
        T_world_camera = B_TRUE @ T_board_camera
        T_world_hand = T_world_camera @ invert(X_TRUE)
        noise = make_T(matrix_from_rotvec(rng.normal(0, sigma_arm_rad, 3)), rng.normal(0, sigma_arm_m, 3))
        q = (invert(T_board_camera)[:3, :3] @ pts.T).T + invert(T_board_camera)[:3, 3]
        uv = q[:, :2] / q[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2] + rng.normal(0, sigma_px, (len(pts), 2))
        det = BoardDetection(np.arange(len(pts)), uv)
        T_pnp, _ = board_pose_pnp(det, t, K)
        views.append(BoardView(i, T_world_hand @ noise, pts, uv, T_pnp))
        truth[i] = T_world_camera
    return views, truth


def test_board_graph_recovers_hand_eye_with_an_honest_covariance():
    views, truth = synthetic_views(n=12)
    r = refine_board_graph(views, K, np.eye(4))
    mm, deg = pose_error(r.T_hand_camera, X_TRUE)
    assert mm < 4e-3 and deg < 0.4  # 1 mm / 0.1 deg arm noise over 12 views: ~1 mm, 0.1 deg sigma
    xi = gtsam.Pose3.Logmap(gtsam.Pose3(r.T_hand_camera).between(gtsam.Pose3(X_TRUE)))
    assert np.all(np.abs(xi) / np.sqrt(np.diag(r.cov_hand_eye)) < 4.0)
    # variance components recover the simulated noise levels
    assert r.sigmas["corner_px"] == pytest.approx(0.3, rel=0.15)
    assert r.sigmas["arm_translation_m"] == pytest.approx(0.001, rel=0.5)
    assert r.sigmas["arm_rotation_rad"] == pytest.approx(np.radians(0.1), rel=0.5)
    assert pose_error(r.T_world_board, B_TRUE)[0] < 3e-3
    assert not r.observability["unobservable"]


def test_pure_translation_is_named_unobservable():
    views, _ = synthetic_views(n=8, rotate=False)
    r = refine_board_graph(views, K, np.eye(4))
    assert any("translation" in name for name in r.observability["unobservable"])
    assert any("turn the hand about two clearly different axes" in w for w in r.warnings)


def test_half_turned_chessboard_views_are_relabelled():
    t = parse_target("chessboard:9x6:0.025")
    views, _ = synthetic_views(n=6)
    dets = [BoardDetection(np.arange(54), v.corners_px.copy()) for v in views]
    reference = [v.T_camera_board.copy() for v in views]
    for k in (2, 4):  # read from the opposite corner, as OpenCV may
        dets[k] = dets[k].half_turned(t)
        views[k].points_board = dets[k].points_board(t)
        views[k].T_camera_board = board_pose_pnp(dets[k], t, K)[0]
    flipped = resolve_half_turns(views, dets, t, K)
    assert flipped == [2, 4]
    for v, T in zip(views, reference):
        assert pose_error(v.T_camera_board, T)[1] < 0.01
