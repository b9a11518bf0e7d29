"""Honest 6x6 information of a point-to-plane ICP edge, with unconstrained directions removed.

Conventions (GTSAM): tangent order (omega, v), rotation first; right perturbation
``T_i_j * Exp(xi)``. For a correspondence (p_j in camera j, q_i with unit normal n_i in
camera i) the residual is ``r = n_i . (T_i_j p_j - q_i)`` and

    d r / d xi = n_i^T R [ -[p_j]x , I ]       (R = rotation of T_i_j)

so ``H = sum J^T J / sigma^2``. On a flat wall H has rank 3 (the two tilts and the offset
along the normal); Open3D's ``get_information_matrix_from_point_clouds`` looks full rank
because noise fills the null space, which a factor graph then trusts. Here H is scaled
(rotation columns times a characteristic length, so radians and metres compare), its
eigen-directions below ``rank_threshold`` x the largest eigenvalue are zeroed, and the
result is scaled back.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from posegraph_map.clouds.config import InformationConfig


def point_to_plane_jacobians(T_i_j: np.ndarray, p_j: np.ndarray, n_i: np.ndarray) -> np.ndarray:
    """Nx6 rows d r / d xi, xi = (omega, v) in the right-perturbation tangent of T_i_j."""
    R = T_i_j[:3, :3]
    m = np.asarray(n_i, float) @ R  # rows n_i^T R (the normal in camera j's axes)
    p = np.asarray(p_j, float)
    # n^T R (-[p]x w) = -(m . (p x w)) = -(w . (m x p)) = w . (p x m)
    return np.concatenate([np.cross(p, m), m], axis=1)


def point_to_plane_residuals(T_i_j: np.ndarray, p_j: np.ndarray, q_i: np.ndarray, n_i: np.ndarray) -> np.ndarray:
    p = np.asarray(p_j, float) @ T_i_j[:3, :3].T + T_i_j[:3, 3]
    return np.einsum("ni,ni->n", np.asarray(n_i, float), p - np.asarray(q_i, float))


@dataclass
class TruncatedInformation:
    """Eigen-truncated information and the pieces needed to solve or test with it."""

    information: np.ndarray  # 6x6, original (rad, m) units, zero in unconstrained directions
    rank: int
    range_basis: np.ndarray  # 6 x rank, orthonormal in scaled coordinates, mapped back (not orthonormal)
    null_basis: np.ndarray  # 6 x (6 - rank), spans the unconstrained tangent directions
    eigenvalues_scaled: np.ndarray  # 6, descending, of the scaled information
    length_m: float


def scale_matrix(length_m: float) -> np.ndarray:
    """D with xi = D xi_scaled: rotation components of xi_scaled are arc lengths in metres."""
    return np.diag([1.0 / length_m] * 3 + [1.0] * 3)


def truncate_information(H: np.ndarray, length_m: float, rank_threshold: float) -> TruncatedInformation:
    """Zero the eigen-directions of ``H`` the geometry does not constrain (see module doc)."""
    D = scale_matrix(length_m)
    Hs = D @ H @ D
    Hs = 0.5 * (Hs + Hs.T)
    vals, vecs = np.linalg.eigh(Hs)
    vals, vecs = vals[::-1], vecs[:, ::-1]
    top = max(float(vals[0]), 0.0)
    keep = vals > rank_threshold * top if top > 0 else np.zeros(6, bool)
    rank = int(keep.sum())
    Vk, Lk = vecs[:, keep], vals[keep]
    Hs_trunc = (Vk * Lk) @ Vk.T
    D_inv = np.linalg.inv(D)
    H_trunc = D_inv @ Hs_trunc @ D_inv
    return TruncatedInformation(
        information=0.5 * (H_trunc + H_trunc.T),
        rank=rank,
        range_basis=D_inv @ Vk,
        null_basis=D @ vecs[:, ~keep],
        eigenvalues_scaled=vals,
        length_m=length_m,
    )


def truncated_step(H: np.ndarray, g: np.ndarray, length_m: float, rank_threshold: float) -> tuple[np.ndarray, int]:
    """Gauss-Newton step -H^+ g restricted to the constrained directions (zero along the rest).

    This is the "solution remapping" of Zhang, Kaess and Singh (ICRA 2016): along directions
    the geometry does not constrain, the estimate stays at the initial guess (the arm prior)
    instead of sliding on noise.
    """
    D = scale_matrix(length_m)
    Hs = D @ H @ D
    vals, vecs = np.linalg.eigh(0.5 * (Hs + Hs.T))
    top = max(float(vals.max()), 0.0)
    keep = vals > rank_threshold * top if top > 0 else np.zeros(6, bool)
    Vk = vecs[:, keep]
    step_scaled = -Vk @ ((Vk.T @ (D @ g)) / vals[keep])
    return D @ step_scaled, int(keep.sum())


def normal_noise_floor(n_i: np.ndarray, n_j_in_i: np.ndarray) -> float:
    """Eigenvalue fraction that normal noise alone puts in an unconstrained direction.

    With per-axis normal tilt noise s (radians) in each cloud, a matched pair's normals
    differ by theta with E[theta^2] = 4 s^2, and an unconstrained in-plane direction picks
    up about s^2 of the largest eigenvalue (scaled coordinates). s comes from the median
    theta^2, robust to matches whose normals differ by real geometry.
    """
    if len(n_i) == 0:
        return 0.0
    cos = np.abs(np.einsum("ni,ni->n", np.asarray(n_i, float), np.asarray(n_j_in_i, float)))
    # median, not mean: matches across edges and corners differ by geometry, not noise;
    # theta^2 of two noisy normals ~ 4 s^2 * chi2(2)/2, whose median is 4 s^2 * ln 2
    theta2_median = 2.0 * float(np.median(1.0 - np.clip(cos, 0.0, 1.0)))
    return theta2_median / (4.0 * np.log(2.0))


def effective_threshold(config: InformationConfig, floor_fraction: float) -> float:
    return max(config.rank_threshold, config.normal_noise_floor_factor * floor_fraction)


def effective_sample_factor(n_points: int, area_m2: float, correlation_length_m: float, voxel_size_m: float) -> float:
    """How many matched points share one independent depth-noise sample (>= 1).

    Depth noise correlated over a disc of radius L makes the points inside it one sample,
    not many. Points per disc = n * pi L^2 / area, with the area covered by the matched
    points; without an area, one point per voxel.
    """
    if correlation_length_m <= 0:
        return 1.0
    disc = np.pi * correlation_length_m**2
    if area_m2 > 0 and n_points > 0:
        per_disc = n_points * disc / area_m2
    else:
        per_disc = disc / voxel_size_m**2
    return float(max(1.0, per_disc))


def footprint_area_m2(points: np.ndarray, normals: np.ndarray, cell_m: float) -> float:
    """Area (m^2) covered by points, counted as occupied cells of a grid in the mean tangent plane."""
    if len(points) == 0:
        return 0.0
    n = normals.mean(axis=0)
    n /= max(np.linalg.norm(n), 1e-12)
    a = np.cross(n, [1.0, 0.0, 0.0])
    if np.linalg.norm(a) < 0.1:
        a = np.cross(n, [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    uv = np.stack([points @ a, points @ b], axis=1)
    cells = np.floor(uv / cell_m).astype(np.int64)
    cells -= cells.min(axis=0)
    keys = cells[:, 0] * (int(cells[:, 1].max()) + 1) + cells[:, 1]  # one integer per cell: a 1-D unique, not a row-wise one
    return float(len(np.unique(keys))) * cell_m**2


@dataclass
class EdgeInformation:
    information: np.ndarray  # 6x6
    rank: int
    sigma_residual_m: float
    sample_factor: float
    truncated: TruncatedInformation


def _residual_statistics(T_i_j, p_j, q_i, n_i, cfg: InformationConfig, voxel_size_m: float, weights):
    """``(J, w, sigma, factor)`` at the ICP solution: point-to-plane Jacobians, weights, the residual sigma and
    the effective-sample factor of spatially correlated depth noise."""
    J = point_to_plane_jacobians(T_i_j, p_j, n_i)
    r = point_to_plane_residuals(T_i_j, p_j, q_i, n_i)
    w = np.ones(len(r)) if weights is None else np.asarray(weights, float)
    mad = float(np.median(np.abs(r - np.median(r)))) if len(r) else 0.0
    # RMS and MAD both: the larger is honest for light-tailed and for outlier-laden residuals
    sigma = max(1.4826 * mad, float(np.sqrt(np.average(r**2, weights=w))) if len(r) else 0.0, cfg.min_residual_sigma_m)
    area = footprint_area_m2(np.asarray(q_i, float), np.asarray(n_i, float), voxel_size_m)
    factor = effective_sample_factor(len(r), area, cfg.noise_correlation_length_m, voxel_size_m)
    return J, w, sigma, factor


def _characteristic_length(p_j, cfg: InformationConfig) -> float:
    """Metres that turn rotations into lengths: the configured one, else the points' RMS radius."""
    p = np.asarray(p_j, float)
    return cfg.characteristic_length_m or float(np.sqrt(np.mean(np.sum((p - p.mean(axis=0)) ** 2, axis=1)))) or 1.0


