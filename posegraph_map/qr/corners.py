"""Quad geometry in the image: centre from the diagonals, plausibility, sub-pixel corners.

All coordinates are on OpenCV's pixel-centre convention. Corners are ordered top-left,
top-right, bottom-right, bottom-left in the code's own orientation.

Why edge fitting: zxing-cpp returns integer corners, and for version-1 codes (no alignment
pattern) its bottom-right corner is extrapolated from the finder patterns and can be
1.5-3 px off at 30-45 deg. The four outer edges of a QR code are straight lines in the
image (a homography keeps lines straight) and carry strong dark-to-light steps along the
finder patterns and every dark border module, so fitting a line to each edge and
intersecting neighbouring lines gives all four corners, the fourth included, to a fraction
of a pixel.
"""

from __future__ import annotations

import logging

import cv2
import numpy as np

logger = logging.getLogger(__name__)


def quad_center(corners_px: np.ndarray) -> np.ndarray:
    """Intersection of the diagonals TL-BR and TR-BL (the image of the code's centre)."""
    c = np.asarray(corners_px, dtype=float)
    point = _intersect(_line_through(c[0], c[2]), _line_through(c[1], c[3]))
    return c.mean(axis=0) if point is None else point


def quad_area_px(corners_px: np.ndarray) -> float:
    c = np.asarray(corners_px, dtype=float)
    x, y = c[:, 0], c[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def is_convex(corners_px: np.ndarray) -> bool:
    """True when the quad is strictly convex (all turns in the same direction)."""
    c = np.asarray(corners_px, dtype=float)
    edges = np.roll(c, -1, axis=0) - c
    cross = edges[:, 0] * np.roll(edges, -1, axis=0)[:, 1] - edges[:, 1] * np.roll(edges, -1, axis=0)[:, 0]
    return bool(np.all(cross > 0) or np.all(cross < 0))


def quads_overlap(a: np.ndarray, b: np.ndarray, min_iou: float = 0.3) -> bool:
    """True when two quads are the same code: intersection over union at least ``min_iou``.

    A small code printed inside a large one (qrcode-2/16 of zxing's set) has a small IoU and
    stays a separate code.
    """
    a32, b32 = np.asarray(a, np.float32), np.asarray(b, np.float32)
    if not (is_convex(a) and is_convex(b)):
        return bool(np.linalg.norm(quad_center(a) - quad_center(b)) < 0.25 * np.sqrt(max(quad_area_px(a), 1.0)))
    inter, _ = cv2.intersectConvexConvex(a32, b32)
    union = quad_area_px(a) + quad_area_px(b) - inter
    return union > 0 and inter / union >= min_iou


def _line_through(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Homogeneous line (a, b, c) with a x + b y + c = 0 through two points."""
    return np.cross([p[0], p[1], 1.0], [q[0], q[1], 1.0])


def _intersect(l1: np.ndarray, l2: np.ndarray) -> np.ndarray | None:
    x = np.cross(l1, l2)
    if abs(x[2]) < 1e-12:
        return None
    return x[:2] / x[2]


def _sample(image: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Bilinear samples of a float image at float pixel-centre coordinates (...x2), edges clamped.

    Done in numpy: cv2.remap quantises positions to 1/32 px, whose steps make ripples in a
    profile's derivative that pull the sub-pixel peak.
    """
    h, w = image.shape
    x = np.clip(pts[..., 0], 0.0, w - 1.000001)
    y = np.clip(pts[..., 1], 0.0, h - 1.000001)
    x0 = np.floor(x).astype(np.intp)
    y0 = np.floor(y).astype(np.intp)
    fx, fy = x - x0, y - y0
    top = image[y0, x0] * (1 - fx) + image[y0, x0 + 1] * fx
    bottom = image[y0 + 1, x0] * (1 - fx) + image[y0 + 1, x0 + 1] * fx
    return top * (1 - fy) + bottom * fy


def _edge_points(
    image: np.ndarray, a: np.ndarray, b: np.ndarray, outward: np.ndarray, search_px: float, polarity: float,
    window_px: float = 1.25,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sub-pixel positions of the dark-inside/light-outside step nearest to the line a-b.

    Returns (points Nx2, strength N, t N) for samples along the side.
    """
    length = float(np.linalg.norm(b - a))
    n_samples = int(np.clip(length / 1.0, 8, 160))
    t = np.linspace(0.03, 0.97, n_samples)
    base = a[None, :] + t[:, None] * (b - a)[None, :]
    step = 0.25
    s = np.arange(-search_px, search_px + step / 2, step)
    pts = base[:, None, :] + s[None, :, None] * outward[None, None, :]
    profile = _sample(image, pts) * polarity
    deriv = np.gradient(profile, step, axis=1)
    # a bilinear profile's derivative is piecewise constant (flat over each pixel): smooth it
    # over one pixel so the peak search lands in the middle of the steepest pixel, not at its end
    box = int(round(1.0 / step)) | 1
    padded = np.pad(deriv, ((0, 0), (box // 2, box // 2)), mode="edge")
    csum = np.concatenate([np.zeros((len(deriv), 1)), np.cumsum(padded, axis=1)], axis=1)
    deriv_peak = (csum[:, box:] - csum[:, :-box]) / box
    # a local maximum nearest to s = 0 among the strong ones
    strong = deriv_peak > 0.35 * np.maximum(np.percentile(deriv_peak.max(axis=1), 80), 1e-6)
    peak = np.zeros_like(strong)
    dp = deriv_peak
    peak[:, 1:-1] = (dp[:, 1:-1] >= dp[:, :-2]) & (dp[:, 1:-1] > dp[:, 2:]) & strong[:, 1:-1]
    dist = np.where(peak, np.abs(s)[None, :], np.inf)
    idx = np.argmin(dist, axis=1)
    found = np.isfinite(dist[np.arange(len(t)), idx])
    # sub-pixel: centroid of the gradient within +-window_px of the peak (a bilinear profile's
    # derivative is piecewise constant, so a parabola through the peak samples is meaningless);
    # the centroid is exact when the window holds the whole blurred step
    rows = np.arange(len(t))
    half = int(round(window_px / step))
    window = np.arange(-half, half + 1)
    cols = np.clip(idx[:, None] + window[None, :], 0, len(s) - 1)
    weights = np.clip(deriv[rows[:, None], cols], 0.0, None)
    y1 = deriv[rows, idx]
    total = weights.sum(axis=1)
    offset = np.where(total > 0, (weights * s[cols]).sum(axis=1) / np.where(total > 0, total, 1.0), s[idx])
    points = base + offset[:, None] * outward[None, :]
    return points[found], y1[found], t[found]


def _fit_line(points: np.ndarray, weights: np.ndarray) -> np.ndarray | None:
    """Weighted total-least-squares line (a, b, c), a^2 + b^2 = 1."""
    if len(points) < 2 or weights.sum() <= 0:
        return None
    w = weights / weights.sum()
    mean = (w[:, None] * points).sum(axis=0)
    d = points - mean
    cov = (w[:, None, None] * d[:, :, None] * d[:, None, :]).sum(axis=0)
    _, vecs = np.linalg.eigh(cov)
    normal = vecs[:, 0]
    return np.array([normal[0], normal[1], -float(normal @ mean)])


def refine_corners_by_edges(
    gray: np.ndarray,
    corners_px: np.ndarray,
    modules: int | None = None,
    max_shift_px: float | None = None,
    gamma: float = 2.2,
) -> np.ndarray:
    """Refine a QR quad by fitting its four outer edges; returns 4x2 (unchanged on failure).

    ``modules`` is the number of modules per side (17 + 4 * version) when known; it sets
    the search width (a fraction of a module, so the step to the next module inwards is not
    taken for the edge) and which stretches of the edges are finder patterns.
    ``gamma``: the image is linearised as (I / 255) ** gamma first: optics blur linear light,
    so only there is a blurred step symmetric about the true edge (on a gamma-encoded image
    the steepest point moves 0.2-0.3 px towards the light side at 0.6 px blur, and every
    code looks bigger). 1.0 = use the intensities as they are.
    """
    c = np.asarray(corners_px, dtype=float)
    if not is_convex(c):
        return c
    # work on a blurred crop around the quad (blurring the whole capture per code is slow)
    pad = 0.25 * float(np.ptp(c, axis=0).max()) + 8.0
    x0, y0 = np.maximum(np.floor(c.min(axis=0) - pad).astype(int), 0)
    x1, y1 = np.minimum(np.ceil(c.max(axis=0) + pad).astype(int), np.array(gray.shape[1::-1]) - 1)
    if x1 - x0 < 8 or y1 - y0 < 8:
        return c
    offset = np.array([x0, y0], dtype=float)
    crop = gray[y0 : y1 + 1, x0 : x1 + 1].astype(np.float32)
    if gamma != 1.0:
        crop = 255.0 * (crop / 255.0) ** gamma
    image = cv2.GaussianBlur(crop, (0, 0), 0.5)
    c = c - offset
    side_px = float(np.mean(np.linalg.norm(np.roll(c, -1, axis=0) - c, axis=1)))
    n_mod = modules if modules else 25
    module_px = side_px / n_mod
    if max_shift_px is None:
        max_shift_px = max(2.0, 1.0 * module_px)
    centre = c.mean(axis=0)
    orientation = np.sign((c[1] - c[0])[0] * (c[3] - c[0])[1] - (c[1] - c[0])[1] * (c[3] - c[0])[0]) or 1.0
    lines = []
    current = c.copy()
    for side in range(4):
        a, b = current[side], current[(side + 1) % 4]
        d = (b - a) / max(np.linalg.norm(b - a), 1e-9)
        outward = np.array([d[1], -d[0]]) * orientation
        if np.dot(outward, (a + b) / 2 - centre) < 0:
            outward = -outward
        # the finder patterns make the stretch next to TL, TR and BL trustworthy
        finder_t = min(7.0 / n_mod, 0.45)
        trusted_start = side in (0, 3)  # TL->TR starts at TL; BL->TL starts at BL
        trusted_end = side in (0, 1)  # TL->TR ends at TR; TR->BR starts at TR
        line = None
        search = min(max(1.5, 0.6 * module_px) + 1.0, 5.0)  # decoder corners are within a few px
        window = float(np.clip(0.45 * module_px, 1.25, 3.0))
        for iteration in range(2):
            pts, strength, t = _edge_points(image, a, b, outward, search, polarity=1.0, window_px=window)
            if len(pts) < 6:
                break
            w = np.ones(len(pts))
            if line is None:
                seed = np.zeros(len(pts), dtype=bool)
                if trusted_start:
                    seed |= t < finder_t
                if trusted_end:
                    seed |= t > 1.0 - finder_t
                if side == 1:  # TR->BR: only the TR end is a finder
                    seed = t < finder_t
                if side == 2:  # BR->BL: only the BL end is a finder
                    seed = t > 1.0 - finder_t
                if seed.sum() >= 4:
                    line = _fit_line(pts[seed], w[seed])
                else:
                    line = _fit_line(pts, w)
            if line is None:
                break
            for _ in range(3):
                resid = np.abs(pts @ line[:2] + line[2])
                inlier = resid < max(0.35, 0.15 * module_px) * (3 - iteration)
                if inlier.sum() < 6:
                    break
                line = _fit_line(pts[inlier], w[inlier])
            # move the endpoints onto the new line for the next, narrower search
            a = _project_to_line(a, line)
            b = _project_to_line(b, line)
            search = max(1.0, 0.4 * module_px)
        if line is None:
            return c + offset
        lines.append(line)
    refined = np.empty_like(c)
    for k in range(4):
        p = _intersect(lines[(k - 1) % 4], lines[k])
        if p is None:
            return c + offset
        refined[k] = p
    shift = np.linalg.norm(refined - c, axis=1)
    limit = np.array([max_shift_px, max_shift_px, max(max_shift_px, 0.12 * side_px), max_shift_px])
    if np.any(shift > limit) or not is_convex(refined):
        logger.debug("edge refinement rejected (shifts %s px)", np.round(shift, 2))
        return c + offset
    return refined + offset


def _project_to_line(p: np.ndarray, line: np.ndarray) -> np.ndarray:
    return p - (p @ line[:2] + line[2]) * line[:2]
