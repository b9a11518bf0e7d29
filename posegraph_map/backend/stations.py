"""Multi-station mapping: station submaps, which stations overlap, one factor per station pair.

As Open3D's reconstruction system does with fragments (make, register, refine, integrate):

1. ``station_submaps``: each station's captures, with the poses refined within the station
   (a first graph solve), are merged into one cloud in that station's base frame.
2. ``overlapping_pairs``: two stations are a pair when their submaps cover the same wall:
   the share of one submap's coarse cells that lie near the other's surface under the
   current station estimates, with a search radius that covers the station prior's error
   (5 cm, 3 degrees at 1 m is another 5 cm). Never camera proximity: two stations whose
   cameras are close but look at different wall are no pair, and yawed stations on curved
   walls are judged by what they saw.
3. ``register_station_pair``: the overlap of b is registered onto a. When the fine
   point-to-plane ICP from the estimate fits badly, a global FPFH + RANSAC registration is
   tried (the prior may be far off) and kept only if it fits better. The fine ICP is the
   project's degeneracy-aware Gauss-Newton (``clouds.registration``), finished by steps in every
   direction the debiased information keeps (``_refine_debiased``); the information is
   ``clouds.information.debiased_edge_information`` on smoothed submap normals: the information
   normal noise fakes is subtracted rather than hidden under a threshold that would also drop a
   junction's weak slide, so it has the rank and the directions the shared geometry constrains
   (a flat/curved junction fixes the slide along the wall, a flat overlap does not; the vertical
   shift is never claimed on vertically extruded walls). One factor per pair replaces the many capture-to-capture edges across the two
   stations, which share one patch of wall and are not independent; its information is also
   capped (``min_sigma_*``) because the submaps carry the within-station pose errors, which
   more points do not average away.
4. ``pair_determination``: per pair, the directions that geometry and the codes both
   stations decoded leave undetermined, named in the base frame of the pair's first station
   (x along the wall, y into the wall, z up), and where one more shot or code would fix them
   (the ``advice`` of report.json).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.spatial import cKDTree

from posegraph_map.clouds.config import CloudConfig
from posegraph_map.clouds.information import (
    debiased_edge_information,
    calibrated_noise_information,
    point_to_plane_jacobians,
    point_to_plane_residuals,
    scale_matrix,
    truncate_information,
)
from posegraph_map.backend.texture import TextureConfig
from posegraph_map.clouds.prepare import PreparedCloud
from posegraph_map.geometry import invert, se3_log, transform_points

log = logging.getLogger(__name__)

# tangent (rotation first) of a station's base frame: x along the wall, y into it, z up
BASE_DIRECTION_NAMES = (
    "tilt about the wall's horizontal (base x)",
    "roll about the wall normal (base y)",
    "yaw about the vertical (base z)",
    "slide along the wall (base x)",
    "distance to the wall (base y)",
    "vertical shift (base z)",
)


class StationPairsConfig(BaseModel):
    """Station submaps and the one factor per overlapping station pair."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    enabled: bool = Field(True, description="Register station submaps and add one factor per overlapping station pair "
                          "(replacing the capture edges across stations); off = capture edges only, as before.")
    submap_voxel_m: float = Field(0.015, gt=0, description="Voxel (metres) of a station's merged submap.")
    submap_normal_radius_m: float = Field(
        0.07, ge=0, description="A submap's normals are re-estimated (PCA) over this radius (metres; 0 = keep the captures' "
        "averaged normals): a pair factor's weak directions (a junction's slide) stand out of normal noise only when "
        "the noise is averaged over several centimetres."
    )
    coarse_cell_m: float = Field(0.05, gt=0, description="Cell (metres) of the coarse submap used to find overlaps.")
    overlap_radius_m: float = Field(
        0.15, gt=0, description="A coarse cell overlaps the other submap when its surface is within this (metres): covers "
        "the station prior's error (5 cm and 3 degrees at about 1 m)."
    )
    min_overlap_m2: float = Field(0.08, ge=0, description="Stations sharing less wall than this (m^2) are no pair.")
    max_partners: int = Field(
        2, ge=1, description="A pair is registered only when it is among this many largest overlaps of both its stations "
        "(2: neighbours along a wall)."
    )
    min_overlap_fraction: float = Field(
        0.2, ge=0, le=1, description="A pair is kept only when its shared area is at least this fraction of the largest "
        "shared area of each of its stations: the station beyond a neighbour, seeing a sliver of the same wall, is no pair."
    )
    crop_margin_m: float = Field(0.2, gt=0, description="Each submap is cropped to within this (metres) of the other before ICP.")
    icp_start_gate_m: float = Field(0.12, gt=0, description="First correspondence gate (metres) of the submap ICP.")
    icp_end_gate_m: float = Field(0.012, gt=0, description="Final correspondence gate (metres) of the submap ICP.")
    global_min_fitness: float = Field(
        0.6, ge=0, le=1, description="Below this fitness of the fine ICP from the estimate, FPFH + RANSAC is tried too."
    )
    global_voxel_m: float = Field(0.03, gt=0, description="Voxel (metres) of the FPFH + RANSAC global registration.")
    max_inlier_rmse_m: float = Field(0.006, gt=0, description="Reject a pair whose registered overlap fits worse (metres RMS).")
    max_correction_translation_m: float = Field(0.25, gt=0, description="Reject a pair factor that moved farther (metres).")
    max_correction_rotation_rad: float = Field(0.1, gt=0, description="Reject a pair factor that turned more (radians).")
    min_sigma_translation_m: float = Field(
        0.0015, gt=0, description="Floor (metres, and rotation x overlap size) on a pair factor's sigma in any direction: "
        "the submaps carry the within-station pose errors, which more points do not average away."
    )
    relative_rank_threshold: float = Field(
        1e-5, gt=0, lt=1, description="Eigen-directions below this fraction of the largest (scaled) eigenvalue are dropped "
        "(the capture edges use 3e-3; a submap pair has enough points for a junction's weak direction)."
    )
    max_sigma_m: float = Field(
        0.005, gt=0, description="A pair factor keeps only directions whose sigma (metres; rotations times the overlap's "
        "RMS radius) is below this: weaker ones are left to the codes and the priors."
    )
    noise_bias_ratio: float = Field(
        1.5, gt=0, description="A pair factor keeps an eigen-direction only where its information, after subtracting "
        "what normal noise adds in expectation, exceeds this many times that noise information "
        "(``clouds.information.debiased_truncation``): the noise model's scale is uncertain by tens of per cent when "
        "the two stations' normal errors are partly shared."
    )
    vertical_extrusion: bool = Field(
        True, description="Walls are vertical extrusions (base z up): a pair factor never claims the vertical shift, "
        "which only normal noise and the submaps' shape errors fake (the codes fix it)."
    )
    planar_overlap_rms_m: float = Field(
        0.004, ge=0, description="An overlap whose points lie within this RMS (metres) of one plane is flat: its slide, "
        "vertical shift and roll about the plane's normal are never claimed (only normal noise and the submaps' shape "
        "errors put information there; 0 = no such check). A junction's arc departs from its chord by centimetres."
    )
    refine_iterations: int = Field(30, ge=0, description="Gauss-Newton steps of the debiased final refinement of a pair.")
    refine_source_points: int = Field(6000, ge=200, description="Source points of the debiased final refinement.")
    slide_starts_m: list[float] = Field(
        [0.0, -0.04, 0.04], description="Offsets (metres) along the wall of the ICP starts tried; the best fit is kept."
    )
    robust_k: float = Field(3.0, gt=0, description="Robust kernel threshold (whitened) of a pair factor.")
    determined_sigma_m: float = Field(
        0.004, gt=0, description="A direction counts as determined by a pair when its sigma (metres; rotations times 1 m) is below this."
    )
    code_sigma_m: float = Field(0.002, gt=0, description="Sigma (metres) of a shared code's centre, for the determination check.")
    texture: TextureConfig = Field(default_factory=TextureConfig, description="Photometric alignment of flat overlaps "
                                   "(``backend.texture``), information only in the directions the geometry leaves free.")


