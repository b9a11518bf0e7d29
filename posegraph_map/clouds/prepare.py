"""Depth image -> small camera-frame cloud with normals, and an on-disk cache of them.

Only numpy and scipy here (no Open3D): the clouds travel to worker processes and the
normal fit is a batched 3x3 eigen-decomposition, a few milliseconds per capture.
"""

from __future__ import annotations

import hashlib
import logging
import os
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydantic import BaseModel
from scipy.spatial import cKDTree

from posegraph_map.clouds.config import CloudConfig, PrepareConfig
from posegraph_map.datatypes import CameraIntrinsics
from posegraph_map.depth_codes import as_depth_codes, depth_code_range, valid_depth_median
from posegraph_map.errors import InputError

log = logging.getLogger(__name__)

CACHE_FORMAT = "posegraph-map/cloud@1"


@dataclass
class PreparedCloud:
    """One capture's downsampled cloud in its camera frame (metres, OpenCV optical axes).

    ``normals`` are unit vectors pointing towards the camera; ``colors`` (uint8 RGB) is None
    when no colour image was given. ``median_depth_m`` is the median valid depth of the
    full image (used to predict overlaps).
    """

    points: np.ndarray  # Nx3 float32
    normals: np.ndarray  # Nx3 float32
    colors: np.ndarray | None = None  # Nx3 uint8
    median_depth_m: float = float("nan")

    def __len__(self) -> int:
        return int(self.points.shape[0])

    @property
    def nbytes(self) -> int:
        return int(self.points.nbytes + self.normals.nbytes + (0 if self.colors is None else self.colors.nbytes))


def _pixel_grid(intrinsics: CameraIntrinsics, stride: int) -> tuple[np.ndarray, np.ndarray]:
    v, u = np.mgrid[0 : intrinsics.height : stride, 0 : intrinsics.width : stride]
    return u, v


def backproject(
    depth_u16: np.ndarray,
    intrinsics: CameraIntrinsics,
    min_range_m: float = 0.2,
    max_range_m: float = 3.0,
    stride: int = 1,
) -> np.ndarray:
    """Nx3 camera-frame points (metres) of the valid pixels of a 16-bit depth image.

    Pixel-centre convention: pixel (u, v) -> ((u - cx) / fx * z, (v - cy) / fy * z, z),
    z = depth * depth_scale; 0 and depths outside [min_range_m, max_range_m] are dropped.
    Rows come in image order (row-major) over the strided grid.
    """
    points, _ = _backproject_with_pixels(depth_u16, intrinsics, min_range_m, max_range_m, stride)
    return points


def _checked_depth(depth_u16: np.ndarray, intrinsics: CameraIntrinsics) -> np.ndarray:
    """The depth image as an array, refused when its size is not the camera's; warns that distortion is ignored."""
    depth = np.asarray(depth_u16)
    if depth.shape != (intrinsics.height, intrinsics.width):
        raise ValueError(
            f"depth image is {depth.shape[1]}x{depth.shape[0]} but the camera is {intrinsics.width}x{intrinsics.height}"
        )
    if intrinsics.has_distortion:
        log.warning("back-projection ignores lens distortion %s", intrinsics.distortion)
    return depth


def _backproject_with_pixels(
    depth_u16: np.ndarray, intrinsics: CameraIntrinsics, min_range_m: float, max_range_m: float, stride: int
) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]:
    depth = _checked_depth(depth_u16, intrinsics)
    u, v = _pixel_grid(intrinsics, stride)
    z = depth[::stride, ::stride].astype(np.float64) * intrinsics.depth_scale
    valid = (z >= min_range_m) & (z <= max_range_m) & (depth[::stride, ::stride] > 0)
    z, u, v = z[valid], u[valid], v[valid]
    points = np.stack([(u - intrinsics.cx) / intrinsics.fx * z, (v - intrinsics.cy) / intrinsics.fy * z, z], axis=1)
    return points, (v, u)


