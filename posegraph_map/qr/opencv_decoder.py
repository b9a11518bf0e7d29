"""The one module that owns OpenCV's QR detectors (the fallback decoder and candidate finder).

OpenCV's corners are on its own pixel-centre convention already. ``QRCodeDetectorAruco``
finds finder patterns more robustly than zxing-cpp on some blurred or tilted views, so it
serves two roles: proposing candidate quads for the recovery path, and decoding on its
own where zxing-cpp found nothing.

Its detector thresholds the image at three window sizes (3, 13, 23 px, 7 grey levels below the
window's mean) and traces every contour: on a noisy plain wall that is tens of thousands of
noise specks per image, most of its time. ``featureless_flattened`` replaces the areas far from
any dark structure (no pixel there is much darker than its surroundings: no QR module can lie in
them) by their blur, where the threshold finds nothing; the structure and a margin wider than the
largest window around it keep their pixels, so the detector sees the same contours there
(``detect_and_decode(..., flatten=...)``; same quads and texts on every capture of paper, faults
and large: ``tests/test_qr_flatten.py``).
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


@dataclass(frozen=True)
class Flatten:
    """Where ``featureless_flattened`` keeps the image: within ``margin_px`` of a pixel ``contrast``
    grey levels darker (3x3 mean) than the 31x31 mean around it."""

    contrast: int = 30
    margin_px: int = 64


def featureless_flattened(gray: np.ndarray, flatten: Flatten) -> np.ndarray | None:
    """``gray`` with every pixel farther than ``margin_px`` from dark structure replaced by a 63x63 blur
    (None when there is no dark structure at all: a blank image, where the detector finds nothing)."""
    smooth = cv2.blur(gray, (3, 3))
    dark = cv2.blur(smooth, (31, 31)).astype(np.int16) - smooth > flatten.contrast
    if not dark.any():
        return None
    side = 2 * flatten.margin_px + 1
    keep = cv2.dilate(dark.view(np.uint8), cv2.getStructuringElement(cv2.MORPH_RECT, (side, side))).view(bool)
    return np.where(keep, gray, cv2.blur(gray, (63, 63)))


def detect_and_decode(gray: np.ndarray, flatten: Flatten | None = None) -> list[OpenCvResult]:
    """Every QR code OpenCV's Aruco-based detector locates, decoded where it can (``flatten``: first
    ``featureless_flattened``, the same result in a fifth of the time; see the module docstring)."""
    if flatten is not None:
        flat = featureless_flattened(gray, flatten)
        if flat is None:
            return []
        gray = flat
    try:
        ok, texts, points, _ = cv2.QRCodeDetectorAruco().detectAndDecodeMulti(gray)
    except cv2.error as err:  # OpenCV raises on some malformed symbols instead of skipping them
        logger.debug("OpenCV detectAndDecodeMulti failed: %s", err)
        return []
    if not ok:
        return []
    quads = _quads(points)
    return [OpenCvResult(text=str(t), corners_px=q) for t, q in zip(texts, quads, strict=False)]
