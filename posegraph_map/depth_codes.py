"""16-bit depth images in their own integer codes: range masks and medians without a float image.

A depth pixel holds a code d (0 = no depth) standing for d * depth_scale metres. Range tests
on metres become integer code ranges, found once per image (exactly as the float test
``min_m <= d * depth_scale <= max_m`` decides each code), so masks are one ``cv2.inRange``
and medians come from a histogram of the codes instead of a sort of a float copy.
"""

from __future__ import annotations

import numpy as np

MAX_CODE = 65535


def depth_code_range(depth_scale: float, min_m: float, max_m: float) -> tuple[int, int]:
    """The codes 1 <= d <= 65535 with min_m <= d * depth_scale <= max_m, as (lo, hi); hi < lo when none."""
    lo = max(1, int(np.ceil(min_m / depth_scale - 1e-9)))
    hi = min(MAX_CODE, int(np.floor(max_m / depth_scale + 1e-9)))
    while lo > 1 and (lo - 1) * depth_scale >= min_m:
        lo -= 1
    while lo <= hi and lo * depth_scale < min_m:
        lo += 1
    while hi < MAX_CODE and (hi + 1) * depth_scale <= max_m:
        hi += 1
    while hi >= lo and hi * depth_scale > max_m:
        hi -= 1
    return lo, hi


def as_depth_codes(depth: np.ndarray) -> np.ndarray:
    """The image as contiguous uint16 codes (other integer types clipped to 0..65535)."""
    depth = np.asarray(depth)
    if depth.dtype != np.uint16:
        depth = np.clip(depth, 0, MAX_CODE).astype(np.uint16)
    return np.ascontiguousarray(depth)


def in_range_mask(depth: np.ndarray, depth_scale: float, min_m: float, max_m: float) -> np.ndarray:
    """Boolean mask of the pixels with depth (code > 0) within [min_m, max_m] metres."""
    import cv2

    lo, hi = depth_code_range(depth_scale, min_m, max_m)
    if hi < lo:
        return np.zeros(np.shape(depth), bool)
    return cv2.inRange(as_depth_codes(depth), lo, hi) > 0


def depth_code_histogram(depth: np.ndarray) -> np.ndarray:
    """How many pixels hold each code 0..65535 (to share between the medians and quantiles of one image)."""
    return np.bincount(as_depth_codes(depth).ravel(), minlength=MAX_CODE + 1)


def _in_range_histogram(depth, depth_scale: float, min_m: float, max_m: float, histogram):
    """``(lo, hist, n)``: the first in-range code, the histogram of the in-range codes and their count (0: none)."""
    lo, hi = depth_code_range(depth_scale, min_m, max_m)
    if hi < lo:
        return lo, np.zeros(0, dtype=np.int64), 0
    hist = (depth_code_histogram(depth) if histogram is None else histogram)[lo : hi + 1]
    return lo, hist, int(hist.sum())


def valid_depth_quantile(depth: np.ndarray, depth_scale: float, min_m: float, max_m: float, q: float,
                         histogram: np.ndarray | None = None) -> float:
    """The in-range depth (metres) at quantile ``q`` in [0, 1], the lower of two codes (nan when none), from a histogram."""
    lo, hist, n = _in_range_histogram(depth, depth_scale, min_m, max_m, histogram)
    if n == 0:
        return float("nan")
    rank = int(np.floor(float(np.clip(q, 0.0, 1.0)) * (n - 1)))  # the sorted values' rank-th
    return float((lo + int(np.searchsorted(np.cumsum(hist), rank + 1))) * depth_scale)


def valid_depth_median(depth: np.ndarray, depth_scale: float, min_m: float, max_m: float,
                       histogram: np.ndarray | None = None) -> float:
    """``np.median`` of the in-range depths in metres (nan when none), from a histogram of the codes (``histogram``: given)."""
    lo, hist, n = _in_range_histogram(depth, depth_scale, min_m, max_m, histogram)
    if n == 0:
        return float("nan")
    cum = np.cumsum(hist)
    a = lo + int(np.searchsorted(cum, (n - 1) // 2 + 1))  # the sorted values' (n-1)//2-th and n//2-th
    b = lo + int(np.searchsorted(cum, n // 2 + 1))
    return float(np.mean([a * depth_scale, b * depth_scale]))
