"""The benchmark's baselines: OpenCV hand-eye wrappers and Open3D multiway registration."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from benchmarks import opencv_handeye as he
from posegraph_map.datatypes import CameraIntrinsics, QRObservation
from posegraph_map.geometry import angle_between_rad, invert, make_T, matrix_from_rotvec, se3_exp
from posegraph_map.testing import look_at

VISP = Path(__file__).resolve().parents[2] / "shared" / "data" / "visp_handeye_franka_d435" / "data-eye-in-hand"
CAMERA = CameraIntrinsics(640, 480, 612.4, 610.6, 314.3, 237.8)


def _random_pose(rng: np.random.Generator, rot_rad: float, trans_m: float) -> np.ndarray:
    return se3_exp(np.concatenate([rng.normal(0, rot_rad, 3), rng.normal(0, trans_m, 3)]))


def _exact_views(seed: int, n: int = 12):
    """Exact AX = XB data: known X = T_hand_camera, target fixed in the base frame."""
    rng = np.random.default_rng(seed)
    X = make_T(matrix_from_rotvec([0.1, -0.2, 3.0]), [0.01, 0.055, -0.065])
    T_base_target = make_T(matrix_from_rotvec([0.3, 0.1, -0.2]), [0.6, 0.2, 0.1])
    hands = [make_T(matrix_from_rotvec([np.pi, 0, 0]), [0.4, 0.1, 0.4]) @ _random_pose(rng, 0.4, 0.1) for _ in range(n)]
    targets = [invert(X) @ invert(T) @ T_base_target for T in hands]
    return X, T_base_target, hands, targets


@pytest.mark.parametrize("method", he.ALL_METHODS)
def test_every_opencv_method_recovers_exact_hand_eye(method):
    X, _, hands, targets = _exact_views(seed=3)
    X_est = he.calibrate(hands, targets, method)
    assert np.linalg.norm(X_est[:3, 3] - X[:3, 3]) < 1e-6
    assert angle_between_rad(X_est[:3, :3], X[:3, :3]) < 1e-6


@pytest.mark.parametrize("method", tuple(he.ROBOT_WORLD_METHODS))
def test_robot_world_also_recovers_the_target_in_the_base(method):
    X, T_base_target, hands, targets = _exact_views(seed=5)
    X_est, T_bt = he.calibrate_robot_world_hand_eye(hands, targets, method)
    assert np.linalg.norm(T_bt[:3, 3] - T_base_target[:3, 3]) < 1e-6
    assert angle_between_rad(T_bt[:3, :3], T_base_target[:3, :3]) < 1e-6
    assert np.linalg.norm(X_est[:3, 3] - X[:3, 3]) < 1e-6


def test_too_few_views_is_a_hand_eye_error_and_calibrate_all_records_it():
    _, _, hands, targets = _exact_views(seed=1, n=2)
    with pytest.raises(he.HandEyeError):
        he.calibrate_hand_eye(hands, targets, "tsai")
    views = he.TargetViews("A", 0, [0, 1], hands, targets)
    out = he.calibrate_all(views, ("park", "rw-li"))
    assert out["park"].T_hand_camera is None and "at least 3" in out["park"].error
    assert out["rw-li"].T_hand_camera is None


def test_noisy_views_degrade_gracefully():
    """2 mm / 0.2 deg target noise: every method within a few cm and a degree (sanity, not a target)."""
    rng = np.random.default_rng(11)
    X, _, hands, targets = _exact_views(seed=7, n=25)
    noisy = [T @ _random_pose(rng, np.radians(0.2), 0.002) for T in targets]
    for m in he.ALL_METHODS:
        X_est = he.calibrate(hands, noisy, m)
        assert np.linalg.norm(X_est[:3, 3] - X[:3, 3]) < 0.03, m
        assert np.degrees(angle_between_rad(X_est[:3, :3], X[:3, :3])) < 1.0, m


def _observation(T_camera_code: np.ndarray, size_m: float, capture_id: int = 0, text: str = "A") -> QRObservation:
    h = size_m / 2
    corners_code = np.array([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]])  # TL TR BR BL, y down
    p_cam = corners_code @ T_camera_code[:3, :3].T + T_camera_code[:3, 3]
    px = CAMERA.project(p_cam)
    centre = T_camera_code[:3, 3]
    return QRObservation(
        capture_id, text, px, CAMERA.project(centre)[0], centre / np.linalg.norm(centre), False,
        p_camera=centre.copy(), R_camera_code=T_camera_code[:3, :3].copy(), size_m=size_m,
    )


def test_pnp_code_pose_matches_the_code_frame_convention():
    # a code 0.4 m ahead, tilted 25 deg, rolled 30 deg: x along the top edge, y down, z into the wall
    R = matrix_from_rotvec([np.radians(25), 0, 0]) @ matrix_from_rotvec([0, 0, np.radians(30)])
    T = make_T(R, [0.03, -0.02, 0.4])
    obs = _observation(T, 0.06)
    T_pnp = he.code_pose_pnp(obs, CAMERA)
    assert T_pnp is not None
    assert np.linalg.norm(T_pnp[:3, 3] - T[:3, 3]) < 1e-6
    assert angle_between_rad(T_pnp[:3, :3], R) < 1e-6
    assert np.allclose(he.code_pose_depth(obs), T)
    obs.size_m = None
    assert he.code_pose_pnp(obs, CAMERA) is None


def test_collect_target_views_picks_the_most_seen_code_and_calibrates():
    X, T_base_target, hands, _ = _exact_views(seed=9, n=10)
    T_base_other = T_base_target @ make_T(t=[0.2, 0.0, 0.0])
    observations, stations, T_bh = {}, {}, {}
    for k, T in enumerate(hands):
        obs = [_observation(invert(X) @ invert(T) @ T_base_target, 0.1, k, "REF")]
        if k < 4:  # a second code seen less often; one capture sees a repeated text twice
            obs.append(_observation(invert(X) @ invert(T) @ T_base_other, 0.1, k, "OTHER"))
        if k == 2:
            obs.append(_observation(invert(X) @ invert(T) @ T_base_other, 0.1, k, "OTHER"))
        observations[k], stations[k], T_bh[k] = obs, 0, T
    views = he.collect_target_views(observations, stations, T_bh, CAMERA, "pnp")
    assert [(v.text, len(v)) for v in views] == [("REF", 10), ("OTHER", 3)]
    X_est = he.calibrate(views[0].T_base_hand, views[0].T_camera_target, "park")
    assert np.linalg.norm(X_est[:3, 3] - X[:3, 3]) < 1e-5


def _read_visp_pose(path: Path) -> np.ndarray:
    import yaml

    v = np.array(yaml.safe_load(path.read_text())["data"], dtype=float).reshape(6)
    return make_T(matrix_from_rotvec(v[3:]), v[:3])  # [t, theta-u]


@pytest.mark.skipif(not VISP.is_dir(), reason="ViSP eye-in-hand data not present")
def test_opencv_park_reproduces_visp_on_real_franka_data():
    import cv2

    cam = CameraIntrinsics(640, 480, 607.5931396484375, 607.574951171875, 323.46282958984375, 243.25529479980469)
    pattern, square = (9, 6), 0.0236
    obj = np.zeros((pattern[0] * pattern[1], 3))
    obj[:, :2] = np.mgrid[0 : pattern[0], 0 : pattern[1]].T.reshape(-1, 2) * square
    hands, targets = [], []
    for i in range(1, 9):
        gray = cv2.imread(str(VISP / f"franka_image-{i}.png"), cv2.IMREAD_GRAYSCALE)
        found, corners = cv2.findChessboardCorners(gray, pattern)
        assert found, i
        corners = cv2.cornerSubPix(gray, corners, (5, 5), (-1, -1), (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4))
        ok, rvec, tvec = cv2.solvePnP(obj, corners, cam.K, np.zeros(5))
        assert ok
        targets.append(make_T(cv2.Rodrigues(rvec)[0], tvec.reshape(3)))
        hands.append(_read_visp_pose(VISP / f"franka_pose_rPe_{i}.yaml"))
    X = he.calibrate_hand_eye(hands, targets, "park")
    visp_eMc = make_T(matrix_from_rotvec([0.001783530191, 0.009173747947, 1.581782359]), [0.05771519632, -0.03392488515, -0.04227690244])
    assert np.linalg.norm(X[:3, 3] - visp_eMc[:3, 3]) < 1e-3
    assert np.degrees(angle_between_rad(X[:3, :3], visp_eMc[:3, :3])) < 0.05
    # the other methods land near it on real data, not on it (measured: tsai 2.0 mm, horaud 0.13,
    # andreff 7.7, daniilidis 0.47, rw-shah 2.1, rw-li 43 mm: Li's linear solution with 8 poses)
    for m in he.ALL_METHODS:
        Xm = he.calibrate(hands, targets, m)
        limit_m = 0.06 if m == "rw-li" else 0.01
        assert np.linalg.norm(Xm[:3, 3] - visp_eMc[:3, 3]) < limit_m, m
        assert np.degrees(angle_between_rad(Xm[:3, :3], visp_eMc[:3, :3])) < 0.5, m


# --------------------------------------------------------------------------- Open3D multiway


def _corner_scene(rng: np.random.Generator, n: int = 60000) -> tuple[np.ndarray, np.ndarray]:
    """Points and normals of a room corner (three planes) with a box on it: ICP is fully constrained."""
    pts, nrm = [], []
    for axis in range(3):
        p = rng.uniform(0, 1.2, (n // 4, 3))
        p[:, axis] = 0
        nv = np.zeros(3)
        nv[axis] = 1
        pts.append(p)
        nrm.append(np.tile(nv, (len(p), 1)))
    box = rng.uniform(0, 1, (n // 4, 3)) * 0.2 + np.array([0.4, 0.4, 0.0])
    face = rng.integers(0, 3, len(box))
    box[np.arange(len(box)), face] = np.array([0.6, 0.6, 0.2])[face]
    nb = np.zeros((len(box), 3))
    nb[np.arange(len(box)), face] = 1
    pts.append(box)
    nrm.append(nb)
    return np.concatenate(pts), np.concatenate(nrm)


def test_multiway_registration_pulls_perturbed_cameras_back_together():
    from benchmarks.multiway import multiway_registration

    rng = np.random.default_rng(2)
    P, N = _corner_scene(rng)
    truth, init, clouds = {}, {}, {}
    for k in range(8):
        a = np.radians(20 + 7 * k)
        eye = np.array([0.3 + 1.4 * np.cos(a), 0.3 + 1.4 * np.sin(a), 0.9 + 0.05 * k])
        T = look_at(eye, np.array([0.45, 0.45, 0.2]), up=np.array([0.0, 0.0, -1.0]))
        truth[k] = T
        init[k] = T if k == 0 else T @ _random_pose(rng, np.radians(1.0), 0.01)
        p_cam = (P - T[:3, 3]) @ T[:3, :3]
        n_cam = N @ T[:3, :3]
        keep = (p_cam[:, 2] > 0.2) & (np.abs(p_cam[:, 0] / p_cam[:, 2]) < 0.6) & (np.abs(p_cam[:, 1] / p_cam[:, 2]) < 0.45)
        keep &= np.einsum("ij,ij->i", n_cam, p_cam) < 0  # faces seen from the front
        p_cam = p_cam[keep][rng.choice(int(keep.sum()), 4000, replace=False)]
        clouds[k] = (p_cam + rng.normal(0, 0.001, p_cam.shape), None)
    pairs = [(i, j) for i in range(8) for j in range(i + 1, min(8, i + 3))]
    # a capture with no partner: Open3D refuses a disconnected graph, so it must keep its pose
    clouds[99], init[99] = clouds[7], init[7] @ make_T(t=[0.5, 0, 0])
    res = multiway_registration(clouds, init, pairs, reference_id=0)
    assert res.reference_id == 0 and res.pairs_tried == len(pairs) and res.nodes_optimised == 8
    assert np.array_equal(res.T_world_camera[99], init.pop(99))
    res.T_world_camera.pop(99)
    assert res.odometry_edges == 7 and res.loop_edges == 6
    assert np.allclose(res.T_world_camera[0], truth[0])

    def worst(T):
        return max(np.linalg.norm(T[k][:3, 3] - truth[k][:3, 3]) for k in truth)

    assert worst(init) > 0.01
    assert worst(res.T_world_camera) < 0.004


def test_board_of_all_codes_recovers_the_hand_eye_from_exact_views():
    X, T_base_target, hands, _ = _exact_views(seed=13, n=9)
    # three codes on a "wall" (the board frame is the base frame here: station pose = identity)
    codes = {t: T_base_target @ make_T(matrix_from_rotvec([0, 0.1 * k, 0]), [0.12 * k, 0.03 * k, 0]) for k, t in enumerate("ABC")}
    observations, stations, T_bh, T_nominal = {}, {}, {}, {}
    for k, T in enumerate(hands):
        T_camera_base = invert(X) @ invert(T)
        seen = "ABC" if k % 3 == 0 else ("AB" if k % 3 == 1 else "C")
        observations[k] = [_observation(T_camera_base @ codes[t], 0.05, k, t) for t in seen]
        stations[k], T_bh[k], T_nominal[k] = 0, T, T @ X
    board = he.board_from_merge(observations, T_nominal)
    assert set(board) == set("ABC")
    for t in "ABC":
        assert np.allclose(board[t].T_board_code, codes[t], atol=1e-9)
        assert board[t].size_m == pytest.approx(0.05)
    views = he.collect_board_views(observations, stations, T_bh, T_nominal, CAMERA)
    assert len(views) == 1 and len(views[0]) == 9 and views[0].text == "board"
    for T_bh_k, T_cb in zip(views[0].T_base_hand, views[0].T_camera_target):
        assert np.allclose(T_cb, invert(X) @ invert(T_bh_k), atol=1e-6)  # board frame = base frame
    for m in ("park", "rw-shah"):
        X_est = he.calibrate(views[0].T_base_hand, views[0].T_camera_target, m)
        assert np.linalg.norm(X_est[:3, 3] - X[:3, 3]) < 1e-5, m
        assert angle_between_rad(X_est[:3, :3], X[:3, :3]) < 1e-5, m
