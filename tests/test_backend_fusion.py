"""TSDF fusion and the seed paper's merge on synthetic depth images of a plane."""

from __future__ import annotations

import numpy as np
import pytest

from posegraph_map.backend.config import FusionConfig
from posegraph_map.backend.fusion import fuse, merge_clouds, repeats_for_depth
from posegraph_map.datatypes import CameraIntrinsics
from posegraph_map.geometry import make_T, matrix_from_rotvec

K = CameraIntrinsics(320, 240, 306.2, 305.3, 157.15, 118.65)
WALL_Y_M = 0.8023  # off the voxel grid on purpose
R_LOOK = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])  # camera z = world +y


def _render(T_world_camera, rng, noise: bool):
    v, u = np.mgrid[0 : K.height, 0 : K.width]
    d = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones(u.shape)], axis=-1)
    n_camera = T_world_camera[:3, :3].T @ np.array([0.0, 1.0, 0.0])
    z = (WALL_Y_M - T_world_camera[1, 3]) / (d @ n_camera)
    if noise:  # D435-like: sigma = Z^2 * 0.08 px / (f * baseline), at 848 px width
        z = z + rng.normal(size=z.shape) * 0.08 * z**2 / (427.3 * 0.05)
    color = np.zeros((K.height, K.width, 3), np.uint8)
    color[..., 0] = 200
    color[..., 1] = 50
    return color, np.round(z / K.depth_scale).astype(np.uint16)


def _frames(distances_m, seed=0, noise=True):
    rng = np.random.default_rng(seed)
    out = []
    for dist in distances_m:
        R = R_LOOK @ matrix_from_rotvec(rng.normal(size=3) * 0.15)
        T = make_T(R, [rng.uniform(-0.03, 0.03), WALL_Y_M - dist, 0.3 + rng.uniform(-0.03, 0.03)])
        out.append((*_render(T, rng, noise), T))
    return out


def _plane_errors_mm(points):
    centre = (np.abs(points[:, 0]) < 0.08) & (np.abs(points[:, 2] - 0.3) < 0.08)
    e = np.abs(points[centre, 1] - WALL_Y_M) * 1000
    return np.median(e), np.percentile(e, 95), int(centre.sum())


def test_fusion_of_a_plane_lies_on_it():
    result = fuse(_frames([0.4, 0.45, 0.5, 0.6]), K, FusionConfig())
    median_mm, p95_mm, n = _plane_errors_mm(result.points)
    assert n > 500
    assert median_mm < 1.0 and p95_mm < 2.5
    np.testing.assert_array_equal(np.unique(result.colors, axis=0), [[200, 50, 0]])
    assert result.stats["frames"] == 4 and result.stats["blocks"] > 0 and result.warnings == []


def test_near_repeat_weighting_beats_uniform_on_mixed_distances():
    frames = _frames([0.4] * 2 + [1.2] * 5, seed=1)
    uniform = _plane_errors_mm(fuse(frames, K, FusionConfig(weighting="none")).points)
    weighted = _plane_errors_mm(fuse(frames, K, FusionConfig(weighting="near-repeat")).points)
    assert weighted[1] < 0.8 * uniform[1]  # p95 error
    assert repeats_for_depth(0.4, FusionConfig()) == 4 and repeats_for_depth(1.2, FusionConfig()) == 1


def test_tsdf_beats_seed_paper_merge_and_merge_is_on_plane():
    frames = _frames([0.4] * 2 + [1.2] * 5, seed=1)
    merged = merge_clouds(frames, K, voxel_m=0.005, depth_max_m=1.5)
    merged_err = _plane_errors_mm(merged.points)
    fused_err = _plane_errors_mm(fuse(frames, K, FusionConfig()).points)
    assert merged_err[0] < 5.0  # the seed paper's method is on the plane, but noisier
    assert fused_err[1] < 0.5 * merged_err[1]
    assert merged.colors.shape == merged.points.shape and merged.stats["frames"] == 7


def test_depth_range_and_block_cap():
    frames = _frames([0.5, 0.5], noise=False)
    far_only = fuse(frames, K, FusionConfig(depth_max_m=0.3))
    assert len(far_only.points) == 0
    capped = fuse(_frames([0.5, 0.3, 0.7]), K, FusionConfig(max_block_count=300, block_count=64))
    assert capped.stats["blocks"] <= 300 + 64
    assert any("max_block_count" in w for w in capped.warnings)
    mesh = fuse(frames, K, FusionConfig(extract_mesh=True))
    assert mesh.mesh_triangles is not None and len(mesh.mesh_triangles) > 100
    assert np.max(np.abs(mesh.mesh_vertices[:, 1] - WALL_Y_M)) < 0.003


def test_empty_input():
    result = fuse([], K)
    assert result.points.shape == (0, 3) and result.stats["frames"] == 0


def test_one_weighted_integration_equals_repeats():
    """_integrate_with_weight(k) leaves the voxels as k repeated integrations would (weights exactly, TSDF to rounding)."""
    import open3d as o3d
    import open3d.core as o3c

    from posegraph_map.backend.fusion import _integrate_with_weight
    from posegraph_map.geometry import invert

    frames = _frames([0.45, 0.5, 0.55, 0.6], seed=4)
    Kt = o3c.Tensor(K.K, o3c.float64)

    def volume(weighted: bool):
        vbg = o3d.t.geometry.VoxelBlockGrid(("tsdf", "weight", "color"), (o3c.float32,) * 3, ((1), (1), (3)), 0.005, 8,
                                            64, o3c.Device("CPU:0"))  # small: the map rehashes as it grows
        for i, (color, depth, T) in enumerate(frames):
            d, c = o3d.t.geometry.Image(depth), o3d.t.geometry.Image(color)
            ext = o3c.Tensor(invert(T), o3c.float64)
            coords = vbg.compute_unique_block_coordinates(d, Kt, ext, 1000.0, 1.5, 4.0)
            k = (1, 3, 2, 4)[i]
            once = lambda: vbg.integrate(coords, d, c, Kt, Kt, ext, 1000.0, 1.5, 4.0)  # noqa: E731
            if weighted:
                _integrate_with_weight(vbg, coords, k, once)
            else:
                for _ in range(k):
                    once()
        hm = vbg.hashmap()
        buf = hm.active_buf_indices().to(o3c.int64)
        order = np.lexsort(hm.key_tensor()[buf].numpy().T)
        return {name: vbg.attribute(name)[buf].numpy()[order] for name in ("tsdf", "weight", "color")}

    repeated, weighted = volume(False), volume(True)
    assert repeated["weight"].max() == 10.0  # 1 + 3 + 2 + 4 where all four frames see the wall
    np.testing.assert_array_equal(weighted["weight"], repeated["weight"])
    for name in ("tsdf", "weight", "color"):
        assert repeated[name].shape == weighted[name].shape
        np.testing.assert_allclose(weighted[name], repeated[name], rtol=1e-5, atol=1e-5, err_msg=name)
