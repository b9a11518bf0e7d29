"""Locate a decoded QR code in 3D from registered depth: plane fit, centre ray, covariance.

The plane is fitted in inverse depth: a plane n . p = d seen through the normalised ray
(x, y, 1) has 1/Z = (n_x x + n_y y + n_z) / d, which is linear in (x, y, 1). Fitting
w = 1/Z = a x + b y + c robustly (RANSAC, then least squares on the inliers) gives the
plane, and the centre ray (x_c, y_c, 1) meets it at Z_c = 1 / (a x_c + b y_c + c).

Noise model (D435, Intel's tuning guide): per-pixel depth sigma
``sigma_z = Z^2 * subpixel / (f_depth_px * baseline)`` plus the depth unit's quantisation.
A share rho of its variance is spatially correlated over L pixels (the stereo matcher's
window, the projector pattern): that part averages over N pixels like over
N / (1 + N / (4 pi L^2)) independent ones, so a code smaller than one correlation patch
gets no averaging at all; the white part averages as 1/N. A floor covers what averaging
never removes. The centre pixel's noise adds lateral
uncertainty.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np

from posegraph_map.datatypes import CameraIntrinsics
from posegraph_map.qr.config import LocateConfig

logger = logging.getLogger(__name__)


@dataclass
class Location:
    ray_camera: np.ndarray  # 3, unit
    bearing_sigma_rad: float
    p_camera: np.ndarray | None = None
    cov_p_camera: np.ndarray | None = None
    normal_camera: np.ndarray | None = None  # towards the camera
    R_camera_code: np.ndarray | None = None
    size_m: float | None = None
    corners_camera: np.ndarray | None = None  # 4x3
    n_depth_pixels: int = 0
    depth_residual_m: float | None = None


def depth_sigma_m(z_m: np.ndarray | float, cfg: LocateConfig) -> np.ndarray | float:
    """Per-pixel 1-sigma of the depth camera at depth z (stereo model only)."""
    return np.asarray(z_m) ** 2 * cfg.depth_subpixel / (cfg.depth_focal_px * cfg.depth_baseline_m)


def _normalised(uv: np.ndarray, intr: CameraIntrinsics) -> np.ndarray:
    uv = np.atleast_2d(uv)
    return np.stack([(uv[:, 0] - intr.cx) / intr.fx, (uv[:, 1] - intr.cy) / intr.fy, np.ones(len(uv))], axis=1)


def _region_pixels(corners_px: np.ndarray, scale: float, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    centre = corners_px.mean(axis=0)
    quad = centre + (corners_px - centre) * scale
    x0, y0 = np.floor(quad.min(axis=0)).astype(int)
    x1, y1 = np.ceil(quad.max(axis=0)).astype(int)
    x0, y0 = max(x0, 0), max(y0, 0)
    x1, y1 = min(x1, shape[1] - 1), min(y1, shape[0] - 1)
    if x1 <= x0 or y1 <= y0:
        return np.empty(0, int), np.empty(0, int)
    mask = np.zeros((y1 - y0 + 1, x1 - x0 + 1), np.uint8)
    # fillConvexPoly with fractional bits: pixel centres inside the quad
    shift = 4
    pts = np.round((quad - [x0, y0]) * (1 << shift)).astype(np.int32)
    cv2.fillConvexPoly(mask, pts, 1, lineType=cv2.LINE_8, shift=shift)
    v, u = np.nonzero(mask)
    return u + x0, v + y0


def _depth_points(
    corners_px: np.ndarray, scale: float, depth: np.ndarray, intr: CameraIntrinsics, cfg: LocateConfig,
    max_points: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Normalised image coordinates (Nx2) and depths (N, metres) of the valid pixels in the scaled quad."""
    u, v = _region_pixels(corners_px, scale, depth.shape[:2])
    if max_points is not None and len(u) > max_points:
        stride = int(np.ceil(len(u) / max_points))
        u, v = u[::stride], v[::stride]
    raw = depth[v, u]
    z = raw.astype(float) * intr.depth_scale
    ok = (raw > 0) & (z > cfg.min_depth_m) & (z < cfg.max_depth_m)
    u, v, z = u[ok], v[ok], z[ok]
    return _normalised(np.column_stack([u, v]).astype(float), intr)[:, :2], z


