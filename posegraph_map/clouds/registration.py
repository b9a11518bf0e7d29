"""Pairwise point-to-plane ICP from the arm-prior guess, edge checks, and a worker pool.

The default engine is a small degeneracy-aware Gauss-Newton point-to-plane solver (numpy +
scipy's cKDTree): each step is solved only in the eigen-directions the geometry
constrains, so on a flat wall the estimate keeps the arm prior along the wall instead of
sliding 10-550 mm on noise as Open3D, GICP and kiss-icp do (FACTS.md). Open3D's
point-to-plane ICP is available as ``method='open3d'`` for comparison
(benchmarks/icp_bench.py measures both).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass
from functools import partial

import numpy as np
from scipy.spatial import cKDTree

from posegraph_map.clouds.config import CloudConfig
from posegraph_map.clouds.information import (
    edge_information,
    effective_threshold,
    normal_noise_floor,
    point_to_plane_jacobians,
    point_to_plane_residuals,
    truncated_step,
)
from posegraph_map.clouds.prepare import PreparedCloud
from posegraph_map.datatypes import IcpEdge
from posegraph_map.executors import LocalExecutor
from posegraph_map.geometry import invert, se3_exp, se3_log

log = logging.getLogger(__name__)

ProgressCallback = Callable[[int, int], None]


@dataclass
class Correspondences:
    src_idx: np.ndarray  # indices into the source (j) cloud
    tgt_idx: np.ndarray  # indices into the target (i) cloud
    weights: np.ndarray
    normal_floor: float = 0.0  # eigenvalue fraction faked by normal noise (information.normal_noise_floor)


@dataclass
class IcpResult:
    T_i_j: np.ndarray
    iterations: int
    converged: bool
    correspondences: Correspondences


@dataclass
class PairResult:
    """Outcome of one pair: the accepted edge, or why it was rejected."""

    i: int
    j: int
    edge: IcpEdge | None
    rejected: str | None
    seconds: float
    predicted_overlap: float = float("nan")


@dataclass(frozen=True)
class TargetIndex:
    """A target cloud ready for correspondence queries: float64 points and normals and their KD-tree.

    Built once per capture and reused by every pair it is the target of (``_run_batch``); the tree
    is unbalanced (sliding-midpoint splits: a third faster to query on these clouds than median
    splits, and faster to build; the same nearest neighbours).
    """

    points: np.ndarray  # Nx3 float64
    normals: np.ndarray  # Nx3 float64
    tree: cKDTree

    @classmethod
    def of(cls, cloud: PreparedCloud) -> "TargetIndex":
        points = np.asarray(cloud.points, np.float64)
        return cls(points, np.asarray(cloud.normals, np.float64), kd_tree(points))


def kd_tree(points: np.ndarray) -> cKDTree:
    """The KD-tree ICP queries (unbalanced, not compacted: see ``TargetIndex``)."""
    return cKDTree(np.asarray(points, np.float64), balanced_tree=False, compact_nodes=False)


def _match(
    tree: cKDTree,
    target: PreparedCloud,
    src_points: np.ndarray,
    src_normals: np.ndarray,
    T: np.ndarray,
    gate_m: float,
    cos_normal: float,
    huber_m: float,
) -> Correspondences:
    R, t = T[:3, :3], T[:3, 3]
    p = src_points @ R.T + t
    dist, idx = tree.query(p, k=1, distance_upper_bound=gate_m)
    ok = np.isfinite(dist)
    src_idx = np.nonzero(ok)[0]
    tgt_idx = idx[ok]
    n_t = np.asarray(target.normals[tgt_idx], np.float64)
    n_s = src_normals[src_idx] @ R.T
    agree = np.abs(np.einsum("ni,ni->n", n_t, n_s)) > cos_normal  # sign-free: fragments may lack a viewpoint
    src_idx, tgt_idx, n_t = src_idx[agree], tgt_idx[agree], n_t[agree]
    r = np.einsum("ni,ni->n", n_t, p[src_idx] - target.points[tgt_idx])
    a = np.abs(r)
    w = np.where(a <= huber_m, 1.0, huber_m / np.maximum(a, 1e-12))
    return Correspondences(src_idx, tgt_idx, w, normal_noise_floor(n_t, n_s[agree]))


def icp_gauss_newton(
    source: PreparedCloud,
    target: PreparedCloud,
    T_init: np.ndarray,
    config: CloudConfig,
    tree: cKDTree | None = None,
    target_index: TargetIndex | None = None,
) -> IcpResult:
    """Align source (capture j) to target (capture i): returns T_i_j with p_i = T_i_j p_j.

    ``target_index`` (``TargetIndex.of(target)``) saves building the target's tree again.
    """
    reg, inf = config.registration, config.information
    if target_index is not None:
        tree, target = target_index.tree, target_index
    tree = tree if tree is not None else kd_tree(target.points)
    all_p = source.points.astype(np.float64)
    all_n = source.normals.astype(np.float64)
    if len(all_p) > reg.max_source_points:
        sub = np.random.default_rng(0).choice(len(all_p), reg.max_source_points, replace=False)
        src_p, src_n = all_p[sub], all_n[sub]
    else:
        src_p, src_n = all_p, all_n
    length = inf.characteristic_length_m or float(np.sqrt(np.mean(np.sum((src_p - src_p.mean(0)) ** 2, axis=1)))) or 1.0
    cos_normal = float(np.cos(reg.max_normal_angle_rad))
    n_shrink = reg.gate_shrink_iterations
    T = np.array(T_init, dtype=float)
    converged = False
    it = 0
    for it in range(1, reg.max_iterations + 1):
        frac = min(1.0, (it - 1) / n_shrink)
        gate = reg.max_correspondence_start_m * (reg.max_correspondence_end_m / reg.max_correspondence_start_m) ** frac
        c = _match(tree, target, src_p, src_n, T, gate, cos_normal, reg.huber_m)
        if len(c.src_idx) < 6:
            break
        p_j = src_p[c.src_idx]
        q_i = np.asarray(target.points[c.tgt_idx], np.float64)
        n_i = np.asarray(target.normals[c.tgt_idx], np.float64)
        J = point_to_plane_jacobians(T, p_j, n_i)
        r = point_to_plane_residuals(T, p_j, q_i, n_i)
        Jw = J * c.weights[:, None]
        threshold = effective_threshold(inf, c.normal_floor)
        step, _ = truncated_step(Jw.T @ J, Jw.T @ r, length, threshold)
        T = T @ se3_exp(step)
        if (
            frac >= 1.0
            and np.linalg.norm(step[:3]) < reg.convergence_rotation_rad
            and np.linalg.norm(step[3:]) < reg.convergence_translation_m
        ):
            converged = True
            break
    final = _match(tree, target, all_p, all_n, T, reg.max_correspondence_end_m, cos_normal, reg.huber_m)
    return IcpResult(T, it, converged, final)


def icp_open3d(source: PreparedCloud, target: PreparedCloud, T_init: np.ndarray, config: CloudConfig) -> IcpResult:
    """Open3D point-to-plane ICP (Tukey kernel) with the same gates; for comparison."""
    import open3d as o3d

    reg = config.registration
    reg_mod = o3d.pipelines.registration

    def to_o3d(cloud: PreparedCloud) -> "o3d.geometry.PointCloud":
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud.points.astype(np.float64)))
        pc.normals = o3d.utility.Vector3dVector(cloud.normals.astype(np.float64))
        return pc

    src, tgt = to_o3d(source), to_o3d(target)
    T = np.array(T_init, dtype=float)
    estimation = reg_mod.TransformationEstimationPointToPlane(reg_mod.TukeyLoss(k=3 * reg.huber_m))
    iters_each = max(1, reg.max_iterations // 3)
    total = 0
    for gate in (reg.max_correspondence_start_m, np.sqrt(reg.max_correspondence_start_m * reg.max_correspondence_end_m),
                 reg.max_correspondence_end_m):
        result = reg_mod.registration_icp(
            src, tgt, float(gate), T, estimation, reg_mod.ICPConvergenceCriteria(1e-7, 1e-7, iters_each)
        )
        T = np.asarray(result.transformation).copy()
        total += iters_each
    tree = cKDTree(target.points.astype(np.float64))
    final = _match(
        tree, target, source.points.astype(np.float64), source.normals.astype(np.float64), T,
        reg.max_correspondence_end_m, float(np.cos(reg.max_normal_angle_rad)), reg.huber_m,
    )
    return IcpResult(T, total, True, final)


def orthonormalized(T: np.ndarray) -> np.ndarray:
    """T with its rotation projected onto SO(3) (SVD): guesses built from float32 or CSV data drift off it."""
    U, _, Vt = np.linalg.svd(np.asarray(T, float)[:3, :3])
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] *= -1
        R = U @ Vt
    out = np.array(T, dtype=float)
    out[:3, :3] = R
    return out


def register_pair(
    i: int,
    j: int,
    cloud_i: PreparedCloud,
    cloud_j: PreparedCloud,
    T_i_j_init: np.ndarray,
    config: CloudConfig | None = None,
    target_index: TargetIndex | None = None,
) -> PairResult:
    """ICP of capture j onto capture i from the arm-prior guess, checked and with information.

    ``target_index`` is ``TargetIndex.of(cloud_i)`` when the caller keeps it for several pairs.
    """
    cfg = config or CloudConfig()
    reg = cfg.registration
    start = time.perf_counter()
    T_i_j_init = orthonormalized(T_i_j_init)
    if len(cloud_i) < reg.min_inliers or len(cloud_j) < reg.min_inliers:
        return PairResult(i, j, None, "too few points", time.perf_counter() - start)
    if reg.method == "open3d":
        res = icp_open3d(cloud_j, cloud_i, T_i_j_init, cfg)
    else:
        res = icp_gauss_newton(cloud_j, cloud_i, T_i_j_init, cfg, target_index=target_index)
    c = res.correspondences
    n_in = len(c.src_idx)
    fitness = n_in / max(len(cloud_j), 1)
    overlap = n_in / max(min(len(cloud_i), len(cloud_j)), 1)
    p_j = cloud_j.points[c.src_idx].astype(np.float64)
    q_i = cloud_i.points[c.tgt_idx].astype(np.float64)
    n_i = cloud_i.normals[c.tgt_idx].astype(np.float64)
    r = point_to_plane_residuals(res.T_i_j, p_j, q_i, n_i) if n_in else np.zeros(0)
    rmse = float(np.sqrt(np.mean(r**2))) if n_in else float("inf")
    correction = se3_log(invert(T_i_j_init) @ res.T_i_j)
    reason = None
    if n_in < reg.min_inliers:
        reason = f"{n_in} inliers < {reg.min_inliers}"
    elif fitness < reg.min_fitness:
        reason = f"fitness {fitness:.2f} < {reg.min_fitness}"
    elif overlap < reg.min_overlap:
        reason = f"overlap {overlap:.2f} < {reg.min_overlap}"
    elif rmse > reg.max_inlier_rmse_m:
        reason = f"inlier RMSE {rmse * 1000:.1f} mm > {reg.max_inlier_rmse_m * 1000:.1f} mm"
    elif np.linalg.norm(correction[3:]) > reg.max_correction_translation_m:
        reason = f"moved {np.linalg.norm(correction[3:]) * 1000:.0f} mm from the arm prior"
    elif np.linalg.norm(correction[:3]) > reg.max_correction_rotation_rad:
        reason = f"turned {np.degrees(np.linalg.norm(correction[:3])):.1f} deg from the arm prior"
    if reason is not None:
        return PairResult(i, j, None, reason, time.perf_counter() - start)
    n_j = cloud_j.normals[c.src_idx].astype(np.float64)
    info = edge_information(res.T_i_j, p_j, q_i, n_i, cfg.information, cfg.prepare.voxel_size_m, c.weights, n_j)
    seconds = time.perf_counter() - start
    edge = IcpEdge(
        i=i, j=j, T_i_j=res.T_i_j, information=info.information, rank=info.rank,
        fitness=float(fitness), inlier_rmse_m=rmse, overlap=float(overlap), seconds=seconds,
    )
    return PairResult(i, j, edge, None, seconds)


# --------------------------------------------------------------------------- many pairs

def _run_batch(
    batch: list[tuple[int, int, np.ndarray, float]], clouds: Mapping[int, PreparedCloud], config: CloudConfig
) -> list[PairResult]:
    out = []
    index: dict[int, TargetIndex] = {}  # pairs come sorted by i: a target's tree serves its run of pairs
    for i, j, T_init, predicted in batch:
        if i not in index:
            index.clear()
            index[i] = TargetIndex.of(clouds[i])
        res = register_pair(i, j, clouds[i], clouds[j], T_init, config, target_index=index[i])
        res.predicted_overlap = predicted
        out.append(res)
    return out


def _pose_lookup(T_world_camera: Mapping[int, np.ndarray] | Sequence[np.ndarray]) -> Callable[[int], np.ndarray]:
    return lambda k: np.asarray(T_world_camera[k], float)  # a dict by id or a list by index


def register_all(
    clouds: Mapping[int, PreparedCloud],
    pairs: Sequence[tuple[int, int, float]] | Sequence[tuple[int, int]],
    T_world_camera: Mapping[int, np.ndarray] | Sequence[np.ndarray],
    config: CloudConfig | None = None,
    workers: int = 2,
    progress: ProgressCallback | None = None,
    batch_size: int = 8,
    executor=None,
) -> list[PairResult]:
    """Register every pair (accepted and rejected results, in the order of ``pairs``).

    ``executor`` (``posegraph_map.executors``) runs the batches of pairs, e.g. as Ray tasks;
    without one, ``workers`` local processes (or threads, ``registration.parallel``) do.
    """
    cfg = config or CloudConfig()
    pose = _pose_lookup(T_world_camera)
    jobs = []
    for pair in pairs:
        i, j = int(pair[0]), int(pair[1])
        predicted = float(pair[2]) if len(pair) > 2 else float("nan")
        jobs.append((i, j, invert(pose(i)) @ pose(j), predicted))
    total = len(jobs)
    batches = [jobs[k : k + batch_size] for k in range(0, total, batch_size)]
    results: list[list[PairResult] | None] = [None] * len(batches)
    done = 0
    run = partial(_run_batch, clouds=clouds, config=cfg)
    if executor is None and workers > 1 and len(batches) > 1 and cfg.registration.parallel != "thread":
        # forked workers: the clouds reach them without pickling (copy-on-write) and stay there; Ctrl-C reaches only this process
        executor = LocalExecutor(workers, min_parallel=2)
    if executor is not None and not (executor.name == "local" and cfg.registration.parallel == "thread"):
        finished = [0]

        def on_done(k: int) -> None:
            finished[0] += k
            if progress is not None:
                progress(min(total, finished[0] * batch_size), total)

        results = executor.map(run, batches, chunksize=1, on_done=on_done)
    elif workers <= 1 or len(batches) <= 1:
        for b, batch in enumerate(batches):
            results[b] = run(batch)
            done += len(batch)
            if progress is not None:
                progress(done, total)
    else:
        with ThreadPoolExecutor(workers) as pool:
            futures = {pool.submit(run, batch): b for b, batch in enumerate(batches)}
            try:
                for fut in as_completed(futures):
                    b = futures[fut]
                    results[b] = fut.result()
                    done += len(batches[b])
                    if progress is not None:
                        progress(done, total)
            except BaseException:  # Ctrl-C or a failed batch: nothing queued runs after it
                for fut in futures:
                    fut.cancel()
                raise
    flat = [r for batch in results if batch is not None for r in batch]
    kept = sum(r.edge is not None for r in flat)
    log.info("ICP: %d of %d pairs kept", kept, total)
    return flat


def register_pairs(
    clouds: Mapping[int, PreparedCloud],
    pairs: Sequence[tuple[int, int, float]] | Sequence[tuple[int, int]],
    T_world_camera: Mapping[int, np.ndarray] | Sequence[np.ndarray],
    config: CloudConfig | None = None,
    workers: int = 2,
    progress: ProgressCallback | None = None,
    executor=None,
) -> list[IcpEdge]:
    """The accepted ICP edges of ``pairs`` (rejections are logged at debug level)."""
    out = []
    for r in register_all(clouds, pairs, T_world_camera, config, workers, progress, executor=executor):
        if r.edge is None:
            log.debug("edge %d-%d rejected: %s", r.i, r.j, r.rejected)
        else:
            out.append(r.edge)
    return out
