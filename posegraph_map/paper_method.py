"""The paper's method, kept only to be compared with (``evaluation`` and the benchmark).

Its answer: the reported hand poses with the nominal hand-eye, QR centres from depth averaged
per text, and the prepared clouds merged with those poses (its pcmerge). ``refine`` never
calls it; the report does when the session has ``truth/``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from posegraph_map.geometry import transform_points
from posegraph_map.session import Session


@dataclass(frozen=True)
class PaperMethodResult:
    """Camera poses (capture id -> T_world_camera) and QR centres (text -> p_world, metres)."""

    T_world_camera: dict[int, np.ndarray]
    qr_centres: dict[str, np.ndarray]


def paper_method(session: Session, front) -> PaperMethodResult:
    """Reported poses, nominal hand-eye, QR centres from depth (``front``: the front-end's captures)."""
    T = {c.id: session.T_world_camera_nominal(c) for c in session.captures}
    return PaperMethodResult(T, depth_qr_centres(front, T))


def depth_qr_centres(front, T_world_camera: dict[int, np.ndarray]) -> dict[str, np.ndarray]:
    """QR centres measured with depth, moved into the world and averaged per text."""
    sums: dict[str, list[np.ndarray]] = {}
    for fe in front.values():
        if fe.capture_id not in T_world_camera:
            continue
        for o in fe.observations:
            if o.p_camera is not None:
                sums.setdefault(o.text, []).append(transform_points(T_world_camera[fe.capture_id], o.p_camera))
    return {text: np.mean(ps, axis=0) for text, ps in sums.items()}


def merged_cloud(front, T_world_camera: dict[int, np.ndarray], max_points: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The prepared clouds moved into the world and concatenated (the paper's pcmerge), at most ``max_points``."""
    pts, cols = [], []
    for cid, fe in front.items():
        if fe.cloud is None or cid not in T_world_camera:
            continue
        pts.append(transform_points(T_world_camera[cid], fe.cloud.points.astype(np.float64)))
        c = fe.cloud.colors
        cols.append(c if c is not None else np.full((len(fe.cloud), 3), 180, np.uint8))
    if not pts:
        return np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
    P, C = np.concatenate(pts), np.concatenate(cols)
    if len(P) > max_points:
        keep = np.sort(np.random.default_rng(seed).choice(len(P), max_points, replace=False))
        P, C = P[keep], C[keep]
    return P, C