def _fit_inverse_depth_plane(
    xy: np.ndarray, w: np.ndarray, tol_w: float, cfg: LocateConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Robust LSQ of w = a x + b y + c; returns (theta, inlier mask)."""
    A = np.column_stack([xy, np.ones(len(w))])
    rng = np.random.default_rng(cfg.ransac_seed)
    best_inliers = np.ones(len(w), bool)
    best_count = -1
    if len(w) > 3:
        # hypotheses are scored on a subsample (the final fit uses every pixel)
        sub = rng.choice(len(w), min(len(w), 400), replace=False)
        A_sub, w_sub = A[sub], w[sub]
        for _ in range(cfg.ransac_iterations):
            idx = rng.choice(len(w_sub), 3, replace=False)
            try:
                theta = np.linalg.solve(A_sub[idx], w_sub[idx])
            except np.linalg.LinAlgError:
                continue
            inliers_sub = np.abs(A_sub @ theta - w_sub) < tol_w
            count = int(inliers_sub.sum())
            if count > best_count:
                best_count, best_theta = count, theta
        best_inliers = np.abs(A @ best_theta - w) < tol_w
        if best_inliers.sum() < 3:
            best_inliers = np.ones(len(w), bool)
    theta = np.linalg.lstsq(A[best_inliers], w[best_inliers], rcond=None)[0]
    for _ in range(2):  # re-select inliers against the refitted plane
        inliers = np.abs(A @ theta - w) < tol_w
        if inliers.sum() < 3:
            break
        theta = np.linalg.lstsq(A[inliers], w[inliers], rcond=None)[0]
    return theta, np.abs(A @ theta - w) < tol_w


def locate_code(
    corners_px: np.ndarray,
    center_px: np.ndarray,
    intrinsics: CameraIntrinsics,
    depth: np.ndarray | None,
    cfg: LocateConfig | None = None,
) -> Location:
    """3D centre, normal, orientation, size and centre covariance of one code (or its ray only)."""
    cfg = cfg or LocateConfig()
    corners_px = np.asarray(corners_px, float)
    ray_h = _normalised(center_px, intrinsics)[0]
    ray = ray_h / np.linalg.norm(ray_h)
    bearing_sigma = cfg.center_sigma_px / float(np.sqrt(intrinsics.fx * intrinsics.fy))
    loc = Location(ray_camera=ray, bearing_sigma_rad=bearing_sigma)
    if depth is None:
        return loc

    xy, z = _depth_points(corners_px, cfg.region_scale, depth, intrinsics, cfg)
    if len(z) < cfg.min_depth_pixels:
        logger.debug("only %d valid depth pixels: bearing-only", len(z))
        return loc

    z_med = float(np.median(z))
    sigma_pixel = float(np.hypot(depth_sigma_m(z_med, cfg), intrinsics.depth_scale / np.sqrt(12.0)))
    w = 1.0 / z
    tol_w = cfg.outlier_sigmas * max(sigma_pixel, intrinsics.depth_scale) / z_med**2
    theta, inliers = _fit_inverse_depth_plane(xy, w, tol_w, cfg)
    n_in = int(inliers.sum())
    if n_in < cfg.min_depth_pixels:
        return loc
    w_c = float(theta @ ray_h)
    if w_c <= 0:
        return loc
    z_c = 1.0 / w_c
    p = ray_h * z_c

    # plane n . p = 1 with n = theta: unit normal towards the camera is -theta/|theta|
    n_away = theta / np.linalg.norm(theta)
    if cfg.normal_region_scale > cfg.region_scale:
        # the wall around the code gives a better tilt (a symmetric region on a curved wall
        # still yields the tangent plane's slope at the centre)
        xy_n, z_n = _depth_points(corners_px, cfg.normal_region_scale, depth, intrinsics, cfg, max_points=6000)
        if len(z_n) >= 3 * cfg.min_depth_pixels:
            theta_n, _ = _fit_inverse_depth_plane(xy_n, 1.0 / z_n, tol_w, cfg)
            if np.all(np.isfinite(theta_n)) and np.linalg.norm(theta_n) > 0:
                candidate = theta_n / np.linalg.norm(theta_n)
                if candidate @ n_away > np.cos(np.deg2rad(cfg.normal_max_disagreement_deg)):
                    n_away = candidate
    normal = -n_away
    plane = n_away / float(n_away @ p)  # through the centre, n . X = 1
    corners_cam = _normalised(corners_px, intrinsics)
    corners_cam = corners_cam / (corners_cam @ plane)[:, None]
    sides = np.linalg.norm(np.roll(corners_cam, -1, axis=0) - corners_cam, axis=1)
    size = float(sides.mean())
    x_axis = (corners_cam[1] - corners_cam[0]) + (corners_cam[2] - corners_cam[3])
    x_axis -= n_away * (x_axis @ n_away)
    x_axis /= np.linalg.norm(x_axis)
    y_axis = np.cross(n_away, x_axis)
    R = np.column_stack([x_axis, y_axis, n_away])

    # --- covariance of the centre
    resid = (xy @ theta[:2] + theta[2] - w)[inliers] * z_med**2  # metres, roughly
    resid_sigma = float(1.4826 * np.median(np.abs(resid - np.median(resid))))
    A = np.column_stack([xy[inliers], np.ones(n_in)])
    g = np.array([ray_h[0], ray_h[1], 1.0])
    leverage = float(g @ np.linalg.solve(A.T @ A, g))  # ~ 1/N at the centroid
    # the stereo noise: a share rho correlated over L pixels, which N pixels average like
    # N / (1 + N / n_corr) independent ones (never better than one patch); the rest and the
    # depth unit's quantisation are white. Residuals larger than the model scale both up.
    var_model = float(depth_sigma_m(z_med, cfg)) ** 2
    var_quant = intrinsics.depth_scale**2 / 12.0
    inflate = max(1.0, resid_sigma**2 / (var_model + var_quant))
    n_corr = max(1.0, 4.0 * np.pi * cfg.depth_correlation_px**2)
    rho = cfg.depth_correlated_fraction
    var_corr = rho * var_model * n_corr * leverage / (1.0 + n_corr * leverage)
    var_white = ((1.0 - rho) * var_model + var_quant) * leverage
    var_z_fit = inflate * (var_corr + var_white)
    var_z = var_z_fit + cfg.depth_sigma_floor_m**2
    # Z_c's variance along the (unnormalised) centre ray; depth error moves p along the ray
    J_z = ray_h
    cov = var_z * np.outer(J_z, J_z)
    # centre pixel noise: p(u, v) = ray_h(u, v) / (theta . ray_h(u, v))
    for axis, f in ((0, intrinsics.fx), (1, intrinsics.fy)):
        d_ray = np.zeros(3)
        d_ray[axis] = 1.0 / f
        dp = d_ray * z_c - ray_h * z_c**2 * (theta @ d_ray)
        cov += cfg.center_sigma_px**2 * np.outer(dp, dp)

    loc.p_camera = p
    loc.cov_p_camera = cov
    loc.normal_camera = normal
    loc.R_camera_code = R
    loc.size_m = size
    loc.corners_camera = corners_cam
    loc.n_depth_pixels = n_in
    loc.depth_residual_m = resid_sigma
    return loc
