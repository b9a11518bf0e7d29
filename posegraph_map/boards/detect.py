"""Board corners in an image, with OpenCV's detectors (the one module that calls them).

Corners come back on OpenCV's pixel-centre convention, sub-pixel refined, keyed by the
corner ids of ``BoardTarget.corner_points`` so that a partial view (ChArUco, AprilTag) still
pairs each pixel with its board point.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from posegraph_map.boards.targets import BoardTarget

SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4)
APRILTAG_DICTS = {
    "16h5": cv2.aruco.DICT_APRILTAG_16h5, "25h9": cv2.aruco.DICT_APRILTAG_25h9,
    "36h10": cv2.aruco.DICT_APRILTAG_36h10, "36h11": cv2.aruco.DICT_APRILTAG_36h11,
}


@dataclass
class BoardDetection:
    """Corners of one board in one image: ``ids[k]`` is seen at pixel ``corners_px[k]``."""

    ids: np.ndarray  # (N,) int corner ids
    corners_px: np.ndarray  # (N, 2) float64, pixel-centre convention

    def __len__(self) -> int:
        return len(self.ids)

    def points_board(self, target: BoardTarget) -> np.ndarray:
        pts = target.corner_points()
        return np.array([pts[int(i)] for i in self.ids])

    def half_turned(self, target: BoardTarget) -> "BoardDetection":
        """The same corners read from the opposite corner of a symmetric chessboard."""
        n = target.cols * target.rows
        return BoardDetection(n - 1 - self.ids, self.corners_px.copy())


def _gray(image: np.ndarray) -> np.ndarray:
    if image.ndim == 2:
        return image if image.dtype == np.uint8 else cv2.convertScaleAbs(image)
    return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)


def min_corners(target: BoardTarget) -> int:
    """Fewest corners a view needs for a board pose: one tag's four, or six ChArUco corners."""
    return {"chessboard": target.cols * target.rows, "charuco": 6, "apriltag": 4}[target.kind]


def detect_board(image: np.ndarray, target: BoardTarget) -> BoardDetection | None:
    """Corners of ``target`` in an RGB or grey image, or None when too few are found."""
    gray = _gray(image)
    if target.kind == "chessboard":
        det = _chessboard(gray, target)
    elif target.kind == "charuco":
        det = _charuco(gray, target)
    else:
        det = _apriltags(gray, target)
    if det is None or len(det) < min_corners(target):
        return None
    return det


def _chessboard(gray: np.ndarray, target: BoardTarget) -> BoardDetection | None:
    pattern = (target.cols, target.rows)
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    found, corners = cv2.findChessboardCorners(gray, pattern, flags=flags)
    if not found:
        return None
    corners = cv2.cornerSubPix(gray, corners, (5, 5), (-1, -1), SUBPIX_CRITERIA)
    return BoardDetection(np.arange(len(corners)), corners.reshape(-1, 2).astype(np.float64))


def _charuco(gray: np.ndarray, target: BoardTarget) -> BoardDetection | None:
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, target.dictionary))
    board = cv2.aruco.CharucoBoard((target.cols, target.rows), target.square_m, target.marker_m, dictionary)
    corners, ids, _, _ = cv2.aruco.CharucoDetector(board).detectBoard(gray)
    if ids is None or len(ids) == 0:
        return None
    return BoardDetection(ids.reshape(-1).astype(int), corners.reshape(-1, 2).astype(np.float64))


def _apriltags(gray: np.ndarray, target: BoardTarget) -> BoardDetection | None:
    dictionary = cv2.aruco.getPredefinedDictionary(APRILTAG_DICTS[target.dictionary])
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    corners, ids, _ = cv2.aruco.ArucoDetector(dictionary, params).detectMarkers(gray)
    if ids is None:
        return None
    wanted = set(range(target.first_id, target.first_id + target.cols * target.rows))
    out_ids, out_px = [], []
    for tag, quad in zip(ids.reshape(-1), corners):
        if int(tag) in wanted:
            out_ids += [4 * int(tag) + k for k in range(4)]
            out_px.append(quad.reshape(4, 2))
    if not out_ids:
        return None
    return BoardDetection(np.array(out_ids), np.concatenate(out_px).astype(np.float64))


def board_pose_pnp(det: BoardDetection, target: BoardTarget, K: np.ndarray) -> tuple[np.ndarray, float] | None:
    """T_camera_board from the (undistorted) corners, and the RMS reprojection error in pixels."""
    obj = det.points_board(target)
    img = det.corners_px
    flag = cv2.SOLVEPNP_IPPE if len(obj) >= 4 else cv2.SOLVEPNP_ITERATIVE
    ok, rvec, tvec = cv2.solvePnP(obj, img, K, None, flags=flag)
    if not ok:
        return None
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, None, rvec, tvec)
    proj, _ = cv2.projectPoints(obj, rvec, tvec, K, None)
    rms = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img) ** 2, axis=1))))
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rvec)[0]
    T[:3, 3] = tvec.reshape(3)
    return T, rms


def undistort_pixels(corners_px: np.ndarray, K: np.ndarray, distortion) -> np.ndarray:
    """Corners of a distorted image moved to where the undistorted pinhole camera K sees them."""
    if not any(abs(d) > 0 for d in distortion):
        return corners_px
    pts = cv2.undistortPoints(corners_px.reshape(-1, 1, 2), K, np.asarray(distortion, dtype=float), P=K)
    return pts.reshape(-1, 2).astype(np.float64)
