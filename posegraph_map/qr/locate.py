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
    return _normalised(np.column_stack([u, v]).astype(float), intr)[:, :2], z, u, v


def correlated_variance_factor(u: np.ndarray, v: np.ndarray, h: np.ndarray, correlation_px: float) -> float:
    """sum_ij h_i h_j C(r_i - r_j) for unit-variance noise with C(r) = exp(-r^2 / (4 L^2)).

    That C is the correlation of white noise blurred by a Gaussian of sigma L. The linear
    estimator with weights h (a fitted value: h = A (A^T A)^-1 g) then has variance
    sigma^2 times this factor; computed exactly by blurring the weight image.
    """
    if correlation_px <= 0 or len(h) == 0:
        return float(h @ h)
    u0, v0 = int(u.min()), int(v.min())
    image = np.zeros((int(v.max()) - v0 + 1, int(u.max()) - u0 + 1))
    np.add.at(image, (v - v0, u - u0), h)
    sigma = np.sqrt(2.0) * correlation_px
    blurred = cv2.GaussianBlur(image, (0, 0), sigma, borderType=cv2.BORDER_CONSTANT)
    return float(4.0 * np.pi * correlation_px**2 * np.sum(h * blurred[v - v0, u - u0]))


def _lsq(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Least squares by the normal equations (few, well-scaled columns; 10x faster than SVD)."""
    return np.linalg.solve(A.T @ A, A.T @ b)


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
    theta = _lsq(A[best_inliers], w[best_inliers])
    for _ in range(2):  # re-select inliers against the refitted plane
        inliers = np.abs(A @ theta - w) < tol_w
        if inliers.sum() < 3:
            break
        theta = _lsq(A[inliers], w[inliers])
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

    xy, z, u_px, v_px = _depth_points(corners_px, cfg.region_scale, depth, intrinsics, cfg)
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
    if cfg.normal_region_scale > cfg.region_scale and cfg.surface == "plane":
        # the wall around the code gives a better tilt (a symmetric region on a curved wall
        # still yields the tangent plane's slope at the centre)
        xy_n, z_n, _, _ = _depth_points(corners_px, cfg.normal_region_scale, depth, intrinsics, cfg, max_points=6000)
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
    # the stereo noise: a share rho correlated over L pixels, the rest and the depth unit's
    # quantisation white; residuals larger than the model scale both up
    var_model = float(depth_sigma_m(z_med, cfg)) ** 2
    var_quant = intrinsics.depth_scale**2 / 12.0
    rho = cfg.depth_correlated_fraction
    quadric = None
    if cfg.surface == "quadric":
        quadric = _quadric_location(corners_px, intrinsics, depth, cfg, n_away, z_med, var_model, var_quant, rho)
    if quadric is not None:  # its centre, covariance and frame replace the plane's (not computed then)
        p, cov, normal, R, size, corners_cam, n_in = quadric
    else:
        A = np.column_stack([xy[inliers], np.ones(n_in)])
        g = np.array([ray_h[0], ray_h[1], 1.0])
        h = A @ np.linalg.solve(A.T @ A, g)  # the centre's depth is sum_i h_i z_i (linearised)
        inflate = max(1.0, resid_sigma**2 / (var_model + var_quant))
        var_corr = rho * var_model * correlated_variance_factor(u_px[inliers], v_px[inliers], h, cfg.depth_correlation_px)
        var_white = ((1.0 - rho) * var_model + var_quant) * float(h @ h)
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

    # where the printed code's centre really is, beyond what the pixels tell (print, paper, bending)
    cov = cov + cfg.center_sigma_m**2 * (np.eye(3) - np.outer(normal, normal))
    loc.p_camera = p
    loc.cov_p_camera = cov
    loc.normal_camera = normal
    loc.R_camera_code = R
    loc.size_m = size
    loc.corners_camera = corners_cam
    loc.n_depth_pixels = n_in
    loc.depth_residual_m = resid_sigma
    return loc


def _quadric_features(dxy: np.ndarray) -> np.ndarray:
    dx, dy = dxy[:, 0], dxy[:, 1]
    return np.column_stack([np.ones(len(dx)), dx, dy, dx * dx, dx * dy, dy * dy])


def _quadric_location(
    corners_px: np.ndarray, intr: CameraIntrinsics, depth: np.ndarray, cfg: LocateConfig, n_away_plane: np.ndarray,
    z_med: float, var_model: float, var_quant: float, rho: float,
):
    """Centre, covariance, normal, rotation, size on a quadric fitted to the wall around the code.

    On a curved wall the printed code is bent: its corners leave the tangent plane by the
    sagitta, so a plane fit (and the diagonals' intersection) shift the centre sideways on
    oblique views. Fitting 1/Z as a quadratic in the normalised image coordinates over the
    wider region, intersecting the corner rays with it (an evaluation), and taking the
    surface point under the corners' 3D mean removes that shift; on a flat wall the mean of
    the 3D corners of a square is its centre exactly.
    """
    xy, z, u_px, v_px = _depth_points(
        corners_px, max(cfg.normal_region_scale, cfg.region_scale), depth, intr, cfg, max_points=8000
    )
    if len(z) < 3 * cfg.min_depth_pixels:
        return None
    corners_n = _normalised(corners_px, intr)
    origin = corners_n[:, :2].mean(axis=0)
    A = _quadric_features(xy - origin)
    w = 1.0 / z
    floor_w = np.sqrt(var_model + var_quant) / z_med**2
    inliers = np.ones(len(w), bool)
    for _ in range(4):
        if inliers.sum() < 3 * cfg.min_depth_pixels:
            return None
        coef = _lsq(A[inliers], w[inliers])
        resid = A @ coef - w
        spread = 1.4826 * float(np.median(np.abs(resid[inliers])))
        inliers = np.abs(resid) < cfg.outlier_sigmas * max(spread, floor_w)

    def surface(xy_n: np.ndarray) -> np.ndarray:
        return _quadric_features(np.atleast_2d(xy_n) - origin) @ coef

    w_corners = surface(corners_n[:, :2])
    if np.any(w_corners <= 0):
        return None
    corners_cam = corners_n / w_corners[:, None]
    mean = corners_cam.mean(axis=0)
    xy_c = mean[:2] / mean[2]
    w_c = float(surface(xy_c)[0])
    if w_c <= 0:
        return None
    ray_h = np.array([xy_c[0], xy_c[1], 1.0])
    p = ray_h / w_c
    # surface normal at the centre from the two tangent vectors
    eps = 1e-4
    P = lambda x, y: np.array([x, y, 1.0]) / float(surface(np.array([x, y]))[0])  # noqa: E731
    t_x = P(xy_c[0] + eps, xy_c[1]) - P(xy_c[0] - eps, xy_c[1])
    t_y = P(xy_c[0], xy_c[1] + eps) - P(xy_c[0], xy_c[1] - eps)
    n_away = np.cross(t_x, t_y)
    n_away /= np.linalg.norm(n_away)
    if n_away @ p < 0:
        n_away = -n_away
    if n_away @ n_away_plane < np.cos(np.deg2rad(cfg.normal_max_disagreement_deg)):
        return None
    sides = np.linalg.norm(np.roll(corners_cam, -1, axis=0) - corners_cam, axis=1)
    x_axis = (corners_cam[1] - corners_cam[0]) + (corners_cam[2] - corners_cam[3])
    x_axis -= n_away * (x_axis @ n_away)
    x_axis /= np.linalg.norm(x_axis)
    R = np.column_stack([x_axis, np.cross(n_away, x_axis), n_away])

    n_in = int(inliers.sum())
    Ai = A[inliers]
    g = _quadric_features((xy_c - origin)[None, :])[0]
    h = Ai @ np.linalg.solve(Ai.T @ Ai, g)
    resid_sigma = 1.4826 * float(np.median(np.abs((A @ coef - w)[inliers]))) * z_med**2
    inflate = max(1.0, resid_sigma**2 / (var_model + var_quant))
    var_corr = rho * var_model * correlated_variance_factor(u_px[inliers], v_px[inliers], h, cfg.depth_correlation_px)
    var_white = ((1.0 - rho) * var_model + var_quant) * float(h @ h)
    var_z = inflate * (var_corr + var_white) + cfg.depth_sigma_floor_m**2
    z_c = float(p[2])
    cov = var_z * np.outer(ray_h, ray_h)
    grad = np.array([coef[1] + 2 * coef[3] * (xy_c - origin)[0] + coef[4] * (xy_c - origin)[1],
                     coef[2] + coef[4] * (xy_c - origin)[0] + 2 * coef[5] * (xy_c - origin)[1]])
    for axis, f in ((0, intr.fx), (1, intr.fy)):
        d_ray = np.zeros(3)
        d_ray[axis] = 1.0 / f
        dp = d_ray * z_c - ray_h * z_c**2 * (grad[axis] / f)
        cov += cfg.center_sigma_px**2 * np.outer(dp, dp)
    # a bent code's edges are curves in the image, which the straight-edge corners do not
    # follow: sideways uncertainty grows with the bend (the corners' offset from the surface)
    bend_m = abs(float((p - mean) @ n_away))
    cov += (cfg.bend_lateral_fraction * bend_m) ** 2 * (np.eye(3) - np.outer(n_away, n_away))
    return p, cov, -n_away, R, float(sides.mean()), corners_cam, n_in