def edge_information(
    T_i_j: np.ndarray,
    p_j: np.ndarray,
    q_i: np.ndarray,
    n_i: np.ndarray,
    config: InformationConfig | None = None,
    voxel_size_m: float = 0.01,
    weights: np.ndarray | None = None,
    n_j: np.ndarray | None = None,
) -> EdgeInformation:
    """Information of T_i_j from the inlier correspondences at the ICP solution.

    sigma^2 is the measured (robust, MAD-based) residual variance, floored; H is divided
    by the effective-sample factor of spatially correlated depth noise, then truncated.
    ``n_j`` (source normals in camera j) lets the truncation threshold rise above the
    normal-noise floor (see ``normal_noise_floor``).
    """
    cfg = config or InformationConfig()
    J, w, sigma, factor = _residual_statistics(T_i_j, p_j, q_i, n_i, cfg, voxel_size_m, weights)
    H = (J * w[:, None]).T @ J / sigma**2 / factor
    length = _characteristic_length(p_j, cfg)
    threshold = cfg.rank_threshold
    if n_j is not None:
        threshold = effective_threshold(cfg, normal_noise_floor(n_i, np.asarray(n_j, float) @ T_i_j[:3, :3].T))
    trunc = truncate_information(H, length, threshold)
    return EdgeInformation(trunc.information, trunc.rank, sigma, factor, trunc)