def voxel_downsample(
    points: np.ndarray, voxel_size_m: float, colors: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray | None]:
    """Centroid of the points (and mean colour) in each occupied voxel, in first-seen order."""
    if len(points) == 0:
        return points.reshape(0, 3), None if colors is None else colors.reshape(0, 3)
    keys = np.floor(points / voxel_size_m).astype(np.int64)
    keys -= keys.min(axis=0)
    dims = keys.max(axis=0) + 1
    flat = (keys[:, 0] * dims[1] + keys[:, 1]) * dims[2] + keys[:, 2]
    _, first, inverse = np.unique(flat, return_index=True, return_inverse=True)
    order = np.argsort(first)  # keep image order, so results do not depend on hashing
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    inverse = rank[inverse.reshape(-1)]
    count = np.bincount(inverse).astype(np.float64)
    centroids = np.stack([np.bincount(inverse, weights=points[:, k]) for k in range(3)], axis=1) / count[:, None]
    mean_colors = None
    if colors is not None:
        c = colors.astype(np.float64)
        mean_colors = np.stack([np.bincount(inverse, weights=c[:, k]) for k in range(3)], axis=1) / count[:, None]
        mean_colors = np.clip(np.round(mean_colors), 0, 255).astype(np.uint8)
    return centroids, mean_colors


