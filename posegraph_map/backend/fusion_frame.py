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
from posegraph_map.depth_codes import as_depth_codes, depth_code_range, valid_depth_median, valid_depth_quantile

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


def fusion_stride(depth: np.ndarray, intrinsics: CameraIntrinsics, config: FusionConfig) -> int:
    """The block size fusion needs for this depth image (see the module docstring)."""
    if config.max_pixel_footprint_voxels <= 0:
        return 1
    z = valid_depth_quantile(depth, intrinsics.depth_scale, config.depth_min_m, config.depth_max_m, FOOTPRINT_QUANTILE)
    if not np.isfinite(z) or z <= 0:
        return 1
    f = max(intrinsics.fx, intrinsics.fy)
    s = int(np.floor(config.max_pixel_footprint_voxels * config.voxel_size_m * f / z + 1e-9))
    return int(np.clip(s, 1, min(intrinsics.width, intrinsics.height)))


def fusion_frame(color: np.ndarray | None, depth: np.ndarray, intrinsics: CameraIntrinsics, config: FusionConfig) -> FusionFrame:
    """The ``FusionFrame`` of a capture's decoded full-resolution images (colour RGB HxWx3, depth uint16 HxW)."""
    codes = as_depth_codes(depth)
    s = fusion_stride(codes, intrinsics, config)
    median = valid_depth_median(codes, intrinsics.depth_scale, config.depth_min_m, config.depth_max_m)
    spread = int(np.floor(config.trunc_voxels * config.voxel_size_m / intrinsics.depth_scale))
    reduced_depth = block_mean_depth(codes, s, intrinsics.depth_scale, config.depth_min_m, config.depth_max_m, spread)
    reduced_color = None if color is None else block_mean_color(np.asarray(color, np.uint8), s)
    return FusionFrame(s, reduced_depth, reduced_color, median)


def block_mean_depth(codes: np.ndarray, s: int, depth_scale: float, min_m: float, max_m: float, max_spread_codes: int) -> np.ndarray:
    """Each s x s block's mean in-range depth code (rounded), 0 where under half the block is in range or it spans more than ``max_spread_codes``."""
    codes = as_depth_codes(codes)
    lo, hi = depth_code_range(depth_scale, min_m, max_m)
    h, w = codes.shape[0] // s, codes.shape[1] // s
    d = codes[: h * s, : w * s]
    if hi < lo:
        return np.zeros((h, w), np.uint16)
    if s == 1:
        return np.where((d >= lo) & (d <= hi), d, np.uint16(0))
    ok = (d >= lo) & (d <= hi)
    blocks = d.reshape(h, s, w, s)
    ok4 = ok.reshape(h, s, w, s)
    n = ok4.sum(axis=(1, 3), dtype=np.int64)
    total = np.where(ok4, blocks, 0).sum(axis=(1, 3), dtype=np.int64)
    dmax = np.where(ok4, blocks, 0).max(axis=(1, 3))
    dmin = np.where(ok4, blocks, np.uint16(65535)).min(axis=(1, 3))
    keep = (2 * n >= s * s) & (dmax.astype(np.int64) - dmin.astype(np.int64) <= max_spread_codes)
    mean = np.floor(total / np.maximum(n, 1) + 0.5).astype(np.int64)
    return np.where(keep, mean, 0).astype(np.uint16)


def block_mean_color(color: np.ndarray, s: int) -> np.ndarray:
    """Each s x s block's mean colour (rounded, uint8)."""
    h, w = color.shape[0] // s, color.shape[1] // s
    c = color[: h * s, : w * s]
    if s == 1:
        return np.ascontiguousarray(c)
    sums = c.reshape(h, s, w, s, -1).sum(axis=(1, 3), dtype=np.int64)
    return ((sums + (s * s) // 2) // (s * s)).astype(np.uint8)


def strided_K(K: np.ndarray, stride: int) -> np.ndarray:
    """The 3x3 camera matrix of the image of ``stride`` x ``stride`` block means (pixel-centre convention)."""
    K = np.asarray(K, dtype=np.float64).copy()
    s = float(stride)
    K[0, 0], K[1, 1] = K[0, 0] / s, K[1, 1] / s
    K[0, 1] /= s
    K[0, 2], K[1, 2] = (K[0, 2] - (s - 1) / 2) / s, (K[1, 2] - (s - 1) / 2) / s
    return K