@dataclass
class Submap:
    """One station's captures merged in its base frame."""

    station: int
    cloud: PreparedCloud  # base frame, normals towards the station's cameras
    coarse_points: np.ndarray  # Nx3, base frame
    coarse_normals: np.ndarray
    captures: list[int]


@dataclass
class StationEdge:
    """One factor between two stations: T_a_b (p_a = T_a_b p_b) with direction-aware information."""

    a: int
    b: int
    T_a_b: np.ndarray
    information: np.ndarray  # 6x6, tangent of T_a_b (right perturbation, rotation first)
    rank: int
    overlap_m2: float
    fitness: float
    inlier_rmse_m: float
    global_registration: bool
    null_basis: np.ndarray  # 6 x (6 - rank)
    centre_a: np.ndarray  # centre of the overlap in base a (metres)
    extent_m: float  # RMS radius of the overlap


@dataclass
class PairDetermination:
    a: int
    b: int
    overlap_m2: float
    geometry_rank: int
    shared_codes: list[str]
    undetermined: list[str]
    sigmas: list[float]  # per base direction of b (rotations in rad, translations in m)
    centre_world: np.ndarray | None
    advice: str | None = None


# --------------------------------------------------------------------------- submaps


def _voxel_merge(points: np.ndarray, normals: np.ndarray, colors: np.ndarray | None, voxel_m: float,
                 weights: np.ndarray | None = None):
    """Weighted mean point, normal and colour per voxel (voxels in the lexicographic order of their integer keys)."""
    keys = np.floor(points / voxel_m).astype(np.int64)
    inverse, m = _voxel_index(keys)
    w = np.ones(len(points)) if weights is None else np.asarray(weights, float)
    W = np.bincount(inverse, weights=w, minlength=m).astype(float, copy=False)  # sums in the points' order, as np.add.at's
    P = _sum_rows(inverse, points * w[:, None], m)
    N = _sum_rows(inverse, normals * w[:, None], m)
    P /= W[:, None]
    N /= np.maximum(np.linalg.norm(N, axis=1, keepdims=True), 1e-12)
    C = None
    if colors is not None:
        C = _sum_rows(inverse, colors.astype(np.float64) * w[:, None], m)
        C = (C / W[:, None]).astype(np.uint8)
    return P, N, C


def _voxel_index(keys: np.ndarray) -> tuple[np.ndarray, int]:
    """(each row's voxel index, voxel count) for integer keys (n x 3), voxels numbered in lexicographic key order.

    ``np.unique(keys, axis=0)`` sorts rows as structured records (on 418 captures' submaps 3 s of the graph
    stage); one int64 code per row, ``((x - x0) * ny + y - y0) * nz + z - z0``, sorts in the same order."""
    if len(keys) == 0:
        return np.zeros(0, dtype=np.intp), 0
    lo = keys.min(axis=0)
    span = keys.max(axis=0) - lo + 1
    if float(span[0]) * float(span[1]) * float(span[2]) >= 2.0**62:  # a code would overflow: the general path
        _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
        return inverse.ravel(), len(counts)
    k = keys - lo
    code = (k[:, 0] * span[1] + k[:, 1]) * span[2] + k[:, 2]
    _, inverse = np.unique(code, return_inverse=True)
    inverse = inverse.ravel()
    return inverse, int(inverse.max()) + 1


