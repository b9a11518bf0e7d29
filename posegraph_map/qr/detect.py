"""QR front-end pipeline: decode every code in a capture, refine corners, locate in 3D.

Stages (each timed, each can be switched off in ``QRConfig.decode``):

1. ``zxing``: zxing-cpp on the full image. Invalid results (finder patterns found, not
   decoded) become recovery candidates.
2. ``mask_retry``: every decoded code is painted white and zxing-cpp runs again (a code
   next to another is often missed while both are there), also with the GlobalHistogram
   binarizer; small images are also tried upscaled 2x.
3. ``opencv``: OpenCV's QRCodeDetectorAruco runs once on the masked image (its areas far from
   any dark structure flattened first: ``opencv_decoder.featureless_flattened``).
4. ``candidates``: quads located but not decoded (zxing-cpp's invalid results and every
   OpenCV quad) are cropped, rectified to a square, denoised and upscaled, then decoded by
   zxing-cpp again; corners map back through the homography. Then OpenCV's own texts are
   added, only where no zxing result lies, so OpenCV never overrides zxing's text.

Then the corners are refined (``corners``), implausible quads dropped, and with depth each
code is located in 3D (``locate``).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from posegraph_map.datatypes import CameraIntrinsics, QRObservation
import posegraph_map.qr.opencv_decoder as opencv_decoder
import posegraph_map.qr.zxing_decoder as zxing_decoder
from posegraph_map.qr.config import DecodeConfig, QRConfig
from posegraph_map.qr.corners import is_convex, quad_area_px, quad_center, quads_overlap, refine_corners_by_edges
from posegraph_map.qr.locate import locate_code

logger = logging.getLogger(__name__)


@dataclass
class Code2D:
    """A decoded code in the image, before 3D localisation."""

    text: str
    corners_px: np.ndarray  # 4x2, TL TR BR BL, pixel-centre convention
    decoder: str  # which path decoded it, e.g. 'zxing', 'zxing-masked', 'zxing-rectified', 'opencv'
    version: int | None = None
    raw_corners_px: np.ndarray | None = None  # as the decoder gave them (converted to pixel-centre)


@dataclass
class Rejected:
    text: str
    corners_px: np.ndarray
    decoder: str
    reason: str


@dataclass
class DetectionResult:
    """What ``detect_codes`` found in one capture.

    ``observations`` has one entry per accepted code (``decoder`` says which path decoded
    it); without intrinsics their ``ray_camera`` is NaN. ``timings`` holds seconds per
    stage and ``total``.
    """

    capture_id: int
    observations: list[QRObservation]
    codes: list[Code2D]
    timings: dict[str, float]
    rejected: list[Rejected] = field(default_factory=list)

    @property
    def decoders(self) -> dict[str, str]:
        """text -> decoder path of every accepted code."""
        return {o.text: o.decoder for o in self.observations}


def to_gray(color: np.ndarray) -> np.ndarray:
    """uint8 grayscale from an RGB, RGBA or grayscale image (uint8 or uint16)."""
    image = np.asarray(color)
    if image.dtype == np.uint16:
        image = (image >> 8).astype(np.uint8)
    elif image.dtype != np.uint8:
        image = np.clip(image, 0, 255).astype(np.uint8)
    if image.ndim == 2:
        return image
    if image.ndim == 3 and image.shape[2] == 1:
        return image[..., 0]
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    if image.ndim == 3 and image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_RGBA2GRAY)
    raise ValueError(f"expected an HxW, HxWx3 or HxWx4 image, got shape {image.shape}")


class _Collector:
    """Decoded codes so far; a new result is only added where no accepted code lies."""

    def __init__(self) -> None:
        self.codes: list[Code2D] = []
        self.candidates: list[np.ndarray] = []

    def add(self, text: str, corners: np.ndarray, decoder: str, version: int | None) -> bool:
        for code in self.codes:
            if quads_overlap(code.corners_px, corners):
                if code.text != text:
                    logger.info("%s read %r where %s read %r: kept %s", decoder, text, code.decoder, code.text, code.decoder)
                return False
        self.codes.append(Code2D(text, np.asarray(corners, float), decoder, version, np.asarray(corners, float)))
        return True

    def add_candidate(self, corners: np.ndarray) -> None:
        corners = np.asarray(corners, float)
        if not is_convex(corners) or quad_area_px(corners) < 64:
            return
        if any(quads_overlap(c.corners_px, corners) for c in self.codes):
            return
        if any(quads_overlap(c, corners, 0.6) for c in self.candidates):
            return
        self.candidates.append(corners)


def _grown(corners: np.ndarray, fraction: float) -> np.ndarray:
    centre = quad_center(corners)
    return centre + (corners - centre) * (1.0 + 2.0 * fraction)


def _masked(gray: np.ndarray, codes: list[Code2D], grow: float) -> np.ndarray:
    out = gray.copy()
    for code in codes:
        cv2.fillConvexPoly(out, np.round(_grown(code.corners_px, grow)).astype(np.int32), 255)
    return out


def _zxing_pass(image: np.ndarray, found: _Collector, decoder: str, cfg: QRConfig, scale: float = 1.0, **kw) -> int:
    d = cfg.decode
    results = zxing_decoder.read_qr(
        image, text_mode=d.text_mode, try_rotate=d.try_rotate, try_downscale=d.try_downscale,
        try_invert=d.try_invert, return_errors=True, **kw,
    )
    added = 0
    for r in results:
        corners = (r.corners_px + 0.5) / scale - 0.5  # back to the capture's pixel-centre coordinates
        if r.valid:
            added += found.add(r.text, corners, decoder, r.version)
        else:
            found.add_candidate(corners)
    return added


def _rectify_and_decode(gray: np.ndarray, quad: np.ndarray, found: _Collector, cfg: QRConfig) -> bool:
    d = cfg.decode
    side = float(d.candidate_side_px)
    margin = d.candidate_margin * side
    full = int(round(side + 2 * margin))
    target = np.array([[margin, margin], [margin + side, margin], [margin + side, margin + side], [margin, margin + side]])
    # candidate corner order may be any rotation/handedness: zxing handles that, the homography just has to be consistent
    H = cv2.getPerspectiveTransform(quad.astype(np.float32), target.astype(np.float32))
    warped = cv2.warpPerspective(gray, H, (full, full), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
    H_inv = np.linalg.inv(H)
    variants = (
        ("plain", warped),
        ("denoised", cv2.GaussianBlur(warped, (0, 0), max(1.0, side / 150.0))),
        ("median", cv2.medianBlur(warped, 5)),
    )
    for name, image in variants:
        for binarizer in ("local-average", "global-histogram"):
            results = zxing_decoder.read_qr(
                image, binarizer=binarizer, text_mode=d.text_mode, try_rotate=True, try_downscale=True, try_invert=d.try_invert
            )
            for r in results:
                pts = cv2.perspectiveTransform(r.corners_px.reshape(-1, 1, 2), H_inv).reshape(4, 2)
                if found.add(r.text, pts, "zxing-rectified", r.version):
                    logger.debug("rectified candidate decoded (%s, %s)", name, binarizer)
                    return True
    return False


def _flatten(d: DecodeConfig, candidates: list[np.ndarray]) -> opencv_decoder.Flatten:
    """``opencv_flatten``'s settings; the margin at least 5 modules of the largest candidate quad zxing
    located (a side over 21 modules, the smallest version: the widest module it can have)."""
    margin = d.opencv_flat_margin_px
    for quad in candidates:
        side = max(float(np.linalg.norm(quad[i] - quad[(i + 1) % 4])) for i in range(4))
        if np.isfinite(side):
            margin = max(margin, int(np.ceil(5.0 * side / 21.0)))
    return opencv_decoder.Flatten(d.opencv_flat_contrast, margin, d.opencv_flat_noise_sigmas, d.opencv_flat_min_contrast)


def decode_image(gray: np.ndarray, config: QRConfig | None = None) -> tuple[list[Code2D], dict[str, float]]:
    """Stages 1-4 on a uint8 grayscale image: the decoded codes (raw corners) and timings."""
    cfg = config or QRConfig()
    d = cfg.decode
    timings: dict[str, float] = {}
    found = _Collector()

    t0 = time.perf_counter()
    _zxing_pass(gray, found, "zxing", cfg)
    timings["zxing"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    masked = gray
    if d.mask_and_retry:
        for _ in range(d.max_mask_rounds):
            if not found.codes:
                break
            masked = _masked(gray, found.codes, d.mask_grow)
            if _zxing_pass(masked, found, "zxing-masked", cfg) == 0:
                break
    if d.alt_binarizer:
        masked = _masked(gray, found.codes, d.mask_grow)
        _zxing_pass(masked, found, "zxing-global-histogram", cfg, binarizer="global-histogram")
    if d.upscale_small_image_px and max(gray.shape) < d.upscale_small_image_px:
        masked = _masked(gray, found.codes, d.mask_grow)
        up = cv2.resize(masked, None, fx=2.0, fy=2.0, interpolation=cv2.INTER_CUBIC)
        _zxing_pass(up, found, "zxing-upscaled", cfg, scale=2.0)
    timings["mask_retry"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    masked = _masked(gray, found.codes, d.mask_grow)
    # one OpenCV pass serves both: its undecoded quads are candidates, its texts the fallback
    flatten = _flatten(d, found.candidates) if d.opencv_flatten else None
    opencv_results = opencv_decoder.detect_and_decode(masked, flatten) if (d.opencv_candidates or d.opencv_fallback) else []
    timings["opencv"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    if d.recover_candidates:
        if d.opencv_candidates:
            for r in opencv_results:
                found.add_candidate(r.corners_px)
        for quad in list(found.candidates)[: d.max_candidates]:
            if not any(quads_overlap(c.corners_px, quad) for c in found.codes):
                _rectify_and_decode(gray, quad, found, cfg)
    if d.opencv_fallback:
        for r in opencv_results:
            if r.text:
                found.add(r.text, r.corners_px, "opencv", None)
    timings["candidates"] = time.perf_counter() - t0
    return found.codes, timings


def _plausibility_problem(corners: np.ndarray, cfg: QRConfig) -> str | None:
    p = cfg.plausibility
    if not np.all(np.isfinite(corners)):
        return "corners are not finite"
    if not is_convex(corners):
        return "quad is not convex"
    area = quad_area_px(corners)
    if area < p.min_area_px:
        return f"quad area {area:.0f} px^2 < {p.min_area_px:.0f}"
    sides = np.linalg.norm(np.roll(corners, -1, axis=0) - corners, axis=1)
    if sides.max() > p.max_side_ratio * sides.min():
        return f"side ratio {sides.max() / sides.min():.1f} > {p.max_side_ratio:.1f}"
    return None


def detect_codes(
    color_rgb: np.ndarray,
    intrinsics: CameraIntrinsics | None = None,
    depth: np.ndarray | None = None,
    capture_id: int = -1,
    config: QRConfig | None = None,
) -> DetectionResult:
    """Decode, refine and (with intrinsics and depth) locate every QR code in one capture.

    ``color_rgb`` is HxWx3 RGB (or grayscale) uint8; ``depth`` is uint16 HxW registered to
    the colour image, in units of ``intrinsics.depth_scale`` metres, 0 = no depth.
    """
    cfg = config or QRConfig()
    t_start = time.perf_counter()
    gray = to_gray(color_rgb)
    if depth is not None and depth.shape[:2] != gray.shape[:2]:
        raise ValueError(f"depth shape {depth.shape[:2]} differs from colour shape {gray.shape[:2]}")
    codes, timings = decode_image(gray, cfg)

    t0 = time.perf_counter()
    for code in codes:
        modules = 17 + 4 * code.version if code.version else None
        if cfg.corners.refinement == "edges":
            code.corners_px = refine_corners_by_edges(gray, code.corners_px, modules, gamma=cfg.corners.gamma)
    timings["corners"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    observations: list[QRObservation] = []
    accepted: list[Code2D] = []
    rejected: list[Rejected] = []
    for code in codes:
        problem = _plausibility_problem(code.corners_px, cfg)
        obs = None
        if problem is None:
            obs = _observation(code, intrinsics, depth, capture_id, cfg)
            if obs.size_m is not None and not (cfg.plausibility.min_side_m <= obs.size_m <= cfg.plausibility.max_side_m):
                problem = f"side {obs.size_m * 1000:.1f} mm outside {cfg.plausibility.min_side_m * 1000:.0f}-" \
                          f"{cfg.plausibility.max_side_m * 1000:.0f} mm"
        if problem is not None:
            logger.info("capture %d: rejected %r (%s): %s", capture_id, code.text, code.decoder, problem)
            rejected.append(Rejected(code.text, code.corners_px, code.decoder, problem))
            continue
        observations.append(obs)
        accepted.append(code)
    timings["locate"] = time.perf_counter() - t0
    timings["total"] = time.perf_counter() - t_start
    return DetectionResult(capture_id, observations, accepted, timings, rejected)


def _observation(
    code: Code2D, intrinsics: CameraIntrinsics | None, depth: np.ndarray | None, capture_id: int, cfg: QRConfig
) -> QRObservation:
    center = quad_center(code.corners_px)
    if intrinsics is None:
        return QRObservation(
            capture_id=capture_id, text=code.text, corners_px=code.corners_px, center_px=center,
            ray_camera=np.full(3, np.nan), bearing_only=True, decoder=code.decoder,
        )
    loc = locate_code(code.corners_px, center, intrinsics, depth, cfg.locate)
    return QRObservation(
        capture_id=capture_id,
        text=code.text,
        corners_px=code.corners_px,
        center_px=center,
        ray_camera=loc.ray_camera,
        bearing_only=loc.p_camera is None,
        p_camera=loc.p_camera,
        cov_p_camera=loc.cov_p_camera,
        normal_camera=loc.normal_camera,
        R_camera_code=loc.R_camera_code,
        size_m=loc.size_m,
        decoder=code.decoder,
        bearing_sigma_rad=loc.bearing_sigma_rad,
    )
