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


# --------------------------------------------------------------------------- normal noise, subtracted


def _junction(rng, normal_noise_deg: float, arc: bool = True, half_width_m: float = 0.5, step_m: float = 0.01):
    """Points of a flat/concave-arc junction 1 m ahead along y: flat for s < 0 along x, then an arc of radius 2 m.

    A vertical extrusion along z.
    Returns points, true normals, two independently noisy copies of the normals.
    """
    s, z = np.meshgrid(np.arange(-half_width_m, half_width_m, step_m), np.arange(-0.5, 0.5, step_m))
    s, z = s.ravel(), z.ravel()
    x, y = s.copy(), np.full_like(s, 1.0)
    nx, ny = np.zeros_like(s), np.full_like(s, -1.0)
    if arc:
        on = s > 0
        t = s[on] / 2.0
        x[on], y[on] = 2.0 * np.sin(t), 1.0 - 2.0 + 2.0 * np.cos(t)
        nx[on], ny[on] = -np.sin(t), -np.cos(t)
    P = np.stack([x, y, z], axis=1)
    N = np.stack([nx, ny, np.zeros_like(s)], axis=1)

    def noisy():
        e = rng.normal(0, np.radians(normal_noise_deg), N.shape)
        e -= np.einsum("ij,ij->i", e, N)[:, None] * N
        out = N + e
        return out / np.linalg.norm(out, axis=1, keepdims=True)

    return P, N, noisy(), noisy()


def test_normal_noise_information_is_what_noisy_normals_add():
    from posegraph_map.clouds.information import normal_noise_information

    rng = np.random.default_rng(5)
    P, N, _, _ = _junction(rng, 0.0, step_m=0.03)
    T = se3_exp(np.array([0.01, -0.02, 0.015, 0.02, 0.01, -0.03]))
    p_j = (P - T[:3, 3]) @ T[:3, :3]  # the same points in camera j
    s = np.radians(2.0)
    J0 = point_to_plane_jacobians(T, p_j, N)
    extra = np.zeros((6, 6))
    trials = 200
    for _ in range(trials):
        e = rng.normal(0, s, N.shape)
        e -= np.einsum("ij,ij->i", e, N)[:, None] * N
        dJ = point_to_plane_jacobians(T, p_j, N + e) - J0  # J is linear in the normal: the cross terms average out
        extra += dJ.T @ dJ / trials
    predicted = s**2 * normal_noise_information(T, p_j, N)
    # per direction: the Monte-Carlo mean of what the noise adds matches the prediction
    _, V = np.linalg.eigh(predicted)
    ratio = np.einsum("ik,ij,jk->k", V, extra, V) / np.einsum("ik,ij,jk->k", V, predicted, V)
    np.testing.assert_allclose(ratio, 1.0, atol=0.1)


def test_normal_noise_information_equals_its_einsum_definition():
    """The batched products give the four-operand einsum of the docstring's sum (weights and a covariance too)."""
    from posegraph_map.clouds.information import normal_noise_information

    rng = np.random.default_rng(7)
    P, N, _, _ = _junction(rng, 1.0, arc=True, step_m=0.02)
    T = se3_exp(np.array([0.02, -0.01, 0.03, 0.05, -0.02, 0.01]))
    w = rng.uniform(0.2, 1.0, len(P))
    A = rng.normal(size=(3, 3))
    C_i = A @ A.T * 1e-4
    got = normal_noise_information(T, P, N, w, C_i)
    R = T[:3, :3]
    m = N @ R
    C = R.T @ C_i @ R
    px = np.zeros((len(P), 3, 3))
    px[:, 0, 1], px[:, 0, 2], px[:, 1, 2] = -P[:, 2], P[:, 1], -P[:, 0]
    px[:, 1, 0], px[:, 2, 0], px[:, 2, 1] = P[:, 2], -P[:, 1], P[:, 0]
    B = np.concatenate([px, np.broadcast_to(np.eye(3), px.shape)], axis=1)
    Pm = np.eye(3)[None] - m[:, :, None] * m[:, None, :]
    S = np.einsum("kab,bc,kcd->kad", Pm, C, Pm)
    want = np.einsum("k,kia,kab,kjb->ij", w, B, S, B)
    want = 0.5 * (want + want.T)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12 * np.abs(want).max())
    assert not np.allclose(got, normal_noise_information(T, P, N, None, C_i))  # the weights count


