"""Raycast the wall for a D435-like colour camera and a registered depth image.

Rays are built in numpy on OpenCV's pixel-centre convention from the camera AS BUILT
(``sensor_truth.TrueSensor``: true focal lengths, principal point and radial distortion),
with a camera-frame z of 1, so open3d's ``t_hit`` is the depth Z itself (not the ray
length). The registered depth is cast separately on the stated pixel grid from the frame
it is really seen from (the colour-depth misregistration) unless the sensor is ideal, and
written in units of the true depth scale. Colour: texture at each hit's (u, v), supersampled where QR codes are in view,
lit by a soft ring light, then optical blur, gain, vignetting, gamma, shot and read noise.
Depth: D435 stereo noise ``sigma = Z^2 * subpixel / (f_depth * baseline)``, mostly
spatially correlated, quantised to the depth unit, with the invalid regions of a D435.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from posegraph_map.geometry import invert, transform_points
from posegraph_map.simulator.config import ImagingConfig
from posegraph_map.simulator.sensor_truth import TrueSensor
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

    def __init__(self, wall: WallModel, texture: WallTexture, sensor: TrueSensor, imaging: ImagingConfig):
        import open3d as o3d

        self.wall = wall
        self.texture = texture
        self.sensor = sensor
        self.camera = sensor.stated  # what the session states (the pcd layout back-projects with it)
        self.imaging = imaging
        verts, tris = wall.mesh_arrays()
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(verts.astype(np.float32)), o3d.core.Tensor(tris.astype(np.uint32)))
        self._o3d = o3d
        H, W = sensor.height, sensor.width
        xs = (np.arange(W) - sensor.cx) / sensor.fx
        ys = (np.arange(H) - sensor.cy) / sensor.fy
        X, Y = np.meshgrid(xs, ys)
        self.dirs_camera = sensor.colour_rays()
        self.dirs_depth = None if sensor.is_ideal else sensor.depth_rays()
        self._rays = np.empty((H * W, 6), np.float32)
        r2 = (X**2 + Y**2) / (xs.max() ** 2 + ys.max() ** 2)
        self.vignette = (1.0 - 0.15 * r2).astype(np.float32)
        tri_normals = np.cross(verts[tris[:, 1]] - verts[tris[:, 0]], verts[tris[:, 2]] - verts[tris[:, 0]])
        self.tri_normals = tri_normals / np.linalg.norm(tri_normals, axis=1, keepdims=True)

    # -- rays ---------------------------------------------------------------------------
    def _cast(self, T_world_camera: np.ndarray, dirs_camera: np.ndarray):
        """(t_hit = depth Z, triangle ids, world ray directions, camera centre) for camera-frame rays with z = 1."""
        o3d = self._o3d
        R = T_world_camera[:3, :3].astype(np.float32)
        if self._rays.shape[0] < len(dirs_camera):
            self._rays = np.empty((len(dirs_camera), 6), np.float32)
        rays = self._rays[: len(dirs_camera)]  # reused: fresh big allocations are slow (page faults)
        rays[:, :3] = T_world_camera[:3, 3]
        for i in range(3):  # d_world = R @ d_camera, column by column (faster than matmul on N x 3)
            rays[:, 3 + i] = dirs_camera[:, 0] * R[i, 0] + dirs_camera[:, 1] * R[i, 1] + dirs_camera[:, 2] * R[i, 2]
        ans = self.scene.cast_rays(o3d.core.Tensor.from_numpy(rays))
        t = ans["t_hit"].numpy()
        prim = ans["primitive_ids"].numpy()
        return t, prim, rays[:, 3:], T_world_camera[:3, 3]

    def _radiance(self, T_world_camera: np.ndarray, dirs_camera: np.ndarray, codes: list[PrintedCode]):
        """Linear RGB (N x 3 float32), depth Z (N, inf = miss), and per ray u, v (NaN = miss) and light factor."""
        t, prim, d, c = self._cast(T_world_camera, dirs_camera)
        hit = np.isfinite(t)
        n = len(t)
        out = np.full((n, 3), BACKGROUND, np.float32)
        u_all = np.full(n, np.nan)
        v_all = np.full(n, np.nan)
        light_all = np.zeros(n, np.float32)
        if np.any(hit):
            th, ph, dh = t[hit].astype(np.float64), prim[hit].astype(np.int64), d[hit]
            p = c + th[:, None] * dh
            u, v = self.wall.uv_of_hits(p, ph)
            albedo = self.texture.albedo(u, v, codes)
            cos = np.abs(np.einsum("ij,ij->i", dh, self.tri_normals[ph])) / np.linalg.norm(dh, axis=1)
            light = (0.72 + 0.28 * cos).astype(np.float32)  # ambient plus a soft light near the camera
            out[hit] = albedo * light[:, None]
            u_all[hit], v_all[hit], light_all[hit] = u, v, light
        return out, t, u_all, v_all, light_all

    def _codes_in_view(self, T_world_camera: np.ndarray) -> list[tuple[PrintedCode, tuple[int, int, int, int], float]]:
        """Codes whose printed square (with quiet zone) may be in view: (code, pixel box x0 y0 x1 y1, module size in px)."""
        cam = self.sensor
        T_cw = invert(T_world_camera)
        out = []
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
            side_px = 0.5 * (np.linalg.norm(uv[1] - uv[0]) + np.linalg.norm(uv[2] - uv[1]))
            module_px = side_px / (code.modules.shape[0] + 8)
            out.append((code, (max(x0, 0), max(y0, 0), min(x1, cam.width), min(y1, cam.height)), float(module_px)))
        return out

    def render_linear(self, T_world_camera: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(H x W x 3 linear radiance, H x W depth Z in metres (inf = no surface), H x W cos of the incidence angle).

        One ray per pixel everywhere. Where a code is in view, the texture is averaged over
        S x S subpixel samples (S = imaging.supersample for modules under 6 px, 2 for
        bigger ones): the subpixel (u, v) come from the pixel's own hit and the local
        derivatives of (u, v) across the image, which is exact for a flat facet and avoids
        casting more rays. Pixels at the wall's silhouette are cast again per subpixel.
        """
        cam = self.sensor
        H, W = cam.height, cam.width
        visible = self._codes_in_view(T_world_camera)
        codes = [v[0] for v in visible]
        rad, z, u, v, light = self._radiance(T_world_camera, self.dirs_camera, codes)
        S_max = self.imaging.supersample
        if S_max > 1 and visible:
            factor = np.zeros((H, W), np.int8)
            for _code, (x0, y0, x1, y1), module_px in visible:
                S = S_max if module_px < 6 else min(2, S_max)
                region = factor[y0:y1, x0:x1]
                np.maximum(region, S, out=region)
            U, V = u.reshape(H, W), v.reshape(H, W)
            du_dy, du_dx = np.gradient(U)
            dv_dy, dv_dx = np.gradient(V)
            smooth = np.isfinite(du_dx) & np.isfinite(du_dy) & np.isfinite(dv_dx) & np.isfinite(dv_dy)
            flat = factor.reshape(-1)
            ok = smooth.reshape(-1)
            for S in sorted(set(np.unique(flat).tolist()) - {0, 1}):
                offs = (np.arange(S) + 0.5) / S - 0.5
                idx = np.flatnonzero((flat == S) & ok)
                if len(idx):
                    acc = np.zeros((len(idx), 3), np.float32)
                    ux, uy = du_dx.reshape(-1)[idx], du_dy.reshape(-1)[idx]
                    vx, vy = dv_dx.reshape(-1)[idx], dv_dy.reshape(-1)[idx]
                    for oy in offs:
                        for ox in offs:
                            acc += self.texture.albedo(u[idx] + ox * ux + oy * uy, v[idx] + ox * vx + oy * vy, codes)
                    rad[idx] = acc / (S * S) * light[idx, None]
                edge = np.flatnonzero((flat == S) & ~ok)  # silhouette: cast subpixel rays
                if len(edge):
                    acc = np.zeros((len(edge), 3), np.float32)
                    base = self.dirs_camera[edge]
                    for oy in offs:
                        for ox in offs:
                            sub = base + np.array([ox / cam.fx, oy / cam.fy, 0.0], np.float32)
                            acc += self._radiance(T_world_camera, sub, codes)[0]
                    rad[edge] = acc / (S * S)
        cos_incidence = ((light - 0.72) / 0.28).reshape(H, W)
        return rad.reshape(H, W, 3), z.reshape(H, W).astype(np.float64), cos_incidence

    # -- image formation ------------------------------------------------------------------
    def colour_image(self, radiance: np.ndarray, rng: np.random.Generator, job: RenderJob) -> np.ndarray:
        import cv2

        im = self.imaging
        white_balance = rng.normal(1.0, 0.02, 3).astype(np.float32)  # per-capture auto white balance wobble
        img = radiance.astype(np.float32) * self.vignette[..., None] * (np.float32(rng.uniform(*im.gain)) * white_balance)
        sigma = float(rng.uniform(*im.blur_sigma_px))
        img = cv2.GaussianBlur(img, (0, 0), sigmaX=sigma, sigmaY=sigma, borderType=cv2.BORDER_REFLECT)
        if "motion_blur" in job.faults:
            img = motion_blur(img, job.motion_blur_px, float(rng.uniform(0, 180)))
        dn = 255.0 * np.clip(img, 0, 1) ** GAMMA
        noise_sd = np.sqrt(im.shot_noise * dn + im.read_noise_dn**2)
        dn = dn + noise_sd * rng.standard_normal(dn.shape, dtype=np.float32)
        return np.clip(np.rint(dn), 0, 255).astype(np.uint8)

    def registered_depth(self, T_world_camera: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(H x W depth Z in metres on the stated grid, seen from the true depth frame; H x W cos of incidence)."""
        T_world_depth = T_world_camera @ self.sensor.T_camera_depth
        t, prim, d, _c = self._cast(T_world_depth, self.dirs_depth)
        cos = np.zeros(len(t), np.float32)
        hit = np.isfinite(t)
        if np.any(hit):
            dh = d[hit]
            cos[hit] = np.abs(np.einsum("ij,ij->i", dh, self.tri_normals[prim[hit].astype(np.int64)])) / np.linalg.norm(dh, axis=1)
        H, W = self.sensor.height, self.sensor.width
        return t.reshape(H, W).astype(np.float64), cos.reshape(H, W)

    def depth_image(self, z_m: np.ndarray, rng: np.random.Generator, job: RenderJob, cos_incidence: np.ndarray | None = None) -> np.ndarray:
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
        units = np.rint(noisy / self.sensor.depth_unit_m)
        invalid = ~valid | (z < z_min) | (z > im.max_depth_m)
        if cos_incidence is not None:  # stereo matching fails at grazing incidence (beyond ~80 deg)
            invalid |= cos_incidence < 0.17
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
        radiance, z, cos_incidence = self.render_linear(job.T_world_camera)
        if self.dirs_depth is not None:
            z, cos_incidence = self.registered_depth(job.T_world_camera)
        rgb = self.colour_image(radiance, rng, job)
        depth = self.depth_image(z, rng, job, cos_incidence)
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


def depth_to_points(depth_units: np.ndarray, camera) -> np.ndarray:
    """H x W x 3 camera-frame points (metres), NaN where the depth is 0, by the STATED intrinsics ``camera``."""
    H, W = depth_units.shape
    z = depth_units.astype(np.float64) * camera.depth_scale
    xs = (np.arange(W) - camera.cx) / camera.fx
    ys = (np.arange(H) - camera.cy) / camera.fy
    X, Y = np.meshgrid(xs, ys)
    pts = np.stack([X * z, Y * z, z], axis=-1)
    pts[depth_units == 0] = np.nan
    return pts


__all__ = ["Renderer", "RenderJob", "DEPTH_MODES", "PrintedCode", "depth_to_points", "motion_blur"]
