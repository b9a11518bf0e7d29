"""The one module that owns OpenCV's QR detectors (the fallback decoder and candidate finder).

OpenCV's corners are on its own pixel-centre convention already. ``QRCodeDetectorAruco``
finds finder patterns more robustly than zxing-cpp on some blurred or tilted views, so it
serves two roles: proposing candidate quads for the recovery path, and decoding on its
own where zxing-cpp found nothing.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np

logger = logging.getLogger(__name__)


@dataclass
class OpenCvResult:
    """One quad OpenCV found; ``text`` is empty when it was located but not decoded."""

    text: str
    corners_px: np.ndarray  # 4x2 float64, pixel-centre convention


def _quads(points: np.ndarray | None) -> list[np.ndarray]:
    if points is None:
        return []
    pts = np.asarray(points, dtype=float).reshape(-1, 4, 2)
    return [q for q in pts if np.all(np.isfinite(q))]


def detect_quads(gray: np.ndarray) -> list[np.ndarray]:
    """Candidate QR quads (4x2 each) without decoding."""
    ok, points = cv2.QRCodeDetectorAruco().detectMulti(gray)  # built per call (0.02 ms): no per-process cache
    return _quads(points) if ok else []


def detect_and_decode(gray: np.ndarray) -> list[OpenCvResult]:
    """Every QR code OpenCV's Aruco-based detector locates, decoded where it can."""
    try:
        ok, texts, points, _ = cv2.QRCodeDetectorAruco().detectAndDecodeMulti(gray)
    except cv2.error as err:  # OpenCV raises on some malformed symbols instead of skipping them
        logger.debug("OpenCV detectAndDecodeMulti failed: %s", err)
        return []
    if not ok:
        return []
    quads = _quads(points)
    return [OpenCvResult(text=str(t), corners_px=q) for t, q in zip(texts, quads, strict=False)]
