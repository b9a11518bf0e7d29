"""TSDF fusion of depth images with refined camera poses (owns open3d's VoxelBlockGrid).

``fuse`` streams frames (colour, depth, T_world_camera) into an open3d
``t.geometry.VoxelBlockGrid`` on the CPU (FACTS.md: the legacy ScalableTSDFVolume returns an
empty volume in this wheel) and extracts the zero crossing as a coloured point cloud (and
optionally a mesh). VoxelBlockGrid integrates every frame with weight 1; D435 depth noise grows
as Z^2, so under ``weighting='near-repeat'`` a frame of median depth Z is integrated
round((Z_ref / Z)^2) times (capped), which approximates a 1/Z^2 weight per frame. Memory is
bounded: once the hash map holds ``max_block_count`` blocks, later frames only update blocks
that already exist.

``merge_clouds`` is the seed paper's method for comparison: back-project every depth image,
move it to the world, concatenate and voxel-downsample.
"""

from __future__ import annotations

import itertools
import logging
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import numpy as np
import open3d as o3d
import open3d.core as o3c

from posegraph_map.backend.config import FusionConfig
from posegraph_map.datatypes import CameraIntrinsics
from posegraph_map.backend.fusion_frame import strided_K
from posegraph_map.depth_codes import as_depth_codes, in_range_mask, valid_depth_median
from posegraph_map.geometry import invert, transform_points

log = logging.getLogger(__name__)

# (colour RGB uint8 HxWx3 or None, depth uint16 HxW, T_world_camera 4x4)
Frame = tuple[np.ndarray | None, np.ndarray, np.ndarray]
# the same images reduced to stride x stride block means, and the full image's median in-range depth (metres, nan
# when none; None: from the reduced depth): ``backend.fusion_frame``
StridedFrame = tuple[np.ndarray | None, np.ndarray, np.ndarray, int, float | None]


@dataclass
class FusionResult:
    points: np.ndarray  # Nx3 float64, world frame, metres
    colors: np.ndarray  # Nx3 uint8
    mesh_vertices: np.ndarray | None = None  # Vx3
    mesh_triangles: np.ndarray | None = None  # Tx3 int
    mesh_colors: np.ndarray | None = None  # Vx3 uint8
    stats: dict = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)


def _to_uint8(colors: np.ndarray) -> np.ndarray:
    colors = np.asarray(colors, dtype=float)
    if colors.size and colors.max() <= 1.0 + 1e-6:
        colors = colors * 255.0
    return np.clip(np.round(colors), 0, 255).astype(np.uint8)


def _masked_depth(depth: np.ndarray, intrinsics: CameraIntrinsics, config: FusionConfig) -> tuple[np.ndarray, float]:
    """Depth with out-of-range pixels set to 0, and the median valid depth in metres (nan if none)."""
    codes = as_depth_codes(depth)
    ok = in_range_mask(codes, intrinsics.depth_scale, config.depth_min_m, config.depth_max_m)
    out = np.where(ok, codes, np.uint16(0))
    return out, valid_depth_median(out, intrinsics.depth_scale, config.depth_min_m, config.depth_max_m)


def repeats_for_depth(median_depth_m: float, config: FusionConfig) -> int:
    """How many times a frame is integrated (the 'near-repeat' weighting)."""
    if config.weighting == "none" or not np.isfinite(median_depth_m):
        return 1
    return int(np.clip(round((config.weight_reference_depth_m / median_depth_m) ** 2), 1, config.max_repeats))


