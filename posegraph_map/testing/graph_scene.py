"""Seeded synthetic back-end inputs (no images): a flat wall with QR codes, an arm on a crawler.

Used by the tests and the timing benchmark. The wall is the plane y = ``wall_y_m`` of the
world, QR centres lie on it; station k's nominal base sits at x = k * ``station_spacing_m``.
Everything the graph consumes is generated from a ground truth that is returned alongside:
arm hand poses (true pose composed with white noise), QR centres in the camera frame with a
depth-dependent covariance, and ICP edges whose information has rank 3 (a plane constrains
the two tilts and the offset along its normal only) and whose measurement is noisy only there.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from posegraph_map.backend.graph import CaptureInput
from posegraph_map.datatypes import CameraIntrinsics, IcpEdge, QRObservation, Station
from posegraph_map.geometry import Rz, invert, make_T, matrix_from_rotvec, perturb, se3_exp
from posegraph_map.testing import D435_640

PAPER_T_HAND_CAMERA = make_T(Rz(np.pi), [0.0, 0.055, -0.065])


@dataclass
class SyntheticScene:
    captures: list[CaptureInput]
    stations: list[Station]
    T_hand_camera_nominal: np.ndarray
    qr: list[QRObservation]
    edges: list[IcpEdge]
    truth_T_world_camera: dict[int, np.ndarray]
    truth_T_world_base: dict[int, np.ndarray]
    truth_T_hand_camera: np.ndarray
    truth_landmarks: dict[str, np.ndarray]  # text (or text#k for planted repeats) -> p_world
    intrinsics: CameraIntrinsics = D435_640
    notes: dict = field(default_factory=dict)


def read_with_depth_scale(scene: SyntheticScene, s: float) -> tuple[list[QRObservation], list[IcpEdge]]:
    """The scene's QR points and ICP edges as a depth camera reading ``1 - s`` of every length would give them:
    each camera-frame point and each edge's translation shrunk by ``1 - s`` (rotations unchanged)."""
    qr = [dataclasses.replace(o, p_camera=(1 - s) * np.asarray(o.p_camera)) for o in scene.qr]
    edges = []
    for e in scene.edges:
        T = np.array(e.T_i_j, float)
        T[:3, 3] *= 1 - s
        edges.append(dataclasses.replace(e, T_i_j=T))
    return qr, edges


def _camera_rotation(rng: np.random.Generator, max_tilt_rad: float, max_roll_rad: float) -> np.ndarray:
    """R_world_camera looking into the wall (+y world), tilted and rolled at random."""
    # Base: camera z = +y world (into the wall), x = +x world, y = -z world (image down = world down).
    R0 = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
    axis = rng.normal(size=2)
    axis /= np.linalg.norm(axis)
    tilt = rng.uniform(0, max_tilt_rad) * np.array([axis[0], axis[1], 0.0])
    roll = np.array([0.0, 0.0, rng.uniform(-max_roll_rad, max_roll_rad)])
    return R0 @ matrix_from_rotvec(tilt) @ matrix_from_rotvec(roll)


def plane_information(R_world_camera: np.ndarray, p_world_camera: np.ndarray, wall_y_m: float,
                      sigma_m: float, n_points: int, rng: np.random.Generator) -> np.ndarray:
    """6x6 point-to-plane information (rank 3) of a wall patch seen by a camera, in its tangent."""
    n_cam = R_world_camera.T @ np.array([0.0, 1.0, 0.0])
    dist = wall_y_m - p_world_camera[1]
    uv = rng.uniform(-0.15, 0.15, size=(n_points, 2))
    pts_world = np.column_stack([p_world_camera[0] + uv[:, 0], np.full(n_points, wall_y_m), p_world_camera[2] + uv[:, 1]])
    pts_cam = (pts_world - p_world_camera) @ R_world_camera
    del dist
    A = np.column_stack([np.cross(pts_cam, n_cam), np.tile(n_cam, (n_points, 1))])
    return A.T @ A / sigma_m**2


