"""Data association: which QR observations belong to which landmark.

A QR text names a landmark, but a text can repeat at two places (a labelling mistake).
Observations with depth are projected to the world with the nominal camera poses and
clustered per text (single linkage, a pair joins when closer than the split distance plus
``n_sigma`` times their combined sigma); each cluster becomes one landmark, keyed ``text``
for the largest and ``text#2``, ``text#3`` ... for the others, with a warning. Bearing-only
observations join the cluster whose centre is nearest their ray; a text seen only
bearing-only is triangulated from its rays.
"""

from __future__ import annotations

import logging
from collections import defaultdict
from dataclasses import dataclass, field

import numpy as np

from posegraph_map.backend.config import BackendConfig
from posegraph_map.datatypes import QRObservation

log = logging.getLogger(__name__)


@dataclass
class LandmarkGroup:
    """One landmark: the observations (indices into the QR list) that see it and a first guess."""

    key: str
    text: str
    observation_indices: list[int]
    p_world_init: np.ndarray
    bearing_only: bool  # True when no observation of it has depth
    parallax_rad: float = 0.0  # largest angle between its bearing rays (bearing-only landmarks)
    prior_sigma_m: float | None = None  # weak position prior (bearing-only landmarks), metres
    notes: list[str] = field(default_factory=list)


def _point_sigma_m(obs: QRObservation, config: BackendConfig) -> float:
    own = config.qr_default_sigma_m if obs.cov_p_camera is None else float(np.sqrt(np.max(np.linalg.eigvalsh(obs.cov_p_camera))))
    return float(np.hypot(own, config.association_arm_error_m))


def _clusters(points: np.ndarray, sigmas: np.ndarray, config: BackendConfig) -> list[list[int]]:
    """Single-linkage clusters (lists of row indices, largest first) of world points."""
    n = len(points)
    parent = list(range(n))

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    d = np.linalg.norm(points[:, None, :] - points[None, :, :], axis=2)
    gate = config.association_split_distance_m + config.association_n_sigma * np.hypot(sigmas[:, None], sigmas[None, :])
    for a, b in zip(*np.nonzero(np.triu(d < gate, 1))):
        parent[find(int(a))] = find(int(b))
    groups: dict[int, list[int]] = defaultdict(list)
    for a in range(n):
        groups[find(a)].append(a)
    return sorted(groups.values(), key=lambda g: (-len(g), g[0]))


def triangulate_rays(origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray | None, float]:
    """Least-squares point nearest to all rays, and the largest angle between them (radians)."""
    directions = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    cosines = np.clip(directions @ directions.T, -1.0, 1.0)
    parallax = float(np.arccos(np.min(cosines))) if len(directions) > 1 else 0.0
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for o, u in zip(origins, directions):
        P = np.eye(3) - np.outer(u, u)
        A += P
        b += P @ o
    if len(directions) < 2 or np.linalg.cond(A) > 1e8:
        return None, parallax
    return np.linalg.solve(A, b), parallax


def _ray_distance(p: np.ndarray, origin: np.ndarray, u: np.ndarray) -> float:
    v = p - origin
    along = float(v @ u)
    if along <= 0:
        return float("inf")
    return float(np.linalg.norm(v - along * u))


def associate(
    qr: list[QRObservation], T_world_camera_nominal: dict[int, np.ndarray], config: BackendConfig
) -> tuple[list[LandmarkGroup], list[str]]:
    """Group QR observations into landmarks; return the groups and warnings."""
    warnings: list[str] = []
    by_text: dict[str, list[int]] = defaultdict(list)
    for index, obs in enumerate(qr):
        if obs.capture_id not in T_world_camera_nominal:
            warnings.append(f"QR observation of {obs.text!r} in unknown capture {obs.capture_id}: ignored")
            continue
        by_text[obs.text].append(index)

    groups: list[LandmarkGroup] = []
    for text in sorted(by_text):
        indices = by_text[text]
        point_idx = [i for i in indices if not qr[i].bearing_only and qr[i].p_camera is not None]
        bearing_idx = [i for i in indices if i not in set(point_idx)]
        if point_idx:
            groups.extend(_point_groups(text, point_idx, bearing_idx, qr, T_world_camera_nominal, config, warnings))
        else:
            groups.append(_bearing_group(text, bearing_idx, qr, T_world_camera_nominal, config, warnings))
    for group in groups:
        if group.bearing_only and group.notes:
            _depth_from_neighbour_plane(group, groups, qr, T_world_camera_nominal, config, warnings)
    return groups, warnings