@pytest.mark.parametrize("arc, expected_rank", [(False, 3), (True, 5)])
def test_debiased_information_keeps_a_junctions_slide_that_the_noise_threshold_drops(arc, expected_rank):
    from posegraph_map.clouds.information import debiased_edge_information, edge_information

    rng = np.random.default_rng(11)
    P, N, n_i, n_j = _junction(rng, 1.0, arc=arc, half_width_m=0.3)
    q = P + N * rng.normal(0, 0.001, (len(P), 1))  # depth noise along the normal
    p_j = P + N * rng.normal(0, 0.001, (len(P), 1))
    T = np.eye(4)
    cfg = CFG.information.model_copy(update={"rank_threshold": 1e-5})
    thresholded = edge_information(T, p_j, q, n_i, cfg, 0.01, None, n_j)
    free_z = np.array([0.0, 0, 0, 0, 0, 1])
    debiased = debiased_edge_information(T, p_j, q, n_i, n_j, cfg, 0.01, None, 1.5, free_z)
    assert debiased.rank == expected_rank
    if arc:
        assert thresholded.rank < expected_rank  # the normal-noise threshold (10 x s^2) loses the slide
    # the vertical shift is never claimed, and on the flat wall neither the slide nor the roll
    expected_null = [[0, 0, 0, 0, 0, 1]] if arc else [[0, 0, 0, 0, 0, 1], [0, 0, 0, 1, 0, 0], [0, 1, 0, 0, 0, 0]]
    D = np.diag([1.0 / debiased.truncated.length_m] * 3 + [1.0] * 3)
    null = debiased.truncated.null_basis
    angles = subspace_angles(np.linalg.inv(D) @ null, np.linalg.inv(D) @ np.array(expected_null, float).T)
    assert np.degrees(angles.max()) < 10.0


def test_calibrated_noise_scale_grows_when_the_two_clouds_share_their_normal_errors():
    from posegraph_map.clouds.information import calibrated_noise_information, normal_noise_information

    rng = np.random.default_rng(3)
    P, N, n_i, n_j = _junction(rng, 1.0)
    shared = n_i  # target normals noisy, the source's equal to them: the differences see no noise
    T = np.eye(4)
    H = point_to_plane_jacobians(T, P, n_i).T @ point_to_plane_jacobians(T, P, n_i)
    independent = calibrated_noise_information(H, T, P, n_i, n_j)
    # the free vertical shift calibrates the scale: what the noise put there is all of H there
    ez = np.array([0.0, 0, 0, 0, 0, 1])
    assert 0.7 < float(ez @ independent @ ez) / float(ez @ H @ ez) <= 1.0 + 1e-6
    mixed = 0.5 * (shared + n_j)
    mixed /= np.linalg.norm(mixed, axis=1, keepdims=True)
    partly = calibrated_noise_information(H, T, P, n_i, mixed)
    unit = normal_noise_information(T, P, n_i)
    assert float(ez @ partly @ ez) / float(ez @ H @ ez) > 0.7  # rescaled up to what the free direction shows
    assert np.all(np.isfinite(unit))


def test_footprint_area_counts_occupied_cells_like_a_row_wise_unique():
    from posegraph_map.clouds.information import footprint_area_m2

    rng = np.random.default_rng(11)
    for tilt in (0.0, 0.4, 1.2):
        n = np.array([np.sin(tilt), 0.0, np.cos(tilt)])
        a = np.cross(n, [1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.cross(n, [0.0, 1.0, 0.0])
        a /= np.linalg.norm(a)
        b = np.cross(n, a)
        uv = rng.uniform(-0.3, 0.2, size=(3000, 2))
        pts = uv[:, :1] * a + uv[:, 1:] * b + rng.normal(0, 0.001, (3000, 1)) * n
        normals = np.tile(n, (3000, 1))
        # reference: the cells as rows, in the same tangent frame the function builds
        m = normals.mean(axis=0) / np.linalg.norm(normals.mean(axis=0))
        ea = np.cross(m, [1.0, 0.0, 0.0])
        if np.linalg.norm(ea) < 0.1:
            ea = np.cross(m, [0.0, 1.0, 0.0])
        ea /= np.linalg.norm(ea)
        eb = np.cross(m, ea)
        cells = np.unique(np.floor(np.stack([pts @ ea, pts @ eb], axis=1) / 0.01).astype(np.int64), axis=0)
        assert footprint_area_m2(pts, normals, 0.01) == pytest.approx(len(cells) * 0.01**2, rel=1e-12)
    assert footprint_area_m2(np.zeros((0, 3)), np.zeros((0, 3)), 0.01) == 0.0
