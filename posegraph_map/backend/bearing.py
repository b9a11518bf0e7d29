"""Placing QR codes that were decoded only without depth (closer than the sensor's minimum range).

Such a code is a ray from one camera, and that camera (no depth, hence no ICP edge and no QR
point factor) is held only by its arm prior: on the simulated ``paper`` scan the two near
captures of 15 mm codes end 4-5 mm off while the captures with depth are within 1.5 mm.
Two steps put the code where the better-held cameras see it:

1. ``place_bearing_landmarks``: intersect the decoding camera's refined ray with the fused
   wall (a plane fitted to the first surface of map points near the ray).
2. ``relocate_in_other_views`` (also for codes decoded only in near shots that have a little
   depth but no ICP edge): project the estimate into the captures *with* depth that
   should see the code without being able to decode it (a 15 mm code is a 20 px square at
   0.7 m), find the code there as the compact patch of high local contrast of the expected
   size (the wall itself is low-texture; decoded codes are masked out), and intersect those
   cameras' rays through it with the fused wall. The mean of these hits replaces the
   estimate when it agrees with it within a gate.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from posegraph_map.datatypes import CameraIntrinsics, QRObservation
from posegraph_map.geometry import invert, transform_points

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class MovedLandmark:
    """A landmark re-placed from other views (a new object: the graph's own is left as it was)."""

    landmark: object  # backend.graph.Landmark
    views: int


def ray_surface_hit(tree, points: np.ndarray, origin: np.ndarray, d: np.ndarray, radius_m: float) -> tuple[float, float] | None:
    """Range (m) along a unit ray to the first surface of ``points`` it meets, and that range's spread.

    Map points within ``radius_m`` of the ray are gathered (the radius doubles, up to 8x, where
    the fused map is too sparse); the first surface they form is fitted with a plane and the
    ray is intersected with it, so the hit does not depend on which voxels happen to lie on
    the ray.
    """
    for r in radius_m * np.array([1.0, 2.0, 4.0, 8.0]):
        samples = origin + np.outer(np.arange(0.05, 2.5, r), d)
        idx = sorted({k for ks in tree.query_ball_point(samples, r) for k in ks})
        if len(idx) < 6:
            continue
        P = points[idx]
        along = (P - origin) @ d
        keep = np.linalg.norm(P - origin - np.outer(along, d), axis=1) < r
        along, P = along[keep], P[keep]
        if along.size < 6:
            continue
        first = along <= np.min(along) + 4 * r  # the first surface the ray meets
        Q, a = P[first], along[first]
        if len(Q) < 6:
            continue
        centre = Q.mean(axis=0)
        normal = np.linalg.svd(Q - centre)[2][-1]
        cos = float(normal @ d)
        if abs(cos) < 0.2:  # grazing: the plane intersection is ill-conditioned, use the points' median
            return float(np.median(a)), float(np.std(a))
        rng = float(normal @ (centre - origin) / cos)
        if rng <= 0:
            continue
        spread = float(np.std((Q - centre) @ normal)) / abs(cos)
        return rng, spread
    return None


def _typical_landmark_sigma_m(graph) -> float:
    """The camera-pose uncertainty a ray inherits: a typical depth landmark's sigma (median)."""
    typical = [np.sqrt(np.trace(lm.cov_world) / 3) for lm in graph.landmarks
               if not lm.bearing_only and np.all(np.isfinite(lm.cov_world))]
    return float(np.median(typical)) if typical else 0.0


def _covariance(d: np.ndarray, sigma_along_m: float, sigma_lateral_m: float) -> np.ndarray:
    basis = np.linalg.svd(np.eye(3) - np.outer(d, d))[0][:, :2]
    return sigma_along_m**2 * np.outer(d, d) + sigma_lateral_m**2 * (basis @ basis.T)


def place_bearing_landmarks(graph, observations: list[QRObservation], map_points: np.ndarray, radius_m: float) -> dict:
    """Put bearing-only landmarks where their refined rays meet the fused wall.

    Returns {key: the placed landmark} (new objects; ``graph.landmarks`` is not changed).

    Covariance: lateral from the bearing sigma and the typical camera-pose sigma, along the
    ray from the spread of that surface and of the ranges of the different views.
    """
    if len(map_points) == 0:
        return {}
    from scipy.spatial import cKDTree

    tree = None
    placed = {}
    sigma_pose = _typical_landmark_sigma_m(graph)
    by_capture_text: dict[tuple[int, str], QRObservation] = {(o.capture_id, o.text): o for o in observations}
    for lm in graph.landmarks:
        if not lm.bearing_only:
            continue
        if tree is None:
            tree = cKDTree(map_points)
        hits, dirs = [], []
        for cid in lm.capture_ids:
            o = by_capture_text.get((cid, lm.text))
            T = graph.T_world_camera.get(cid)
            if o is None or T is None or not np.all(np.isfinite(o.ray_camera)):
                continue
            origin, d = T[:3, 3], T[:3, :3] @ o.ray_camera
            hit = ray_surface_hit(tree, map_points, origin, d, radius_m)
            if hit is None:
                continue
            rng, spread_surface = hit
            hits.append((origin + rng * d, rng, spread_surface, o.bearing_sigma_rad))
            dirs.append(d)
        if not hits:
            log.warning("bearing-only QR %s: no fused surface near its ray(s); left where the graph put it", lm.key)
            continue
        p = np.mean([h[0] for h in hits], axis=0)
        rng = float(np.mean([h[1] for h in hits]))
        d = np.mean(dirs, axis=0)
        d /= np.linalg.norm(d)
        spread = float(np.std([h[1] for h in hits])) if len(hits) > 1 else 0.0
        sigma_along = max(float(np.mean([h[2] for h in hits])) / np.sqrt(len(hits)), spread, 0.002)
        sigma_lat = max(rng * float(np.mean([h[3] for h in hits])), 0.0005, sigma_pose)
        placed[lm.key] = dataclasses.replace(lm, p_world=p, cov_world=_covariance(d, sigma_along, sigma_lat), weakly_determined=False)
    return placed


def find_code_patch(gray: np.ndarray, uv: np.ndarray, radius_px: float, size_px: float,
                    exclude: list[np.ndarray] = ()) -> np.ndarray | None:
    """Pixel centre of a QR-like patch (high local contrast, about ``size_px`` wide) near ``uv``, or None.

    ``exclude`` are pixel quads (4x2) of codes decoded in this image, masked out so that a
    neighbouring code is not taken for the one sought.
    """
    import cv2

    h, w = gray.shape
    x0, x1 = int(max(0, uv[0] - radius_px)), int(min(w, uv[0] + radius_px + 1))
    y0, y1 = int(max(0, uv[1] - radius_px)), int(min(h, uv[1] + radius_px + 1))
    if x1 - x0 < 5 or y1 - y0 < 5:
        return None
    g = gray[y0:y1, x0:x1].astype(np.float32)
    k = max(3, int(round(size_px / 3)) | 1)
    mean = cv2.blur(g, (k, k))
    sd = np.sqrt(np.maximum(cv2.blur(g * g, (k, k)) - mean * mean, 0.0))
    if exclude:
        mask = np.zeros(g.shape, np.uint8)
        for quad in exclude:
            q = np.asarray(quad, np.float64) - [x0, y0]
            c = q.mean(axis=0)
            grown = c + 1.6 * (q - c)  # the quiet zone and the blur kernel too
            cv2.fillConvexPoly(mask, np.round(grown).astype(np.int32), 1)
        sd[mask > 0] = 0.0
    peak = float(sd.max())
    if peak < 20.0:  # grey levels: a printed code is black on white; paint grain is a few levels
        return None
    n, labels, stats, centroids = cv2.connectedComponentsWithStats((sd > 0.5 * peak).astype(np.uint8))
    iy, ix = np.unravel_index(int(np.argmax(sd)), sd.shape)
    lab = labels[iy, ix]
    bw, bh = stats[lab, 2], stats[lab, 3]
    # measured on rendered codes: the patch is 1.3-1.5x the code (quiet zone + kernel)
    if not (0.8 * size_px <= min(bw, bh) and max(bw, bh) <= 2.2 * size_px + k):
        return None
    if bw >= x1 - x0 - 1 or bh >= y1 - y0 - 1:  # runs off the window: a seam or a larger structure
        return None
    return np.array([centroids[lab][0] + x0, centroids[lab][1] + y0])


def relocate_in_other_views(
    graph,
    observations: list[QRObservation],
    map_points: np.ndarray,
    camera: CameraIntrinsics,
    read_gray: Callable[[int], np.ndarray],
    captures_with_depth: set[int],
    held_captures: set[int],
    radius_m: float,
    max_views: int = 6,
    max_range_m: float = 1.2,
    station_of: dict[int, int] | None = None,
    gate_m: float = 0.015,
) -> dict[str, MovedLandmark]:
    """Re-place codes seen only by cameras the arm alone holds, from captures with depth that see them undecoded.

    A landmark qualifies when none of the captures that decoded it is in ``held_captures``
    (the captures with an ICP edge): such a camera's pose is its arm prior's, so other views
    locate the code better. That is every bearing-only code (once placed) and a code decoded
    in a single near shot with a little depth. ``read_gray(capture_id)`` returns a capture's
    8-bit grey image. With ``station_of`` (capture -> station) only captures from the decoding
    captures' own station are used: another station's cameras carry that station's error (on
    the simulated ``large`` scan one 7 mm code was otherwise moved 44 mm, into its
    neighbour's frame). ``gate_m`` bounds the move: the decoding camera and the other views
    share a station, so they disagree by the arm's relative error, not by the landmark's
    absolute sigma (which carries the station's). Views must agree with each other within a
    third of it. Returns {landmark key: the moved landmark (a new object) and the views used}
    for the landmarks moved; ``graph.landmarks`` is not changed. Run after
    ``place_bearing_landmarks``.
    """
    if len(map_points) == 0:
        return {}
    from scipy.spatial import cKDTree

    tree = None
    sigma_pose = _typical_landmark_sigma_m(graph)
    quads: dict[int, list[np.ndarray]] = {}
    for o in observations:
        quads.setdefault(o.capture_id, []).append(np.asarray(o.corners_px, float))
    by_capture_text = {(o.capture_id, o.text): o for o in observations}
    moved: dict[str, MovedLandmark] = {}
    for lm in graph.landmarks:
        if set(lm.capture_ids) & held_captures or lm.weakly_determined:
            continue
        if not (np.all(np.isfinite(lm.p_world)) and np.all(np.isfinite(lm.cov_world))):
            continue
        size_m = _size_from_decoding_views(lm, by_capture_text, graph, camera)
        if size_m is None:
            continue
        candidates = []
        pool = captures_with_depth - set(lm.capture_ids)
        if station_of is not None:
            own = {station_of.get(c) for c in lm.capture_ids}
            pool = {c for c in pool if station_of.get(c) in own}
        for cid in pool:
            T = graph.T_world_camera.get(cid)
            if T is None:
                continue
            p_cam = transform_points(invert(T), lm.p_world)
            if not 0.2 < p_cam[2] < max_range_m:
                continue
            uv = camera.project(p_cam[None])[0]
            size_px = size_m * camera.fx / p_cam[2]  # also the margin kept from the image border
            if size_px < 6 or not (size_px <= uv[0] < camera.width - size_px and size_px <= uv[1] < camera.height - size_px):
                continue
            candidates.append((p_cam[2], cid, uv, size_px))
        candidates.sort()
        hits = []
        for z, cid, uv, size_px in candidates[:max_views]:
            # search window: the gate projected, at least two code widths
            radius_px = max(2.0 * size_px, gate_m * camera.fx / z)
            centre = find_code_patch(read_gray(cid), uv, radius_px, size_px, quads.get(cid, []))
            if centre is None:
                continue
            if tree is None:
                tree = cKDTree(map_points)
            T = graph.T_world_camera[cid]
            d = T[:3, :3] @ camera.ray(centre[None])[0]
            hit = ray_surface_hit(tree, map_points, T[:3, 3], d, radius_m)
            if hit is not None:
                hits.append((T[:3, 3] + hit[0] * d, d, hit[0], hit[1]))
        if not hits:
            continue
        median = np.median([h[0] for h in hits], axis=0)
        agree = [h for h in hits if np.linalg.norm(h[0] - median) <= gate_m / 3]
        if 2 * len(agree) < len(hits) + 1 and len(hits) > 1:  # no majority: something else was found
            log.warning("QR %s: its %d other views disagree with each other; not moved", lm.key, len(hits))
            continue
        hits = agree
        p = np.mean([h[0] for h in hits], axis=0)
        if np.linalg.norm(p - lm.p_world) > gate_m:
            log.warning("QR %s: seen %.1f mm away in other views, beyond the %.1f mm gate; not moved",
                        lm.key, 1e3 * np.linalg.norm(p - lm.p_world), 1e3 * gate_m)
            continue
        d = np.mean([h[1] for h in hits], axis=0)
        d /= np.linalg.norm(d)
        sigma_along = max(float(np.mean([h[3] for h in hits])) / np.sqrt(len(hits)), 0.001)
        sigma_lat = max(float(np.mean([h[2] for h in hits])) / camera.fx, sigma_pose)  # 1 px, and the cameras' own
        cov = _covariance(d, max(sigma_along, sigma_pose), sigma_lat)
        moved[lm.key] = MovedLandmark(dataclasses.replace(lm, p_world=p, cov_world=cov), len(hits))
    return moved


def _size_from_decoding_views(lm, by_capture_text, graph, camera: CameraIntrinsics) -> float | None:
    """Side length (m) of a bearing-only code from its quad's pixel size and its placed range."""
    sizes = []
    for cid in lm.capture_ids:
        o = by_capture_text.get((cid, lm.text))
        T = graph.T_world_camera.get(cid)
        if o is None or T is None:
            continue
        if o.size_m is not None:
            sizes.append(o.size_m)
            continue
        q = np.asarray(o.corners_px, float)
        side_px = float(np.mean(np.linalg.norm(q - np.roll(q, 1, axis=0), axis=1)))
        z = transform_points(invert(T), lm.p_world)[2]
        if z > 0 and side_px > 0:
            sizes.append(side_px * z / camera.fx)
    return float(np.median(sizes)) if sizes else None
