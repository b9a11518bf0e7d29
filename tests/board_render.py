"""Test helper: render calibration boards seen by a pinhole camera (plain OpenCV warps).

Independent of ``posegraph_map.boards`` on purpose: the boards are drawn from their printed
layout (squares, tags) and a homography, not from the estimator's corner tables.
"""

from __future__ import annotations

import cv2
import numpy as np

PX_PER_M = 4000.0  # texture resolution: 0.25 mm per texel


def _chessboard_texture(cols: int, rows: int, square_m: float, margin_m: float) -> tuple[np.ndarray, float]:
    s = int(round(square_m * PX_PER_M))
    m = int(round(margin_m * PX_PER_M))
    tex = np.full(((rows + 1) * s + 2 * m, (cols + 1) * s + 2 * m), 255, np.uint8)
    for b in range(rows + 1):
        for a in range(cols + 1):
            if (a + b) % 2 == 0:
                tex[m + b * s : m + (b + 1) * s, m + a * s : m + (a + 1) * s] = 0
    # texel edge 0 of the squares sits at board coordinate -square (the first inner corner is the origin)
    return tex, margin_m + square_m


def _apriltag_texture(cols, rows, tag_m, gap_m, family_dict, first_id, margin_m):
    s = int(round(tag_m * PX_PER_M))
    g = int(round(gap_m * PX_PER_M))
    m = int(round(margin_m * PX_PER_M))
    dictionary = cv2.aruco.getPredefinedDictionary(family_dict)
    tex = np.full((rows * s + (rows - 1) * g + 2 * m, cols * s + (cols - 1) * g + 2 * m), 255, np.uint8)
    for r in range(rows):
        for c in range(cols):
            tag = cv2.aruco.generateImageMarker(dictionary, first_id + r * cols + c, s)
            y0, x0 = m + r * (s + g), m + c * (s + g)
            tex[y0 : y0 + s, x0 : x0 + s] = tag
    return tex, margin_m


def _charuco_texture(cols, rows, square_m, marker_m, dict_id, margin_m):
    s = int(round(square_m * PX_PER_M))
    m = int(round(margin_m * PX_PER_M))
    board = cv2.aruco.CharucoBoard((cols, rows), square_m, marker_m, cv2.aruco.getPredefinedDictionary(dict_id))
    img = board.generateImage((cols * s, rows * s), marginSize=0, borderBits=1)
    tex = np.full((rows * s + 2 * m, cols * s + 2 * m), 255, np.uint8)
    tex[m : m + rows * s, m : m + cols * s] = img
    return tex, margin_m


def render(texture: np.ndarray, origin_offset_m: float, K: np.ndarray, T_camera_board: np.ndarray,
           size: tuple[int, int] = (640, 480), supersample: int = 4) -> np.ndarray:
    """Grey image of the texture (board plane z = 0) seen from T_camera_board, area-sampled.

    Texel u's centre is at board x = (u + 0.5) / ppm - offset; the image is rendered ``supersample``
    times larger (pixel-centre convention kept) and averaged down, so edges are anti-aliased.
    """
    A = np.array([[1 / PX_PER_M, 0, 0.5 / PX_PER_M - origin_offset_m], [0, 1 / PX_PER_M, 0.5 / PX_PER_M - origin_offset_m], [0, 0, 1]])
    k = supersample
    K_big = np.array([[K[0, 0] * k, 0, (K[0, 2] + 0.5) * k - 0.5], [0, K[1, 1] * k, (K[1, 2] + 0.5) * k - 0.5], [0, 0, 1]])
    Rt = np.column_stack([T_camera_board[:3, 0], T_camera_board[:3, 1], T_camera_board[:3, 3]])
    big = cv2.warpPerspective(texture, K_big @ Rt @ A, (size[0] * k, size[1] * k), flags=cv2.INTER_LINEAR, borderValue=160)
    return cv2.resize(big, size, interpolation=cv2.INTER_AREA)


def chessboard_image(cols, rows, square_m, K, T_camera_board, size=(640, 480)):
    tex, off = _chessboard_texture(cols, rows, square_m, square_m)
    return render(tex, off, K, T_camera_board, size)


def apriltag_image(cols, rows, tag_m, gap_m, K, T_camera_board, first_id=0, size=(640, 480)):
    tex, off = _apriltag_texture(cols, rows, tag_m, gap_m, cv2.aruco.DICT_APRILTAG_36h11, first_id, tag_m / 2)
    return render(tex, off, K, T_camera_board, size)


def charuco_image(cols, rows, square_m, marker_m, dict_id, K, T_camera_board, size=(640, 480)):
    tex, off = _charuco_texture(cols, rows, square_m, marker_m, dict_id, square_m / 2)
    return render(tex, off, K, T_camera_board, size)


def look_at(eye: np.ndarray, target: np.ndarray, down=(0.0, 1.0, 0.0)) -> np.ndarray:
    """T_board_camera for a camera at ``eye`` (z < 0: in front of the printed face) looking at ``target``,
    its image y axis roughly along ``down`` (board frame: x right, y down the print, z into the board)."""
    z = np.asarray(target, float) - np.asarray(eye, float)
    z /= np.linalg.norm(z)
    x = np.cross(down, z)
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, np.cross(z, x), z])
    T[:3, 3] = eye
    return T
