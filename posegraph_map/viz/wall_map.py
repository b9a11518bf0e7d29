"""The wall map: the fused cloud unrolled into a picture, every QR code drawn and labelled.

World z is up. The wall's footprint in the horizontal plane is fitted as a smooth curve
(principal direction of the points, then binned medians of the perpendicular offset
along it, smoothed), so flat, curved, concave and convex walls all
unroll, as long as the footprint is a function of the position along its principal
direction (an arc up to about 150 degrees; not a closed ring). A point maps to

    u = arc length along the curve (metres, 0 at the left end as seen by the viewer)
    v = z (height, metres)
    w = signed distance from the curve, positive towards the viewer (metres)

and the picture is an orthographic view of (u, v) at a stated scale (mm per pixel), each
pixel showing the point nearest to the curve (a z-buffer on |w|), small holes filled.
Pixel coordinates follow OpenCV (pixel (0, 0)'s centre at 0, 0; column right, row down).
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

log = logging.getLogger(__name__)

BACKGROUND_RGB = (236, 236, 236)
CODE_RGB = (255, 0, 255)  # magenta square around each code
CODE_OUTLINE_RGB = (0, 0, 0)
ORIGIN_RGB = (0, 90, 255)
TEXT_RGB = (0, 0, 0)
LABEL_BG_RGB = (255, 255, 255)
FONT = cv2.FONT_HERSHEY_SIMPLEX
NICE_MANTISSAS = (1.0, 1.25, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0, 6.0, 8.0)
TARGET_SIZE_PX = 1800
MIN_CODE_HALF_PX = 4
MARGIN_LEFT_PX, MARGIN_RIGHT_PX, MARGIN_TOP_PX, MARGIN_BOTTOM_PX = 70, 40, 90, 100
MAX_FIT_POINTS = 50_000
EXTENT_TRIM_PERCENT = 0.05


@dataclass(frozen=True)
class WallCode:
    """A QR code to draw: its text, centre in the world frame (metres) and side length (metres)."""

    text: str
    p_world: np.ndarray
    size_m: float


@dataclass(frozen=True)
class WallMark:
    """A scan-plan advice marker: where on the wall (world metres) one more shot or code would help, and why."""

    p_world: np.ndarray
    label: str


@dataclass(frozen=True)
class WallCurve:
    """The wall's footprint: a smooth curve in the xy plane, sampled uniformly in arc length.

    ``u_at_s_m`` tabulates arc length against the coordinate ``s`` along the footprint's
    principal axis (through ``axis_origin_xy`` along ``axis_xy``, uniform grid from
    ``s0_m`` in steps of ``ds_m``): it gives the first guess of a point's foot on the curve.
    """

    xy: np.ndarray  # Kx2 samples, metres, uniform in arc length
    tangent: np.ndarray  # Kx2 unit, direction of increasing u (the viewer's right)
    normal: np.ndarray  # Kx2 unit, towards the viewer
    du_m: float  # arc length between samples
    axis_origin_xy: np.ndarray  # 2
    axis_xy: np.ndarray  # 2, unit
    s0_m: float
    ds_m: float
    u_at_s_m: np.ndarray  # arc length at s0 + i * ds

    @property
    def length_m(self) -> float:
        return float(self.du_m * (len(self.xy) - 1))

    @property
    def u_m(self) -> np.ndarray:
        return self.du_m * np.arange(len(self.xy))

    def project(self, p_world: np.ndarray, iterations: int = 2) -> np.ndarray:
        """Nx3 world points -> Nx3 (u, v, w): arc length, height, signed offset towards the viewer.

        The foot of each point on the curve is found by Newton steps on u from the guess
        the principal axis gives, with table look-ups only (O(N), no search); beyond the
        curve's ends u and w continue along the end tangent.
        """
        p = np.atleast_2d(np.asarray(p_world, dtype=float))
        xy = p[:, :2]
        i = ((xy - self.axis_origin_xy) @ self.axis_xy - self.s0_m) / self.ds_m
        i = np.clip(i, 0.0, len(self.u_at_s_m) - 1.0)
        i0 = np.minimum(i.astype(np.int64), len(self.u_at_s_m) - 2)
        frac = i - i0
        u = (1.0 - frac) * self.u_at_s_m[i0] + frac * self.u_at_s_m[i0 + 1]
        last = len(self.xy) - 1
        for _ in range(iterations + 1):
            k = np.clip(np.rint(u / self.du_m), 0, last).astype(np.int64)
            d = xy - self.xy[k]
            u = k * self.du_m + np.einsum("ij,ij->i", d, self.tangent[k])  # exact on the local tangent
        w = np.einsum("ij,ij->i", d, self.normal[k])
        return np.stack([u, p[:, 2], w], axis=1)


@dataclass(frozen=True)
class DrawnCode:
    """Where a code went on the map."""

    text: str
    p_world: np.ndarray  # 3
    size_m: float
    uvw_m: np.ndarray  # 3: u, v, w
    pixel: np.ndarray  # 2: column, row of the square's centre (OpenCV convention)
    half_size_px: float  # half side of the drawn square


@dataclass
class WallMapInfo:
    """The scale and the mapping of a rendered wall map (see ``world_to_pixel``)."""

    path: Path
    mm_per_px: float
    width_px: int
    height_px: int
    curve: WallCurve
    u_left_m: float  # u at column ``left_px``
    v_top_m: float  # v (height) at row ``top_px``
    left_px: int
    top_px: int
    codes: list[DrawnCode] = field(default_factory=list)
    origin_uvw_m: np.ndarray | None = None
    origin_pixel: np.ndarray | None = None
    origin_on_map: bool = True
    points_drawn: int = 0

    def world_to_uvw(self, p_world: np.ndarray) -> np.ndarray:
        """Nx3 world points -> Nx3 (u, v, w) in metres."""
        return self.curve.project(p_world)

    def uv_to_pixel(self, uv_m: np.ndarray) -> np.ndarray:
        """Nx2 (u, v) metres -> Nx2 (column, row) pixels."""
        uv = np.atleast_2d(np.asarray(uv_m, dtype=float))
        px_per_m = 1000.0 / self.mm_per_px
        return np.stack(
            [self.left_px + (uv[:, 0] - self.u_left_m) * px_per_m, self.top_px + (self.v_top_m - uv[:, 1]) * px_per_m],
            axis=1,
        )

    def world_to_pixel(self, p_world: np.ndarray) -> np.ndarray:
        """Nx3 world points -> Nx2 (column, row) pixels of the unrolled map."""
        return self.uv_to_pixel(self.world_to_uvw(p_world)[:, :2])


# -- the curve --------------------------------------------------------------------------


def fit_wall_curve(
    points_world: np.ndarray,
    viewpoint_world: np.ndarray | None = None,
    bin_m: float | None = None,
    smooth_bins: int = 5,
    sample_m: float = 0.002,
    seed: int = 0,
) -> WallCurve:
    """Fit the wall's footprint (Nx3 points, z up) as a smooth curve parametrised by arc length.

    ``viewpoint_world`` (e.g. the mean camera position, or the start zone) says which side
    the wall is seen from: u grows to the viewer's right and w towards the viewer. Without
    it the side is the one the footprint's bulge faces away from (the concave side).
    """
    xy = np.asarray(points_world, dtype=float).reshape(-1, 3)[:, :2]
    xy = xy[np.all(np.isfinite(xy), axis=1)]
    if len(xy) < 2:
        raise ValueError(f"fit_wall_curve needs at least 2 points, got {len(xy)}")
    if len(xy) > MAX_FIT_POINTS:
        xy = xy[np.random.default_rng(seed).choice(len(xy), MAX_FIT_POINTS, replace=False)]
    centre = xy.mean(axis=0)
    eigval, eigvec = np.linalg.eigh(np.cov((xy - centre).T) if len(xy) > 2 else np.eye(2))
    d = eigvec[:, int(np.argmax(eigval))]
    n = np.array([-d[1], d[0]])
    s = (xy - centre) @ d
    t = (xy - centre) @ n
    s_lo, s_hi = float(s.min()), float(s.max())
    span = max(s_hi - s_lo, 1e-6)
    bin_m = bin_m or max(span / 120.0, 0.01)
    n_bins = max(1, int(math.ceil(span / bin_m)))
    edges = np.linspace(s_lo, s_hi, n_bins + 1)
    which = np.clip(np.searchsorted(edges, s, side="right") - 1, 0, n_bins - 1)
    centres = 0.5 * (edges[:-1] + edges[1:])
    medians = np.full(n_bins, np.nan)
    knot_s = np.full(n_bins, np.nan)
    order = np.argsort(which, kind="stable")
    splits = np.searchsorted(which[order], np.arange(n_bins + 1))
    for b in range(n_bins):
        members = order[splits[b] : splits[b + 1]]
        if len(members) >= 3 or (len(members) and len(xy) < 3 * n_bins):
            # The median offset belongs to the median position, not to the bin's centre: on a
            # steep stretch the two differ by slope x (half a bin).
            medians[b], knot_s[b] = np.median(t[members]), np.median(s[members])
    valid = np.isfinite(medians)
    if valid.sum() < 2:  # a straight segment through the points
        centres, medians = np.array([s_lo, s_hi]), np.array([np.median(t)] * 2)
    else:
        medians = np.interp(centres, knot_s[valid], medians[valid])
        medians = _moving_average(medians, smooth_bins)
        if len(centres) >= 2:  # continue the end slopes out to the extreme points (half a bin)
            slope_lo = (medians[1] - medians[0]) / (centres[1] - centres[0])
            slope_hi = (medians[-1] - medians[-2]) / (centres[-1] - centres[-2])
            centres = np.concatenate([[s_lo], centres, [s_hi]])
            medians = np.concatenate([[medians[0] - slope_lo * (centres[1] - s_lo)], medians,
                                      [medians[-1] + slope_hi * (s_hi - centres[-2])]])
    n_samples = int(np.clip(span / sample_m, 200, 20_000))
    s_dense = np.linspace(s_lo, s_hi, n_samples)
    t_dense = np.interp(s_dense, centres, medians)
    # A box filter one bin wide turns the piecewise-linear medians into a curve with a
    # continuous tangent (a quadratic-spline-like smoothing), no scipy needed.
    t_dense = _moving_average(t_dense, int(round(bin_m / (span / (n_samples - 1)))))
    curve_xy = centre + s_dense[:, None] * d + t_dense[:, None] * n
    if _viewer_is_behind(curve_xy, _normals(curve_xy), viewpoint_world):
        curve_xy, s_dense = curve_xy[::-1].copy(), s_dense[::-1].copy()
    u_raw = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(curve_xy, axis=0), axis=1))])
    u_uniform = np.linspace(0.0, u_raw[-1], n_samples)
    xy_uniform = np.stack([np.interp(u_uniform, u_raw, curve_xy[:, 0]), np.interp(u_uniform, u_raw, curve_xy[:, 1])], 1)
    tangent = _tangents(xy_uniform)
    normal = np.stack([tangent[:, 1], -tangent[:, 0]], axis=1)
    increasing = s_dense[0] <= s_dense[-1]
    u_at_s = u_raw if increasing else u_raw[::-1].copy()
    return WallCurve(
        xy=xy_uniform, tangent=tangent, normal=normal, du_m=float(u_uniform[1] - u_uniform[0]),
        axis_origin_xy=centre, axis_xy=d, s0_m=s_lo, ds_m=float(s_dense[1] - s_dense[0]) if increasing
        else float(s_dense[0] - s_dense[1]), u_at_s_m=u_at_s,
    )


def _tangents(xy: np.ndarray) -> np.ndarray:
    tangent = np.gradient(xy, axis=0)
    return tangent / np.linalg.norm(tangent, axis=1, keepdims=True)


def _normals(xy: np.ndarray) -> np.ndarray:
    """Unit normals towards the viewer: the viewer's right is z x n, so n = tangent x z = (t_y, -t_x)."""
    tangent = _tangents(xy)
    return np.stack([tangent[:, 1], -tangent[:, 0]], axis=1)


