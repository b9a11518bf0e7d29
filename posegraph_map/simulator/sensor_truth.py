"""The simulated D435 as built, against what its driver states, and the stated hand-eye.

``stated_camera(resolution)`` is what session.yaml says: Intel's typical D435 colour
factory intrinsics, zero distortion, 1 mm depth unit (../shared/FACTS.md). The camera as
built (``as_built_sensor``) differs from it the way a real unit does:

* colour focal lengths 0.3-0.5 % and the principal point 1-3 px off the stated values,
  and a little radial distortion (k1, k2) that is rendered but never stated;
* the registered depth image is seen from a frame 0.5-1 mm / about 0.1 deg off the colour
  camera (a colour-depth extrinsic error), on the STATED colour pixel grid (the driver
  registers depth with the stated intrinsics);
* one depth unit is 0.2-0.5 % more or less than the stated ``depth_scale``.

``ideal_sensor`` is exactly the stated camera (the old world, for tests of the machinery).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from posegraph_map.datatypes import CameraIntrinsics
from posegraph_map.geometry import make_T, matrix_from_rotvec
from posegraph_map.simulator.config import SensorTruthConfig

# Intel RealSense D435 colour factory intrinsics (width, height, fx, fy, cx, cy) as a driver
# states them; 1920x1080 is the 1280x720 camera scaled by 1.5 on the pixel-centre convention.
D435_STATED = {
    "640x480": (640, 480, 612.4, 610.6, 314.3, 237.8),
    "1280x720": (1280, 720, 918.6, 916.0, 631.4, 356.7),
    "1920x1080": (1920, 1080, 1377.9, 1374.0, 947.35, 535.3),
}
DEPTH_UNIT_M = 0.001  # the D435's stated metres per depth unit

# The nominal T_hand_camera the session states (the seed paper's T67 made proper: 180 deg
# about z, translation (0, 0.055, -0.065) m; Ogawa et al., SHS Web of Conf. 102, 04010).
STATED_HAND_EYE = make_T(np.diag([-1.0, -1.0, 1.0]), np.array([0.0, 0.055, -0.065]))


def stated_camera(resolution: str) -> CameraIntrinsics:
    """The intrinsics session.yaml states for a colour resolution like ``1280x720``."""
    w, h, fx, fy, cx, cy = D435_STATED[resolution]
    return CameraIntrinsics(w, h, fx, fy, cx, cy, (0.0, 0.0, 0.0, 0.0, 0.0), DEPTH_UNIT_M)


@dataclass(frozen=True)
class TrueSensor:
    """The colour camera and registered depth as they really form images."""

    stated: CameraIntrinsics
    fx: float
    fy: float
    cx: float
    cy: float
    k1: float
    k2: float
    depth_unit_m: float  # true metres per depth unit
    T_camera_depth: np.ndarray  # the frame the registered depth is really seen from, in the colour camera frame

    @property
    def width(self) -> int:
        return self.stated.width

    @property
    def height(self) -> int:
        return self.stated.height

    @property
    def is_ideal(self) -> bool:
        s = self.stated
        return (self.fx, self.fy, self.cx, self.cy, self.k1, self.k2) == (s.fx, s.fy, s.cx, s.cy, 0.0, 0.0) and \
            self.depth_unit_m == s.depth_scale and np.array_equal(self.T_camera_depth, np.eye(4))

    def distort(self, xy: np.ndarray) -> np.ndarray:
        """Nx2 ideal normalised coordinates -> distorted normalised coordinates (radial k1, k2)."""
        r2 = np.sum(xy**2, axis=1, keepdims=True)
        return xy * (1 + self.k1 * r2 + self.k2 * r2**2)

    def undistort(self, xy_d: np.ndarray, iterations: int = 12) -> np.ndarray:
        """Inverse of ``distort`` by fixed-point iteration (converges for the small k of this model)."""
        xy = xy_d.copy()
        for _ in range(iterations):
            r2 = np.sum(xy**2, axis=1, keepdims=True)
            xy = xy_d / (1 + self.k1 * r2 + self.k2 * r2**2)
        return xy

    def project(self, p_camera: np.ndarray) -> np.ndarray:
        """Nx3 colour-camera points -> Nx2 pixels where the true lens images them."""
        p = np.atleast_2d(np.asarray(p_camera, float))
        xy = self.distort(p[:, :2] / p[:, 2:3])
        return np.column_stack([self.fx * xy[:, 0] + self.cx, self.fy * xy[:, 1] + self.cy])

    def colour_rays(self) -> np.ndarray:
        """(H W) x 3 camera-frame ray directions with z = 1 through every colour pixel centre, row-major."""
        xs = (np.arange(self.width) - self.cx) / self.fx
        ys = (np.arange(self.height) - self.cy) / self.fy
        X, Y = np.meshgrid(xs, ys)
        xy = np.column_stack([X.ravel(), Y.ravel()])
        if self.k1 or self.k2:
            xy = self.undistort(xy)
        return np.column_stack([xy, np.ones(len(xy))]).astype(np.float32)

    def depth_rays(self) -> np.ndarray:
        """(H W) x 3 ray directions (z = 1) of the registered depth grid: the STATED intrinsics, no distortion."""
        s = self.stated
        X, Y = np.meshgrid((np.arange(s.width) - s.cx) / s.fx, (np.arange(s.height) - s.cy) / s.fy)
        return np.column_stack([X.ravel(), Y.ravel(), np.ones(X.size)]).astype(np.float32)

    def describe(self) -> dict:
        """The planted values, for truth/sensor_errors.yaml (units in the keys)."""
        s = self.stated
        corner = np.array([[(0 - self.cx) / self.fx, (0 - self.cy) / self.fy]])
        shift_px = float(np.linalg.norm((self.distort(self.undistort(corner)) - self.undistort(corner)) * [self.fx, self.fy]))
        R = self.T_camera_depth[:3, :3]
        angle = math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(R) - 1) / 2))))
        return {
            "model": "ideal" if self.is_ideal else "as-built",
            "stated": {"fx": s.fx, "fy": s.fy, "cx": s.cx, "cy": s.cy, "depth_scale": s.depth_scale},
            "as_built": {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy, "k1": self.k1, "k2": self.k2,
                     "depth_scale": self.depth_unit_m},
            "focal_error_percent": [100 * (self.fx / s.fx - 1), 100 * (self.fy / s.fy - 1)],
            "principal_point_error_px": [self.cx - s.cx, self.cy - s.cy],
            "distortion_at_top_left_corner_px": shift_px,
            "depth_scale_error_percent": 100 * (self.depth_unit_m / s.depth_scale - 1),
            "T_camera_depth": {"translation": self.T_camera_depth[:3, 3].tolist(), "rotation": self.T_camera_depth[:3, :3].tolist()},
            "misregistration_mm": float(np.linalg.norm(self.T_camera_depth[:3, 3]) * 1e3),
            "misregistration_deg": angle,
            "note": "colour pixels follow as_built (with k1, k2); the registered depth lies on the stated grid, "
                    "seen from T_camera_depth, in units of the true depth_scale",
        }


def ideal_sensor(stated: CameraIntrinsics) -> TrueSensor:
    """Exactly what session.yaml states."""
    return TrueSensor(stated, stated.fx, stated.fy, stated.cx, stated.cy, 0.0, 0.0, stated.depth_scale, np.eye(4))


def _signed(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(rng.uniform(lo, hi) * rng.choice([-1.0, 1.0]))


def _random_direction(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def as_built_sensor(stated: CameraIntrinsics, config: SensorTruthConfig, rng: np.random.Generator) -> TrueSensor:
    """The stated camera with intrinsic, distortion, depth-scale and colour-depth registration errors."""
    fp = config.focal_error_percent
    pp = config.principal_point_error_px
    fx = stated.fx * (1 + _signed(rng, *fp) / 100)
    fy = stated.fy * (1 + _signed(rng, *fp) / 100)
    cx = stated.cx + _signed(rng, *pp)
    cy = stated.cy + _signed(rng, *pp)
    k1 = _signed(rng, *config.radial_k1)
    k2 = _signed(rng, *config.radial_k2)
    depth_unit = stated.depth_scale * (1 + _signed(rng, *config.depth_scale_error_percent) / 100)
    t = _random_direction(rng) * rng.uniform(*config.misregistration_mm) * 1e-3
    r = _random_direction(rng) * math.radians(rng.uniform(*config.misregistration_deg))
    return TrueSensor(stated, fx, fy, cx, cy, k1, k2, depth_unit, make_T(matrix_from_rotvec(r), t))