def normal_noise_covariance(n_i: np.ndarray, n_j_in_i: np.ndarray, keep_fraction: float = 0.98) -> np.ndarray:
    """3x3 per-cloud covariance of normal errors (camera i axes) from matched normals' differences.

    Half the mean outer product of the differences (projected onto the tangent plane of n_i),
    trimmed of the largest ``1 - keep_fraction`` (matches across an edge differ by geometry).
    Errors the two clouds share are not in it: ``calibrated_noise_information`` rescales it.
    """
    n = np.asarray(n_i, float)
    d = np.asarray(n_j_in_i, float) * np.sign(np.einsum("ij,ij->i", n, n_j_in_i))[:, None] - n
    d -= np.einsum("ij,ij->i", d, n)[:, None] * n
    d2 = np.einsum("ij,ij->i", d, d)
    if len(d) == 0:
        return np.zeros((3, 3))
    ok = d2 <= np.quantile(d2, keep_fraction)
    return 0.5 * (d[ok].T @ d[ok]) / max(int(ok.sum()), 1)


def normal_noise_information(T_i_j: np.ndarray, p_j: np.ndarray, n_i: np.ndarray, weights: np.ndarray | None = None,
                             covariance_i: np.ndarray | None = None) -> np.ndarray:
    """Expected 6x6 ``sum w J^T J`` that normal errors of covariance ``covariance_i`` (camera i axes) add.

    A row is ``J = m^T [[p]x; I]^T`` with ``m = R^T n_i``; a noisy normal ``m + e`` with
    ``E[e e^T] = S`` (S = P C P, P the tangent projector of m, C the covariance in camera j axes;
    default C = I) adds ``[[p]x; I] S [[p]x; I]^T`` per point in expectation. That is information in
    directions the surface does not constrain (the nearest-point matches slide along with the
    pose there), so it is subtracted (``debiased_truncation``) instead of hidden under a threshold.
    """
    R = T_i_j[:3, :3]
    m = np.asarray(n_i, float) @ R
    p = np.asarray(p_j, float)
    w = np.ones(len(p)) if weights is None else np.asarray(weights, float)
    C = np.eye(3) if covariance_i is None else R.T @ np.asarray(covariance_i, float) @ R
    # With C = L L^T and B = [[p]x; I], the point's term is (B P L)(B P L)^T, and B P L's column c is
    # [p x l - (p x m)(m . l); l - m (m . l)] with l = L[:, c]: the sum is one (6 x 3N) @ (3N x 6) product.
    # (numpy's einsum over the four factors looped in C without BLAS: 15 ms for 6000 points, 20 % of a station
    # pair's registration; tests/test_clouds_information.py checks this against that einsum to 1e-12.)
    lam, U = np.linalg.eigh(0.5 * (C + C.T))
    L = U * np.sqrt(np.clip(lam, 0.0, None))
    pm = np.cross(p, m)
    columns = []
    for c in range(3):
        l_c = L[:, c]
        ml = m @ l_c
        columns.append(np.hstack([np.cross(p, l_c) - pm * ml[:, None], l_c - m * ml[:, None]]))  # N x 6
    X = np.concatenate(columns)  # 3N x 6
    out = (X * np.tile(w, 3)[:, None]).T @ X
    return 0.5 * (out + out.T)


