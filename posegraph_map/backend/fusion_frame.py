"""One capture's images at the resolution the TSDF map needs, made once in the front-end pass.

The front-end decodes every colour and depth image at full resolution (the QR codes need it);
the TSDF does not: Open3D's ``integrate`` reads one depth pixel per voxel, and a wall pixel at
half a metre is a tenth of a 5 mm voxel. ``fusion_frame`` keeps, from the decoded images, the
mean of each ``stride`` x ``stride`` block of pixels (depth: of its valid pixels, a block kept
only when at least half of them are valid and they span at most the TSDF's truncation
distance, so no block mixes two surfaces; colour: the block's mean) and the median in-range
depth of the full image (the 'near-repeat' weight). Fusion integrates these instead of
reading and decoding every image again; averaging a block also averages its depth noise.

``stride`` is the largest s whose block footprint s * z / f at the frame's 90th-percentile
in-range depth z is at most ``max_pixel_footprint_voxels`` voxels (1 when that is 0 or no depth
is in range). A block's mean stands for its centre, so on the pixel-centre convention the
camera of the reduced image is fx / s, fy / s, (cx - (s - 1) / 2) / s, (cy - (s - 1) / 2) / s
(``strided_K``). An image whose size is not a multiple of s loses its last partial rows and
columns.

Only numpy and OpenCV here: this runs in the front-end's worker processes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from posegraph_map.backend.config import FusionConfig
from posegraph_map.datatypes import CameraIntrinsics
from posegraph_map.depth_codes import as_depth_codes, depth_code_histogram, depth_code_range, valid_depth_median, valid_depth_quantile

FOOTPRINT_QUANTILE = 0.9  # the depth (quantile of the in-range depths) whose pixel footprint sets the stride


@dataclass(frozen=True)
class FusionFrame:
    """A capture's depth (uint16 codes, 0 = none) and colour (RGB uint8) images reduced to ``stride`` x ``stride`` block means."""

    stride: int  # pixels of the full image per pixel kept, in each direction (count)
    depth: np.ndarray  # (H // stride) x (W // stride) uint16
    color: np.ndarray | None  # (H // stride) x (W // stride) x 3 uint8
    median_depth_m: float  # median in-range depth of the full-resolution image (nan when none)

    @property
    def nbytes(self) -> int:
        return int(self.depth.nbytes + (0 if self.color is None else self.color.nbytes))


def fusion_stride(depth: np.ndarray, intrinsics: CameraIntrinsics, config: FusionConfig, far_m: float | None = None) -> int:
    """The block size fusion needs for this depth image (see the module docstring); ``far_m``: its far depth, if known."""
    if config.max_pixel_footprint_voxels <= 0:
        return 1
    z = far_m if far_m is not None else valid_depth_quantile(
        depth, intrinsics.depth_scale, config.depth_min_m, config.depth_max_m, FOOTPRINT_QUANTILE)
    if not np.isfinite(z) or z <= 0:
        return 1
    f = max(intrinsics.fx, intrinsics.fy)
    s = int(np.floor(config.max_pixel_footprint_voxels * config.voxel_size_m * f / z + 1e-9))
    return int(np.clip(s, 1, min(intrinsics.width, intrinsics.height)))


def fusion_frame(color: np.ndarray | None, depth: np.ndarray, intrinsics: CameraIntrinsics, config: FusionConfig,
                 depth_histogram: np.ndarray | None = None) -> FusionFrame:
    """The ``FusionFrame`` of a capture's decoded full-resolution images (colour RGB HxWx3, depth uint16 HxW);
    ``depth_histogram``: ``depth_code_histogram(depth)`` when the caller has it."""
    codes = as_depth_codes(depth)
    hist = depth_code_histogram(codes) if depth_histogram is None else depth_histogram  # one pass for both depths below
    median = valid_depth_median(codes, intrinsics.depth_scale, config.depth_min_m, config.depth_max_m, hist)
    far = valid_depth_quantile(codes, intrinsics.depth_scale, config.depth_min_m, config.depth_max_m, FOOTPRINT_QUANTILE, hist)
    s = fusion_stride(codes, intrinsics, config, far)
    spread = int(np.floor(config.trunc_voxels * config.voxel_size_m / intrinsics.depth_scale))
    reduced_depth = block_mean_depth(codes, s, intrinsics.depth_scale, config.depth_min_m, config.depth_max_m, spread)
    reduced_color = None if color is None else block_mean_color(np.asarray(color, np.uint8), s)
    return FusionFrame(s, reduced_depth, reduced_color, median)


def block_mean_depth(codes: np.ndarray, s: int, depth_scale: float, min_m: float, max_m: float, max_spread_codes: int) -> np.ndarray:
    """Each s x s block's mean in-range depth code (rounded), 0 where under half the block is in range or it spans more than ``max_spread_codes``.

    OpenCV does the block sums (``resize`` with ``INTER_AREA`` averages whole blocks) and the
    block extremes (``dilate`` / ``erode`` with an s x s kernel anchored at its corner), a few
    milliseconds for a 1280x720 image.
    """
    import cv2

    codes = as_depth_codes(codes)
    lo, hi = depth_code_range(depth_scale, min_m, max_m)
    h, w = codes.shape[0] // s, codes.shape[1] // s
    d = np.ascontiguousarray(codes[: h * s, : w * s])
    if hi < lo:
        return np.zeros((h, w), np.uint16)
    mask = cv2.inRange(d, lo, hi)  # 255 where in range
    if s == 1:
        return cv2.bitwise_and(d, d, mask=mask)
    valid = cv2.bitwise_and(d, d, mask=mask)
    mean_all = cv2.resize(valid.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)  # sum / s^2
    frac = cv2.resize((mask > 0).astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)  # n / s^2
    kernel = np.ones((s, s), np.uint8)
    dmax = cv2.dilate(valid, kernel, anchor=(0, 0), borderType=cv2.BORDER_CONSTANT, borderValue=0)[::s, ::s]
    filled = valid.copy()
    filled[mask == 0] = 65535
    dmin = cv2.erode(filled, kernel, anchor=(0, 0), borderType=cv2.BORDER_CONSTANT, borderValue=65535)[::s, ::s]
    n = np.rint(frac * (s * s))
    keep = (2 * n >= s * s) & (dmax.astype(np.int32) - dmin.astype(np.int32) <= max_spread_codes)
    total = np.rint(mean_all.astype(np.float64) * (s * s))  # the exact integer sum (float32 is exact to far beyond it)
    mean = np.floor(total / np.maximum(n, 1.0) + 0.5)
    return np.where(keep, mean, 0).astype(np.uint16)


def block_mean_color(color: np.ndarray, s: int) -> np.ndarray:
    """Each s x s block's mean colour (uint8; OpenCV's ``INTER_AREA`` resize, rounded)."""
    import cv2

    h, w = color.shape[0] // s, color.shape[1] // s
    c = np.ascontiguousarray(color[: h * s, : w * s])
    if s == 1:
        return c
    return cv2.resize(c, (w, h), interpolation=cv2.INTER_AREA)


def strided_K(K: np.ndarray, stride: int) -> np.ndarray:
    """The 3x3 camera matrix of the image of ``stride`` x ``stride`` block means (pixel-centre convention)."""
    K = np.asarray(K, dtype=np.float64).copy()
    s = float(stride)
    K[0, 0], K[1, 1] = K[0, 0] / s, K[1, 1] / s
    K[0, 1] /= s
    K[0, 2], K[1, 2] = (K[0, 2] - (s - 1) / 2) / s, (K[1, 2] - (s - 1) / 2) / s
    return K