def block_downsample(
    points: np.ndarray,
    pixels_vu: tuple[np.ndarray, np.ndarray],
    block_px: int,
    depth_gate_m: float,
    colors: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray | None]:
    """Centroid of the points of each block_px x block_px pixel block (depth outliers gated).

    Averaging in image blocks never splits one surface patch between two voxel layers, so
    the centroids carry the averaged noise only.
    """
    v, u = pixels_vu
    if len(points) == 0 or block_px <= 1:
        return points, colors
    bw = int(u.max()) // block_px + 1
    inverse = (v // block_px) * bw + (u // block_px)  # dense block index
    count = np.bincount(inverse).astype(np.float64)
    mean_z = np.bincount(inverse, weights=points[:, 2]) / np.maximum(count, 1.0)
    keep = np.abs(points[:, 2] - mean_z[inverse]) <= depth_gate_m
    inv = inverse[keep]
    count = np.bincount(inv, minlength=len(mean_z)).astype(np.float64)
    occupied = count >= max(1.0, 0.25 * block_px * block_px)
    safe = np.maximum(count, 1.0)
    centroids = np.stack([np.bincount(inv, weights=points[keep, k], minlength=len(mean_z)) for k in range(3)], axis=1)
    centroids = (centroids / safe[:, None])[occupied]
    mean_colors = None
    if colors is not None:
        c = colors[keep].astype(np.float64)
        mc = np.stack([np.bincount(inv, weights=c[:, k], minlength=len(mean_z)) for k in range(3)], axis=1)
        mean_colors = np.clip(np.round(mc / safe[:, None]), 0, 255).astype(np.uint8)[occupied]
    return centroids, mean_colors


def block_downsample_image(
    depth_u16: np.ndarray,
    intrinsics: CameraIntrinsics,
    block_px: int,
    depth_gate_m: float,
    min_range_m: float = 0.2,
    max_range_m: float = 3.0,
    stride: int = 1,
    color: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray | None]:
    """``block_downsample`` of the back-projected depth image, computed on the image grid.

    The same blocks, gate and occupancy rule as back-projecting every valid pixel and calling
    ``block_downsample`` (equal to floating-point rounding, tested), without building the
    per-pixel cloud: in integer depth codes, exact per-block sums of d, u*d and v*d over the
    kept pixels give the centroid ((sum u z - cx sum z) / fx / n, ...); the u and v weights
    are applied after summing over a block's rows (columns), on arrays b times smaller.
    ``color`` (HxWx3 or HxW uint8) gives the mean colour of the kept pixels.
    """
    import cv2

    depth = np.asarray(depth_u16)
    if depth.shape != (intrinsics.height, intrinsics.width):
        raise ValueError(
            f"depth image is {depth.shape[1]}x{depth.shape[0]} but the camera is {intrinsics.width}x{intrinsics.height}"
        )
    b = max(1, int(block_px))
    d = as_depth_codes(depth[::stride, ::stride])
    h, w = d.shape
    bh, bw = -(-h // b), -(-w // b)
    H, W = bh * b, bw * b
    scale = intrinsics.depth_scale
    lo, hi = depth_code_range(scale, min_range_m, max_range_m)
    empty = (np.zeros((0, 3)), None if color is None else np.zeros((0, 3), np.uint8))
    if hi < lo:
        return empty
    dp = cv2.copyMakeBorder(d, 0, H - h, 0, W - w, cv2.BORDER_CONSTANT, value=0)
    dv = cv2.bitwise_and(dp, dp, mask=cv2.inRange(dp, lo, hi))  # valid depth codes, 0 elsewhere
    # Every sum below is an exact integer: a block's rows first (contiguous, int32: b rows of codes
    # <= 65535 fit), then its columns as differences of a running sum along the block row (int64).
    acc = np.int32 if b < 2**15 else np.int64

    def across(rows_summed: np.ndarray) -> np.ndarray:  # (bh, W, ...) -> (bh, bw, ...): each block's columns summed
        run = np.cumsum(rows_summed, axis=1, dtype=np.int64)[:, b - 1 :: b]
        run[:, 1:] -= run[:, :-1].copy()
        return run

    def block_sum(image: np.ndarray) -> np.ndarray:  # (H, W, ...) -> (bh, bw, ...), exact
        return across(image.reshape(bh, b, *image.shape[1:]).sum(axis=1, dtype=acc))

    count = block_sum(dv > 0).astype(np.float64)
    mean_z = block_sum(dv) * scale / np.maximum(count, 1.0)
    # the gate |d * scale - mean_z| <= gate as a per-block range of codes [glo, ghi] (glo >= 1)
    glo = np.maximum(np.ceil((mean_z - depth_gate_m) / scale) - 1, 1)
    ghi = np.floor((mean_z + depth_gate_m) / scale) + 1
    for _ in range(2):
        glo = np.where(np.abs(glo * scale - mean_z) <= depth_gate_m, glo, glo + 1)
        ghi = np.where(np.abs(ghi * scale - mean_z) <= depth_gate_m, ghi, ghi - 1)
    glo = np.clip(glo, 1, 65536).astype(np.int32)
    ghi = np.clip(ghi, 0, 65535).astype(np.int32)
    dv4 = dv.reshape(bh, b, bw, b)
    keep = ((dv4 >= glo[:, None, :, None]) & (dv4 <= ghi[:, None, :, None])).reshape(H, W)
    n = block_sum(keep).astype(np.float64)
    occupied = n >= max(1.0, 0.25 * b * b)
    if not occupied.any():
        return empty
    keep_mask = keep.view(np.uint8)  # 1 where kept: OpenCV's masked copies below zero the rest
    dk = cv2.bitwise_and(dv, dv, mask=keep_mask)
    cols = np.arange(W, dtype=np.int64) * stride
    rows = np.arange(H, dtype=np.int32 if H * stride * 65535 < 2**31 else np.int64)[:, None] * stride  # row * code fits
    col_sums = dk.reshape(bh, b, W).sum(axis=1, dtype=np.int64)  # (bh, W): each block row summed over its rows
    sd = across(col_sums)
    sud = across(col_sums * cols)
    svd = across((dk * rows).reshape(bh, b, W).sum(axis=1, dtype=np.int64))
    cnt = n[occupied]
    sz = sd[occupied] * scale
    centroids = np.stack(
        [(sud[occupied] * scale - intrinsics.cx * sz) / intrinsics.fx / cnt,
         (svd[occupied] * scale - intrinsics.cy * sz) / intrinsics.fy / cnt, sz / cnt], axis=1,
    )
    mean_colors = None
    if color is not None:
        c = np.asarray(color)
        if c.shape[:2] != (intrinsics.height, intrinsics.width):
            raise ValueError(f"colour image shape {c.shape} does not match the camera {intrinsics.width}x{intrinsics.height}")
        c = c[::stride, ::stride]
        c = np.ascontiguousarray(c[..., :3] if c.ndim == 3 else np.repeat(c[..., None], 3, axis=2))
        cp = cv2.copyMakeBorder(c, 0, H - h, 0, W - w, cv2.BORDER_CONSTANT, value=0)
        ck = cv2.bitwise_and(cp, cp, mask=keep_mask)
        sums = block_sum(ck)[occupied]
        mean_colors = np.clip(np.round(sums / cnt[:, None]), 0, 255).astype(np.uint8)
    return centroids, mean_colors


def estimate_normals(
    points: np.ndarray, neighbours: int, radius_m: float, viewpoint: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals from a PCA of each point's neighbourhood, oriented towards ``viewpoint``.

    Returns (normals Nx3, ok N bool); ``ok`` is False where fewer than 5 neighbours lie
    within ``radius_m`` (such normals are meaningless).
    """
    n = len(points)
    if n == 0:
        return np.zeros((0, 3)), np.zeros(0, bool)
    k = min(neighbours, n)
    tree = cKDTree(points)
    dist, idx = tree.query(points, k=k, distance_upper_bound=radius_m)
    if k == 1:
        dist, idx = dist[:, None], idx[:, None]
    valid = np.isfinite(dist)
    idx = np.where(valid, idx, 0)
    w = valid.astype(np.float64)
    cnt = w.sum(axis=1)
    nb = points[idx]  # N x k x 3
    mean = (nb * w[..., None]).sum(axis=1) / np.maximum(cnt, 1)[:, None]
    d = (nb - mean[:, None, :]) * w[..., None]
    cov = np.matmul(d.transpose(0, 2, 1), d)  # N x 3 x 3 (BLAS; einsum without optimize is 4x slower)
    _, vecs = np.linalg.eigh(cov)
    normals = vecs[:, :, 0]
    vp = np.zeros(3) if viewpoint is None else np.asarray(viewpoint, float)
    flip = np.einsum("ni,ni->n", normals, vp - points) < 0
    normals[flip] *= -1.0
    return normals, cnt >= 5


def prepare_cloud(
    depth_u16: np.ndarray,
    intrinsics: CameraIntrinsics,
    color: np.ndarray | None = None,
    config: CloudConfig | PrepareConfig | None = None,
    depth_histogram: np.ndarray | None = None,
) -> PreparedCloud:
    """Back-project, voxel-downsample, fit normals (towards the camera), cap the size.

    ``depth_histogram``: ``depth_codes.depth_code_histogram(depth_u16)`` when the caller has it
    (the front-end shares one with the fusion frame), so the median depth needs no second pass.
    """
    cfg = _prepare_section(config)
    color = None if color is None or not cfg.keep_colors else np.asarray(color)
    if cfg.downsample == "image-blocks":
        points, colors, median_depth = image_blocks(depth_u16, intrinsics, color, cfg, depth_histogram)
    else:
        points, (v, u) = _backproject_with_pixels(depth_u16, intrinsics, cfg.min_range_m, cfg.max_range_m, cfg.stride_px)
        median_depth = float(np.median(points[:, 2])) if len(points) else float("nan")
        colors = None
        if color is not None:
            _check_color(color, intrinsics)
            colors = color[v, u, :3] if color.ndim == 3 else np.repeat(color[v, u][:, None], 3, axis=1)
        points, colors = voxel_downsample(points, cfg.voxel_size_m, colors)
    if len(points) > cfg.max_points:
        rng = np.random.default_rng(cfg.seed)
        keep = np.sort(rng.choice(len(points), cfg.max_points, replace=False))
        # Fit normals on the full downsampled cloud, then subset: normals stay as good.
        normals, ok = estimate_normals(points, cfg.normal_neighbours, cfg.normal_radius_m)
        points, normals, ok = points[keep], normals[keep], ok[keep]
        colors = None if colors is None else colors[keep]
    else:
        normals, ok = estimate_normals(points, cfg.normal_neighbours, cfg.normal_radius_m)
    return PreparedCloud(
        points=points[ok].astype(np.float32),
        normals=normals[ok].astype(np.float32),
        colors=None if colors is None else colors[ok],
        median_depth_m=median_depth,
    )


def _check_color(color: np.ndarray, intrinsics: CameraIntrinsics) -> None:
    if color.shape[:2] != (intrinsics.height, intrinsics.width):
        raise ValueError(f"colour image shape {color.shape} does not match the camera {intrinsics.width}x{intrinsics.height}")


def image_blocks(
    depth_u16: np.ndarray, intrinsics: CameraIntrinsics, color: np.ndarray | None, cfg: PrepareConfig,
    depth_histogram: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray | None, float]:
    """Block centroids (and mean colours) at a block size of about voxel_size_m at the median depth; the median depth."""
    depth = _checked_depth(depth_u16, intrinsics)
    if color is not None:
        _check_color(color, intrinsics)
    strided = depth[:: cfg.stride_px, :: cfg.stride_px]
    histogram = depth_histogram if cfg.stride_px == 1 else None  # the full image's: only for every pixel
    median_depth = valid_depth_median(strided, intrinsics.depth_scale, cfg.min_range_m, cfg.max_range_m, histogram)
    if not np.isfinite(median_depth):
        return np.zeros((0, 3)), None if color is None else np.zeros((0, 3), np.uint8), median_depth
    f = 0.5 * (intrinsics.fx + intrinsics.fy)
    block_px = max(1, int(round(cfg.voxel_size_m * f / median_depth / cfg.stride_px)))
    points, colors = block_downsample_image(depth, intrinsics, block_px, cfg.block_depth_gate_m, cfg.min_range_m,
                                            cfg.max_range_m, cfg.stride_px, color)
    return points, colors, median_depth


def _prepare_section(config: CloudConfig | PrepareConfig | None) -> PrepareConfig:
    if config is None:
        return PrepareConfig()
    if isinstance(config, CloudConfig):
        return config.prepare
    return config


# --------------------------------------------------------------------------- cache


def _hash_files(paths: Sequence[str | Path], extra: str) -> str:
    h = hashlib.sha256(CACHE_FORMAT.encode())
    for path in paths:
        path = Path(path)
        try:
            with path.open("rb") as fh:
                for chunk in iter(lambda: fh.read(1 << 20), b""):
                    h.update(chunk)
        except OSError as err:
            raise InputError(path, f"cannot read it to build the cloud cache key: {err.strerror}") from err
        h.update(b"\0")
    h.update(extra.encode())
    return h.hexdigest()[:32]


class CloudCache:
    """Prepared clouds on disk, one ``<hash>.npz`` per capture in ``folder``.

    The key hashes the *content* of the input files (depth, colour, ...) and the config,
    so a renamed file still hits and a changed config misses.
    """

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)
        self.hits = 0
        self.misses = 0

    def key(self, key_paths: Sequence[str | Path], config: BaseModel | None = None, extra: str = "") -> str:
        return _hash_files(key_paths, ("" if config is None else config.model_dump_json()) + "\0" + extra)

    def get_or_compute(
        self,
        key_paths: Sequence[str | Path],
        fn: Callable[[], PreparedCloud],
        config: BaseModel | None = None,
        extra: str = "",
    ) -> PreparedCloud:
        """The cached cloud for these input files (and config / extra key text), computed and stored on a miss."""
        path = self.folder / f"{self.key(key_paths, config, extra)}.npz"
        if path.exists():
            try:
                cloud = _load_npz(path)
            except (OSError, ValueError, KeyError) as err:
                log.warning("ignoring unreadable cache file %s: %s", path, err)
            else:
                self.hits += 1
                return cloud
        self.misses += 1
        cloud = fn()
        self.folder.mkdir(parents=True, exist_ok=True)
        _save_npz(path, cloud)
        return cloud


def _save_npz(path: Path, cloud: PreparedCloud) -> None:
    arrays = {"points": cloud.points, "normals": cloud.normals, "median_depth_m": np.array(cloud.median_depth_m)}
    if cloud.colors is not None:
        arrays["colors"] = cloud.colors
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp.npz")
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, **arrays)
        os.replace(tmp, path)  # whole file or nothing
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _load_npz(path: Path) -> PreparedCloud:
    with np.load(path) as data:
        return PreparedCloud(
            points=data["points"].astype(np.float32),
            normals=data["normals"].astype(np.float32),
            colors=data["colors"] if "colors" in data.files else None,
            median_depth_m=float(data["median_depth_m"]),
        )
