"""The images fusion integrates, reduced once in the front-end (backend/fusion_frame.py), and the nearest-pixel lookup."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from posegraph_map.backend.config import FusionConfig
from posegraph_map.backend.fusion import fuse, nearest_pixel_K
from posegraph_map.backend.fusion_frame import (
    block_mean_color,
    block_mean_depth,
    fusion_frame,
    fusion_stride,
    strided_K,
)
from posegraph_map.datatypes import CameraIntrinsics
from posegraph_map.depth_codes import valid_depth_quantile
from posegraph_map.geometry import make_T, matrix_from_rotvec

CAM = CameraIntrinsics(320, 240, 306.2, 305.3, 157.15, 118.65)
R_LOOK = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])  # camera z = world +y
WALL_Y_M = 0.8023


def _brute_block_depth(codes, s, lo, hi, spread):
    h, w = codes.shape[0] // s, codes.shape[1] // s
    out = np.zeros((h, w), np.uint16)
    for i in range(h):
        for j in range(w):
            b = codes[i * s : (i + 1) * s, j * s : (j + 1) * s].astype(np.int64).ravel()
            ok = b[(b >= lo) & (b <= hi)]
            if 2 * len(ok) >= s * s and ok.max() - ok.min() <= spread:
                out[i, j] = int(np.floor(ok.mean() + 0.5))
    return out


@pytest.mark.parametrize("s", [1, 2, 3, 5])
def test_block_mean_depth_is_the_mean_of_the_valid_pixels_of_each_block(s):
    rng = np.random.default_rng(s)
    codes = rng.integers(600, 660, (37, 53)).astype(np.uint16)
    codes[rng.random(codes.shape) < 0.3] = 0  # holes
    codes[:, 40:] += 200  # a step between two surfaces
    codes[rng.random(codes.shape) < 0.05] = 3000  # out of range
    got = block_mean_depth(codes, s, 0.001, 0.15, 1.5, 120)
    assert got.shape == (37 // s, 53 // s)
    np.testing.assert_array_equal(got, _brute_block_depth(codes, s, 150, 1500, 120))
    if s > 1:
        assert (got == 0).any() and (got > 0).any()  # both rules (half valid, spread) bite


def test_block_mean_color_is_each_blocks_mean():
    rng = np.random.default_rng(3)
    color = rng.integers(0, 256, (13, 17, 3), dtype=np.uint8)
    got = block_mean_color(color, 4)
    want = np.array([[np.floor(color[i * 4 : i * 4 + 4, j * 4 : j * 4 + 4].reshape(-1, 3).mean(axis=0) + 0.5)
                      for j in range(4)] for i in range(3)])
    assert got.shape == (3, 4, 3) and got.dtype == np.uint8
    np.testing.assert_allclose(got, want, atol=1)  # OpenCV's fixed-point rounding


def test_stride_is_the_largest_whose_footprint_at_the_far_depth_is_within_the_budget():
    depth = np.full((240, 320), 500, np.uint16)
    depth[:, 280:] = 800  # the farthest eighth sets it
    z = valid_depth_quantile(depth, 0.001, 0.15, 1.5, 0.9)
    assert z == pytest.approx(0.8)
    cfg = FusionConfig(voxel_size_m=0.005, max_pixel_footprint_voxels=1.0)
    s = fusion_stride(depth, CAM, cfg)
    assert s == int(0.005 * 306.2 / 0.8)  # 1
    assert fusion_stride(depth // 2, CAM, cfg) == int(0.005 * 306.2 / 0.4)  # 3
    assert fusion_stride(depth // 2, CAM, cfg.model_copy(update={"max_pixel_footprint_voxels": 0.0})) == 1
    assert fusion_stride(np.zeros_like(depth), CAM, cfg) == 1


@pytest.mark.parametrize("s", [2, 3, 4])
def test_strided_camera_sees_a_point_at_its_blocks_centre(s):
    K, Ks = CAM.K, strided_K(CAM.K, s)
    p = np.array([0.031, -0.017, 0.6])
    u = K @ p / p[2]
    k = Ks @ p / p[2]
    # block k spans full pixels s k .. s k + s - 1, whose centre is s k + (s - 1) / 2
    np.testing.assert_allclose(s * k[:2] + (s - 1) / 2, u[:2], atol=1e-12)
    np.testing.assert_allclose(np.linalg.inv(Ks) @ k, np.linalg.inv(K) @ u, atol=1e-12)  # and back


def _plane_frame(tilt_rad: float, dist_m: float, width=CAM.width, height=CAM.height, cam=CAM):
    """Noise-free depth of the wall y = WALL_Y_M seen from a camera turned by ``tilt_rad`` about its y axis."""
    R = R_LOOK @ matrix_from_rotvec([0.0, tilt_rad, 0.0])
    T = make_T(R, [0.0, WALL_Y_M - dist_m, 0.3])
    v, u = np.mgrid[0:height, 0:width]
    d = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones(u.shape)], axis=-1)
    z = (WALL_Y_M - T[1, 3]) / (d @ (T[:3, :3].T @ np.array([0.0, 1.0, 0.0])))
    color = np.full((height, width, 3), (10, 120, 240), np.uint8)
    return color, np.round(z / cam.depth_scale).astype(np.uint16), T


def _signed_error_mm(points):
    centre = (np.abs(points[:, 0]) < 0.1) & (np.abs(points[:, 2] - 0.3) < 0.1)
    return 1000 * (points[centre, 1] - WALL_Y_M), int(centre.sum())


def test_each_voxel_reads_its_nearest_pixel_so_a_tilted_wall_has_no_depth_bias():
    frames = [_plane_frame(t, 0.5) for t in (0.5, 0.55, 0.6)]  # 29-34 degrees: a half-pixel shift is a depth bias
    cfg = FusionConfig(weighting="none", max_pixel_footprint_voxels=0.0)
    err, n = _signed_error_mm(fuse(frames, CAM, cfg).points)
    assert n > 500
    assert abs(np.mean(err)) < 0.08  # with Open3D's truncating lookup alone: -0.39 mm
    np.testing.assert_allclose(nearest_pixel_K(CAM.K) - CAM.K, [[0, 0, 1.5], [0, 0, 1.5], [0, 0, 0]])  # + 1: a padded image


def test_reduced_frames_fuse_to_the_same_wall_as_full_ones():
    cfg = FusionConfig(weighting="none", max_pixel_footprint_voxels=1.0)
    frames = [_plane_frame(t, d) for t, d in ((0.3, 0.35), (0.4, 0.4), (0.2, 0.3))]
    reduced = [fusion_frame(c, d, CAM, cfg) for c, d, _ in frames]
    assert all(f.stride >= 2 for f in reduced) and all(f.nbytes * 4 <= c.nbytes + d.nbytes for f, (c, d, _) in zip(reduced, frames))
    full = fuse(frames, CAM, cfg)
    small = fuse([(f.color, f.depth, T, f.stride, f.median_depth_m) for f, (_, _, T) in zip(reduced, frames)], CAM, cfg)
    e_full, n_full = _signed_error_mm(full.points)
    e_small, n_small = _signed_error_mm(small.points)
    assert n_small > 0.9 * n_full
    assert np.percentile(np.abs(e_small), 95) < 0.5 and abs(np.mean(e_small)) < 0.15
    np.testing.assert_array_equal(np.unique(small.colors, axis=0), [[10, 120, 240]])


def test_fusion_from_the_front_end_frames_equals_reading_the_images_again(tiny_session):
    from posegraph_map.config import PipelineConfig
    from posegraph_map.progress import Progress
    from posegraph_map.session import load_session
    from posegraph_map.stages.front_end import run_front_end
    from posegraph_map.stages.fusion import fuse_captures
    from posegraph_map.viz.recorder import NullRecorder

    session = load_session(tiny_session(n_captures=4, width=96, height=72))
    cfg = PipelineConfig(workers=1, cache={"enabled": False}, fusion={"voxel_size_m": 0.04})
    front = run_front_end(session, cfg, Progress())
    assert all(fe.fusion_frame is not None and fe.fusion_frame.stride > 1 for fe in front.values())
    graph = SimpleNamespace(
        T_world_camera={c.id: session.T_world_camera_nominal(c) for c in session.captures},
        T_hand_camera=session.T_hand_camera, T_world_base={k: s.T_world_base for k, s in session.stations.items()},
    )
    kept = fuse_captures(session, front, graph, cfg, NullRecorder(), Progress())
    import dataclasses

    without = {k: dataclasses.replace(fe, fusion_frame=None) for k, fe in front.items()}
    again = fuse_captures(session, without, graph, cfg, NullRecorder(), Progress())
    assert len(kept.points) > 100
    np.testing.assert_array_equal(kept.points, again.points)
    np.testing.assert_array_equal(kept.colors, again.colors)


def test_a_reduced_frame_with_no_depth_left_is_skipped_not_integrated():
    """Its full image had depth (finite median), its reduced blocks none: Open3D must not be asked to integrate it."""
    cfg = FusionConfig(weighting="none", max_pixel_footprint_voxels=1.0)
    color, depth, T = _plane_frame(0.3, 0.35)
    good = fusion_frame(color, depth, CAM, cfg)
    empty = (good.color, np.zeros_like(good.depth), T, good.stride, good.median_depth_m)
    result = fuse([empty, (good.color, good.depth, T, good.stride, good.median_depth_m)], CAM, cfg)
    assert len(result.points) > 0


def test_a_frame_whose_reduced_depth_kept_nothing_is_skipped():
    cfg = FusionConfig(weighting="none", max_pixel_footprint_voxels=1.0)
    color, depth, T = _plane_frame(0.3, 0.35)
    f = fusion_frame(color, depth, CAM, cfg)
    sparse = np.zeros_like(depth)
    sparse[::7, ::7] = depth[::7, ::7]  # valid pixels, but under half of every block
    g = fusion_frame(color, sparse, CAM, cfg)
    assert np.isfinite(g.median_depth_m) and g.stride > 1 and not g.depth.any()
    result = fuse([(g.color, g.depth, T, g.stride, g.median_depth_m), (f.color, f.depth, T, f.stride, f.median_depth_m)], CAM, cfg)
    assert result.stats["frames"] == 2 and result.stats["integrations"] == 1 and len(result.points) > 100


def test_a_frame_touching_no_block_in_open3ds_sample_is_skipped():
    cfg = FusionConfig(weighting="none", max_pixel_footprint_voxels=0.0)
    color, depth, T = _plane_frame(0.3, 0.35)
    lonely = np.zeros_like(depth)
    lonely[101, 103] = depth[101, 103]  # one valid pixel, off Open3D's sampling grid
    result = fuse([(color, lonely, T), (color, depth, T)], CAM, cfg)
    assert result.stats["frames"] == 2 and len(result.points) > 100
