"""A tiny analytic depth renderer for tests and benchmarks (plane and cylinder walls).

World frame of these scenes: the wall passes through the origin facing +z (cameras sit
at z > 0 and look towards -z). The cylinder's axis is parallel to world y, through
(0, 0, -radius), so its convex face touches the plane z = 0 along x = 0.
Depth noise follows the D435 model sigma = Z^2 * subpixel / (f * baseline), part white
and part spatially correlated (Gaussian-blurred), quantised to depth units.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter

from posegraph_map.datatypes import CameraIntrinsics
from posegraph_map.testing import D435_640, look_at



@dataclass(frozen=True)
class PlaneWall:
    """The plane z = 0 (world), normal +z."""

    def intersect(self, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -origin[2] / dirs[:, 2]
        return np.where(t > 0, t, np.nan)

    def normal(self, points_world: np.ndarray) -> np.ndarray:
        return np.tile([0.0, 0.0, 1.0], (len(points_world), 1))


@dataclass(frozen=True)
class CylinderWall:
    """Convex cylinder of ``radius_m`` about the axis x = 0, z = -radius (parallel to y)."""

    radius_m: float = 0.5

    def intersect(self, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        ox, oz = origin[0], origin[2] + self.radius_m
        dx, dz = dirs[:, 0], dirs[:, 2]
        a = dx**2 + dz**2
        b = 2 * (ox * dx + oz * dz)
        c = ox**2 + oz**2 - self.radius_m**2
        disc = b**2 - 4 * a * c
        with np.errstate(invalid="ignore", divide="ignore"):
            t = (-b - np.sqrt(disc)) / (2 * a)
        return np.where((disc >= 0) & (t > 0), t, np.nan)

    def normal(self, points_world: np.ndarray) -> np.ndarray:
        d = np.stack([points_world[:, 0], np.zeros(len(points_world)), points_world[:, 2] + self.radius_m], axis=1)
        return d / np.linalg.norm(d, axis=1, keepdims=True)


def depth_sigma_m(z_m: np.ndarray, f_px: float, subpixel: float = 0.08, baseline_m: float = 0.05) -> np.ndarray:
    return np.asarray(z_m) ** 2 * subpixel / (f_px * baseline_m)


def render_depth(
    surface: PlaneWall | CylinderWall,
    T_world_camera: np.ndarray,
    intrinsics: CameraIntrinsics = D435_640,
    rng: np.random.Generator | None = None,
    noise_scale: float = 1.0,
    correlated_fraction: float = 0.5,
    correlation_px: float = 4.0,
    max_range_m: float = 3.0,
) -> np.ndarray:
    """16-bit depth image (depth_scale units) of ``surface`` seen from ``T_world_camera``.

    ``correlated_fraction`` is the share of the noise variance that is spatially correlated
    (white noise blurred over ``correlation_px`` and rescaled to unit variance).
    """
    v, u = np.mgrid[0 : intrinsics.height, 0 : intrinsics.width]
    rays_cam = np.stack(
        [(u.ravel() - intrinsics.cx) / intrinsics.fx, (v.ravel() - intrinsics.cy) / intrinsics.fy, np.ones(u.size)],
        axis=1,
    )  # z component 1, so t along these rays is the optical depth
    R, origin = T_world_camera[:3, :3], T_world_camera[:3, 3]
    t = surface.intersect(origin, rays_cam @ R.T)
    z = t.reshape(intrinsics.height, intrinsics.width)
    if rng is not None and noise_scale > 0:
        white = rng.standard_normal(z.shape)
        smooth = gaussian_filter(rng.standard_normal(z.shape), correlation_px)
        smooth /= max(float(smooth.std()), 1e-12)
        unit = np.sqrt(1 - correlated_fraction) * white + np.sqrt(correlated_fraction) * smooth
        z = z + noise_scale * depth_sigma_m(np.nan_to_num(z), intrinsics.fx) * unit
    z = np.where(np.isfinite(z) & (z > 0) & (z < max_range_m), z, 0.0)
    return np.round(z / intrinsics.depth_scale).astype(np.uint16)


def random_view_pair(
    rng: np.random.Generator,
    depth_range_m: tuple[float, float] = (0.6, 1.0),
    max_offset_m: float = 0.2,
    aim_sigma_m: float = 0.04,
) -> tuple[np.ndarray, np.ndarray]:
    """Two overlapping camera poses T_world_camera in front of the wall (see module doc)."""
    centre = rng.uniform(-0.1, 0.1, 2)
    offset = rng.uniform(-max_offset_m, max_offset_m, 2)
    poses = []
    for c in (centre, centre + offset):
        depth = rng.uniform(*depth_range_m)
        aim = c + rng.normal(0.0, aim_sigma_m, 2)
        poses.append(look_at(np.array([c[0], c[1], depth]), np.array([aim[0], aim[1], 0.0])))
    return poses[0], poses[1]
