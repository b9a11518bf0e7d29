"""Edge information: Jacobian convention, rank and null space on a wall, gain on a curve, honesty."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import subspace_angles

from posegraph_map.clouds import CloudConfig, prepare_cloud, register_pair
from posegraph_map.clouds.information import (
    point_to_plane_jacobians,
    point_to_plane_residuals,
    truncate_information,
)
from posegraph_map.testing import D435_640, look_at
from posegraph_map.testing.clouds import CylinderWall, PlaneWall, random_view_pair, render_depth
from posegraph_map.geometry import invert, perturb, se3_exp, se3_log

CFG = CloudConfig()


def test_jacobian_matches_numerical_right_perturbation():
    rng = np.random.default_rng(0)
    T = se3_exp(rng.normal(0, 0.3, 6))
    p = rng.normal(0, 1, (7, 3))
    q = rng.normal(0, 1, (7, 3))
    n = rng.normal(0, 1, (7, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    J = point_to_plane_jacobians(T, p, n)
    h = 1e-6
    J_num = np.zeros_like(J)
    for k in range(6):
        d = np.zeros(6)
        d[k] = h
        J_num[:, k] = (point_to_plane_residuals(T @ se3_exp(d), p, q, n)
                       - point_to_plane_residuals(T @ se3_exp(-d), p, q, n)) / (2 * h)
    np.testing.assert_allclose(J, J_num, atol=1e-7)


def test_truncation_keeps_rank_and_scales_back():
    # plane z = 1 seen in its own frame: rank 3 exactly; full-rank H stays untouched
    rng = np.random.default_rng(1)
    p = np.column_stack([rng.uniform(-0.3, 0.3, 500), rng.uniform(-0.3, 0.3, 500), np.ones(500)])
    n = np.tile([0.0, 0.0, -1.0], (500, 1))
    J = point_to_plane_jacobians(np.eye(4), p, n)
    t = truncate_information(J.T @ J, 0.2, 1e-3)
    assert t.rank == 3
    np.testing.assert_allclose(t.information, J.T @ J, atol=1e-9)
    H = np.diag([4.0, 3.0, 2.0, 1.0, 1.0, 1.0])
    full = truncate_information(H, 0.5, 1e-3)
    assert full.rank == 6
    np.testing.assert_allclose(full.information, H, atol=1e-12)
    weak = truncate_information(np.diag([1.0, 1.0, 1.0, 1.0, 1.0, 1e-6]), 1.0, 1e-3)
    assert weak.rank == 5 and weak.information[5, 5] == 0.0


FIXED_PAIR = (
    look_at(np.array([0.0, 0.0, 0.8]), np.array([0.05, 0.0, 0.0])),
    look_at(np.array([0.15, 0.05, 0.75]), np.array([0.1, 0.08, 0.0])),
)


def _edge(surface, seed: int, init_sigma_m: float = 0.01, init_sigma_rad: float = np.radians(1.0), fixed=False):
    rng = np.random.default_rng(seed)
    T_w_i, T_w_j = FIXED_PAIR if fixed else random_view_pair(rng)
    cloud_i = prepare_cloud(render_depth(surface, T_w_i, D435_640, rng), D435_640, None, CFG)
    cloud_j = prepare_cloud(render_depth(surface, T_w_j, D435_640, rng), D435_640, None, CFG)
    T_true = invert(T_w_i) @ T_w_j
    T_init = perturb(T_true, init_sigma_m, init_sigma_rad, rng)
    result = register_pair(0, 1, cloud_i, cloud_j, T_init, CFG)
    return result, T_true, T_init, T_w_j


def _null_space(information: np.ndarray) -> np.ndarray:
    w, V = np.linalg.eigh(information)
    return V[:, w <= 1e-9 * w.max()]


def test_flat_wall_edge_has_rank_3_with_the_in_plane_null_space():
    result, T_true, _, T_w_j = _edge(PlaneWall(), seed=3, fixed=True)
    edge = result.edge
    assert edge is not None, result.rejected
    assert edge.rank == 3
    assert np.linalg.matrix_rank(edge.information, tol=1e-9 * np.abs(edge.information).max()) == 3
    n_j = T_w_j[:3, :3].T @ np.array([0.0, 0.0, 1.0])  # wall normal in camera j
    a = np.cross(n_j, [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(n_j, a)
    expected = np.zeros((6, 3))
    expected[:3, 0] = n_j  # rotation about the normal
    expected[3:, 1] = a  # the two in-plane translations
    expected[3:, 2] = b
    angles = subspace_angles(_null_space(edge.information), expected)
    assert np.degrees(angles.max()) < 3.0


def test_curved_wall_gains_rank_and_keeps_the_axis_free():
    result, _, _, T_w_j = _edge(CylinderWall(radius_m=0.5), seed=3, fixed=True)
    edge = result.edge
    assert edge is not None, result.rejected
    assert edge.rank >= 4
    axis_j = T_w_j[:3, :3].T @ np.array([0.0, 1.0, 0.0])  # cylinder axis in camera j
    along_axis = np.concatenate([np.zeros(3), axis_j])[:, None]
    assert np.degrees(subspace_angles(_null_space(edge.information), along_axis).max()) < 3.0


def _whitened_errors(information: np.ndarray, error: np.ndarray) -> np.ndarray:
    w, V = np.linalg.eigh(information)
    keep = w > 1e-9 * w.max()
    return np.sqrt(w[keep]) * (V[:, keep].T @ error)


@pytest.mark.slow
@pytest.mark.parametrize("surface", [PlaneWall(), CylinderWall(radius_m=0.5)], ids=["plane", "cylinder"])
def test_information_is_honest_in_constrained_directions(surface):
    within, whitened, ranks = [], [], []
    for seed in range(24):
        result, T_true, _, _ = _edge(surface, seed=1000 + seed)
        if result.edge is None:  # too little overlap for this random pair
            continue
        error = se3_log(invert(T_true) @ result.edge.T_i_j)
        z = _whitened_errors(result.edge.information, error)
        whitened.append(z)
        within.append(bool(np.all(np.abs(z) < 3.0)))
        ranks.append(result.edge.rank)
    assert len(within) >= 20
    assert np.mean(within) >= 0.95
    z_all = np.concatenate(whitened)
    # honest, not uselessly timid: the whitened errors are not far below unit scale
    assert 0.25 < float(np.std(z_all)) < 1.2
    expected_rank = 3 if isinstance(surface, PlaneWall) else 4
    assert np.mean(np.array(ranks) == expected_rank) >= 0.9
