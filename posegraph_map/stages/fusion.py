"""Stage 5, fusion: the depth images streamed again with the refined poses into a TSDF map.

The recorder watches each capture go by (image, depth, refined pose, decoded quads).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from posegraph_map.config import PipelineConfig
from posegraph_map.geometry import invert
from posegraph_map.progress import Progress
from posegraph_map.session import Session
from posegraph_map.stages.front_end import FrontEnd


@dataclass(frozen=True)
class FusedMap:
    """The fused map's points (Nx3 metres, world) and colours (Nx3 uint8); empty when not fused."""

    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    colors: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.uint8))


def fuse_captures(session: Session, front: FrontEnd, graph, config: PipelineConfig, recorder, progress: Progress) -> FusedMap:
    """TSDF-fuse every capture at its refined pose (``backend.fusion.fuse``)."""
    from posegraph_map.backend.fusion import fuse

    recorder.log_setup(session.name, session.camera, graph.T_world_base)

    def frames(advance):
        for c in session.captures:
            color, depth = session.read_color(c), session.read_depth(c)
            T = graph.T_world_camera[c.id]
            quads = [(o.text, o.corners_px) for o in front[c.id].observations]
            recorder.log_capture(c.id, T, T @ invert(graph.T_hand_camera), color, depth, session.camera.depth_scale, quads)
            yield color, depth, T
            advance(1)

    with progress.stage("fusion (TSDF)", total=len(session.captures)) as advance:
        fused = fuse(frames(advance), session.camera, config.fusion)
    return FusedMap(np.asarray(fused.points, dtype=np.float64), _as_uint8(fused.colors))


def _as_uint8(colors) -> np.ndarray:
    c = np.asarray(colors)
    if c.size and c.dtype != np.uint8:
        c = np.clip(c * (255.0 if c.max() <= 1.0 else 1.0), 0, 255).astype(np.uint8)
    return c
