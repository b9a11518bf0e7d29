"""Stage 6, relocation: codes decoded without depth, or held by the arm alone, placed on the fused map.

``backend.bearing`` does the geometry; this stage gathers its inputs and returns the new
landmarks (the graph stage's result is not changed).
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field

import numpy as np

from posegraph_map.config import PipelineConfig
from posegraph_map.datatypes import QRObservation
from posegraph_map.session import Session
from posegraph_map.stages.front_end import FrontEnd
from posegraph_map.stages.icp_edges import IcpEdges

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Relocation:
    """The landmarks after relocation (every one, in the graph's order) and what moved."""

    landmarks: list  # backend.graph.Landmark
    placed: list[str] = field(default_factory=list)  # bearing-only keys put on the fused wall
    relocated: dict[str, int] = field(default_factory=dict)  # key -> other views it was re-placed from


def relocate_codes(
    session: Session, front: FrontEnd, graph, observations: list[QRObservation], icp: IcpEdges,
    map_points: np.ndarray, config: PipelineConfig,
) -> Relocation:
    """Place bearing-only codes on the fused wall, then re-place arm-held codes from other views."""
    from posegraph_map.backend.bearing import place_bearing_landmarks, relocate_in_other_views

    placed = place_bearing_landmarks(graph, observations, map_points, config.bearing_radius_m)
    if placed:
        log.info("placed %d bearing-only landmark(s) on the fused map: %s", len(placed), list(placed))
    landmarks = [placed.get(lm.key, lm) for lm in graph.landmarks]
    if config.bearing_other_views <= 0:
        return Relocation(landmarks, list(placed))
    import cv2

    def read_gray(cid: int) -> np.ndarray:
        return cv2.cvtColor(session.read_color(session.capture_by_id(cid)), cv2.COLOR_RGB2GRAY)

    with_depth = {cid for cid, fe in front.items() if fe.cloud is not None}
    moved = relocate_in_other_views(
        dataclasses.replace(graph, landmarks=landmarks), observations, map_points, session.camera, read_gray, with_depth,
        icp.held_captures, config.bearing_radius_m, max_views=config.bearing_other_views,
        station_of={c.id: c.station for c in session.captures}, gate_m=config.bearing_relocation_gate_m,
    )
    for key, m in moved.items():
        log.info("QR %s (decoded only where the arm alone holds the camera) re-placed from %d other view(s)", key, m.views)
    landmarks = [moved[lm.key].landmark if lm.key in moved else lm for lm in landmarks]
    return Relocation(landmarks, list(placed), {key: m.views for key, m in moved.items()})