def _sum_rows(inverse: np.ndarray, values: np.ndarray, m: int) -> np.ndarray:
    """m x 3: the rows of ``values`` summed per index, in row order (``np.add.at``'s sums)."""
    sums = [np.bincount(inverse, weights=values[:, c], minlength=m) for c in range(values.shape[1])]
    return np.column_stack(sums).astype(float, copy=False)


def smoothed_normals(points: np.ndarray, normals: np.ndarray, radius_m: float, max_neighbours: int = 120) -> np.ndarray:
    """Normals from the PCA of each point's neighbours within ``radius_m`` (Open3D), oriented as ``normals``."""
    import open3d as o3d

    if len(points) < 3:
        return np.array(normals, float, copy=True)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius_m, max_nn=max_neighbours))
    out = np.asarray(pc.normals).copy()
    bad = ~np.isfinite(out).all(axis=1) | (np.linalg.norm(out, axis=1) < 0.5)
    out[bad] = np.asarray(normals, float)[bad]
    out *= np.where(np.einsum("ij,ij->i", out, normals) < 0, -1.0, 1.0)[:, None]
    return out


def station_submaps(
    clouds: dict[int, PreparedCloud],
    T_world_camera: dict[int, np.ndarray],
    T_world_base: dict[int, np.ndarray],
    station_of: dict[int, int],
    config: StationPairsConfig | None = None,
    executor=None,
) -> dict[int, Submap]:
    """Each station's clouds moved into its base frame with the within-station poses and merged (one
    ``executor`` task per station when given: the same submaps)."""
    cfg = config or StationPairsConfig()
    by_station: dict[int, list[int]] = {}
    for cid in sorted(clouds):
        if cid in T_world_camera and clouds[cid] is not None and len(clouds[cid]):
            by_station.setdefault(station_of[cid], []).append(cid)
    merge = _StationSubmap(clouds, T_world_camera, T_world_base, cfg)
    return {s.station: s for s in _map(executor, merge, list(by_station.items()))}


def _map(executor, fn, items: list) -> list:
    """``fn`` over ``items`` in order: on ``executor`` (``posegraph_map.executors``) when given, else here."""
    return [fn(item) for item in items] if executor is None else executor.map(fn, items, chunksize=1)


@dataclass(frozen=True)
class _StationSubmap:
    """One station's submap from its captures (an executor's task: independent of the other stations)."""

    clouds: dict[int, PreparedCloud]
    T_world_camera: dict[int, np.ndarray]
    T_world_base: dict[int, np.ndarray]
    cfg: StationPairsConfig

    def __call__(self, job: tuple[int, list[int]]) -> Submap:
        sid, cids = job
        clouds, T_world_camera, T_world_base, cfg = self.clouds, self.T_world_camera, self.T_world_base, self.cfg
        T_base_world = invert(T_world_base[sid])
        pts, nrm, col, wts = [], [], [], []
        with_colors = all(clouds[c].colors is not None for c in cids)
        for cid in cids:
            T = T_base_world @ T_world_camera[cid]
            p_cam = clouds[cid].points.astype(np.float64)
            pts.append(transform_points(T, p_cam))
            nrm.append(clouds[cid].normals.astype(np.float64) @ T[:3, :3].T)
            # D435 depth variance grows as Z^4: near views dominate a voxel they share with far ones
            wts.append(1.0 / np.maximum(p_cam[:, 2], 0.15) ** 4)
            if with_colors:
                col.append(clouds[cid].colors)
        P, N, C = _voxel_merge(np.concatenate(pts), np.concatenate(nrm), np.concatenate(col) if with_colors else None,
                               cfg.submap_voxel_m, np.concatenate(wts))
        if cfg.submap_normal_radius_m > 0:
            N = smoothed_normals(P, N, cfg.submap_normal_radius_m)
        Pc, Nc, _ = _voxel_merge(P, N, None, cfg.coarse_cell_m)
        cloud = PreparedCloud(P.astype(np.float32), N.astype(np.float32), C)
        return Submap(sid, cloud, Pc, Nc, cids)


# --------------------------------------------------------------------------- pairs


def overlap_m2(sub_a: Submap, sub_b: Submap, T_a_b: np.ndarray, config: StationPairsConfig | None = None) -> float:
    """Wall area (m^2) of b's coarse cells whose surface lies near a's under T_a_b (normals roughly agree)."""
    cfg = config or StationPairsConfig()
    if len(sub_a.coarse_points) == 0 or len(sub_b.coarse_points) == 0:
        return 0.0
    p = transform_points(T_a_b, sub_b.coarse_points)
    n = sub_b.coarse_normals @ T_a_b[:3, :3].T
    dist, idx = cKDTree(sub_a.coarse_points).query(p, k=1, distance_upper_bound=cfg.overlap_radius_m)
    ok = np.isfinite(dist)
    agree = np.zeros(len(p), bool)
    agree[ok] = np.einsum("ij,ij->i", n[ok], sub_a.coarse_normals[idx[ok]]) > 0.5
    return float(agree.sum()) * cfg.coarse_cell_m**2


