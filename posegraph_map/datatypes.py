"""Small typed records that cross module boundaries (numpy inside, no engine objects).

Poses are 4x4 float64 arrays named ``T_a_b`` (see ``posegraph_map.geometry``); lengths
are metres, angles radians; covariances in GTSAM's Pose3 tangent order (rotation first).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Station:
    """A crawler stop: nominal T_world_base and the 1-sigma of that nominal pose (both 0 = fixed, the gauge)."""

    id: int
    T_world_base: np.ndarray
    sigma_translation_m: float = 0.0
    sigma_rotation_rad: float = 0.0

    @property
    def fixed(self) -> bool:
        return self.sigma_translation_m == 0.0 and self.sigma_rotation_rad == 0.0


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics on OpenCV's pixel-centre convention (pixel (0, 0) centre at 0, 0)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    depth_scale: float = 0.001  # metres per depth unit

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def has_distortion(self) -> bool:
        return any(abs(d) > 0 for d in self.distortion)

    def project(self, p_camera: np.ndarray) -> np.ndarray:
        """Nx3 camera-frame points -> Nx2 pixels (no distortion)."""
        p = np.atleast_2d(np.asarray(p_camera, dtype=float))
        return np.stack([self.fx * p[:, 0] / p[:, 2] + self.cx, self.fy * p[:, 1] / p[:, 2] + self.cy], axis=1)

    def ray(self, uv: np.ndarray) -> np.ndarray:
        """Nx2 pixels -> Nx3 unit rays in the camera frame (no distortion)."""
        uv = np.atleast_2d(np.asarray(uv, dtype=float))
        d = np.stack([(uv[:, 0] - self.cx) / self.fx, (uv[:, 1] - self.cy) / self.fy, np.ones(len(uv))], axis=1)
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    def scaled(self, width: int, height: int) -> "CameraIntrinsics":
        """The same camera resampled to another resolution (pixel-centre convention kept)."""
        sx, sy = width / self.width, height / self.height
        return CameraIntrinsics(
            width, height, self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5,
            self.distortion, self.depth_scale,
        )


@dataclass
class QRObservation:
    """One decoded QR code in one capture (the QR front-end's output).

    ``corners_px`` are the four corners (top-left, top-right, bottom-right, bottom-left in
    the code's own orientation) on OpenCV's pixel-centre convention. When ``bearing_only``
    is True there was no usable depth: ``p_camera`` is None and only ``ray_camera`` (unit
    vector through the centre) is known.
    """

    capture_id: int
    text: str
    corners_px: np.ndarray  # 4x2
    center_px: np.ndarray  # 2, from the diagonals' intersection
    ray_camera: np.ndarray  # 3, unit
    bearing_only: bool
    p_camera: np.ndarray | None = None  # 3, centre in the camera frame, metres
    cov_p_camera: np.ndarray | None = None  # 3x3, m^2
    normal_camera: np.ndarray | None = None  # 3, unit, pointing away from the wall (towards camera)
    R_camera_code: np.ndarray | None = None  # 3x3, code frame: x along top edge, y down, z into wall
    size_m: float | None = None  # side length without quiet zone
    decoder: str = "zxing"  # which path decoded it
    bearing_sigma_rad: float = 0.002  # 1-sigma of the centre ray direction


@dataclass
class IcpEdge:
    """A relative-pose constraint between two captures from ICP.

    ``T_i_j`` is the pose of capture j's camera in capture i's camera frame
    (``p_cam_i = T_i_j @ p_cam_j``). ``information`` is 6x6 in GTSAM's Pose3 tangent order
    (rotation first), expressed in the tangent space of ``T_i_j``, of rank ``rank``: the
    directions the geometry does not constrain carry zero information.
    """

    i: int
    j: int
    T_i_j: np.ndarray
    information: np.ndarray
    rank: int
    fitness: float
    inlier_rmse_m: float
    overlap: float
    seconds: float = 0.0

