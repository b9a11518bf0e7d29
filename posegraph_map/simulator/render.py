"""Raycast the wall for a D435-like colour camera and a registered depth image.

Rays are built in numpy on OpenCV's pixel-centre convention, ``((x - cx)/fx, (y - cy)/fy, 1)``,
with a camera-frame z of 1, so open3d's ``t_hit`` is the depth Z itself (not the ray
length). Colour: texture at each hit's (u, v), supersampled where QR codes are in view,
lit by a soft ring light, then optical blur, gain, vignetting, gamma, shot and read noise.
Depth: D435 stereo noise ``sigma = Z^2 * subpixel / (f_depth * baseline)``, mostly
spatially correlated, quantised to the depth unit, with the invalid regions of a D435.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from posegraph_map.datatypes import CameraIntrinsics
from posegraph_map.geometry import invert, transform_points
from posegraph_map.simulator.config import ImagingConfig
from posegraph_map.simulator.texture import PrintedCode, WallTexture
from posegraph_map.simulator.wall import WallModel

# D435 depth streams: (focal length in depth pixels, depth image width, minimum range in metres)
DEPTH_MODES = {"848x480": (427.3, 848, 0.17), "1280x720": (644.9, 1280, 0.25)}
BACKGROUND = 0.12  # linear intensity where a ray misses the wall
GAMMA = 1 / 2.2


@dataclass
class RenderJob:
    """What one capture needs to be rendered (small and picklable)."""

    capture_id: int
    T_world_camera: np.ndarray
    seed: int
    faults: tuple[str, ...] = ()
    motion_blur_px: float = 15.0


class Renderer:
    """Owns an open3d RaycastingScene of the wall; one per process."""

    def __init__(self, wall: WallModel, texture: WallTexture, camera: CameraIntrinsics, imaging: ImagingConfig):
        import open3d as o3d

        self.wall = wall
        self.texture = texture
        self.camera = camera
        self.imaging = imaging
        verts, tris = wall.mesh_arrays()
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(verts.astype(np.float32)), o3d.core.Tensor(tris.astype(np.uint32)))
        self._o3d = o3d
        H, W = camera.height, camera.width
        xs = (np.arange(W) - camera.cx) / camera.fx
        ys = (np.arange(H) - camera.cy) / camera.fy
        X, Y = np.meshgrid(xs, ys)
        self.dirs_camera = np.stack([X, Y, np.ones_like(X)], axis=-1).reshape(-1, 3)
        r2 = (X**2 + Y**2) / (xs.max() ** 2 + ys.max() ** 2)
        self.vignette = (1.0 - 0.15 * r2).astype(np.float32)
        tri_normals = np.cross(verts[tris[:, 1]] - verts[tris[:, 0]], verts[tris[:, 2]] - verts[tris[:, 0]])
        self.tri_normals = tri_normals / np.linalg.norm(tri_normals, axis=1, keepdims=True)

    # -- rays ---------------------------------------------------------------------------
    def _cast(self, T_world_camera: np.ndarray, dirs_camera: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        o3d = self._o3d
        R, c = T_world_camera[:3, :3], T_world_camera[:3, 3]
        d = dirs_camera @ R.T
        rays = np.empty((len(d), 6), np.float32)
        rays[:, :3] = c
        rays[:, 3:] = d
        ans = self.scene.cast_rays(o3d.core.Tensor(rays))
        t = ans["t_hit"].numpy().astype(np.float64)
        prim = ans["primitive_ids"].numpy().astype(np.int64)
        return t, prim, d, c

    def _radiance(self, T_world_camera: np.ndarray, dirs_camera: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Linear RGB (N x 3) and depth Z (N, inf = miss) along camera-frame rays with z = 1."""
        t, prim, d, c = self._cast(T_world_camera, dirs_camera)
        hit = np.isfinite(t)
        out = np.full((len(t), 3), BACKGROUND)
        if np.any(hit):
            p = c + t[hit, None] * d[hit]
            u, v = self.wall.uv_of_hits(p, prim[hit])
            albedo = self.texture.albedo(u, v)
            dn = d[hit] / np.linalg.norm(d[hit], axis=1, keepdims=True)
            cos = np.abs(np.einsum("ij,ij->i", dn, self.tri_normals[prim[hit]]))
            light = 0.72 + 0.28 * cos  # ambient plus a soft light near the camera
            out[hit] = albedo * light[:, None]
        return out, t

    def _code_mask(self, T_world_camera: np.ndarray) -> np.ndarray:
        """Pixels (H x W bool) where some QR code (with quiet zone) may be in view."""
        cam = self.camera
        mask = np.zeros((cam.height, cam.width), bool)
        T_cw = invert(T_world_camera)
        for code in self.texture.codes:
            h = code.half_extent_m * 1.05
            us = code.u_center_m + np.array([-h, h, h, -h, 0.0])
            vs = code.v_center_m + np.array([h, h, -h, -h, 0.0])
            p = transform_points(T_cw, self.wall.point(us, vs))
            if np.any(p[:, 2] < 0.02):
                continue
            uv = cam.project(p)
            x0, y0 = np.floor(uv.min(axis=0)).astype(int) - 2
            x1, y1 = np.ceil(uv.max(axis=0)).astype(int) + 2
            if x1 < 0 or y1 < 0 or x0 >= cam.width or y0 >= cam.height:
                continue
            mask[max(y0, 0) : min(y1, cam.height), max(x0, 0) : min(x1, cam.width)] = True
        return mask

    def render_linear(self, T_world_camera: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(H x W x 3 linear radiance, H x W depth Z in metres, inf = no surface)."""
        cam = self.camera
        rad, z = self._radiance(T_world_camera, self.dirs_camera)
        mask = self._code_mask(T_world_camera).reshape(-1)
        S = self.imaging.supersample
        n_mask = int(mask.sum())
        if S > 1 and n_mask:
            S = max(2, min(S, int(math.sqrt(6e6 / n_mask))))  # bound the work on huge code areas
            offs = (np.arange(S) + 0.5) / S - 0.5
            ox, oy = np.meshgrid(offs / cam.fx, offs / cam.fy)
            base = self.dirs_camera[mask]
            acc = np.zeros((n_mask, 3))
            for dx, dy in zip(ox.ravel(), oy.ravel()):
                sub = base + np.array([dx, dy, 0.0])
                r, _ = self._radiance(T_world_camera, sub)
                acc += r
            rad[mask] = acc / (S * S)
        return rad.reshape(cam.height, cam.width, 3), z.reshape(cam.height, cam.width)

    # -- image formation ------------------------------------------------------------------
    def colour_image(self, radiance: np.ndarray, rng: np.random.Generator, job: RenderJob) -> np.ndarray:
        import cv2

        im = self.imaging
        img = radiance.astype(np.float32) * self.vignette[..., None] * np.float32(rng.uniform(*im.gain))
        sigma = float(rng.uniform(*im.blur_sigma_px))
        img = cv2.GaussianBlur(img, (0, 0), sigmaX=sigma, sigmaY=sigma, borderType=cv2.BORDER_REFLECT)
        if "motion_blur" in job.faults:
            img = motion_blur(img, job.motion_blur_px, float(rng.uniform(0, 180)))
        dn = 255.0 * np.clip(img, 0, 1) ** GAMMA
        noise_sd = np.sqrt(im.shot_noise * dn + im.read_noise_dn**2)
        dn = dn + noise_sd * rng.standard_normal(dn.shape, dtype=np.float32)
        return np.clip(np.rint(dn), 0, 255).astype(np.uint8)

    def depth_image(self, z_m: np.ndarray, rng: np.random.Generator, job: RenderJob) -> np.ndarray:
        import cv2

        im = self.imaging
        cam = self.camera
        H, W = z_m.shape
        f_depth, w_depth, z_min = DEPTH_MODES[im.depth_mode]
        valid = np.isfinite(z_m)
        z = np.where(valid, z_m, 0.0)
        sigma = z**2 * im.subpixel / (f_depth * im.baseline_m)
        # Spatially correlated part: a coarse normal field, bicubically upsampled, unit variance.
        step = max(2, int(round(im.correlation_px)))
        coarse = rng.standard_normal((H // step + 3, W // step + 3)).astype(np.float32)
        field = cv2.resize(coarse, ((W // step + 3) * step, (H // step + 3) * step), interpolation=cv2.INTER_CUBIC)[:H, :W]
        field /= max(float(field.std()), 1e-6)
        white = rng.standard_normal((H, W)).astype(np.float32)
        cf = im.correlated_fraction
        noisy = z + sigma * (math.sqrt(cf) * field + math.sqrt(1 - cf) * white)
        units = np.rint(noisy / cam.depth_scale)
        invalid = ~valid | (z < z_min) | (z > im.max_depth_m)
        # Left-edge band the right imager does not see: baseline * f / Z depth pixels, in colour pixels.
        band_px = np.where(z > 0, im.baseline_m * f_depth / np.maximum(z, 1e-3) * (W / w_depth), 0.0)
        invalid |= np.arange(W)[None, :] < band_px
        # Random dropouts in small blobs.
        if im.dropout_fraction > 0:
            blobs = rng.uniform(size=(H // 4 + 1, W // 4 + 1)).astype(np.float32)
            blobs = cv2.resize(blobs, ((W // 4 + 1) * 4, (H // 4 + 1) * 4), interpolation=cv2.INTER_NEAREST)[:H, :W]
            invalid |= blobs < im.dropout_fraction
        units[invalid] = 0
        if "empty_depth" in job.faults:
            units[:] = 0
        return np.clip(units, 0, 65535).astype(np.uint16)

    def render(self, job: RenderJob) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(RGB uint8 H x W x 3, depth uint16 H x W, depth Z float H x W before noise)."""
        rng = np.random.default_rng([job.seed, 424242, job.capture_id])
        radiance, z = self.render_linear(job.T_world_camera)
        rgb = self.colour_image(radiance, rng, job)
        depth = self.depth_image(z, rng, job)
        return rgb, depth, z


def motion_blur(img: np.ndarray, length_px: float, angle_deg: float) -> np.ndarray:
    import cv2

    n = int(math.ceil(length_px)) | 1
    kernel = np.zeros((n, n), np.float32)
    kernel[n // 2, :] = 1.0
    rot = cv2.getRotationMatrix2D((n / 2 - 0.5, n / 2 - 0.5), angle_deg, 1.0)
    kernel = cv2.warpAffine(kernel, rot, (n, n))
    kernel /= kernel.sum()
    return cv2.filter2D(img, -1, kernel, borderType=cv2.BORDER_REFLECT)


def depth_to_points(depth_units: np.ndarray, camera: CameraIntrinsics) -> np.ndarray:
    """H x W x 3 camera-frame points (metres), NaN where the depth is 0."""
    H, W = depth_units.shape
    z = depth_units.astype(np.float64) * camera.depth_scale
    xs = (np.arange(W) - camera.cx) / camera.fx
    ys = (np.arange(H) - camera.cy) / camera.fy
    X, Y = np.meshgrid(xs, ys)
    pts = np.stack([X * z, Y * z, z], axis=-1)
    pts[depth_units == 0] = np.nan
    return pts


__all__ = ["Renderer", "RenderJob", "DEPTH_MODES", "PrintedCode", "depth_to_points", "motion_blur"]
