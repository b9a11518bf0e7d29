"""Open3D multiway registration: the pose-graph recipe of Open3D's reconstruction system.

Nodes are the captures (``PoseGraphNode(T_world_camera)``, initialised from the reported arm
poses and the nominal hand-eye); each candidate pair gets Open3D point-to-plane ICP and, when
it fits, an edge with ``get_information_matrix_from_point_clouds``; capture-order neighbours
are "odometry" edges (certain), the others loop closures (uncertain, prunable);
``global_optimization`` with Levenberg-Marquardt then moves every node but the reference.
No arm prior, no hand-eye variable, no landmarks: exactly what the recipe has.

Open3D's convention: an edge (source s, target t) carries ``T_t_s`` (source points into the
target frame) and the optimiser drives ``inv(X_t) @ X_s`` to it, where ``X`` is the node pose
``T_world_node``. For the pair (i, j) the source is j, the target i, the edge ``T_i_j``.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import open3d as o3d
from pydantic import BaseModel, ConfigDict, Field

from posegraph_map.geometry import invert

log = logging.getLogger(__name__)
reg = o3d.pipelines.registration


class MultiwayConfig(BaseModel):
    """Settings of the multiway-registration baseline (Open3D's recipe defaults where it has them)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    max_correspondence_coarse_m: float = Field(0.05, gt=0, description="ICP correspondence gate of the first pass, metres.")
    max_correspondence_fine_m: float = Field(0.015, gt=0, description="ICP gate of the second pass and of the information matrix, metres.")
    icp_max_iterations: int = Field(30, ge=1, description="ICP iterations per pass (count).")
    min_fitness: float = Field(0.3, ge=0, le=1, description="Pairs whose ICP fitness (inlier fraction) is below this get no edge.")
    edge_prune_threshold: float = Field(0.25, ge=0, le=1, description="GlobalOptimizationOption.edge_prune_threshold (line-process weight).")
    preference_loop_closure: float = Field(1.0, gt=0, description="GlobalOptimizationOption.preference_loop_closure.")
    max_iterations: int = Field(100, ge=1, description="Levenberg-Marquardt iterations at most (count).")


@dataclass
class MultiwayResult:
    """Refined camera poses and what the graph held."""

    T_world_camera: dict[int, np.ndarray]
    reference_id: int
    pairs_tried: int
    odometry_edges: int
    loop_edges: int
    edges_after_pruning: int
    timings: dict[str, float] = field(default_factory=dict)
    nodes_optimised: int = 0


def to_open3d(points: np.ndarray, normals: np.ndarray | None) -> o3d.geometry.PointCloud:
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    if normals is not None:
        pcd.normals = o3d.utility.Vector3dVector(np.asarray(normals, dtype=np.float64))
    return pcd


def pairwise_icp(
    source: o3d.geometry.PointCloud, target: o3d.geometry.PointCloud, T_target_source_init: np.ndarray, config: MultiwayConfig
) -> tuple[np.ndarray, np.ndarray, float]:
    """Coarse-to-fine point-to-plane ICP: ``(T_target_source, information 6x6, fitness)``."""
    est = reg.TransformationEstimationPointToPlane()
    crit = reg.ICPConvergenceCriteria(max_iteration=config.icp_max_iterations)
    T = np.asarray(T_target_source_init, dtype=np.float64)
    for gate in (config.max_correspondence_coarse_m, config.max_correspondence_fine_m):
        r = reg.registration_icp(source, target, gate, T, est, crit)
        T = np.asarray(r.transformation)
    info = reg.get_information_matrix_from_point_clouds(source, target, config.max_correspondence_fine_m, T)
    return T, np.asarray(info), float(r.fitness)


def multiway_registration(
    clouds: Mapping[int, tuple[np.ndarray, np.ndarray | None]],
    T_world_camera_init: Mapping[int, np.ndarray],
    pairs: Sequence[tuple[int, int]],
    config: MultiwayConfig | None = None,
    reference_id: int | None = None,
) -> MultiwayResult:
    """Optimise the camera poses of ``clouds`` (id -> (points Nx3, normals Nx3) in the camera frame).

    ``pairs`` are (i, j) capture ids to register (i before j in capture order, e.g. from
    ``clouds.pairs.candidate_pairs``); the reference node (default the first id) stays put.
    Captures without a cloud keep their initial pose.
    """
    cfg = config or MultiwayConfig()
    ids = [cid for cid in T_world_camera_init if cid in clouds]
    if not ids:
        return MultiwayResult({k: v.copy() for k, v in T_world_camera_init.items()}, -1, 0, 0, 0, 0)
    pcds = {cid: to_open3d(*clouds[cid]) for cid in ids}
    for cid, p in pcds.items():
        if not p.has_normals():
            p.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.05, max_nn=30))
    order = {cid: k for k, cid in enumerate(ids)}

    t = time.perf_counter()
    tried = 0
    edges: list[tuple[int, int, np.ndarray, np.ndarray]] = []
    for i, j in pairs:
        if i not in order or j not in order:
            continue
        tried += 1
        T_init = invert(T_world_camera_init[i]) @ T_world_camera_init[j]
        T_i_j, info, fitness = pairwise_icp(pcds[j], pcds[i], T_init, cfg)
        if fitness >= cfg.min_fitness and np.all(np.isfinite(info)):
            edges.append((i, j, T_i_j, info))
    icp_s = time.perf_counter() - t

    # Open3D refuses a graph that is not connected: optimise the component of the reference
    # (the largest one when the reference has no edge); the other captures keep their poses.
    component = _component(ids, [(i, j) for i, j, _, _ in edges], ids[0] if reference_id not in order else reference_id)
    nodes = [cid for cid in ids if cid in component]
    node = {cid: k for k, cid in enumerate(nodes)}
    ref = reference_id if reference_id in node else nodes[0]
    graph = reg.PoseGraph()
    for cid in nodes:
        graph.nodes.append(reg.PoseGraphNode(np.asarray(T_world_camera_init[cid], dtype=np.float64)))
    odo = loop = 0
    for i, j, T_i_j, info in edges:
        if i not in node or j not in node:
            continue
        sequential = order[j] == order[i] + 1
        graph.edges.append(reg.PoseGraphEdge(node[j], node[i], T_i_j, info, uncertain=not sequential))
        odo += int(sequential)
        loop += int(not sequential)

    t = time.perf_counter()
    option = reg.GlobalOptimizationOption(
        max_correspondence_distance=cfg.max_correspondence_fine_m,
        edge_prune_threshold=cfg.edge_prune_threshold,
        preference_loop_closure=cfg.preference_loop_closure,
        reference_node=node[ref],
    )
    criteria = reg.GlobalOptimizationConvergenceCriteria()
    criteria.max_iteration = cfg.max_iterations
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        if graph.edges:
            reg.global_optimization(graph, reg.GlobalOptimizationLevenbergMarquardt(), criteria, option)
    opt_s = time.perf_counter() - t

    out = {k: np.asarray(v, dtype=np.float64).copy() for k, v in T_world_camera_init.items()}
    for cid in nodes:
        out[cid] = np.asarray(graph.nodes[node[cid]].pose).copy()
    log.info("multiway: %d pairs, %d odometry + %d loop edges, %d after pruning", tried, odo, loop, len(graph.edges))
    return MultiwayResult(out, ref, tried, odo, loop, len(graph.edges), {"icp_s": icp_s, "optimise_s": opt_s},
                          nodes_optimised=len(nodes))


def _component(ids: list[int], edges: list[tuple[int, int]], start: int) -> set[int]:
    """Connected component of ``start`` in the edge graph (the largest one if ``start`` is isolated)."""
    nb: dict[int, set[int]] = {cid: set() for cid in ids}
    for i, j in edges:
        nb[i].add(j)
        nb[j].add(i)
    seen: set[int] = set()
    best: set[int] = set()
    for root in [start] + ids:
        if root in seen:
            continue
        comp, stack = {root}, [root]
        while stack:
            for m in nb[stack.pop()] - comp:
                comp.add(m)
                stack.append(m)
        seen |= comp
        if root == start and len(comp) > 1:
            return comp
        if len(comp) > len(best):
            best = comp
    return best