def calibrated_noise_information(
    H: np.ndarray, T_i_j: np.ndarray, p_j: np.ndarray, n_i: np.ndarray, n_j_in_i: np.ndarray,
    weights: np.ndarray | None = None, max_scale: float = 4.0,
) -> np.ndarray:
    """What normal errors add to ``H = sum w J^T J`` (same units), calibrated on its least constrained direction.

    The shape comes from the matched normals' differences (``normal_noise_covariance``); their
    scale misses the errors both clouds share (views of the same patch), which add information
    all the same. The true information is >= 0, so ``H >= c * bias`` in every direction and the
    smallest generalized eigenvalue of (H, bias) bounds c; on a vertical wall the vertical shift
    is free and that bound is the scale. c is kept within [1, ``max_scale``].
    """
    from scipy.linalg import eigh

    bias = normal_noise_information(T_i_j, p_j, n_i, weights, normal_noise_covariance(n_i, n_j_in_i))
    try:
        c = float(eigh(0.5 * (H + H.T), bias + 1e-12 * np.trace(bias) * np.eye(6), eigvals_only=True)[0])
    except np.linalg.LinAlgError:
        c = 1.0
    return float(np.clip(c, 1.0, max_scale)) * bias


def debiased_truncation(
    H: np.ndarray, bias: np.ndarray, length_m: float, rank_threshold: float, bias_ratio: float,
    free_directions: np.ndarray | None = None,
) -> TruncatedInformation:
    """``H - bias`` with its eigen-directions kept only where they exceed ``bias_ratio`` x the bias there.

    The bias (``calibrated_noise_information``) is known to some tens of per cent, so a
    direction the surface does not constrain is left with a fraction of its bias; one it does
    constrain, however weakly (a flat/curved junction's slide along the wall), keeps what the
    geometry gives. ``free_directions`` (6 x k, tangent of T_i_j; columns may repeat or be dependent) are
    known to be unconstrained (the vertical shift on a vertically extruded wall) and are projected out first.
    """
    D = scale_matrix(length_m)
    Hs, Bs = D @ H @ D, D @ bias @ D
    if free_directions is not None and np.size(free_directions):
        U, sv, _ = np.linalg.svd(np.linalg.inv(D) @ np.asarray(free_directions, float).reshape(6, -1), full_matrices=False)
        F = U[:, sv > 1e-3 * max(float(sv.max()), 1e-300)]  # orthonormal span in scaled coordinates; (nearly) repeated columns count once
        Pf = np.eye(6) - F @ F.T
        Hs, Bs = Pf @ Hs @ Pf, Pf @ Bs @ Pf
    C = 0.5 * ((Hs - Bs) + (Hs - Bs).T)
    vals, vecs = np.linalg.eigh(C)
    vals, vecs = vals[::-1], vecs[:, ::-1]
    top = max(float(vals[0]), 0.0)
    noise = np.einsum("ik,ij,jk->k", vecs, Bs, vecs)
    keep = (vals > rank_threshold * top) & (vals > bias_ratio * noise) if top > 0 else np.zeros(6, bool)
    Vk, Lk = vecs[:, keep], vals[keep]
    D_inv = np.linalg.inv(D)
    H_trunc = D_inv @ ((Vk * Lk) @ Vk.T) @ D_inv
    return TruncatedInformation(0.5 * (H_trunc + H_trunc.T), int(keep.sum()), D_inv @ Vk, D @ vecs[:, ~keep], vals, length_m)


def debiased_edge_information(
    T_i_j: np.ndarray,
    p_j: np.ndarray,
    q_i: np.ndarray,
    n_i: np.ndarray,
    n_j: np.ndarray,
    config: InformationConfig | None = None,
    voxel_size_m: float = 0.01,
    weights: np.ndarray | None = None,
    bias_ratio: float = 1.0,
    free_directions: np.ndarray | None = None,
) -> EdgeInformation:
    """As ``edge_information``, with the normal noise's expected information subtracted instead of thresholded.

    For registrations with many points (station submaps), where the normal-noise threshold
    (``normal_noise_floor_factor`` x s^2 of the largest eigenvalue) would also drop weak but real
    directions. The noise comes from the matched normals (``n_j`` in camera j), see
    ``calibrated_noise_information``.
    """
    cfg = config or InformationConfig()
    J, w, sigma, factor = _residual_statistics(T_i_j, p_j, q_i, n_i, cfg, voxel_size_m, weights)
    scale = 1.0 / sigma**2 / factor
    H = (J * w[:, None]).T @ J
    bias = calibrated_noise_information(H, T_i_j, p_j, n_i, np.asarray(n_j, float) @ T_i_j[:3, :3].T, w) * scale
    H = H * scale
    length = _characteristic_length(p_j, cfg)
    trunc = debiased_truncation(H, bias, length, cfg.rank_threshold, bias_ratio, free_directions)
    return EdgeInformation(trunc.information, trunc.rank, sigma, factor, trunc)