def fuse(
    frames: Iterable[Frame | StridedFrame],
    intrinsics: CameraIntrinsics,
    config: FusionConfig | None = None,
    progress: Callable[[int], None] | None = None,
) -> FusionResult:
    """Integrate frames into a TSDF and extract the surface; see the module docstring.

    A ``StridedFrame`` (5 items) is integrated with the camera of its stride (``fusion_frame.strided_K``).
    """
    config = config or FusionConfig()
    t_start, c_start = time.perf_counter(), time.process_time()
    if intrinsics.has_distortion:
        log.warning("fusion ignores lens distortion %s", intrinsics.distortion)
    iterator = iter(frames)
    first = next(iterator, None)
    if first is None:
        return FusionResult(np.zeros((0, 3)), np.zeros((0, 3), np.uint8), stats={"frames": 0})
    Ks: dict[int, o3c.Tensor] = {}
    depth_scale = 1.0 / intrinsics.depth_scale
    trunc = float(config.trunc_voxels)

    def camera(stride: int) -> o3c.Tensor:
        if stride not in Ks:
            Ks[stride] = o3c.Tensor(nearest_pixel_K(strided_K(intrinsics.K, stride)), o3c.float64)
        return Ks[stride]

    def images(frame: Frame | StridedFrame):
        color, depth, T_world_camera = frame[:3]
        stride, full_median = (int(frame[3]), frame[4]) if len(frame) > 3 else (1, None)
        depth_masked, median_z = _masked_depth(np.asarray(depth), intrinsics, config)
        depth_masked = _pad_top_left(depth_masked)  # see nearest_pixel_K
        color = None if color is None else _pad_top_left(np.asarray(color, np.uint8))
        if full_median is not None and np.isfinite(median_z):  # no reduced pixel left: skipped (Open3D would abort)
            median_z = float(full_median)
        depth_img = o3d.t.geometry.Image(np.ascontiguousarray(depth_masked.astype(np.uint16)))
        color_img = None if color is None else o3d.t.geometry.Image(np.ascontiguousarray(np.asarray(color, np.uint8)))
        extrinsic = o3c.Tensor(invert(np.asarray(T_world_camera, float)), o3c.float64)  # world -> camera
        return depth_img, color_img, extrinsic, median_z, camera(stride)

    depth0, color0, ext0, median0, K0 = images(first)
    with_color = color0 is not None
    probe_blocks = vbg_probe_blocks(depth0, K0, ext0, depth_scale, config, trunc) if np.isfinite(median0) else 0
    vbg = o3d.t.geometry.VoxelBlockGrid(
        ("tsdf", "weight", "color") if with_color else ("tsdf", "weight"),
        (o3c.float32, o3c.float32, o3c.float32) if with_color else (o3c.float32, o3c.float32),
        ((1), (1), (3)) if with_color else ((1), (1)),
        config.voxel_size_m,
        config.block_resolution,
        config.block_count or _initial_block_count(probe_blocks, config),
        o3c.Device("CPU:0"),
    )
    warnings: list[str] = []
    n_frames = n_integrations = 0
    capped = False
    for frame in itertools.chain([first], iterator):
        depth_img, color_img, extrinsic, median_z, K = images(frame)
        n_frames += 1
        if not np.isfinite(median_z):
            continue
        coords = touched_blocks(vbg, depth_img, K, extrinsic, depth_scale, config.depth_max_m, trunc)
        if coords is None:
            continue
        if vbg.hashmap().size() + coords.shape[0] > config.max_block_count:
            _, found = vbg.hashmap().find(coords)
            coords = coords[found]
            if not capped:
                capped = True
                warnings.append(
                    f"TSDF reached max_block_count={config.max_block_count} blocks at frame {n_frames}: later frames "
                    "only refine the volume already allocated"
                )
            if coords.shape[0] == 0:
                continue
        def integrate_once() -> None:
            if with_color and color_img is not None:
                vbg.integrate(coords, depth_img, color_img, K, K, extrinsic, depth_scale, config.depth_max_m, trunc)
            else:
                vbg.integrate(coords, depth_img, K, extrinsic, depth_scale, config.depth_max_m, trunc)

        repeats = repeats_for_depth(median_z, config)
        _integrate_with_weight(vbg, coords, repeats, integrate_once)
        n_integrations += repeats
        if progress is not None:
            progress(n_frames)

    if n_integrations == 0:
        warnings.append("no frame had valid depth in range")
        return FusionResult(np.zeros((0, 3)), np.zeros((0, 3), np.uint8), stats={"frames": n_frames, "integrations": 0},
                            warnings=warnings)
    pcd = vbg.extract_point_cloud(config.weight_threshold)
    points = pcd.point.positions.numpy().astype(np.float64) if "positions" in pcd.point else np.zeros((0, 3))
    if with_color and "colors" in pcd.point:
        colors = _to_uint8(pcd.point.colors.numpy())
    else:
        colors = np.zeros((len(points), 3), np.uint8)
    result = FusionResult(points, colors, warnings=warnings)
    if config.extract_mesh and len(points):
        mesh = vbg.extract_triangle_mesh(config.weight_threshold)
        result.mesh_vertices = mesh.vertex.positions.numpy().astype(np.float64)
        result.mesh_triangles = mesh.triangle.indices.numpy().astype(np.int64)
        if with_color and "colors" in mesh.vertex:
            result.mesh_colors = _to_uint8(mesh.vertex.colors.numpy())
    blocks = int(vbg.hashmap().size())
    result.stats = {
        "frames": n_frames,
        "integrations": n_integrations,
        "blocks": blocks,
        "memory_mb_estimate": blocks * config.block_resolution**3 * (20 if with_color else 8) / 1e6,
        "points": int(len(points)),
        "seconds": time.perf_counter() - t_start,
        "cpu_seconds": time.process_time() - c_start,
    }
    log.info("TSDF: %d frames, %d blocks, %d points", n_frames, blocks, len(points))
    return result


