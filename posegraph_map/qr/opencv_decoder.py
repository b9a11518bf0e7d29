"""The one module that owns OpenCV's QR detectors (the fallback decoder and candidate finder).

OpenCV's corners are on its own pixel-centre convention already. ``QRCodeDetectorAruco``
finds finder patterns more robustly than zxing-cpp on some blurred or tilted views, so it
serves two roles: proposing candidate quads for the recovery path, and decoding on its
own where zxing-cpp found nothing.

Its detector thresholds the image at three window sizes (3, 13, 23 px, 7 grey levels below the
window's mean) and traces every contour: on a noisy plain wall that is tens of thousands of
noise specks per image, most of its time. ``featureless_flattened`` replaces the areas far from
any dark structure (no pixel there is darker than its surroundings by 5 times the image's own
noise, 8-30 grey levels: on a quiet image a grey code is kept) by their blur, where the threshold finds nothing; the structure and a margin wider than the
largest window around it keep their pixels, so the detector sees the same contours there
(``detect_and_decode(..., flatten=...)``; same quads and texts on every capture of paper, faults
and large: ``tests/test_qr_flatten.py``; on ZXing's low-contrast photos: ``tests/test_qr_contrast.py``).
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
    """Where ``featureless_flattened`` keeps the image: within ``margin_px`` of a pixel darker (3x3 mean)
    than the 31x31 mean around it by ``noise_sigmas`` times the image's own pixel noise, at least
    ``min_contrast`` and at most ``contrast`` grey levels."""

    contrast: int = 30
    margin_px: int = 64
    noise_sigmas: float = 5.0
    min_contrast: int = 8


def pixel_noise_sigma(gray: np.ndarray, smooth: np.ndarray | None = None) -> float:
    """A robust estimate of the per-pixel noise (grey levels) from the plainest part of the image: the 3x3
    mean minus the pixel (every 4th row and column), its median absolute value in 32x32 px tiles, the
    10th percentile of the tiles (a code's module edges fill the tiles it covers, not the plain surface
    around it), scaled to a Gaussian sigma (for i.i.d. noise that difference has 0.943 sigma:
    sqrt((8/9)^2 + 8/81))."""
    if smooth is None:
        smooth = cv2.blur(gray, (3, 3))
    diff = np.abs(smooth[::4, ::4].astype(np.int16) - gray[::4, ::4])
    ty, tx = diff.shape[0] // 8, diff.shape[1] // 8
    if ty == 0 or tx == 0:
        tiles = diff.reshape(1, -1)
    else:
        tiles = diff[: ty * 8, : tx * 8].reshape(ty, 8, tx, 8).swapaxes(1, 2).reshape(ty * tx, 64)
    if tiles.size == 0:
        return 0.0
    mad = float(np.percentile(np.median(tiles, axis=1), 10))
    return 1.4826 * mad / 0.943


def dark_contrast(gray: np.ndarray, flatten: Flatten, smooth: np.ndarray | None = None) -> int:
    """The grey levels below its 31x31 mean that make a pixel (3x3 mean) dark structure for ``gray``."""
    scaled = flatten.noise_sigmas * pixel_noise_sigma(gray, smooth)
    return int(round(min(float(flatten.contrast), max(float(flatten.min_contrast), scaled))))


def featureless_flattened(gray: np.ndarray, flatten: Flatten) -> np.ndarray | None:
    """``gray`` with every pixel farther than ``margin_px`` from dark structure (``dark_contrast``)
    replaced by a 63x63 blur (None when there is no dark structure at all)."""
    smooth = cv2.blur(gray, (3, 3))
    contrast = dark_contrast(gray, flatten, smooth)
    dark = cv2.blur(smooth, (31, 31)).astype(np.int16) - smooth > contrast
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
        if flat is None:  # nothing as dark as OpenCV's own threshold needs (the codes zxing read are masked out)
            return []
        gray = flat
    try:
        ok, texts, points, _ = cv2.QRCodeDetectorAruco().detectAndDecodeMulti(gray)
    except (cv2.error, UnicodeDecodeError) as err:  # OpenCV raises on some malformed symbols instead of
        # skipping them; its binding raises UnicodeDecodeError on a payload that is not UTF-8
        logger.debug("OpenCV detectAndDecodeMulti failed: %s", err)
        return []
    if not ok:
        return []
    quads = _quads(points)
    return [OpenCvResult(text=str(t), corners_px=q) for t, q in zip(texts, quads, strict=False)]
