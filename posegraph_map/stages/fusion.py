"""Stage 5, fusion: the depth images streamed again with the refined poses into a TSDF map.

The recorder watches each capture go by (image, depth, refined pose, decoded quads). The TSDF
is one volume integrated in capture order (so the map does not depend on the executor); what an
executor spreads is the reading and decoding of the images (``FrameReader``): Ray tasks read the
next frames while this process integrates; the local executor reads them here, one by one.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from posegraph_map.config import PipelineConfig
from posegraph_map.executors import Executor, LocalExecutor
from posegraph_map.geometry import invert
from posegraph_map.progress import Progress
from posegraph_map.session import Session
from posegraph_map.stages.front_end import FrontEnd


@dataclass(frozen=True)
class FusedMap:
    """The fused map's points (Nx3 metres, world) and colours (Nx3 uint8); empty when not fused."""

    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    colors: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.uint8))


@dataclass(frozen=True)
class FrameReader:
    """Reads one capture's colour and depth images (by its index in ``session.captures``)."""

    session: Session

    def __call__(self, capture_index: int) -> tuple[np.ndarray, np.ndarray]:
        c = self.session.captures[capture_index]
        return self.session.read_color(c), self.session.read_depth(c)


def fuse_captures(
    session: Session, front: FrontEnd, graph, config: PipelineConfig, recorder, progress: Progress,
    executor: Executor | None = None,
) -> FusedMap:
    """TSDF-fuse every capture at its refined pose (``backend.fusion.fuse``); images read on ``executor``."""
    from posegraph_map.backend.depth_scale import corrected_camera
    from posegraph_map.backend.fusion import fuse

    recorder.log_setup(session.name, session.camera, graph.T_world_base)
    executor = executor or LocalExecutor(1)
    images = executor.imap(FrameReader(session), range(len(session.captures)), chunksize=1, window=2 * executor.workers)

    def frames(advance):
        for c, (color, depth) in zip(session.captures, images):
            T = graph.T_world_camera[c.id]
            quads = [(o.text, o.corners_px) for o in front[c.id].observations]
            recorder.log_capture(c.id, T, T @ invert(graph.T_hand_camera), color, depth, session.camera.depth_scale, quads)
            yield color, depth, T
            advance(1)

    with progress.stage("fusion (TSDF)", total=len(session.captures)) as advance:
        fused = fuse(frames(advance), corrected_camera(session.camera, getattr(graph, "depth_scale", None)), config.fusion)
    points, colors = np.asarray(fused.points, dtype=np.float64), _as_uint8(fused.colors)
    # The voxel hash map hands its surface points out in an order that changes from run to run;
    # sorted, the map (and every sum over it downstream) is the same bytes for the same input.
    order = np.lexsort((points[:, 2], points[:, 1], points[:, 0])) if len(points) else np.zeros(0, int)
    return FusedMap(points[order], colors[order] if len(colors) == len(points) else colors)


def _as_uint8(colors) -> np.ndarray:
    c = np.asarray(colors)
    if c.size and c.dtype != np.uint8:
        c = np.clip(c * (255.0 if c.max() <= 1.0 else 1.0), 0, 255).astype(np.uint8)
    return c
