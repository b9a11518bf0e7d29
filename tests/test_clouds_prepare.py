"""Cloud preparation: back-projection convention, downsampling, normals, the content-hash cache."""

from __future__ import annotations

import numpy as np
import pytest

from posegraph_map.clouds import CloudCache, CloudConfig, PrepareConfig, PreparedCloud, backproject, prepare_cloud
from posegraph_map.clouds.prepare import (
    _backproject_with_pixels,
    block_downsample,
    block_downsample_image,
    voxel_downsample,
)
from posegraph_map.testing import D435_640, look_at
from posegraph_map.testing.clouds import PlaneWall, render_depth
from posegraph_map.datatypes import CameraIntrinsics
from posegraph_map.depth_codes import valid_depth_median
from posegraph_map.errors import InputError
from posegraph_map.geometry import transform_points

SMALL = CameraIntrinsics(8, 6, 100.0, 110.0, 3.5, 2.5)


def test_backproject_pixel_centre_convention():
    depth = np.zeros((6, 8), np.uint16)
    depth[1, 2] = 1000  # v=1, u=2 -> 1.0 m
    depth[5, 7] = 2500
    p = backproject(depth, SMALL)
    assert p.shape == (2, 3)
    np.testing.assert_allclose(p[0], [(2 - 3.5) / 100.0 * 1.0, (1 - 2.5) / 110.0 * 1.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(p[1], [(7 - 3.5) / 100.0 * 2.5, (5 - 2.5) / 110.0 * 2.5, 2.5], atol=1e-12)
    # reprojection gives back the pixels
    np.testing.assert_allclose(SMALL.project(p), [[2, 1], [7, 5]], atol=1e-9)


def test_backproject_range_and_stride():
    depth = np.full((6, 8), 1000, np.uint16)
    depth[0, 0] = 100  # 0.1 m: below min range
    depth[0, 2] = 3500  # beyond max range
    assert len(backproject(depth, SMALL)) == 48 - 2
    strided = backproject(depth, SMALL, stride=2)
    assert len(strided) == 12 - 2  # (0,0) and (0,2) are on the stride-2 grid
    assert len(backproject(depth, SMALL, min_range_m=1.5, max_range_m=4.0)) == 1
    with pytest.raises(ValueError, match="8x6"):
        backproject(np.zeros((5, 8), np.uint16), SMALL)


def test_voxel_downsample_centroids():
    pts = np.array([[0.001, 0.001, 0.001], [0.003, 0.005, 0.007], [0.021, 0.0, 0.0]])
    c, _ = voxel_downsample(pts, 0.01)
    np.testing.assert_allclose(c, [[0.002, 0.003, 0.004], [0.021, 0.0, 0.0]], atol=1e-12)


def test_block_downsample_does_not_split_noisy_patch():
    # a flat patch at z = 1.000 m +- 2 mm: 3D voxels at 1 cm split it across the layer
    # boundary at 1.00 m and bias both halves by ~2 mm; image blocks do not.
    rng = np.random.default_rng(0)
    v, u = np.mgrid[0:64, 0:64]
    z = 1.0 + rng.normal(0, 0.002, v.shape)
    pts = np.stack([u.ravel() * 0.00125, v.ravel() * 0.00125, z.ravel()], axis=1)
    blocks, _ = block_downsample(pts, (v.ravel(), u.ravel()), 8, 0.03)
    voxels, _ = voxel_downsample(pts, 0.01)
    assert len(blocks) == 64
    assert np.std(blocks[:, 2] - 1.0) < 0.0005
    assert np.std(voxels[:, 2] - 1.0) > 0.001



def _reference_blocks(depth, intrinsics, block_px, gate_m, stride, color):
    """The per-pixel path: back-project every valid pixel, then ``block_downsample``."""
    points, (v, u) = _backproject_with_pixels(depth, intrinsics, 0.2, 3.0, stride)
    colors = None if color is None else color[v, u, :3]
    return block_downsample(points, (v // stride, u // stride), block_px, gate_m, colors)


@pytest.mark.parametrize("block_px,stride", [(5, 1), (7, 1), (4, 2), (1, 1)])
def test_block_downsample_image_equals_the_per_pixel_path(block_px, stride):
    # depth steps (gated pixels), holes, out-of-range pixels and partial blocks at the border
    rng = np.random.default_rng(block_px * 10 + stride)
    cam = CameraIntrinsics(67, 43, 60.0, 62.0, 33.1, 20.7)
    depth = (900 + rng.normal(0, 4, (43, 67))).astype(np.uint16)
    depth[:, 40:] += 80  # an 80 mm step: pixels across it are gated out of a block's centroid
    depth[rng.random(depth.shape) < 0.2] = 0
    depth[rng.random(depth.shape) < 0.02] = 150  # below min range
    depth[rng.random(depth.shape) < 0.02] = 3500  # beyond max range
    depth[:12, :20] = 0  # empty blocks
    color = rng.integers(0, 256, (43, 67, 3), dtype=np.uint8)
    ref_p, ref_c = _reference_blocks(depth, cam, block_px, 0.03, stride, color)
    p, c = block_downsample_image(depth, cam, block_px, 0.03, 0.2, 3.0, stride, color)
    assert len(ref_p) > 10
    assert p.shape == ref_p.shape
    np.testing.assert_allclose(p, ref_p, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(c, ref_c)
    points, _ = _backproject_with_pixels(depth, cam, 0.2, 3.0, stride)
    assert valid_depth_median(depth[::stride, ::stride], cam.depth_scale, 0.2, 3.0) == float(np.median(points[:, 2]))


def _exact_blocks(depth, intrinsics, b, gate_m, lo_m, hi_m, stride, color):
    """``block_downsample_image`` block by block in Python integers (the sums its vectorised code must give exactly)."""
    d = depth[::stride, ::stride].astype(np.int64)
    c = None if color is None else color[::stride, ::stride].astype(np.int64)
    s = intrinsics.depth_scale
    points, colors = [], []
    for i in range(-(-d.shape[0] // b)):
        for j in range(-(-d.shape[1] // b)):
            blk = d[i * b : (i + 1) * b, j * b : (j + 1) * b]
            v, u = np.nonzero((blk > 0) & (blk * s >= lo_m) & (blk * s <= hi_m))
            if len(v) == 0:
                continue
            codes = blk[v, u]
            mean_z = int(codes.sum()) * s / len(codes)
            kept = np.abs(codes * s - mean_z) <= gate_m
            v, u, codes = v[kept], u[kept], codes[kept]
            n = len(codes)
            if n < max(1.0, 0.25 * b * b):
                continue
            rows, cols = (v + i * b) * stride, (u + j * b) * stride
            sz = int(codes.sum()) * s
            sud, svd = int((codes * cols).sum()), int((codes * rows).sum())
            points.append([(sud * s - intrinsics.cx * sz) / intrinsics.fx / n,
                           (svd * s - intrinsics.cy * sz) / intrinsics.fy / n, sz / n])
            if c is not None:
                rgb = c[i * b : (i + 1) * b, j * b : (j + 1) * b][v, u].sum(axis=0)
                colors.append(np.clip(np.round(rgb / n), 0, 255))
    return np.array(points).reshape(-1, 3), None if c is None else np.array(colors, np.uint8).reshape(-1, 3)


@pytest.mark.parametrize("block_px,stride,base_code", [(5, 1, 900), (13, 1, 900), (4, 2, 900), (9, 1, 60000), (40, 1, 2000)])
def test_block_downsample_image_sums_are_exact(block_px, stride, base_code):
    # bit for bit the per-block integer sums (int32 rows, int64 running sums across): codes near 65535 and wide blocks too
    rng = np.random.default_rng(block_px + base_code)
    cam = CameraIntrinsics(97, 83, 60.0, 62.0, 48.3, 40.9, depth_scale=0.001 if base_code < 10000 else 0.00005)
    depth = np.clip(base_code + rng.normal(0, 4, (83, 97)), 1, 65535).astype(np.uint16)
    depth[:, 50:] = np.clip(depth[:, 50:].astype(int) + 80, 0, 65535).astype(np.uint16)  # a step: gated pixels
    depth[rng.random(depth.shape) < 0.2] = 0
    color = rng.integers(0, 256, (83, 97, 3), dtype=np.uint8)
    ref_p, ref_c = _exact_blocks(depth, cam, block_px, 0.03, 0.2, 3.5, stride, color)
    p, c = block_downsample_image(depth, cam, block_px, 0.03, 0.2, 3.5, stride, color)
    assert len(ref_p) >= 2
    np.testing.assert_array_equal(p, ref_p)
    np.testing.assert_array_equal(c, ref_c)


def test_block_downsample_image_of_an_empty_depth_image():
    p, c = block_downsample_image(np.zeros((6, 8), np.uint16), SMALL, 2, 0.03, color=np.zeros((6, 8, 3), np.uint8))
    assert p.shape == (0, 3) and c.shape == (0, 3)
    assert np.isnan(valid_depth_median(np.zeros((6, 8), np.uint16), 0.001, 0.2, 3.0))

def test_prepare_cloud_on_a_wall():
    T_world_camera = look_at(np.array([0.05, 0.0, 0.8]), np.array([0.0, 0.05, 0.0]))
    rng = np.random.default_rng(1)
    depth = render_depth(PlaneWall(), T_world_camera, D435_640, rng)
    color = np.full((480, 640, 3), 200, np.uint8)
    cloud = prepare_cloud(depth, D435_640, color, CloudConfig())
    assert 2000 <= len(cloud) <= CloudConfig().prepare.max_points
    assert cloud.points.dtype == np.float32 and cloud.normals.dtype == np.float32
    assert cloud.colors is not None and cloud.colors.shape == (len(cloud), 3) and np.all(cloud.colors == 200)
    assert cloud.median_depth_m == pytest.approx(0.8, abs=0.02)
    p_world = transform_points(T_world_camera, cloud.points.astype(float))
    assert np.max(np.abs(p_world[:, 2])) < 0.01  # on the wall
    assert np.std(p_world[:, 2]) < 0.0015  # block averaging beats the ~1.7 mm pixel noise
    n_world = cloud.normals.astype(float) @ T_world_camera[:3, :3].T
    np.testing.assert_allclose(np.linalg.norm(n_world, axis=1), 1.0, atol=1e-5)
    angle = np.degrees(np.arccos(np.clip(n_world[:, 2], -1, 1)))  # wall normal +z faces the camera
    assert np.median(angle) < 1.5 and np.percentile(angle, 99) < 6.0
    assert cloud.nbytes < 200_000  # 1000 captures fit in memory


def test_prepare_cloud_caps_points_and_voxel_mode():
    T = look_at(np.array([0.0, 0.0, 0.6]), np.array([0.0, 0.0, 0.0]))
    depth = render_depth(PlaneWall(), T, D435_640, None)
    capped = prepare_cloud(depth, D435_640, None, PrepareConfig(max_points=500))
    assert len(capped) <= 500 and capped.colors is None
    voxel = prepare_cloud(depth, D435_640, None, PrepareConfig(downsample="voxel", voxel_size_m=0.02))
    # 0.6 m: footprint ~0.63 x 0.47 m -> ~740 cells of 2 cm
    assert 500 < len(voxel) < 1100


def test_cloud_cache_hits_on_content_and_misses_on_change(tmp_path):
    depth_file = tmp_path / "d.png"
    depth_file.write_bytes(b"depth-bytes-1")
    calls = []

    def compute() -> PreparedCloud:
        calls.append(1)
        rng = np.random.default_rng(len(calls))
        return PreparedCloud(rng.random((10, 3), dtype=np.float32), rng.random((10, 3), dtype=np.float32),
                             np.zeros((10, 3), np.uint8), 0.7)

    cache = CloudCache(tmp_path / "cache")
    a = cache.get_or_compute([depth_file], compute, CloudConfig())
    b = cache.get_or_compute([depth_file], compute, CloudConfig())
    assert len(calls) == 1 and cache.hits == 1 and cache.misses == 1
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.normals, b.normals)
    assert b.median_depth_m == pytest.approx(0.7) and b.colors is not None
    # a renamed copy with the same content hits
    copy = tmp_path / "renamed.png"
    copy.write_bytes(b"depth-bytes-1")
    cache.get_or_compute([copy], compute, CloudConfig())
    assert len(calls) == 1
    # changed config or content misses
    cache.get_or_compute([depth_file], compute, CloudConfig(prepare=PrepareConfig(voxel_size_m=0.02)))
    depth_file.write_bytes(b"depth-bytes-2")
    cache.get_or_compute([depth_file], compute, CloudConfig())
    cache.get_or_compute([depth_file], compute, CloudConfig(), extra="other")
    assert len(calls) == 4
    assert len(list((tmp_path / "cache").glob("*.npz"))) == 4
    assert not list((tmp_path / "cache").glob("*.tmp*"))


def test_cloud_cache_missing_file_is_input_error(tmp_path):
    cache = CloudCache(tmp_path / "cache")
    with pytest.raises(InputError, match="missing.png"):
        cache.get_or_compute([tmp_path / "missing.png"], lambda: PreparedCloud(np.zeros((0, 3)), np.zeros((0, 3))))
