"""Synthetic RGB-D views of a QR code on a flat wall, with exact truth (for tests and checks).

The code frame has its origin at the code's centre, x along the top edge (TL -> TR),
y down the left edge (TL -> BL), z into the wall; ``T_camera_code`` places it in the
camera. Images are rendered by area sampling (``supersample`` x ``supersample`` points
per pixel on OpenCV's pixel-centre convention), so corners are exact to the convention.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from posegraph_map.datatypes import CameraIntrinsics
from posegraph_map.qr.zxing_decoder import render_qr_modules
from posegraph_map.testing import D435_COLOR_1280



@dataclass
class SyntheticView:
    color_rgb: np.ndarray  # HxWx3 uint8
    depth: np.ndarray  # HxW uint16 (intrinsics.depth_scale units), 0 = none
    corners_px: np.ndarray  # 4x2 true corners, TL TR BR BL, pixel-centre convention
    center_camera: np.ndarray  # 3, metres
    normal_camera: np.ndarray  # 3, towards the camera
    R_camera_code: np.ndarray  # 3x3
    size_m: float


def look_at_code(distance_m: float, tilt_x_rad: float = 0.0, tilt_y_rad: float = 0.0,
                 roll_rad: float = 0.0, offset_camera: np.ndarray | None = None) -> np.ndarray:
    """T_camera_code for a code ``distance_m`` in front of the camera, turned by the given angles."""
    cx, sx = np.cos(tilt_x_rad), np.sin(tilt_x_rad)
    cy, sy = np.cos(tilt_y_rad), np.sin(tilt_y_rad)
    cz, sz = np.cos(roll_rad), np.sin(roll_rad)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = Ry @ Rx @ Rz
    T[:3, 3] = [0.0, 0.0, distance_m] if offset_camera is None else offset_camera
    return T


def _plane_xy(us: np.ndarray, vs: np.ndarray, T_camera_code: np.ndarray, intr: CameraIntrinsics) -> np.ndarray:
    """Code-frame XY (len(vs) x len(us) x 2) where the rays of pixels (us x vs grid) meet the code plane."""
    R, t = T_camera_code[:3, :3], T_camera_code[:3, 3]
    H = intr.K @ np.column_stack([R[:, 0], R[:, 1], t])  # plane (X, Y, 1) -> pixel
    H_inv = np.linalg.inv(H)
    q = H_inv[:, 0][None, None, :] * us[None, :, None] + H_inv[:, 1][None, None, :] * vs[:, None, None] + H_inv[:, 2]
    return q[..., :2] / q[..., 2:3]


def _plane_depth(T_camera_code: np.ndarray, intr: CameraIntrinsics) -> np.ndarray:
    """Camera depth Z (HxW) of the code's plane at every pixel centre (inf/negative where not seen)."""
    R, t = T_camera_code[:3, :3], T_camera_code[:3, 3]
    n = R[:, 2]
    a = n[0] * (np.arange(intr.width) - intr.cx) / intr.fx
    b = n[1] * (np.arange(intr.height) - intr.cy) / intr.fy + n[2]
    with np.errstate(divide="ignore"):
        return (n @ t) / (b[:, None] + a[None, :])


