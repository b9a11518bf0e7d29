"""Stage 1, the front-end: per capture, decode and locate QR codes and prepare a small cloud.

Runs on an executor (``config.workers`` local processes, or Ray tasks); the full-resolution images are not kept. The state a
worker needs (session, config) lives in a ``FrontEndWorker`` object, handed to each process.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from posegraph_map.config import PipelineConfig
from posegraph_map.datatypes import QRObservation
from posegraph_map.errors import InputError
from posegraph_map.executors import Executor, LocalExecutor
from posegraph_map.progress import Progress
from posegraph_map.session import Session


@dataclass
class CaptureFrontEnd:
    """What the front-end keeps of one capture (small: no full-resolution image)."""

    capture_id: int
    observations: list[QRObservation]
    cloud: object | None  # clouds.PreparedCloud, None when the depth image is empty
    valid_depth_fraction: float
    timings: dict[str, float]
    qr_rejected: list[str] = field(default_factory=list)


FrontEnd = dict[int, CaptureFrontEnd]
"""The front-end of a session: capture id -> what was kept of it."""


@dataclass(frozen=True)
class FrontEndWorker:
    """Turns one capture (by its index in ``session.captures``) into a ``CaptureFrontEnd``."""

    session: Session
    config: PipelineConfig

    def __call__(self, capture_index: int) -> CaptureFrontEnd:
        from posegraph_map.clouds.prepare import CloudCache, prepare_cloud
        from posegraph_map.qr.detect import detect_codes

        session, cfg = self.session, self.config
        capture = session.captures[capture_index]
        t0 = time.perf_counter()
        color = session.read_color(capture)
        depth = session.read_depth(capture)
        t_read = time.perf_counter() - t0
        valid = float(np.count_nonzero(depth)) / depth.size
        detection = detect_codes(color, session.camera, depth if valid > 0 else None, capture.id, cfg.qr)
        t1 = time.perf_counter()
        cloud = None
        if valid > 0:
            if cfg.cache_dir is not None:
                cache = CloudCache(cfg.cache_dir)
                cloud = cache.get_or_compute(
                    [session.root / capture.color, session.root / capture.depth],
                    lambda: prepare_cloud(depth, session.camera, color, cfg.clouds),
                    extra=cfg.clouds.model_dump_json(),
                )
            else:
                cloud = prepare_cloud(depth, session.camera, color, cfg.clouds)
            if len(cloud) == 0:
                cloud = None
        timings = {"read_s": t_read, "qr_s": detection.timings.get("total", 0.0), "cloud_s": time.perf_counter() - t1}
        rejected = [f"{r.text!r} ({r.reason})" for r in detection.rejected]
        return CaptureFrontEnd(capture.id, detection.observations, cloud, valid, timings, rejected)


def run_front_end(session: Session, config: PipelineConfig, progress: Progress, executor: Executor | None = None) -> FrontEnd:
    """Every capture through a ``FrontEndWorker``, on ``executor`` (default: ``config.workers`` forked processes)."""
    n = len(session.captures)
    executor = executor or LocalExecutor(config.workers)
    with progress.stage("front-end: QR codes and clouds", total=n) as advance:
        results = executor.map(FrontEndWorker(session, config), range(n), on_done=advance)
    return {r.capture_id: r for r in results}


def empty_depth_captures(session: Session, front: FrontEnd) -> list[int]:
    """Captures whose depth image is all zeros; raises when that is every capture."""
    empty = [cid for cid, fe in front.items() if fe.valid_depth_fraction == 0.0]
    if len(empty) == len(front):
        raise InputError(session.root / "captures.csv", "every depth image of the session is empty (all zeros)")
    return empty