def make_scene(
    seed: int = 0,
    n_stations: int = 2,
    captures_per_station: int = 30,
    n_landmarks: int = 10,
    arm_sigma_translation_m: float = 0.002,
    arm_sigma_rotation_rad: float = np.radians(0.2),
    hand_eye_offset_translation_m: float = 0.005,
    hand_eye_offset_rotation_rad: float = np.radians(1.0),
    station_sigma_translation_m: float = 0.05,
    station_sigma_rotation_rad: float = 0.02,
    station_offset_translation_m: float = 0.03,
    station_offset_rotation_rad: float = 0.01,
    max_tilt_rad: float = np.radians(30.0),
    max_roll_rad: float = np.radians(90.0),
    distance_range_m: tuple[float, float] = (0.3, 0.6),
    station_spacing_m: float = 0.6,
    wall_y_m: float = 0.8,
    wall_height_m: tuple[float, float] = (0.0, 0.6),
    icp_neighbours: int = 2,
    icp_sigma_m: float = 0.001,
    icp_points: int = 20,
    qr_sigma_at_half_metre_m: float = 0.0005,
    bearing_only_fraction: float = 0.0,
    max_qr_per_capture: int | None = None,
) -> SyntheticScene:
    """A seeded scene; see the module docstring. Angles in radians, lengths in metres."""
    rng = np.random.default_rng(seed)
    Y_true = PAPER_T_HAND_CAMERA
    offset = np.concatenate([rng.normal(size=3), rng.normal(size=3)])
    offset[:3] *= hand_eye_offset_rotation_rad / np.linalg.norm(offset[:3])
    offset[3:] *= hand_eye_offset_translation_m / np.linalg.norm(offset[3:])
    Y_nominal = Y_true @ se3_exp(offset)

    stations, truth_S = [], {}
    for k in range(n_stations):
        nominal = make_T(None, [k * station_spacing_m, 0.0, 0.0])
        if k == 0:
            stations.append(Station(0, nominal, 0.0, 0.0))
            truth_S[0] = nominal
        else:
            stations.append(Station(k, nominal, station_sigma_translation_m, station_sigma_rotation_rad))
            truth_S[k] = perturb(nominal, station_offset_translation_m, station_offset_rotation_rad, rng)

    x_lo, x_hi = -0.35, (n_stations - 1) * station_spacing_m + 0.35
    texts = [f"QR-{j:03d}" for j in range(n_landmarks)]
    landmarks = {
        t: np.array([rng.uniform(x_lo, x_hi), wall_y_m, rng.uniform(*wall_height_m)]) for t in texts
    }

    cov_hand = np.diag([arm_sigma_rotation_rad**2] * 3 + [arm_sigma_translation_m**2] * 3)
    captures, truth_W, qr = [], {}, []
    K = D435_640
    cid = 0
    for k in range(n_stations):
        for _ in range(captures_per_station):
            R = _camera_rotation(rng, max_tilt_rad, max_roll_rad)
            target = np.array([k * station_spacing_m + rng.uniform(-0.3, 0.3), wall_y_m, rng.uniform(*wall_height_m)])
            p = target - rng.uniform(*distance_range_m) * R[:, 2]
            W = make_T(R, p)
            truth_W[cid] = W
            T_bh_true = invert(truth_S[k]) @ W @ invert(Y_true)
            T_bh = perturb(T_bh_true, arm_sigma_translation_m, arm_sigma_rotation_rad, rng)
            captures.append(CaptureInput(cid, k, T_bh, cov_hand.copy()))
            seen = []
            for text, L in landmarks.items():
                p_cam = invert(W)[:3, :3] @ L + invert(W)[:3, 3]
                if p_cam[2] < 0.15:
                    continue
                uv = K.project(p_cam)[0]
                if 10 <= uv[0] < K.width - 10 and 10 <= uv[1] < K.height - 10:
                    seen.append((text, p_cam, uv))
            if max_qr_per_capture is not None and len(seen) > max_qr_per_capture:
                seen = [seen[i] for i in rng.choice(len(seen), max_qr_per_capture, replace=False)]
            for text, p_cam, uv in seen:
                qr.append(_observation(cid, text, p_cam, uv, qr_sigma_at_half_metre_m, bearing_only_fraction, rng))
            cid += 1

    edges = _icp_edges(captures, truth_W, wall_y_m, icp_neighbours, icp_sigma_m, icp_points, rng)
    return SyntheticScene(captures, stations, Y_nominal, qr, edges, truth_W, truth_S, Y_true, landmarks)


def _observation(cid, text, p_cam, uv, sigma_half_m, bearing_only_fraction, rng) -> QRObservation:
    sigma = sigma_half_m * (p_cam[2] / 0.5) ** 2 + 0.0002
    cov = np.diag([sigma**2, sigma**2, (2 * sigma) ** 2])  # depth noisier than lateral
    p_obs = p_cam + rng.multivariate_normal(np.zeros(3), cov)
    ray = p_cam / np.linalg.norm(p_cam)
    bearing_only = bool(rng.uniform() < bearing_only_fraction)
    corners = uv + np.array([[-10, -10], [10, -10], [10, 10], [-10, 10]], dtype=float)
    return QRObservation(
        capture_id=cid, text=text, corners_px=corners, center_px=uv.copy(), ray_camera=ray,
        bearing_only=bearing_only, p_camera=None if bearing_only else p_obs, cov_p_camera=None if bearing_only else cov,
        size_m=0.05,
    )


def _icp_edges(captures, truth_W, wall_y_m, neighbours, sigma_m, n_points, rng) -> list[IcpEdge]:
    ids = [c.id for c in captures]
    centres = np.array([truth_W[i][:3, 3] for i in ids])
    edges = []
    for a, i in enumerate(ids):
        d = np.linalg.norm(centres - centres[a], axis=1)
        order = [b for b in np.argsort(d) if b > a][:neighbours]
        for b in order:
            j = ids[b]
            Wi, Wj = truth_W[i], truth_W[j]
            info = plane_information(Wj[:3, :3], Wj[:3, 3], wall_y_m, sigma_m, n_points, rng)
            lam, V = np.linalg.eigh(info)
            keep = lam > 1e-6 * lam.max()
            xi = V[:, keep] @ (rng.normal(size=int(keep.sum())) / np.sqrt(lam[keep]))
            info_clean = (V[:, keep] * lam[keep]) @ V[:, keep].T
            T_i_j = invert(Wi) @ Wj @ se3_exp(xi)
            edges.append(IcpEdge(i, j, T_i_j, info_clean, int(keep.sum()), fitness=0.9, inlier_rmse_m=sigma_m, overlap=0.5))
    return edges