def overlapping_pairs(
    submaps: dict[int, Submap], T_world_base: dict[int, np.ndarray], config: StationPairsConfig | None = None
) -> list[tuple[int, int, float]]:
    """(a, b, shared area m^2) for every station pair a < b that sees the same wall."""
    cfg = config or StationPairsConfig()
    ids = sorted(submaps)
    out = []
    for k, a in enumerate(ids):
        for b in ids[k + 1 :]:
            T_a_b = invert(T_world_base[a]) @ T_world_base[b]
            area = min(overlap_m2(submaps[a], submaps[b], T_a_b, cfg), overlap_m2(submaps[b], submaps[a], invert(T_a_b), cfg))
            if area >= cfg.min_overlap_m2:
                out.append((a, b, area))
    # a pair is kept when it is among the largest overlaps of both its stations: neighbours
    # along the wall, not the station beyond a neighbour that sees a sliver of the same wall
    top: dict[int, set[tuple[int, int]]] = {}
    for sid in ids:
        mine = sorted((p for p in out if sid in p[:2]), key=lambda p: -p[2])[: cfg.max_partners]
        top[sid] = {(a, b) for a, b, area in mine if area >= cfg.min_overlap_fraction * mine[0][2]}
    return [(a, b, area) for a, b, area in out if (a, b) in top[a] and (a, b) in top[b]]


# --------------------------------------------------------------------------- registration


def _crop(cloud: PreparedCloud, near_points: np.ndarray, margin_m: float) -> PreparedCloud:
    d, _ = cKDTree(near_points).query(cloud.points.astype(np.float64), k=1, distance_upper_bound=margin_m)
    keep = np.isfinite(d)
    return PreparedCloud(cloud.points[keep], cloud.normals[keep], None if cloud.colors is None else cloud.colors[keep])


def _icp_config(cfg: StationPairsConfig) -> CloudConfig:
    """The capture ICP's settings with wider gates and a relative rank threshold low enough to keep a junction.

    A submap pair has thousands of points, so a junction's weak direction (1e-4 of the
    largest eigenvalue) is still well determined in absolute terms; what is kept is decided
    by ``max_sigma_m`` (absolute) and the subtracted normal-noise information
    (``noise_bias_ratio``) instead.
    """
    base = CloudConfig()
    reg = base.registration.model_copy(update={
        "max_correspondence_start_m": cfg.icp_start_gate_m, "max_correspondence_end_m": cfg.icp_end_gate_m,
        "gate_shrink_iterations": 8, "max_iterations": 40, "max_source_points": 3000,
    })
    inf = base.information.model_copy(update={"rank_threshold": cfg.relative_rank_threshold})
    return base.model_copy(update={"registration": reg, "information": inf})


def global_registration(source: PreparedCloud, target: PreparedCloud, voxel_m: float, seed: int = 0) -> tuple[np.ndarray, float]:
    """FPFH + RANSAC (Open3D): T_target_source and its fitness, independent of any prior."""
    import open3d as o3d

    reg = o3d.pipelines.registration

    def prep(c: PreparedCloud):
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(c.points.astype(np.float64)))
        pc.normals = o3d.utility.Vector3dVector(c.normals.astype(np.float64))
        pc = pc.voxel_down_sample(voxel_m)
        feat = reg.compute_fpfh_feature(pc, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel_m, max_nn=100))
        return pc, feat

    o3d.utility.random.seed(seed)
    src, fs = prep(source)
    tgt, ft = prep(target)
    result = reg.registration_ransac_based_on_feature_matching(
        src, tgt, fs, ft, True, 1.5 * voxel_m, reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(1.5 * voxel_m)],
        reg.RANSACConvergenceCriteria(100000, 0.999),
    )
    return np.asarray(result.transformation).copy(), float(result.fitness)


def _bounded_information(info: np.ndarray, length_m: float, min_sigma_m: float, max_sigma_m: float):
    """Eigenvalues (scaled: rotations times ``length_m``) clipped at 1 / min_sigma^2, those below 1 / max_sigma^2 dropped.

    Returns (information, rank, null basis in the unscaled tangent).
    """
    D = np.diag([1.0 / length_m] * 3 + [1.0] * 3)  # xi = D xi_scaled
    Hs = D @ info @ D
    vals, vecs = np.linalg.eigh(0.5 * (Hs + Hs.T))
    keep = vals >= 1.0 / max_sigma_m**2
    vals = np.where(keep, np.clip(vals, 0.0, 1.0 / min_sigma_m**2), 0.0)
    Di = np.linalg.inv(D)
    H = Di @ ((vecs * vals) @ vecs.T) @ Di
    return 0.5 * (H + H.T), int(keep.sum()), D @ vecs[:, ~keep]


def _slide_constrained(res, src: PreparedCloud, tgt: PreparedCloud, icp_cfg: CloudConfig, cfg: StationPairsConfig,
                       tangent_b: np.ndarray, free: np.ndarray | None = None) -> bool:
    """Whether the fit's information holds the slide along ``tangent_b`` (so other starts are worth trying)."""
    c = res.correspondences
    if len(c.src_idx) < 200:
        return False
    info = _pair_information(res, src, tgt, icp_cfg, cfg, free)
    _, rank, null = _bounded_information(info.information, info.truncated.length_m, cfg.min_sigma_translation_m, cfg.max_sigma_m)
    if rank == 6 or null.size == 0:
        return True
    Q, _ = np.linalg.qr(null)
    e = np.r_[np.zeros(3), tangent_b]
    return bool(np.linalg.norm(Q.T @ e) < 0.9)


def _within_gates(T_init: np.ndarray, T: np.ndarray, cfg: StationPairsConfig) -> bool:
    """Whether T is within the correction gates (``max_correction_*``) of T_init."""
    correction = se3_log(invert(T_init) @ T)
    return bool(np.linalg.norm(correction[3:]) <= cfg.max_correction_translation_m
                and np.linalg.norm(correction[:3]) <= cfg.max_correction_rotation_rad)


def take_global_registration(fit_local: float, fit_global: float, T_init: np.ndarray, T_global: np.ndarray,
                             cfg: StationPairsConfig) -> bool:
    """Whether the global registration replaces the fit from the estimate: it fits clearly better (+0.05) and is
    within the correction gates of the estimate (a far-off prior is what it is for, but not beyond the gates)."""
    return fit_global > fit_local + 0.05 and _within_gates(T_init, T_global, cfg)


