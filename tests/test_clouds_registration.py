"""Registration: no sliding on a wall, rejection, the worker pool, and a real 3DMatch pair."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from posegraph_map.clouds import (
    CloudConfig,
    InformationConfig,
    PreparedCloud,
    PrepareConfig,
    RegistrationConfig,
    prepare_cloud,
    register_all,
    register_pair,
    register_pairs,
)
from posegraph_map.clouds.prepare import estimate_normals
from posegraph_map.testing import D435_640, look_at
from posegraph_map.testing.clouds import PlaneWall, render_depth
from posegraph_map.geometry import invert, make_T, pose_error, se3_exp, se3_log, transform_points

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "geotransformer_3dmatch_demo"
CFG = CloudConfig()


@pytest.fixture(scope="module")
def wall_scan():
    """Four captures of a flat wall in a row, 12 cm apart, truth and clouds."""
    rng = np.random.default_rng(7)
    T_world_camera = {
        10 + k: look_at(np.array([0.12 * k, 0.02 * k, 0.8]), np.array([0.12 * k + 0.03, 0.0, 0.0])) for k in range(4)
    }
    clouds = {cid: prepare_cloud(render_depth(PlaneWall(), T, D435_640, rng), D435_640, None, CFG)
              for cid, T in T_world_camera.items()}
    return T_world_camera, clouds


def test_flat_wall_does_not_slide_and_fixes_the_constrained_directions(wall_scan):
    T_world_camera, clouds = wall_scan
    T_true = invert(T_world_camera[10]) @ T_world_camera[11]
    # arm-prior error: 3 cm along the wall, 1.5 deg about its normal, 8 mm off it, 1 deg tilt
    n_i = T_world_camera[10][:3, :3].T @ np.array([0.0, 0.0, 1.0])  # wall normal, camera i
    n_j = T_world_camera[11][:3, :3].T @ np.array([0.0, 0.0, 1.0])
    along = np.cross(n_j, [0.0, 1.0, 0.0])
    along /= np.linalg.norm(along)
    tilt = np.cross(n_j, along)
    xi = np.concatenate([np.radians(1.5) * n_j + np.radians(1.0) * tilt, 0.03 * along + 0.008 * n_j])
    T_init = T_true @ se3_exp(xi)
    result = register_pair(10, 11, clouds[10], clouds[11], T_init, CFG)
    assert result.edge is not None, result.rejected
    edge = result.edge
    assert edge.rank == 3 and edge.fitness > 0.5 and edge.inlier_rmse_m < 0.004
    assert 0.0 < edge.seconds < 30.0
    err = se3_log(invert(T_true) @ edge.T_i_j)
    # unconstrained: kept at the arm prior (no sliding on noise)
    assert err[:3] @ n_j == pytest.approx(np.radians(1.5), abs=np.radians(0.1))
    assert err[3:] @ along == pytest.approx(0.03, abs=0.002)
    # constrained: the offset along the normal and the tilt are corrected
    T_est_in_i = edge.T_i_j[:3, 3] @ n_i
    assert abs(T_est_in_i - T_true[:3, 3] @ n_i) < 0.002
    assert np.degrees(abs(err[:3] @ tilt)) < 0.3


def test_bad_pairs_are_rejected(wall_scan):
    T_world_camera, clouds = wall_scan
    T_true = invert(T_world_camera[10]) @ T_world_camera[11]
    # a guess 40 cm off along the optical axis finds no partner within the gates
    far = register_pair(10, 11, clouds[10], clouds[11], T_true @ make_T(t=[0.0, 0.0, 0.4]), CFG)
    assert far.edge is None and far.rejected is not None
    # a tiny cloud is refused outright
    tiny = PreparedCloud(clouds[11].points[:50], clouds[11].normals[:50])
    assert register_pair(10, 11, clouds[10], tiny, T_true, CFG).rejected == "too few points"
    # strict fitness threshold
    strict = CloudConfig(registration=RegistrationConfig(min_fitness=0.99))
    res = register_pair(10, 11, clouds[10], clouds[11], T_true, strict)
    assert res.edge is None and "fitness" in res.rejected


def test_register_pairs_pool_matches_serial_and_reports_progress(wall_scan):
    T_world_camera, clouds = wall_scan
    pairs = [(10, 11, 0.8), (11, 12, 0.8), (12, 13, 0.8), (10, 12, 0.6), (11, 13, 0.6), (10, 13, 0.4)]
    seen = []
    serial = register_all(clouds, pairs, T_world_camera, CFG, workers=1, progress=lambda d, t: seen.append((d, t)))
    pooled = register_all(clouds, pairs, T_world_camera, CFG, workers=2, batch_size=2)
    assert seen[-1] == (6, 6)
    assert [(r.i, r.j) for r in pooled] == [(i, j) for i, j, _ in pairs]
    for a, b in zip(serial, pooled):
        assert (a.edge is None) == (b.edge is None)
        if a.edge is not None:
            np.testing.assert_allclose(a.edge.T_i_j, b.edge.T_i_j, atol=1e-12)
            np.testing.assert_allclose(a.edge.information, b.edge.information, rtol=1e-9)
    edges = register_pairs(clouds, pairs, T_world_camera, CFG, workers=2)
    assert len(edges) >= 4  # the 36 cm pair may or may not pass the overlap gate
    for e in edges:
        T_true = invert(T_world_camera[e.i]) @ T_world_camera[e.j]  # no prior error here
        t_err, r_err = pose_error(e.T_i_j, T_true)
        assert t_err < 0.002 and np.degrees(r_err) < 0.2


# --------------------------------------------------------------------------- real data

FRAGMENT_CFG = CloudConfig(
    prepare=PrepareConfig(voxel_size_m=0.025),
    registration=RegistrationConfig(
        max_correspondence_start_m=0.1, max_correspondence_end_m=0.04, huber_m=0.01, max_inlier_rmse_m=0.03,
        max_correction_translation_m=0.2,
    ),
    # fused fragments at 2.5 cm: matched normals differ by geometry at corners and edges
    # (median 8.5 deg), so the normal-noise floor (made for D435 walls) is switched off
    information=InformationConfig(normal_noise_floor_factor=0.0),
)


def _fragment(points: np.ndarray) -> PreparedCloud:
    normals, ok = estimate_normals(points, 30, 0.1)
    return PreparedCloud(points[ok].astype(np.float32), normals[ok].astype(np.float32))


def _inlier_fraction(tree: cKDTree, src: np.ndarray, T: np.ndarray, gate_m: float) -> float:
    d, _ = tree.query(transform_points(T, src))
    return float(np.mean(d < gate_m))


@pytest.mark.skipif(not DATA.is_dir(), reason="shared/data/geotransformer_3dmatch_demo is absent")
def test_3dmatch_pair_converges_from_perturbed_ground_truth():
    src, ref, gt = (np.load(DATA / f"{name}.npy") for name in ("src", "ref", "gt"))  # ref ~= gt @ src
    cloud_ref, cloud_src = _fragment(ref), _fragment(src)
    # the optimum near gt: ICP started at gt itself
    optimum = register_pair(0, 1, cloud_ref, cloud_src, gt, FRAGMENT_CFG)
    assert optimum.edge is not None, optimum.rejected
    T_opt = optimum.edge.T_i_j
    # Every ICP tried (this one, Open3D point-to-point, point-to-plane, GICP) leaves gt by
    # ~9 cm along the wall-floor corner line (the scene's weakest direction) and fits the
    # data better there than gt does: gt is not a point-to-plane optimum at 1 cm.
    tree = cKDTree(ref)
    assert _inlier_fraction(tree, src, T_opt, 0.025) > _inlier_fraction(tree, src, gt, 0.025) + 0.02
    landed = 0
    for seed in range(10):
        rng = np.random.default_rng(seed)
        w, v = rng.normal(size=3), rng.normal(size=3)
        xi = np.concatenate([np.radians(2.0) * w / np.linalg.norm(w), 0.02 * v / np.linalg.norm(v)])
        result = register_pair(0, 1, cloud_ref, cloud_src, gt @ se3_exp(xi), FRAGMENT_CFG)
        assert result.edge is not None, result.rejected
        t_err, r_err = pose_error(result.edge.T_i_j, T_opt)
        landed += t_err < 0.01 and np.degrees(r_err) < 1.0
    assert landed == 10


def test_register_pairs_threads_match_processes(wall_scan):
    T_world_camera, clouds = wall_scan
    pairs = [(10, 11), (11, 12), (12, 13), (10, 12)]
    threaded = CloudConfig(registration=RegistrationConfig(parallel="thread"))
    a = register_all(clouds, pairs, T_world_camera, threaded, workers=2, batch_size=1)
    b = register_all(clouds, pairs, T_world_camera, CFG, workers=2, batch_size=1)
    assert [(r.i, r.j) for r in a] == [(i, j) for i, j in pairs]
    for x, y in zip(a, b):
        assert x.edge is not None and y.edge is not None
        np.testing.assert_allclose(x.edge.T_i_j, y.edge.T_i_j, atol=1e-12)
        assert np.isnan(x.predicted_overlap)


def test_a_kept_target_index_gives_the_same_edge(wall_scan):
    from posegraph_map.clouds.registration import TargetIndex

    T_world_camera, clouds = wall_scan
    T_init = invert(T_world_camera[10]) @ T_world_camera[11] @ se3_exp(np.array([0.01, -0.01, 0.005, 0.01, 0.004, -0.003]))
    index = TargetIndex.of(clouds[10])
    plain = register_pair(10, 11, clouds[10], clouds[11], T_init, CFG)
    kept = register_pair(10, 11, clouds[10], clouds[11], T_init, CFG, target_index=index)
    assert plain.edge is not None and kept.edge is not None
    np.testing.assert_array_equal(plain.edge.T_i_j, kept.edge.T_i_j)
    np.testing.assert_array_equal(plain.edge.information, kept.edge.information)
    # the unbalanced tree answers like a balanced one
    q = clouds[11].points.astype(np.float64) + 0.003
    d0, i0 = cKDTree(clouds[10].points.astype(np.float64)).query(q, k=1, distance_upper_bound=0.02)
    d1, i1 = index.tree.query(q, k=1, distance_upper_bound=0.02)
    np.testing.assert_array_equal(i0, i1)
    np.testing.assert_array_equal(d0, d1)