def _moving_average(values: np.ndarray, window: int) -> np.ndarray:
    window = int(window)
    if window <= 1 or len(values) < 3:
        return values
    window = min(window | 1, (len(values) // 2) * 2 - 1 or 1)  # odd, not longer than the data
    pad = window // 2
    padded = np.pad(values, pad, mode="reflect", reflect_type="odd")  # keeps slope at the ends
    return np.convolve(padded, np.ones(window) / window, mode="valid")


def _viewer_is_behind(curve_xy: np.ndarray, normal: np.ndarray, viewpoint_world: np.ndarray | None) -> bool:
    if viewpoint_world is not None:
        vp = np.asarray(viewpoint_world, dtype=float).reshape(-1)[:2]
        k = int(np.argmin(np.linalg.norm(curve_xy - vp, axis=1)))
        offset = float((vp - curve_xy[k]) @ normal[k])
        if abs(offset) > 1e-3:
            return offset < 0
    # No usable viewpoint: look from the concave side (where the chord's midpoint is).
    chord_mid = 0.5 * (curve_xy[0] + curve_xy[-1])
    k = len(curve_xy) // 2
    return float((chord_mid - curve_xy[k]) @ normal[k]) < -1e-6


# -- rendering --------------------------------------------------------------------------


def nice_mm_per_px(extent_m: float, target_px: int = TARGET_SIZE_PX) -> float:
    """A round scale (1, 1.25, 1.5, 2, 2.5, 3, 4, 5, 6, 8 x 10^k mm/px) putting extent near target_px."""
    ideal = max(extent_m, 1e-3) * 1000.0 / target_px
    exponent = math.floor(math.log10(ideal))
    candidates = [m * 10.0**e for e in (exponent - 1, exponent, exponent + 1) for m in NICE_MANTISSAS]
    return min(candidates, key=lambda c: abs(math.log(c / ideal)))


def render_wall_map(
    points_world: np.ndarray,
    colors_rgb: np.ndarray,
    codes: Sequence[WallCode],
    out_png: Path,
    mm_per_px: float | None = None,
    origin_world: Sequence[float] = (0.0, 0.0, 0.0),
    viewpoint_world: np.ndarray | None = None,
    title: str = "posegraph-map wall map",
    max_offset_m: float = 0.25,
    fill_holes_m: float = 0.02,
    marks: Sequence[WallMark] = (),
) -> WallMapInfo:
    """Render the unrolled wall to ``out_png`` (written atomically) and return its mapping.

    ``points_world`` Nx3 and ``colors_rgb`` Nx3 (uint8, or floats in [0, 1]) are the fused
    map; points farther than ``max_offset_m`` from the wall's curve are left out. The scale
    is ``mm_per_px`` or, when None, a round value that makes the larger side of the wall
    about 1800 px. ``viewpoint_world`` (default: ``origin_world``, the start zone) says
    which side the wall is seen from. Holes up to ``fill_holes_m`` across are filled
    (the outline of the wall does not grow).
    """
    out_png = Path(out_png)
    points = np.asarray(points_world, dtype=float).reshape(-1, 3)
    colors = _as_uint8_rgb(colors_rgb, len(points))
    finite = np.all(np.isfinite(points), axis=1)
    points, colors = points[finite], colors[finite]
    code_p = np.array([np.asarray(c.p_world, dtype=float).reshape(3) for c in codes]).reshape(-1, 3)
    origin = np.asarray(origin_world, dtype=float).reshape(3)
    fit_input = points if len(points) >= 10 else np.vstack([points, code_p])
    if len(fit_input) < 2:
        raise ValueError(f"render_wall_map: no points to map ({len(points)} points, {len(code_p)} codes)")
    curve = fit_wall_curve(fit_input, viewpoint_world=origin if viewpoint_world is None else viewpoint_world)

    uvw = curve.project(points) if len(points) else np.zeros((0, 3))
    keep = np.abs(uvw[:, 2]) <= max_offset_m
    uvw, colors = uvw[keep], colors[keep]
    code_uvw = curve.project(code_p) if len(code_p) else np.zeros((0, 3))
    origin_uvw = curve.project(origin[None])[0]

    if len(uvw) == 0 and len(code_uvw) == 0:
        raise ValueError("render_wall_map: no points near the wall and no codes to draw")
    # The extent trims 0.05 % of the points at each side: stray points must not stretch the
    # picture (on a uniform cloud this trims about 2 mm of a 4 m wall).
    extent_uv = np.vstack([np.percentile(uvw[:, :2], [EXTENT_TRIM_PERCENT, 100 - EXTENT_TRIM_PERCENT], axis=0)
                           if len(uvw) >= 1000 else uvw[:, :2], code_uvw[:, :2]])
    lo, hi = extent_uv.min(axis=0), extent_uv.max(axis=0)
    near = np.all(origin_uvw[:2] >= lo - 0.5) and np.all(origin_uvw[:2] <= hi + 0.5)
    if near:  # the start zone is close: include it in the picture
        lo, hi = np.minimum(lo, origin_uvw[:2]), np.maximum(hi, origin_uvw[:2])
    pad = 0.02 * float(np.max(hi - lo)) + 0.01
    lo, hi = lo - pad, hi + pad
    if mm_per_px is None:
        mm_per_px = nice_mm_per_px(float(np.max(hi - lo)))
    if mm_per_px <= 0:
        raise ValueError(f"mm_per_px must be positive, got {mm_per_px}")
    px_per_m = 1000.0 / mm_per_px
    wall_w = int(math.ceil((hi[0] - lo[0]) * px_per_m)) + 1
    wall_h = int(math.ceil((hi[1] - lo[1]) * px_per_m)) + 1
    if wall_w * wall_h > 60e6:
        raise ValueError(f"wall map of {wall_w}x{wall_h} px at {mm_per_px} mm/px is too large: choose a coarser scale")
    width, height = MARGIN_LEFT_PX + wall_w + MARGIN_RIGHT_PX, MARGIN_TOP_PX + wall_h + MARGIN_BOTTOM_PX
    info = WallMapInfo(
        path=out_png, mm_per_px=float(mm_per_px), width_px=width, height_px=height, curve=curve,
        u_left_m=float(lo[0]), v_top_m=float(hi[1]), left_px=MARGIN_LEFT_PX, top_px=MARGIN_TOP_PX,
    )

    image = np.empty((height, width, 3), np.uint8)
    image[:] = BACKGROUND_RGB
    info.points_drawn = _splat(image, info, uvw, colors, fill_px=int(round(fill_holes_m * px_per_m)),
                               wall_box=(MARGIN_LEFT_PX, MARGIN_TOP_PX, wall_w, wall_h))
    font_scale = float(np.clip(width / 3600.0, 0.45, 0.9))
    _draw_axes(image, info, lo, hi, font_scale)
    _draw_scale_bar(image, info, float(hi[0] - lo[0]), font_scale)
    info.codes = [_locate_code(info, code, uvw_c) for code, uvw_c in zip(codes, code_uvw)]
    taken = [_draw_square(image, code) for code in info.codes]  # labels keep off squares and each other
    origin_label = _draw_origin(image, info, origin, origin_uvw, taken)
    for code in info.codes:
        _draw_code_label(image, code, font_scale, taken)
    origin_label(font_scale)
    for code in info.codes:  # squares stay on top of any label that had to overlap one
        _draw_square(image, code)
    for mark in marks:
        _draw_mark(image, info, mark, font_scale)
    _draw_title(image, info, title, len(codes), font_scale)
    _write_png_atomic(out_png, image)
    log.info("wall map %s: %dx%d px at %.3g mm/px, %d codes", out_png, width, height, mm_per_px, len(codes))
    return info


def _as_uint8_rgb(colors_rgb: np.ndarray, n: int) -> np.ndarray:
    colors = np.asarray(colors_rgb).reshape(-1, 3) if n else np.zeros((0, 3), np.uint8)
    if len(colors) != n:
        raise ValueError(f"{n} points but {len(colors)} colours")
    if colors.dtype != np.uint8:
        scale = 255.0 if colors.size and float(np.nanmax(colors)) <= 1.0 else 1.0
        colors = np.clip(np.nan_to_num(colors.astype(float)) * scale, 0, 255).astype(np.uint8)
    return colors


def _splat(image: np.ndarray, info: WallMapInfo, uvw: np.ndarray, colors: np.ndarray, fill_px: int,
           wall_box: tuple[int, int, int, int]) -> int:
    """Z-buffer the points into ``image`` (nearest to the curve wins), then fill small holes."""
    if len(uvw) == 0:
        return 0
    x0, y0, w, h = wall_box
    px = np.rint(info.uv_to_pixel(uvw[:, :2])).astype(np.int64) - [x0, y0]
    inside = (px[:, 0] >= 0) & (px[:, 0] < w) & (px[:, 1] >= 0) & (px[:, 1] < h)
    px, colors, depth = px[inside], colors[inside], np.abs(uvw[inside, 2])
    if len(px) == 0:
        return 0
    # One sort on (pixel, quantised |w|): the first entry of each pixel is nearest to the curve.
    depth_q = np.minimum(depth / max(float(depth.max()), 1e-9) * 65535.0, 65535.0).astype(np.int64)
    order = np.argsort((px[:, 1] * w + px[:, 0]) * 65536 + depth_q)
    flat = (px[order, 1] * w + px[order, 0])
    first = np.flatnonzero(np.diff(flat, prepend=-1))
    pixel_ids = flat[first]
    wall = np.zeros((h * w, 3), np.uint8)
    mask = np.zeros(h * w, np.uint8)
    wall[pixel_ids] = colors[order[first]]
    mask[pixel_ids] = 255
    wall, mask = wall.reshape(h, w, 3), mask.reshape(h, w)
    filled, valid = _fill_holes(wall, mask, fill_px)
    cv2.copyTo(filled, cv2.bitwise_and(valid, _reach_mask(mask, fill_px)), image[y0 : y0 + h, x0 : x0 + w])
    return int(len(pixel_ids))


def _reach_mask(mask: np.ndarray, fill_px: int) -> np.ndarray:
    """Pixels inside gaps up to about fill_px across (uint8 0/255): a morphological closing,
    so holes are filled but the wall's outline does not grow."""
    if fill_px <= 1:
        return mask
    size = fill_px | 1
    kernel = cv2.getStructuringElement(cv2.MORPH_RECT, (size, size))
    return cv2.morphologyEx(mask, cv2.MORPH_CLOSE, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=0)


def _fill_holes(wall: np.ndarray, mask: np.ndarray, fill_px: int) -> tuple[np.ndarray, np.ndarray]:
    """Push-pull fill: empty pixels take the mean colour of the finest coarser level with data.

    Returns the filled image and the mask (uint8 0/255) of pixels that got a colour. The
    full-resolution work is one float conversion and a few resizes; the averaging happens
    on the 1/4, 1/16, ... sized levels. ``_reach_mask`` then limits the fill to holes up
    to about ``fill_px`` across.
    """
    levels = int(math.ceil(math.log2(fill_px))) + 1 if fill_px >= 1 else 0
    if levels == 0 or min(mask.shape) < 4:
        return wall, mask
    h, w = mask.shape
    sums, weights = [], []
    half = ((w + 1) // 2, (h + 1) // 2)
    color = cv2.resize(wall.astype(np.float32), half, interpolation=cv2.INTER_AREA)  # float: uint8 rounding
    weight = cv2.resize(mask.astype(np.float32) / 255.0, half, interpolation=cv2.INTER_AREA)  # would bias edges
    sums.append(color)
    weights.append(weight)
    for _ in range(levels - 1):  # push: premultiplied colour and weight, averaged 2x2
        if min(weight.shape) < 2:
            break
        size = ((weight.shape[1] + 1) // 2, (weight.shape[0] + 1) // 2)
        color = cv2.resize(color, size, interpolation=cv2.INTER_AREA)
        weight = cv2.resize(weight, size, interpolation=cv2.INTER_AREA)
        sums.append(color)
        weights.append(weight)
    mean, valid = None, None
    for color, weight in zip(reversed(sums), reversed(weights)):  # pull: coarse fills the gaps of fine
        has_data = weight > 1e-6
        level_mean = color / np.maximum(weight, 1e-6)[:, :, None]
        if mean is not None:
            size = (weight.shape[1], weight.shape[0])
            up = cv2.resize(mean, size, interpolation=cv2.INTER_NEAREST)
            level_mean = np.where(has_data[:, :, None], level_mean, up)
            has_data |= cv2.resize(valid, size, interpolation=cv2.INTER_NEAREST) > 0
        mean, valid = level_mean, has_data.astype(np.uint8)
    out = cv2.resize(np.clip(np.rint(mean), 0, 255).astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST)
    valid_full = cv2.resize(valid, (w, h), interpolation=cv2.INTER_NEAREST) * np.uint8(255)
    cv2.copyTo(wall, mask, out)  # drawn points keep their own colour
    return out, cv2.bitwise_or(valid_full, mask)


def _text(image: np.ndarray, text: str, org: tuple[int, int], scale: float, color=TEXT_RGB, thickness: int = 1) -> None:
    cv2.putText(image, _ascii(text), org, FONT, scale, color, thickness, cv2.LINE_AA)


def _ascii(text: str) -> str:
    return "".join(ch if 32 <= ord(ch) < 127 else "?" for ch in str(text))


def _text_size(text: str, scale: float, thickness: int = 1) -> tuple[int, int, int]:
    (w, h), baseline = cv2.getTextSize(_ascii(text), FONT, scale, thickness)
    return w, h, baseline


def _nice_step(span_m: float, target_count: int) -> float:
    raw = max(span_m, 1e-6) / target_count
    exponent = math.floor(math.log10(raw))
    for m in (1.0, 2.0, 5.0, 10.0):
        if m * 10.0**exponent >= raw:
            return m * 10.0**exponent
    return 10.0 ** (exponent + 1)


def _draw_axes(image: np.ndarray, info: WallMapInfo, lo: np.ndarray, hi: np.ndarray, scale: float) -> None:
    """Ticks along u (bottom) and v (left) in the margins, labelled in metres."""
    bottom = info.height_px - MARGIN_BOTTOM_PX
    small = scale * 0.8
    step = _nice_step(float(max(hi - lo)), 10)
    for u in np.arange(math.ceil(lo[0] / step) * step, hi[0] + 1e-9, step):
        col = int(round(info.uv_to_pixel([[u, 0.0]])[0, 0]))
        cv2.line(image, (col, bottom), (col, bottom + 6), TEXT_RGB, 1)
        label = f"{u:.2f}".rstrip("0").rstrip(".")
        tw, th, _ = _text_size(label, small)
        _text(image, label, (col - tw // 2, bottom + 8 + th), small)
    for v in np.arange(math.ceil(lo[1] / step) * step, hi[1] + 1e-9, step):
        row = int(round(info.uv_to_pixel([[0.0, v]])[0, 1]))
        cv2.line(image, (MARGIN_LEFT_PX - 6, row), (MARGIN_LEFT_PX, row), TEXT_RGB, 1)
        label = f"{v:.2f}".rstrip("0").rstrip(".")
        tw, th, _ = _text_size(label, small)
        _text(image, label, (MARGIN_LEFT_PX - 9 - tw, row + th // 2), small)
    _text(image, "u (m, along the wall)", (info.width_px // 2 - 60, bottom + 8 + 2 * _text_size("0", small)[1] + 6), small)
    _text(image, "z (m)", (8, MARGIN_TOP_PX - 8), small)


def _draw_scale_bar(image: np.ndarray, info: WallMapInfo, width_m: float, scale: float) -> None:
    length_m = _nice_step(width_m, 5)
    length_px = int(round(length_m * 1000.0 / info.mm_per_px))
    x0, y0 = MARGIN_LEFT_PX, info.height_px - 28
    segments = 4
    for i in range(segments):
        xa = x0 + i * length_px // segments
        xb = x0 + (i + 1) * length_px // segments
        cv2.rectangle(image, (xa, y0 - 6), (xb, y0), (0, 0, 0) if i % 2 == 0 else (255, 255, 255), -1)
    cv2.rectangle(image, (x0, y0 - 6), (x0 + length_px, y0), (0, 0, 0), 1)
    label = f"{length_m * 100:.3g} cm" if length_m < 1 else f"{length_m:.3g} m"
    _text(image, f"scale bar {label}  ({info.mm_per_px:.3g} mm per pixel)", (x0 + length_px + 10, y0), scale * 0.85)


def _locate_code(info: WallMapInfo, code: WallCode, uvw: np.ndarray) -> DrawnCode:
    centre = info.uv_to_pixel(uvw[None, :2])[0]
    half = max(0.5 * float(code.size_m) * 1000.0 / info.mm_per_px, MIN_CODE_HALF_PX)
    p = np.asarray(code.p_world, dtype=float).reshape(3)
    return DrawnCode(code.text, p, float(code.size_m), np.asarray(uvw, dtype=float), centre, half)


def _square_corners(code: DrawnCode) -> tuple[tuple[int, int], tuple[int, int]]:
    c = np.rint(code.pixel).astype(int)
    h = int(round(code.half_size_px))
    return (int(c[0] - h), int(c[1] - h)), (int(c[0] + h), int(c[1] + h))


def _draw_square(image: np.ndarray, code: DrawnCode) -> tuple[int, int, int, int]:
    """The code's square (magenta on a black outline); returns the box it covers."""
    top_left, bottom_right = _square_corners(code)
    cv2.rectangle(image, top_left, bottom_right, CODE_OUTLINE_RGB, 4)
    cv2.rectangle(image, top_left, bottom_right, CODE_RGB, 2)
    side = bottom_right[0] - top_left[0]
    return top_left[0] - 2, top_left[1] - 2, side + 5, side + 5


def _draw_code_label(image: np.ndarray, code: DrawnCode, scale: float, taken: list[tuple[int, int, int, int]]) -> None:
    p = code.p_world
    text = code.text if len(code.text) <= 28 else code.text[:25] + "..."
    lines = [text, f"({p[0]:.3f}, {p[1]:.3f}, {p[2]:.3f}) m"]
    c = np.rint(code.pixel).astype(int)
    _place_label(image, lines, (int(c[0]), int(c[1])), int(round(code.half_size_px)), scale, taken)


def _place_label(image: np.ndarray, lines: list[str], anchor: tuple[int, int], clearance: int, scale: float,
                 taken: list[tuple[int, int, int, int]]) -> None:
    """A white box with the lines, beside the anchor where it overlaps no earlier label."""
    sizes = [_text_size(line, scale) for line in lines]
    line_h = max(s[1] + s[2] for s in sizes) + 3
    box_w = max(s[0] for s in sizes) + 8
    box_h = line_h * len(lines) + 4
    ax, ay = anchor
    gap = clearance + 6
    candidates = [(ax + gap, ay - box_h // 2), (ax - gap - box_w, ay - box_h // 2), (ax - box_w // 2, ay + gap),
                  (ax - box_w // 2, ay - gap - box_h)]
    for shift in range(1, 8):
        candidates.append((ax + gap, ay - box_h // 2 + shift * (box_h + 2)))
        candidates.append((ax + gap, ay - box_h // 2 - shift * (box_h + 2)))
    height, width = image.shape[:2]

    def fits(x: int, y: int) -> bool:
        return 0 <= x <= width - box_w and 0 <= y <= height - box_h

    def clamp(x: int, y: int) -> tuple[int, int]:
        return int(np.clip(x, 0, max(width - box_w, 0))), int(np.clip(y, 0, max(height - box_h, 0)))

    free = [(x, y) for x, y in candidates if fits(x, y) and not any(_overlaps((x, y, box_w, box_h), t) for t in taken)]
    chosen = free[0] if free else clamp(*candidates[0])
    x, y = chosen
    taken.append((x, y, box_w, box_h))
    cv2.rectangle(image, (x, y), (x + box_w, y + box_h), LABEL_BG_RGB, -1)
    cv2.rectangle(image, (x, y), (x + box_w, y + box_h), (120, 120, 120), 1)
    for i, line in enumerate(lines):
        _text(image, line, (x + 4, y + 2 + (i + 1) * line_h - sizes[i][2] - 1), scale)


def _overlaps(a: tuple[int, int, int, int], b: tuple[int, int, int, int]) -> bool:
    return a[0] < b[0] + b[2] and b[0] < a[0] + a[2] and a[1] < b[1] + b[3] and b[1] < a[1] + a[3]


def _draw_origin(image: np.ndarray, info: WallMapInfo, origin: np.ndarray, origin_uvw: np.ndarray,
                 taken: list[tuple[int, int, int, int]]):
    """Mark the start zone (clamped to the picture's edge when outside); returns its label drawer."""
    pixel = info.uv_to_pixel(origin_uvw[None, :2])[0]
    info.origin_uvw_m, info.origin_pixel = np.asarray(origin_uvw, dtype=float), pixel
    height, width = image.shape[:2]
    info.origin_on_map = bool(0 <= pixel[0] < width and 0 <= pixel[1] < height)
    cx, cy = (int(v) for v in np.clip(np.rint(pixel), [0, 0], [width - 1, height - 1]))
    cv2.circle(image, (cx, cy), 10, ORIGIN_RGB, 2, cv2.LINE_AA)
    cv2.line(image, (cx - 14, cy), (cx + 14, cy), ORIGIN_RGB, 2)
    cv2.line(image, (cx, cy - 14), (cx, cy + 14), ORIGIN_RGB, 2)
    taken.append((cx - 15, cy - 15, 31, 31))
    lines = [f"start zone ({origin[0]:g}, {origin[1]:g}, {origin[2]:g})",
             f"at u {origin_uvw[0]:.3f} m, z {origin_uvw[1]:.3f} m"]
    if abs(origin_uvw[2]) > 0.01:
        lines.append(f"{abs(origin_uvw[2]):.3f} m {'in front of' if origin_uvw[2] > 0 else 'behind'} the wall")
    if not info.origin_on_map:
        lines.append("(outside the map: drawn at its edge)")

    def draw_label(scale: float) -> None:
        _place_label(image, lines, (cx, cy), 14, scale, taken)

    return draw_label


MARK_RGB = (220, 30, 30)


def _draw_mark(image: np.ndarray, info: WallMapInfo, mark: WallMark, scale: float) -> None:
    """A red ring with a cross at the advised place and its label (scan-plan advice)."""
    uvw = info.curve.project(np.asarray(mark.p_world, float).reshape(1, 3))[0]
    x, y = (int(round(c)) for c in info.uv_to_pixel(uvw[None, :2])[0])
    r = max(12, int(round(0.12 * 1000.0 / info.mm_per_px)))
    cv2.circle(image, (x, y), r, MARK_RGB, 3, cv2.LINE_AA)
    cv2.line(image, (x - r, y), (x + r, y), MARK_RGB, 2, cv2.LINE_AA)
    cv2.line(image, (x, y - r), (x, y + r), MARK_RGB, 2, cv2.LINE_AA)
    _text(image, mark.label, (x - r, y - r - 6), scale, color=MARK_RGB, thickness=2)


def _draw_title(image: np.ndarray, info: WallMapInfo, title: str, n_codes: int, scale: float) -> None:
    _text(image, title, (MARGIN_LEFT_PX, 30), scale * 1.3, thickness=2)
    subtitle = (
        f"wall unrolled along its footprint: u = arc length {info.curve.length_m:.2f} m, v = height z;  "
        f"scale {info.mm_per_px:.3g} mm per pixel;  {n_codes} QR codes, centres in world metres"
    )
    _text(image, subtitle, (MARGIN_LEFT_PX, 58), scale * 0.9)


def _write_png_atomic(out_png: Path, image_rgb: np.ndarray) -> None:
    png_options = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_SUB]  # fast
    ok, data = cv2.imencode(".png", cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR), png_options)
    if not ok:
        raise OSError(f"{out_png}: PNG encoding failed")
    out_png.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_png.with_name(f".{out_png.name}.{os.getpid()}.tmp")
    try:
        tmp.write_bytes(data.tobytes())
        os.replace(tmp, out_png)
    finally:
        if tmp.exists():
            tmp.unlink()