def _tight_inliers(res, src: PreparedCloud, tgt: PreparedCloud, tol_m: float = 0.002) -> int:
    c = res.correspondences
    r = np.einsum("ni,ni->n", tgt.normals[c.tgt_idx].astype(np.float64),
                  transform_points(res.T_i_j, src.points[c.src_idx].astype(np.float64)) - tgt.points[c.tgt_idx])
    return int(np.count_nonzero(np.abs(r) < tol_m))


def overlap_plane(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares plane of ``points`` (Nx3): (unit normal, centroid, RMS distance to the plane in metres)."""
    P = np.asarray(points, float)
    c = P.mean(axis=0)
    w, V = np.linalg.eigh(np.cov((P - c).T))
    return V[:, 0], c, float(np.sqrt(max(w[0], 0.0) * (len(P) - 1) / max(len(P), 1)))


def in_plane_directions(normal: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """6x3 tangent directions (right perturbation, rotation first) that slide a plane within itself.

    Two translations along the plane and the rotation about its normal through ``centre``
    (a point p moves by w x p + v; about the axis n through c: w = n, v = -n x c).
    """
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    u = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    return np.column_stack([np.r_[np.zeros(3), u], np.r_[np.zeros(3), v], np.r_[n, -np.cross(n, centre)]])


def _free_directions(cfg: StationPairsConfig, overlap_b: np.ndarray | None = None) -> np.ndarray | None:
    """Directions a pair factor never claims (6 x k, tangent of T_a_b, rotation first).

    The vertical shift (base z) when walls are vertical extrusions; and, when the overlap
    (``overlap_b``, points in base b) is flat within ``planar_overlap_rms_m``, every in-plane
    motion (``in_plane_directions``): the debiased information of a flat overlap's slide is
    normal noise that the noise model's calibration left over (``large`` seed 1's flat pair 0-1
    claimed a slide 2.9 sigma off).
    """
    if overlap_b is not None and len(overlap_b) >= 3 and cfg.planar_overlap_rms_m > 0:
        n, c, rms = overlap_plane(overlap_b)
        if rms <= cfg.planar_overlap_rms_m:
            # the plane's own translations hold its (nearly) vertical shift: adding base z as well would, on a
            # station tilted by a few mrad, span the difference of the two, i.e. the distance to the wall
            return in_plane_directions(n, c)
    return np.array([[0.0, 0, 0, 0, 0, 1.0]]).T if cfg.vertical_extrusion else None


def _pair_information(res, src: PreparedCloud, tgt: PreparedCloud, icp_cfg: CloudConfig, cfg: StationPairsConfig,
                      free: np.ndarray | None = None):
    """Debiased information of a submap registration (``clouds.information.debiased_edge_information``).

    ``free``: directions never claimed (``_free_directions``; default: the vertical shift alone)."""
    c = res.correspondences
    return debiased_edge_information(
        res.T_i_j, src.points[c.src_idx].astype(np.float64), tgt.points[c.tgt_idx].astype(np.float64),
        tgt.normals[c.tgt_idx].astype(np.float64), src.normals[c.src_idx].astype(np.float64), icp_cfg.information,
        cfg.submap_voxel_m, c.weights, cfg.noise_bias_ratio, _free_directions(cfg) if free is None else free,
    )


def _refine_debiased(src: PreparedCloud, tgt: PreparedCloud, tree: cKDTree, T0: np.ndarray, icp_cfg: CloudConfig,
                     cfg: StationPairsConfig, free: np.ndarray | None = None):
    """Point-to-plane Gauss-Newton steps in every direction the debiased information keeps.

    The capture ICP steps only where the information exceeds 10x what normal noise fakes; a
    junction's slide along the wall is weaker than that, so from an aligned start it would never
    move. Here the expected normal-noise information is subtracted first
    (``debiased_truncation``), and the step is the least-squares step within the kept subspace.
    """
    from posegraph_map.clouds.information import debiased_truncation
    from posegraph_map.clouds.registration import IcpResult, _match
    from posegraph_map.geometry import se3_exp

    reg = icp_cfg.registration
    cos_normal = float(np.cos(reg.max_normal_angle_rad))
    P_all, N_all = src.points.astype(np.float64), src.normals.astype(np.float64)
    if len(P_all) > cfg.refine_source_points:
        sub = np.random.default_rng(0).choice(len(P_all), cfg.refine_source_points, replace=False)
        P, N = P_all[sub], N_all[sub]
    else:
        P, N = P_all, N_all
    length = float(np.sqrt(np.mean(np.sum((P - P.mean(0)) ** 2, axis=1)))) or 1.0
    D = scale_matrix(length)
    T = np.array(T0, float)
    it = 0
    for it in range(1, cfg.refine_iterations + 1):
        c = _match(tree, tgt, P, N, T, reg.max_correspondence_end_m, cos_normal, reg.huber_m)
        if len(c.src_idx) < 200:
            break
        p, q = P[c.src_idx], tgt.points[c.tgt_idx].astype(np.float64)
        n_i = tgt.normals[c.tgt_idx].astype(np.float64)
        J = point_to_plane_jacobians(T, p, n_i)
        r = point_to_plane_residuals(T, p, q, n_i)
        Jw = J * c.weights[:, None]
        H, g = Jw.T @ J, Jw.T @ r
        bias = calibrated_noise_information(H, T, p, n_i, N[c.src_idx] @ T[:3, :3].T, c.weights)
        kept = debiased_truncation(H, bias, length, icp_cfg.information.rank_threshold, cfg.noise_bias_ratio,
                                   _free_directions(cfg) if free is None else free)
        if kept.rank == 0:
            break
        V = D @ kept.range_basis  # the kept subspace, orthonormal in scaled coordinates
        Hs, gs = D @ H @ D, D @ g
        step = D @ (-V @ np.linalg.solve(V.T @ Hs @ V, V.T @ gs))
        T = T @ se3_exp(step)
        if np.linalg.norm(step[:3]) < reg.convergence_rotation_rad and np.linalg.norm(step[3:]) < reg.convergence_translation_m:
            break
    final = _match(tree, tgt, P_all, N_all, T, reg.max_correspondence_end_m, cos_normal, reg.huber_m)
    return IcpResult(T, it, True, final)


def register_station_pair(
    sub_a: Submap, sub_b: Submap, T_a_b_init: np.ndarray, area_m2: float, config: StationPairsConfig | None = None
) -> StationEdge | None:
    """Submap b onto submap a from ``T_a_b_init``; None when the overlap does not register."""
    from posegraph_map.clouds.registration import icp_gauss_newton

    cfg = config or StationPairsConfig()
    icp_cfg = _icp_config(cfg)
    a_in_b = transform_points(invert(T_a_b_init), sub_a.cloud.points.astype(np.float64))
    src = _crop(sub_b.cloud, a_in_b, cfg.crop_margin_m)
    tgt = _crop(sub_a.cloud, transform_points(T_a_b_init, src.points.astype(np.float64)), cfg.crop_margin_m)
    if len(src) < 200 or len(tgt) < 200:
        return None
    tree = cKDTree(tgt.points.astype(np.float64))
    free = _free_directions(cfg, src.points)
    if log.isEnabledFor(logging.INFO):
        log.info("station pair %d-%d: overlap plane RMS %.1f mm%s", sub_a.station, sub_b.station,
                 overlap_plane(src.points)[2] * 1e3, " (flat: in-plane motions not claimed)"
                 if free is not None and free.shape[1] == 3 else "")

    coarse_cfg = icp_cfg.model_copy(update={"information": CloudConfig().information})

    def fine(T0: np.ndarray):
        # first the strongly constrained directions (the capture ICP's thresholds: a misaligned start
        # inflates the normal-noise floor), then, aligned, the weak ones such as a junction's slide
        res = icp_gauss_newton(src, tgt, T0, coarse_cfg, tree)
        res = icp_gauss_newton(src, tgt, res.T_i_j, icp_cfg, tree)
        res = _refine_debiased(src, tgt, tree, res.T_i_j, icp_cfg, cfg, free)
        return res, len(res.correspondences.src_idx) / max(len(src), 1)

    # nearest-point ICP creeps along a weakly curved wall: also start shifted along the wall's
    # horizontal tangent (the overlap's main horizontal axis) and keep the start that fits best
    P = src.points.astype(np.float64)
    w, V = np.linalg.eigh(np.cov((P - P.mean(0))[:, :2].T))
    tangent_b = np.array([V[0, 1], V[1, 1], 0.0])
    best = None
    for k, shift in enumerate(cfg.slide_starts_m):
        T0 = T_a_b_init @ np.block([[np.eye(3), (shift * tangent_b)[:, None]], [np.zeros((1, 3)), np.ones((1, 1))]])
        res_k, fit_k = fine(T0)
        score = _tight_inliers(res_k, src, tgt)
        if best is None or score > best[0]:
            best = (score, res_k, fit_k)
        if k == 0 and not _slide_constrained(res_k, src, tgt, icp_cfg, cfg, tangent_b, free):
            break  # a flat overlap: the slide is free and other starts cannot tell
    _, res, fitness = best
    used_global = False
    if fitness < cfg.global_min_fitness:
        # a far-off prior is what the global search is for, but its answer must still be one the
        # prior allows (the correction gates): on a wall of repeated flat panels FPFH + RANSAC fits
        # another panel metres away about as well, and a sparse far view keeps every fitness low
        T_glob, _ = global_registration(src, tgt, cfg.global_voxel_m)
        res_g, fit_g = fine(T_glob)
        if take_global_registration(fitness, fit_g, T_a_b_init, res_g.T_i_j, cfg):
            res, fitness, used_global = res_g, fit_g, True
        elif fit_g > fitness + 0.05:
            log.info("station pair %d-%d: global registration fits better (%.2f > %.2f) but moved beyond the prior's "
                     "reach: kept the fit from the estimate", sub_a.station, sub_b.station, fit_g, fitness)
    c = res.correspondences
    if len(c.src_idx) < 200:
        return None
    rmse = float(np.sqrt(np.mean(np.einsum("ni,ni->n", tgt.normals[c.tgt_idx].astype(np.float64),
                                           transform_points(res.T_i_j, src.points[c.src_idx].astype(np.float64))
                                           - tgt.points[c.tgt_idx]) ** 2)))
    if rmse > cfg.max_inlier_rmse_m:
        log.info("station pair %d-%d: inlier RMSE %.1f mm after registration: rejected", sub_a.station, sub_b.station, rmse * 1e3)
        return None
    if not _within_gates(T_a_b_init, res.T_i_j, cfg):
        correction = se3_log(invert(T_a_b_init) @ res.T_i_j)
        log.info("station pair %d-%d: registration moved %.0f mm / %.1f deg from the estimate: rejected", sub_a.station,
                 sub_b.station, np.linalg.norm(correction[3:]) * 1e3, np.degrees(np.linalg.norm(correction[:3])))
        return None
    p_j = src.points[c.src_idx].astype(np.float64)
    q_i = tgt.points[c.tgt_idx].astype(np.float64)
    n_i = tgt.normals[c.tgt_idx].astype(np.float64)
    n_j = src.normals[c.src_idx].astype(np.float64)
    info = _pair_information(res, src, tgt, icp_cfg, cfg, free)
    length = info.truncated.length_m
    H, rank, null = _bounded_information(info.information, length, cfg.min_sigma_translation_m, cfg.max_sigma_m)
    if rank == 0:
        return None
    r = np.einsum("ni,ni->n", n_i, transform_points(res.T_i_j, p_j) - q_i)
    return StationEdge(
        a=sub_a.station, b=sub_b.station, T_a_b=res.T_i_j, information=H, rank=rank, overlap_m2=area_m2,
        fitness=float(fitness), inlier_rmse_m=float(np.sqrt(np.mean(r**2))), global_registration=used_global,
        null_basis=null, centre_a=q_i.mean(axis=0), extent_m=float(length),
    )


@dataclass(frozen=True)
class _PairRegistration:
    """One overlapping pair registered (an executor's task: independent of the other pairs)."""

    submaps: dict[int, Submap]
    T_world_base: dict[int, np.ndarray]
    cfg: StationPairsConfig

    def __call__(self, pair: tuple[int, int, float]) -> StationEdge | None:
        a, b, area = pair
        return register_station_pair(self.submaps[a], self.submaps[b], invert(self.T_world_base[a]) @ self.T_world_base[b],
                                     area, self.cfg)


def register_stations(
    submaps: dict[int, Submap], T_world_base: dict[int, np.ndarray], config: StationPairsConfig | None = None,
    executor=None,
) -> tuple[list[StationEdge], list[tuple[int, int, float]]]:
    """Every overlapping pair registered: (edges, pairs tried as (a, b, area)); one ``executor`` task per pair
    when given (the same edges, in the same order)."""
    cfg = config or StationPairsConfig()
    pairs = overlapping_pairs(submaps, T_world_base, cfg)
    edges = []
    registered = _map(executor, _PairRegistration(submaps, T_world_base, cfg), pairs)
    for (a, b, area), e in zip(pairs, registered):
        if e is not None:
            edges.append(e)
            log.info("station pair %d-%d: %.2f m^2 shared, rank %d, fitness %.2f, RMSE %.1f mm%s", a, b, area, e.rank,
                     e.fitness, e.inlier_rmse_m * 1e3, " (global registration)" if e.global_registration else "")
    return edges, pairs


# --------------------------------------------------------------------------- determination and advice


def shared_code_information(T_a_b: np.ndarray, points_b: list[np.ndarray], sigma_m: float) -> np.ndarray:
    """Information on T_a_b (right perturbation) from code centres seen from both stations (in base b)."""
    H = np.zeros((6, 6))
    R = T_a_b[:3, :3]
    for p in points_b:
        px = np.array([[0, -p[2], p[1]], [p[2], 0, -p[0]], [-p[1], p[0], 0]])
        J = R @ np.hstack([-px, np.eye(3)])
        H += J.T @ J / sigma_m**2
    return H


def pair_determination(
    a: int, b: int, T_world_base: dict[int, np.ndarray], edge: StationEdge | None, overlap_area_m2: float,
    shared_codes: dict[str, np.ndarray], config: StationPairsConfig | None = None,
) -> PairDetermination:
    """Which directions of station b relative to a the shared wall and shared codes leave undetermined.

    ``shared_codes``: {text: world centre} of codes decoded from both stations. Sigmas are
    in the tangent of T_a_b (base b's axes); rotations are judged times 1 m.
    """
    cfg = config or StationPairsConfig()
    T_a_b = invert(T_world_base[a]) @ T_world_base[b]
    H = np.zeros((6, 6)) if edge is None else edge.information.copy()
    T_b_world = invert(T_world_base[b])
    H += shared_code_information(T_a_b, [transform_points(T_b_world, p) for p in shared_codes.values()], cfg.code_sigma_m)
    Hs = 0.5 * (H + H.T)  # rotations judged times 1 m: radians and metres compare as they are
    cov = np.linalg.inv(Hs + np.eye(6))  # a 1 m / 1 rad prior keeps it finite: sigmas near 1 mean "nothing"
    vals, vecs = np.linalg.eigh(Hs)
    undetermined = []
    for lam, v in zip(vals, vecs.T):
        if lam < 1.0 / cfg.determined_sigma_m**2:
            name = BASE_DIRECTION_NAMES[int(np.argmax(np.abs(v)))]
            if name not in undetermined:
                undetermined.append(name)
    undetermined.sort(key=BASE_DIRECTION_NAMES.index)  # not the eigenvalues' order: rounding swaps near-equal ones
    sig = [float(np.sqrt(max(cov[k, k], 0.0))) for k in range(6)]
    centre = None if edge is None else transform_points(T_world_base[a], edge.centre_a)
    return PairDetermination(a, b, float(overlap_area_m2), 0 if edge is None else edge.rank, sorted(shared_codes),
                             undetermined, sig, centre)


def advice_for(d: PairDetermination, midpoint_world: np.ndarray) -> str | None:
    """One sentence: what to add so the pair's undetermined directions get fixed, and where."""
    if not d.undetermined:
        return None
    where = d.centre_world if d.centre_world is not None else midpoint_world
    at = f"around world ({where[0]:.2f}, {where[1]:.2f}, {where[2]:.2f}) m"
    free = ", ".join(d.undetermined)
    if d.overlap_m2 <= 0:
        return (f"stations {d.a}-{d.b} share no wall: {free} undetermined; extend both far sweeps into the band between "
                f"them ({at}) and shoot one code there from both stations")
    if not d.shared_codes:
        return (f"stations {d.a}-{d.b}: {free} undetermined by their shared wall ({d.overlap_m2:.2f} m^2); place a code "
                f"in the shared band {at} and shoot it near from both stations (two codes apart also fix the rotations)")
    return (f"stations {d.a}-{d.b}: {free} undetermined with {len(d.shared_codes)} shared code(s) "
            f"({', '.join(d.shared_codes)}); shoot one more code from both stations, {at} or farther along the wall from "
            "those (codes far apart fix the rotations)")


@dataclass
class StationLinks:
    """What report.json's ``stations_links`` and ``advice`` hold."""

    edges: list[StationEdge] = field(default_factory=list)
    overlaps: list[tuple[int, int, float]] = field(default_factory=list)  # (a, b, shared m^2) found by footprint overlap
    pairs: list[PairDetermination] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    texture: list[dict] = field(default_factory=list)  # backend.texture.pair_report per pair tried (texture enabled)

    @property
    def advice(self) -> list[str]:
        return [p.advice for p in self.pairs if p.advice]

    def as_report(self) -> dict:
        return {
            "pairs": [
                {"stations": [p.a, p.b], "overlap_m2": round(p.overlap_m2, 3), "geometry_rank": p.geometry_rank,
                 "shared_codes": p.shared_codes, "undetermined": p.undetermined,
                 "sigma_mrad_mm": [round(s * 1e3, 3) for s in p.sigmas]}
                for p in self.pairs
            ],
            "factors": [
                {"stations": [e.a, e.b], "rank": e.rank, "fitness": round(e.fitness, 3),
                 "inlier_rmse_mm": round(e.inlier_rmse_m * 1e3, 2), "global_registration": e.global_registration}
                for e in self.edges
            ],
            "timings_s": self.timings,
            "texture": self.texture,
        }


def trunc_rank(info: np.ndarray, length_m: float, threshold: float = 3e-3) -> int:
    """Rank of an information matrix as ``truncate_information`` counts it (for tests and reports)."""
    return truncate_information(info, length_m, threshold).rank


def link_stations(
    clouds: dict[int, PreparedCloud], T_world_camera: dict[int, np.ndarray], T_world_base: dict[int, np.ndarray],
    station_of: dict[int, int], config: StationPairsConfig | None = None, executor=None,
) -> StationLinks:
    """Submaps from the within-station solve, their overlaps, one registered factor per pair.

    ``executor`` (``posegraph_map.executors``; None: this process) builds the stations' submaps and
    registers the pairs as independent tasks; the links do not depend on it."""
    import time

    cfg = config or StationPairsConfig()
    t = time.perf_counter()
    submaps = station_submaps(clouds, T_world_camera, T_world_base, station_of, cfg, executor)
    t_sub = time.perf_counter() - t
    edges, pairs = register_stations(submaps, T_world_base, cfg, executor)
    timings = {"submaps_s": t_sub, "registration_s": time.perf_counter() - t - t_sub}
    texture: list[dict] = []
    if cfg.texture.enabled:
        t = time.perf_counter()
        edges, texture = add_texture(edges, clouds, T_world_camera, T_world_base, station_of, cfg.texture)
        timings["texture_s"] = time.perf_counter() - t
    return StationLinks(edges, pairs, [], timings, texture)


def add_texture(
    edges: list[StationEdge], clouds: dict[int, PreparedCloud], T_world_camera: dict[int, np.ndarray],
    T_world_base: dict[int, np.ndarray], station_of: dict[int, int], config: TextureConfig,
) -> tuple[list[StationEdge], list[dict]]:
    """The texture hook: every pair factor the geometry left with free directions gets the paint's information there."""
    from posegraph_map.backend.texture import combine_with_edge, pair_report, station_shading, texture_pair

    shading: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def shade(sid: int):
        if sid not in shading:
            T_base_world = invert(T_world_base[sid])
            shading[sid] = station_shading(clouds, {c: T_base_world @ T_world_camera[c] for c in clouds
                                                    if station_of.get(c) == sid and c in T_world_camera})
        return shading[sid]

    out, reports = [], []
    for e in edges:
        if e.rank >= 6 or e.null_basis.size == 0:
            out.append(e)
            continue
        pair = texture_pair(shade(e.a), shade(e.b), e.T_a_b, e.null_basis, config)
        reports.append(pair_report(e.a, e.b, pair))
        log.info("station pair %d-%d texture: %s", e.a, e.b, pair.alignment.reason)
        out.append(combine_with_edge(e, pair))
    return out, reports


def determine_pairs(
    links: StationLinks, T_world_base: dict[int, np.ndarray], landmarks, station_of: dict[int, int],
    config: StationPairsConfig | None = None,
) -> None:
    """Fill ``links.pairs``: every overlapping pair and every consecutive pair of station ids, with advice."""
    cfg = config or StationPairsConfig()
    areas = {(a, b): area for a, b, area in links.overlaps}
    ids = sorted(T_world_base)
    wanted = set(areas) | {(a, b) for a, b in zip(ids[:-1], ids[1:])}
    by_pair = {(e.a, e.b): e for e in links.edges}
    seen_by: dict[str, set[int]] = {}
    centre: dict[str, np.ndarray] = {}
    for lm in landmarks:
        if getattr(lm, "weakly_determined", False):
            continue
        seen_by[lm.key] = {station_of[c] for c in lm.capture_ids if c in station_of}
        centre[lm.key] = np.asarray(lm.p_world, float)
    links.pairs = []
    for a, b in sorted(wanted):
        shared = {k: centre[k] for k, st in seen_by.items() if a in st and b in st}
        d = pair_determination(a, b, T_world_base, by_pair.get((a, b)), areas.get((a, b), 0.0), shared, cfg)
        mid = 0.5 * (T_world_base[a][:3, 3] + T_world_base[b][:3, 3])
        d.advice = advice_for(d, mid)
        links.pairs.append(d)