def render_view(
    text: str,
    size_m: float,
    T_camera_code: np.ndarray,
    intrinsics: CameraIntrinsics = D435_COLOR_1280,
    rng: np.random.Generator | None = None,
    *,
    supersample: int = 3,
    blur_sigma_px: float = 0.6,
    image_noise: float = 3.0,
    depth_correlation_px: float = 24.0,
    depth_correlated_fraction: float = 0.85,
    depth_sigma_scale: float = 1.0,
    depth_focal_px: float = 427.3,
    min_depth_m: float = 0.17,
    dark: float = 30.0,  # encoded grey levels (0-255) of ink, paper and wall
    paper: float = 230.0,
    wall: float = 170.0,
    quiet_modules: int = 4,
    gamma: float = 1 / 2.2,
    jpeg_quality: int | None = None,
) -> SyntheticView:
    """One capture of a code on an infinite flat wall, with noisy registered depth."""
    rng = rng or np.random.default_rng(0)
    modules = render_qr_modules(text)
    n = modules.shape[0]
    module_m = size_m / n
    h, w = intrinsics.height, intrinsics.width
    corners_code = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], float) * size_m / 2
    corners_cam = corners_code @ T_camera_code[:3, :3].T + T_camera_code[:3, 3]
    corners_px = intrinsics.project(corners_cam)

    # area-sample the code + quiet zone region only, in linear light (the pixel integrates
    # light, the optics blur it, the camera encodes it with its gamma); the rest is the wall
    dark, paper, wall = ((np.array([dark, paper, wall]) / 255.0) ** (1.0 / gamma)).tolist()
    linear = np.full((h, w), wall, np.float64)
    reach = (n / 2 + quiet_modules + 1) * module_m
    outer = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], float) * reach
    outer_px = intrinsics.project(outer @ T_camera_code[:3, :3].T + T_camera_code[:3, 3])
    x0, y0 = np.maximum(np.floor(outer_px.min(0)).astype(int) - 2, 0)
    x1, y1 = np.minimum(np.ceil(outer_px.max(0)).astype(int) + 2, [w - 1, h - 1])
    if x1 > x0 and y1 > y0:
        offs = (np.arange(supersample) + 0.5) / supersample - 0.5
        us = (np.arange(x0, x1 + 1)[:, None] + offs[None, :]).ravel()
        vs = (np.arange(y0, y1 + 1)[:, None] + offs[None, :]).ravel()
        xy = _plane_xy(us, vs, T_camera_code, intrinsics)
        col = np.floor(xy[..., 0] / module_m + n / 2).astype(int)
        row = np.floor(xy[..., 1] / module_m + n / 2).astype(int)
        inside = (col >= 0) & (col < n) & (row >= 0) & (row < n)
        quiet = (col >= -quiet_modules) & (col < n + quiet_modules) & (row >= -quiet_modules) & (row < n + quiet_modules)
        value = np.where(quiet, paper, wall)
        dark_mask = np.zeros_like(inside)
        dark_mask[inside] = modules[row[inside], col[inside]]
        value = np.where(dark_mask, dark, value)
        hh, ww = y1 - y0 + 1, x1 - x0 + 1
        linear[y0 : y1 + 1, x0 : x1 + 1] = value.reshape(hh, supersample, ww, supersample).mean(axis=(1, 3))
    if blur_sigma_px > 0:
        linear = cv2.GaussianBlur(linear, (0, 0), blur_sigma_px)
    image = 255.0 * np.clip(linear, 0.0, 1.0) ** gamma + rng.normal(0.0, image_noise, linear.shape)
    gray = np.clip(np.round(image), 0, 255).astype(np.uint8)
    if jpeg_quality is not None:
        ok, buf = cv2.imencode(".jpg", gray, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
        gray = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
    color = np.repeat(gray[..., None], 3, axis=2)

    # depth of the wall plane with D435-like, spatially correlated noise, in depth units
    z = _plane_depth(T_camera_code, intrinsics)
    white = rng.normal(0.0, 1.0, (h, w))
    field = white
    if depth_correlation_px > 0:
        # white noise on a coarse grid of step ``depth_correlation_px``, bicubically upsampled
        # (the simulator's model; it averages like a Gaussian blur of sigma 0.33 * step)
        step = max(2, int(round(depth_correlation_px)))
        coarse = rng.normal(0.0, 1.0, (h // step + 3, w // step + 3))
        correlated = cv2.resize(coarse, ((w // step + 3) * step, (h // step + 3) * step), interpolation=cv2.INTER_CUBIC)
        correlated = correlated[:h, :w] / correlated.std()
        field = np.sqrt(depth_correlated_fraction) * correlated + np.sqrt(1.0 - depth_correlated_fraction) * white
    sigma = depth_sigma_scale * z**2 * 0.08 / (depth_focal_px * 0.05)
    z_noisy = z + sigma * field
    depth = np.round(z_noisy / intrinsics.depth_scale)
    depth[~np.isfinite(z) | (z < min_depth_m)] = 0
    depth = np.clip(depth, 0, 65535).astype(np.uint16)

    R = T_camera_code[:3, :3]
    return SyntheticView(color, depth, corners_px, T_camera_code[:3, 3].copy(), -R[:, 2], R.copy(), size_m)
