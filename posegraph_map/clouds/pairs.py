"""Which capture pairs to register: view-frustum overlap predicted from the arm-prior poses.

Each capture's footprint is a grid of pixels back-projected to its viewing depth (median
depth, or a typical depth). The predicted overlap of (i, j) is the larger of the two
fractions "footprint of one that the other camera sees inside its image, at a depth
consistent with its own viewing depth" (larger: a near capture inside a far one is a
good pair). A KD-tree on the look-at points keeps this linear in the number of captures;
each capture proposes at most ``max_neighbours`` partners, plus its neighbour in capture
order; then each keeps at most ``max_partners`` of them (a spanning forest by overlap first,
``sparse_pairs``), so the edge count grows as N.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence

import numpy as np
from scipy.spatial import cKDTree

from posegraph_map.clouds.config import CloudConfig, PairsConfig
from posegraph_map.datatypes import CameraIntrinsics

log = logging.getLogger(__name__)

Poses = Mapping[int, np.ndarray] | Sequence[np.ndarray]


def _as_arrays(T_world_camera: Poses) -> tuple[list[int], np.ndarray]:
    if isinstance(T_world_camera, Mapping):
        ids = [int(k) for k in T_world_camera.keys()]
        poses = np.stack([np.asarray(T_world_camera[k], float) for k in T_world_camera.keys()])
    else:
        ids = list(range(len(T_world_camera)))
        poses = np.stack([np.asarray(T, float) for T in T_world_camera]) if ids else np.zeros((0, 4, 4))
    return ids, poses


def _footprint_rays(intrinsics: CameraIntrinsics, samples: int) -> np.ndarray:
    """samples^2 x 3 rays with unit z through the centres of a samples x samples pixel grid."""
    us = (np.arange(samples) + 0.5) / samples * intrinsics.width - 0.5
    vs = (np.arange(samples) + 0.5) / samples * intrinsics.height - 0.5
    u, v = np.meshgrid(us, vs)
    return np.stack([(u.ravel() - intrinsics.cx) / intrinsics.fx, (v.ravel() - intrinsics.cy) / intrinsics.fy,
                     np.ones(u.size)], axis=1)


def _seen_fraction(
    footprint_world: np.ndarray, poses: np.ndarray, depths: np.ndarray, intrinsics: CameraIntrinsics, tol: float
) -> np.ndarray:
    """For M pairs: fraction of footprint_world[m] (M x S x 3) that camera m sees (poses M x 4 x 4)."""
    R = poses[:, :3, :3]
    t = poses[:, :3, 3]
    p = np.matmul(footprint_world - t[:, None, :], R)  # rows (R^T (x - t))^T
    z = p[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = intrinsics.fx * p[..., 0] / z + intrinsics.cx
        v = intrinsics.fy * p[..., 1] / z + intrinsics.cy
    inside = (z > 0) & (u >= -0.5) & (u <= intrinsics.width - 0.5) & (v >= -0.5) & (v <= intrinsics.height - 0.5)
    consistent = np.abs(z - depths[:, None]) <= tol * depths[:, None]
    return (inside & consistent).mean(axis=1)


def predicted_overlap(
    T_world_camera_i: np.ndarray,
    T_world_camera_j: np.ndarray,
    intrinsics: CameraIntrinsics,
    depth_i_m: float,
    depth_j_m: float,
    config: CloudConfig | PairsConfig | None = None,
) -> float:
    """Predicted overlap fraction of one pair (see module doc)."""
    cfg = _pairs_section(config)
    rays = _footprint_rays(intrinsics, cfg.footprint_samples)
    poses = np.stack([T_world_camera_i, T_world_camera_j])
    depths = np.array([depth_i_m, depth_j_m], float)
    return float(_pair_overlaps(np.array([0]), np.array([1]), poses, depths, rays, intrinsics, cfg)[0])


def _pair_overlaps(
    a: np.ndarray, b: np.ndarray, poses: np.ndarray, depths: np.ndarray, rays: np.ndarray,
    intrinsics: CameraIntrinsics, cfg: PairsConfig, chunk: int = 4096,
) -> np.ndarray:
    out = np.zeros(len(a))
    footprints = _footprint_world(poses, depths, rays)  # once per capture
    for s in range(0, len(a), chunk):
        ia, ib = a[s : s + chunk], b[s : s + chunk]
        fa, fb = footprints[ia], footprints[ib]
        o_ab = _seen_fraction(fa, poses[ib], depths[ib], intrinsics, cfg.depth_tolerance)
        o_ba = _seen_fraction(fb, poses[ia], depths[ia], intrinsics, cfg.depth_tolerance)
        axis_cos = np.einsum("mi,mi->m", poses[ia, :3, 2], poses[ib, :3, 2])
        ok = axis_cos >= np.cos(cfg.max_view_angle_rad)
        out[s : s + chunk] = np.where(ok, np.maximum(o_ab, o_ba), 0.0)
    return out


def _footprint_world(poses: np.ndarray, depths: np.ndarray, rays: np.ndarray) -> np.ndarray:
    pts = rays[None, :, :] * depths[:, None, None]  # M x S x 3, camera frame
    return np.matmul(pts, poses[:, :3, :3].transpose(0, 2, 1)) + poses[:, None, :3, 3]


def candidate_pairs(
    T_world_camera: Poses,
    intrinsics: CameraIntrinsics,
    config: CloudConfig | PairsConfig | None = None,
    median_depth_m: Mapping[int, float] | Sequence[float] | None = None,
    groups: Mapping[int, object] | Sequence[object] | None = None,
) -> list[tuple[int, int, float]]:
    """Pairs (i, j, predicted_overlap) worth an ICP attempt, i before j in capture order.

    ``T_world_camera`` is the nominal (arm-prior) camera pose per capture id (a dict) or
    per index (a list); capture order is the dict's or list's order. ``median_depth_m``
    gives each capture's viewing depth (missing or NaN: ``typical_depth_m``). With
    ``groups`` (a label per capture id or index, e.g. its station) only pairs within a group
    are kept, before ``max_partners`` thins them (``sparse_pairs``).
    """
    cfg = _pairs_section(config)
    ids, poses = _as_arrays(T_world_camera)
    n = len(ids)
    if n < 2:
        return []
    depths = np.full(n, cfg.typical_depth_m)
    if median_depth_m is not None:
        for k, cid in enumerate(ids):
            d = median_depth_m.get(cid) if isinstance(median_depth_m, Mapping) else median_depth_m[k]
            if d is not None and np.isfinite(d) and d > 0:
                depths[k] = float(d)
    rays = _footprint_rays(intrinsics, cfg.footprint_samples)
    half_diag = float(np.hypot(intrinsics.width / 2 / intrinsics.fx, intrinsics.height / 2 / intrinsics.fy))
    radius = depths * half_diag
    look_at = poses[:, :3, 3] + poses[:, :3, 2] * depths[:, None]
    tree = cKDTree(look_at)
    # prefilter: the nearest look-at points (a few times k), within reach of both footprints
    k_query = min(n, 4 * cfg.max_neighbours + 1)
    dist, idx = tree.query(look_at, k=k_query, distance_upper_bound=2.0 * float(radius.max()))
    dist, idx = dist.reshape(n, -1), idx.reshape(n, -1)
    rows = np.repeat(np.arange(n), dist.shape[1])
    cols, dd = idx.ravel(), dist.ravel()
    ok = np.isfinite(dd) & (cols != rows)
    rows, cols, dd = rows[ok], cols[ok], dd[ok]
    ok = dd <= radius[rows] + radius[cols]
    rows, cols = rows[ok], cols[ok]
    a_list, b_list = [np.minimum(rows, cols)], [np.maximum(rows, cols)]
    seq = np.arange(n - 1)
    a = np.concatenate(a_list + [seq])
    b = np.concatenate(b_list + [seq + 1])
    key = np.unique(a * n + b)
    a, b = key // n, key % n
    overlap = _pair_overlaps(a, b, poses, depths, rays, intrinsics, cfg)
    chosen: set[tuple[int, int]] = set()
    good = overlap >= cfg.min_overlap
    # each capture proposes its best max_neighbours partners
    for side in (a, b):
        order = np.lexsort((-overlap, side))
        counts: dict[int, int] = {}
        for m in order:
            if not good[m]:
                continue
            k = int(side[m])
            if counts.get(k, 0) < cfg.max_neighbours:
                counts[k] = counts.get(k, 0) + 1
                chosen.add((int(a[m]), int(b[m])))
    sequential = (b == a + 1) & (overlap >= cfg.min_sequential_overlap)
    chosen.update((int(x), int(y)) for x, y in zip(a[sequential], b[sequential]))
    lookup = {(int(x), int(y)): float(o) for x, y, o in zip(a, b, overlap)}
    if groups is not None:
        label = [groups[cid] for cid in ids] if isinstance(groups, Mapping) else list(groups)
        chosen = {(x, y) for x, y in chosen if label[x] == label[y]}
    proposed = len(chosen)
    kept = sparse_pairs([(x, y, lookup[(x, y)]) for x, y in chosen], cfg.max_partners)
    out = [(ids[x], ids[y], o) for x, y, o in sorted(kept)]
    log.info("candidate pairs: %d of %d proposed, %d tested (%d captures)", len(out), proposed, len(a), n)
    return out


def sparse_pairs(pairs: Sequence[tuple[int, int, float]], max_partners: int | None) -> list[tuple[int, int, float]]:
    """At most ``max_partners`` partners a capture, the pairs of largest predicted overlap first, connectivity kept.

    First a maximum spanning forest of ``pairs`` (Kruskal, by overlap: every pair that joins two
    components not yet joined), so whatever the pairs connect stays connected whatever the cap;
    then the remaining pairs by decreasing overlap while both captures have fewer than
    ``max_partners``. Ties break by capture order, so the result does not depend on the input's
    order. ``None`` keeps every pair.
    """
    if max_partners is None:
        return list(pairs)
    order = sorted(pairs, key=lambda p: (-p[2], p[0], p[1]))
    parent: dict[int, int] = {}

    def root(k: int) -> int:
        parent.setdefault(k, k)
        while parent[k] != k:
            parent[k] = parent[parent[k]]
            k = parent[k]
        return k

    degree: dict[int, int] = {}
    kept: list[tuple[int, int, float]] = []
    rest: list[tuple[int, int, float]] = []
    for p in order:
        ra, rb = root(p[0]), root(p[1])
        if ra != rb:
            parent[ra] = rb
            kept.append(p)
            degree[p[0]] = degree.get(p[0], 0) + 1
            degree[p[1]] = degree.get(p[1], 0) + 1
        else:
            rest.append(p)
    for p in rest:
        if degree.get(p[0], 0) < max_partners and degree.get(p[1], 0) < max_partners:
            kept.append(p)
            degree[p[0]] = degree.get(p[0], 0) + 1
            degree[p[1]] = degree.get(p[1], 0) + 1
    return kept


def _pairs_section(config: CloudConfig | PairsConfig | None) -> PairsConfig:
    if config is None:
        return PairsConfig()
    if isinstance(config, CloudConfig):
        return config.pairs
    return config