def _depth_from_neighbour_plane(group: LandmarkGroup, groups: list[LandmarkGroup], qr, T_wc, config, warnings) -> None:
    """Place a ray-only landmark on the plane of nearby landmarks that have depth (the wall is locally flat).

    Without parallax the data say nothing about the depth along the ray; the plane through
    neighbouring codes (within ``neighbour_plane_radius_m`` of the ray, at least 3, not
    collinear) is a far better guess than a fixed depth. Its prior sigma becomes
    ``neighbour_plane_sigma_m`` and the landmark stays reported as weakly determined.
    """
    obs = qr[group.observation_indices[0]]
    T = T_wc[obs.capture_id]
    origin, u = T[:3, 3], T[:3, :3] @ obs.ray_camera
    near = [g.p_world_init for g in groups if not g.bearing_only and _ray_distance(g.p_world_init, origin, u) < config.neighbour_plane_radius_m]
    if len(near) < 3:
        return
    P = np.array(near)
    centre = P.mean(axis=0)
    _, sv, Vt = np.linalg.svd(P - centre)
    if sv[1] < 0.2 * sv[0] or sv[1] < 0.02:  # collinear or clustered: no plane
        return
    n = Vt[2]
    denom = float(n @ u)
    if abs(denom) < 0.2:  # ray almost parallel to the plane
        return
    depth = float(n @ (centre - origin)) / denom
    if not 0.05 < depth < 3.0:
        return
    group.p_world_init = origin + depth * u
    group.prior_sigma_m = config.neighbour_plane_sigma_m
    note = (
        f"QR text {group.text!r} (seen only without depth) placed on the plane of {len(near)} neighbouring codes, "
        f"{depth:.3f} m along its ray (prior sigma {config.neighbour_plane_sigma_m:.3f} m)"
    )
    group.notes.append(note)
    warnings.append(note)


def _point_groups(text, point_idx, bearing_idx, qr, T_wc, config, warnings) -> list[LandmarkGroup]:
    p_world = np.array([T_wc[qr[i].capture_id][:3, :3] @ qr[i].p_camera + T_wc[qr[i].capture_id][:3, 3] for i in point_idx])
    sigmas = np.array([_point_sigma_m(qr[i], config) for i in point_idx])
    clusters = _clusters(p_world, sigmas, config)
    groups = []
    for rank, members in enumerate(clusters):
        key = text if rank == 0 else f"{text}#{rank + 1}"
        groups.append(
            LandmarkGroup(key, text, [point_idx[m] for m in members], p_world[members].mean(axis=0), bearing_only=False)
        )
    if len(clusters) > 1:
        centres = np.array([g.p_world_init for g in groups])
        spread = float(np.max(np.linalg.norm(centres[:, None] - centres[None], axis=2)))
        warnings.append(
            f"QR text {text!r} is seen at {len(clusters)} places up to {spread:.3f} m apart (a repeated label?): "
            f"split into landmarks {[g.key for g in groups]}"
        )
    for i in bearing_idx:
        T = T_wc[qr[i].capture_id]
        origin, u = T[:3, 3], T[:3, :3] @ qr[i].ray_camera
        distances = [_ray_distance(g.p_world_init, origin, u) for g in groups]
        best = int(np.argmin(distances))
        if distances[best] <= config.bearing_association_distance_m:
            groups[best].observation_indices.append(i)
        else:
            warnings.append(
                f"bearing-only observation of {text!r} in capture {qr[i].capture_id} passes {distances[best]:.3f} m "
                f"from every landmark of that text: left out"
            )
    return groups


def _bearing_group(text, bearing_idx, qr, T_wc, config, warnings) -> LandmarkGroup:
    origins = np.array([T_wc[qr[i].capture_id][:3, 3] for i in bearing_idx])
    rays = np.array([T_wc[qr[i].capture_id][:3, :3] @ qr[i].ray_camera for i in bearing_idx])
    p, parallax = triangulate_rays(origins, rays)
    group = LandmarkGroup(text, text, list(bearing_idx), np.zeros(3), bearing_only=True, parallax_rad=parallax)
    if p is None or parallax < config.bearing_min_parallax_rad:
        mean_ray = rays.mean(axis=0)
        mean_ray /= np.linalg.norm(mean_ray)
        group.p_world_init = origins.mean(axis=0) + config.bearing_default_depth_m * mean_ray
        note = (
            f"QR text {text!r} is seen only without depth, in {len(bearing_idx)} capture(s) with "
            f"{np.degrees(parallax):.1f} deg parallax: its position along the ray is weakly determined"
        )
        group.notes.append(note)
        warnings.append(note)
    else:
        group.p_world_init = p
    return group