def nearest_pixel_K(K: np.ndarray) -> np.ndarray:
    """The camera matrix to hand Open3D so that each voxel reads the depth pixel nearest to its projection.

    Open3D's integrate kernel projects a voxel to (u, v) and reads pixel (int(u), int(v)), a
    truncation: with the pixel-centre convention that is the pixel up to one pixel left of and
    above the projection (half a pixel on average, which on a tilted wall is a depth bias).
    With cx + 0.5 and cy + 0.5 it reads pixel (round(u), round(v)), the nearest one. The voxels
    whose pixel is in column or row 0 would then include some projecting to u or v in [-0.5, 0),
    and those get weight but no colour in Open3D 0.20 (black points in the map, measured): so
    ``fuse`` hands Open3D its images with one empty column and row in front (``_pad_top_left``),
    which this camera matrix accounts for (cx + 1.5, cy + 1.5).
    """
    K = np.asarray(K, dtype=np.float64).copy()
    K[0, 2] += 1.5
    K[1, 2] += 1.5
    return K


def _pad_top_left(image: np.ndarray) -> np.ndarray:
    """The image with one row of zeros above it and one column of zeros left of it."""
    out = np.zeros((image.shape[0] + 1, image.shape[1] + 1, *image.shape[2:]), image.dtype)
    out[1:, 1:] = image
    return out


def _integrate_with_weight(vbg, coords, weight: int, integrate_once: Callable[[], None]) -> None:
    """One integration that counts ``weight`` times: the same TSDF, colour and weight as ``weight`` repeats.

    Open3D's update is a running mean, (w t + d) / (w + 1) with weight w + 1; integrating the
    same frame k times gives (w t + k d) / (w + k) with weight w + k. So the touched blocks'
    weights are divided by k before one integration and multiplied by k after it:
    (w/k t + d) / (w/k + 1) = (w t + k d) / (w + k), and (w/k + 1) k = w + k (equal to float32
    rounding; the weights, whole counts, exactly). One integration instead of k: the TSDF's cost no longer
    grows with the weight.
    """
    if weight <= 1:
        integrate_once()
        return
    # Blocks not allocated yet have weight 0 (nothing to divide); integrate allocates them and
    # may rehash the map, moving every block's buffer index: look the blocks up again after it.
    # (Activating through vbg.hashmap() here would not do: it returns a copy of the map.)
    def touched() -> np.ndarray:
        buf, found = vbg.hashmap().find(coords)
        return buf[found].to(o3c.int64).numpy()

    w = vbg.attribute("weight").numpy()  # a view of the voxel weights, (capacity, r, r, r, 1)
    idx = touched()
    w[idx] /= weight
    integrate_once()
    w = vbg.attribute("weight").numpy()
    idx = touched()
    w[idx] = np.rint(w[idx] * weight)  # weights are whole counts (each integration adds 1): exact again


