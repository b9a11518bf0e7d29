"""Stage 5, fusion: every capture's images integrated with the refined poses into a TSDF map.

The images are those the front-end kept (``CaptureFrontEnd.fusion_frame``: the means of s x s
pixel blocks of the decoded images, at the resolution the map needs, ``backend.fusion_frame``), so nothing
is read or decoded again; a front-end without them (computed elsewhere) has its images read
again and reduced the same way (``FrameReader``, on the executor: Ray tasks read the next
frames while this process integrates; the local executor reads them here, one by one). The
recorder watches each capture go by (image, depth, refined pose, decoded quads). The TSDF is
one volume integrated in capture order, so the map depends on neither the executor nor where
the frames came from.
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
    """Reads one capture's images (by its index in ``session.captures``) and reduces them to its ``FusionFrame``."""

    session: Session
    config: PipelineConfig

    def __call__(self, capture_index: int):
        from posegraph_map.backend.fusion_frame import fusion_frame

        c = self.session.captures[capture_index]
        return fusion_frame(self.session.read_color(c), self.session.read_depth(c), self.session.camera, self.config.fusion)


def fuse_captures(
    session: Session, front: FrontEnd, graph, config: PipelineConfig, recorder, progress: Progress,
    executor: Executor | None = None,
) -> FusedMap:
    """TSDF-fuse every capture at its refined pose (``backend.fusion.fuse``) from the front-end's fusion frames.

    Captures whose front-end kept no fusion frame have their images read again, on ``executor``.
    With an estimated depth scale the depth codes are read with the corrected scale; the frames'
    median depths (the 'near-repeat' weight, found with the stated scale) are rescaled with it.
    """
    from posegraph_map.backend.depth_scale import corrected_camera
    from posegraph_map.backend.fusion import fuse

    recorder.log_setup(session.name, session.camera, graph.T_world_base)
    camera = corrected_camera(session.camera, getattr(graph, "depth_scale", None))
    median_scale = camera.depth_scale / session.camera.depth_scale
    missing = [k for k, c in enumerate(session.captures) if front[c.id].fusion_frame is None]
    read_again = iter(())
    if missing:
        executor = executor or LocalExecutor(1)
        read_again = executor.imap(FrameReader(session, config), missing, chunksize=1, window=2 * executor.workers)

    def frames(advance):
        for c in session.captures:
            frame = front[c.id].fusion_frame
            if frame is None:
                frame = next(read_again)
            color, depth = frame.color, frame.depth
            T = graph.T_world_camera[c.id]
            quads = [(o.text, (np.asarray(o.corners_px, float) - (frame.stride - 1) / 2) / frame.stride)
                     for o in front[c.id].observations]
            recorder.log_capture(c.id, T, T @ invert(graph.T_hand_camera), color, depth, session.camera.depth_scale, quads)
            yield color, depth, T, frame.stride, frame.median_depth_m * median_scale
            advance(1)

    with progress.stage("fusion (TSDF)", total=len(session.captures)) as advance:
        fused = fuse(frames(advance), camera, config.fusion)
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
