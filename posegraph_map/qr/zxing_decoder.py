"""The one module that owns zxing-cpp: decode QR codes in a grayscale numpy image.

zxing-cpp reports integer corners on the pixel-edge convention (pixel (0, 0) spans
[0, 1) x [0, 1)); everything leaving this module is on OpenCV's pixel-centre convention
(pixel (0, 0) centred at (0, 0)), i.e. zxing's coordinates minus 0.5.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
import zxingcpp

logger = logging.getLogger(__name__)

ZXING_TO_OPENCV_PX = -0.5  # pixel-edge -> pixel-centre convention

_BINARIZERS = {
    "local-average": zxingcpp.Binarizer.LocalAverage,
    "global-histogram": zxingcpp.Binarizer.GlobalHistogram,
    "fixed-threshold": zxingcpp.Binarizer.FixedThreshold,
}
_TEXT_MODES = {"plain": zxingcpp.TextMode.Plain, "hri": zxingcpp.TextMode.HRI, "escaped": zxingcpp.TextMode.Escaped}


@dataclass
class ZxingResult:
    """One symbol zxing-cpp located; ``valid`` False means located but not decoded."""

    text: str
    corners_px: np.ndarray  # 4x2 float64, TL TR BR BL in the code's orientation, pixel-centre
    valid: bool
    error: str = ""
    version: int | None = None  # QR version (1..40), modules per side = 17 + 4 * version
    ec_level: str = ""
    extra: dict = field(default_factory=dict)


def _corners(barcode: zxingcpp.Barcode) -> np.ndarray:
    pos = barcode.position
    pts = [pos.top_left, pos.top_right, pos.bottom_right, pos.bottom_left]
    return np.array([[p.x, p.y] for p in pts], dtype=float) + ZXING_TO_OPENCV_PX


def _version(extra: dict) -> int | None:
    try:
        return int(extra.get("Version"))
    except (TypeError, ValueError):
        return None


def read_qr(
    gray: np.ndarray,
    *,
    binarizer: str = "local-average",
    try_rotate: bool = True,
    try_downscale: bool = True,
    try_invert: bool = True,
    text_mode: str = "plain",
    return_errors: bool = False,
    is_pure: bool = False,
) -> list[ZxingResult]:
    """Every QR code zxing-cpp finds in a uint8 HxW image (invalid ones only if asked)."""
    if gray.ndim != 2 or gray.dtype != np.uint8:
        raise ValueError(f"read_qr needs a uint8 HxW image, got {gray.dtype} {gray.shape}")
    barcodes = zxingcpp.read_barcodes(
        np.ascontiguousarray(gray),
        formats=zxingcpp.BarcodeFormat.QRCode,
        try_rotate=try_rotate,
        try_downscale=try_downscale,
        try_invert=try_invert,
        text_mode=_TEXT_MODES[text_mode],
        binarizer=_BINARIZERS[binarizer],
        is_pure=is_pure,
        return_errors=return_errors,
    )
    results = []
    for b in barcodes:
        extra = dict(b.extra) if isinstance(b.extra, dict) else {}
        results.append(
            ZxingResult(
                text=b.text if b.valid else "",
                corners_px=_corners(b),
                valid=bool(b.valid),
                error="" if b.valid else str(b.error),
                version=_version(extra),
                ec_level=str(b.ec_level),
                extra=extra,
            )
        )
    return results


def render_qr_modules(text: str, ec_level: str = "M") -> np.ndarray:
    """The module matrix of ``text`` as a QR code: bool HxW, True = dark, no quiet zone.

    For building synthetic test images and simulated walls.
    """
    barcode = zxingcpp.create_barcode(text, zxingcpp.BarcodeFormat.QRCode, ec_level=ec_level)
    image = np.asarray(barcode.to_image(scale=1, add_quiet_zones=False))
    if image.ndim == 3:
        image = image[..., 0]
    return image < 128
