"""Stage 1, the front-end: per capture, decode and locate QR codes and prepare a small cloud.

Runs on an executor (``config.workers`` local processes, or Ray tasks); the full-resolution
images are not kept: what fusion needs of them (means of s x s pixel blocks:
``backend.fusion_frame``) is, so fusion does not read and decode them again. The state a
worker needs (session, config, the cache context) lives in a
``FrontEndWorker`` object, handed to each process. Each capture's result is kept in the
front-end cache (``front_end_cache``) as soon as it is done, keyed by its image bytes, the
camera, the front-end configuration and the code version, so a rerun reads it back instead.

Errors: a worker's ``InputError`` reaches the caller as it was raised (it pickles); a local
worker that dies (``BrokenProcessPool``) is not an answer, so the captures are finished in
this process (those already done come back from the cache), which raises the real error if
there is one. Ctrl-C reaches only this process (``workers.process_pool``).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field

import numpy as np

from posegraph_map.config import PipelineConfig
from posegraph_map.datatypes import QRObservation
from posegraph_map.errors import InputError
from posegraph_map.executors import Executor, default_local_executor
from posegraph_map.front_end_cache import FrontEndCache, code_version
from posegraph_map.progress import Progress
from posegraph_map.session import Session

log = logging.getLogger(__name__)


@dataclass
class CaptureFrontEnd:
    """What the front-end keeps of one capture (small: no full-resolution image)."""

    capture_id: int
    observations: list[QRObservation]
    cloud: object | None  # clouds.PreparedCloud, None when the depth image is empty
    valid_depth_fraction: float
    timings: dict[str, float]
    qr_rejected: list[str] = field(default_factory=list)
    from_cache: bool = False  # read back from the front-end cache (timings: reading and hashing only)
    fusion_frame: object | None = None  # backend.fusion_frame.FusionFrame: the images fusion integrates (None: read them again)


FrontEnd = dict[int, CaptureFrontEnd]
"""The front-end of a session: capture id -> what was kept of it."""


def cache_context(session: Session, config: PipelineConfig) -> str:
    """Everything besides the images that decides a front-end result: camera, QR and cloud settings, code version."""
    return json.dumps(
        {"camera": dataclasses.asdict(session.camera), "qr": config.qr.model_dump(mode="json"),
         "clouds": config.clouds.model_dump(mode="json"), "fusion": config.fusion.model_dump(mode="json"),
         "code": code_version(("stages/front_end.py", "backend/fusion_frame.py", "depth_codes.py"))},
        sort_keys=True, default=str,
    )


def front_end_cache(config: PipelineConfig) -> FrontEndCache | None:
    """The configured cache (None when ``cache.enabled`` is off)."""
    c = config.cache
    return FrontEndCache(c.folder, c.max_size_mb) if c.enabled else None


@dataclass(frozen=True)
class FrontEndWorker:
    """Turns one capture (by its index in ``session.captures``) into a ``CaptureFrontEnd``."""

    session: Session
    config: PipelineConfig
    cache_context: str | None = None  # None: no cache

    def __call__(self, capture_index: int) -> CaptureFrontEnd:
        session = self.session
        capture = session.captures[capture_index]
        t0 = time.perf_counter()
        color_bytes, depth_bytes = session.read_image_bytes(capture)
        cache = front_end_cache(self.config) if self.cache_context is not None else None
        key = None
        if cache is not None:
            key = cache.key(capture.id, color_bytes, depth_bytes, self.cache_context)
            cached = cache.load(key)
            if cached is not None:
                timings = {"read_s": time.perf_counter() - t0, "qr_s": 0.0, "cloud_s": 0.0, "fusion_frame_s": 0.0}
                return dataclasses.replace(cached, timings=timings, from_cache=True)
        result = self._compute(capture, color_bytes, depth_bytes, t0)
        if cache is not None:
            cache.store(key, result)
        return result

    def _compute(self, capture, color_bytes: bytes, depth_bytes: bytes, t0: float) -> CaptureFrontEnd:
        from posegraph_map.backend.fusion_frame import fusion_frame
        from posegraph_map.clouds.prepare import prepare_cloud
        from posegraph_map.qr.detect import detect_codes

        from posegraph_map.depth_codes import as_depth_codes, depth_code_histogram

        session, cfg = self.session, self.config
        color, depth = session.decode_images(capture, color_bytes, depth_bytes)
        t_read = time.perf_counter() - t0
        depth = as_depth_codes(depth)
        histogram = depth_code_histogram(depth)  # one pass for the cloud's and the fusion frame's median depths
        valid = float(depth.size - histogram[0]) / depth.size
        detection = detect_codes(color, session.camera, depth if valid > 0 else None, capture.id, cfg.qr)
        t1 = time.perf_counter()
        cloud = None
        if valid > 0:
            cloud = prepare_cloud(depth, session.camera, color, cfg.clouds, histogram)
            if len(cloud) == 0:
                cloud = None
        t2 = time.perf_counter()
        frame = fusion_frame(color, depth, session.camera, cfg.fusion, histogram)  # fusion integrates it: no second decode
        timings = {"read_s": t_read, "qr_s": detection.timings.get("total", 0.0), "cloud_s": t2 - t1,
                   "fusion_frame_s": time.perf_counter() - t2}
        rejected = [f"{r.text!r} ({r.reason})" for r in detection.rejected]
        return CaptureFrontEnd(capture.id, detection.observations, cloud, valid, timings, rejected, fusion_frame=frame)


def run_front_end(
    session: Session, config: PipelineConfig, progress: Progress, executor: Executor | None = None, alongside=None,
) -> FrontEnd:
    """Every capture through a ``FrontEndWorker``, on ``executor`` (default: ``config.workers`` forked processes, this
    process alone beside a running Ray driver: ``executors.default_local_executor``, as the graph stage and the report);
    ``alongside()`` runs in this process meanwhile (``Executor.map``: the later stages' imports)."""
    n = len(session.captures)
    executor = executor or default_local_executor(config.workers)
    cache = front_end_cache(config)
    worker = FrontEndWorker(session, config, cache_context(session, config) if cache is not None else None)
    with progress.stage("front-end: QR codes and clouds", total=n) as advance:
        try:
            # one capture a task: the last worker to finish waits for one capture, not for a chunk of several
            results = executor.map(worker, range(n), chunksize=1, on_done=advance, alongside=alongside)
        except BrokenProcessPool:
            log.warning("a front-end worker process died; finishing the captures in this process")
            results = [worker(k) for k in range(n)]
    if cache is not None:
        removed = cache.evict()
        if removed:
            log.info("front-end cache over %g MB: removed %d least recently used entries", config.cache.max_size_mb, removed)
    return {r.capture_id: r for r in results}


def cache_summary(config: PipelineConfig, front: FrontEnd) -> dict:
    """report.json's ``cache``: whether the front-end cache was used, and its hits and misses."""
    if not config.cache.enabled:
        return {"enabled": False}
    hits = sum(fe.from_cache for fe in front.values())
    return {"enabled": True, "hits": hits, "misses": len(front) - hits}


def empty_depth_captures(session: Session, front: FrontEnd) -> list[int]:
    """Captures whose depth image is all zeros; raises when that is every capture."""
    empty = [cid for cid, fe in front.items() if fe.valid_depth_fraction == 0.0]
    if len(empty) == len(front):
        raise InputError(session.root / "captures.csv", "every depth image of the session is empty (all zeros)")
    return empty