def touched_blocks(vbg, depth_img, K, extrinsic, depth_scale: float, depth_max_m: float, trunc: float):
    """The blocks a frame touches, or None when it touches none.

    Open3D samples the depth image sparsely for this and raises when no sampled pixel has depth:
    a reduced frame with only a few valid blocks (very sparse depth) can do that; it adds nothing.
    """
    try:
        return vbg.compute_unique_block_coordinates(depth_img, K, extrinsic, depth_scale, depth_max_m, trunc)
    except RuntimeError as err:
        if "No block is touched" in str(err):
            return None
        raise


def vbg_probe_blocks(depth_img, K, extrinsic, depth_scale: float, config: FusionConfig, trunc: float) -> int:
    """Number of blocks the first frame touches (sizes the initial hash map)."""
    probe = o3d.t.geometry.VoxelBlockGrid(
        ("tsdf", "weight"), (o3c.float32, o3c.float32), ((1), (1)), config.voxel_size_m, config.block_resolution, 1024,
        o3c.Device("CPU:0"),
    )
    coords = touched_blocks(probe, depth_img, K, extrinsic, depth_scale, config.depth_max_m, trunc)
    return 0 if coords is None else int(coords.shape[0])


def _initial_block_count(first_frame_blocks: int, config: FusionConfig) -> int:
    # A scan covers many frames' worth of wall; start at 8 frames and let the hash map grow.
    return int(np.clip(8 * max(first_frame_blocks, 1), 1024, config.max_block_count))


# --------------------------------------------------------------------------- the seed paper's merge


def backproject(depth: np.ndarray, intrinsics: CameraIntrinsics, depth_min_m: float, depth_max_m: float,
                stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points (Nx3) of a depth image and the flat pixel indices they came from."""
    h, w = depth.shape
    v, u = np.mgrid[0:h:stride, 0:w:stride]
    z = depth[::stride, ::stride].astype(np.float64) * intrinsics.depth_scale
    ok = (z > max(depth_min_m, 0.0)) & (z <= depth_max_m)
    u, v, z = u[ok], v[ok], z[ok]
    p = np.column_stack([(u - intrinsics.cx) / intrinsics.fx * z, (v - intrinsics.cy) / intrinsics.fy * z, z])
    return p, v * w + u


def merge_clouds(
    frames: Iterable[Frame],
    intrinsics: CameraIntrinsics,
    voxel_m: float = 0.005,
    depth_min_m: float = 0.15,
    depth_max_m: float = 3.0,
    stride: int = 1,
) -> FusionResult:
    """Back-project each depth image, move it to the world, concatenate, voxel-downsample (the seed paper)."""
    t_start = time.perf_counter()
    merged = o3d.geometry.PointCloud()
    n_frames = 0
    for color, depth, T_world_camera in frames:
        p_cam, flat = backproject(np.asarray(depth), intrinsics, depth_min_m, depth_max_m, stride)
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(transform_points(np.asarray(T_world_camera, float), p_cam)))
        if color is not None:
            rgb = np.asarray(color, np.uint8).reshape(-1, 3)[flat] / 255.0
            cloud.colors = o3d.utility.Vector3dVector(rgb)
        merged += cloud.voxel_down_sample(voxel_m)  # per frame first: bounded memory
        n_frames += 1
    merged = merged.voxel_down_sample(voxel_m)
    points = np.asarray(merged.points)
    colors = _to_uint8(np.asarray(merged.colors)) if merged.has_colors() else np.zeros((len(points), 3), np.uint8)
    stats = {"frames": n_frames, "points": len(points), "seconds": time.perf_counter() - t_start}
    return FusionResult(points, colors, stats=stats)
