"""OpenCV's QR detector on the featureless-flattened image finds what it finds on the whole image (seeded views)."""

from __future__ import annotations

import cv2
import numpy as np

from posegraph_map.qr import QRConfig, detect_codes
from posegraph_map.qr.opencv_decoder import Flatten, detect_and_decode, featureless_flattened
from posegraph_map.testing import D435_COLOR_1280 as K
from posegraph_map.testing.qr_views import look_at_code, render_view


def _views(seed: int, n: int):
    """Small, tilted, blurred and noisy codes: the ones zxing-cpp misses and OpenCV's quads recover."""
    rng = np.random.default_rng(seed)
    for trial in range(n):
        distance = rng.uniform(0.35, 0.9)
        tilt = np.deg2rad(rng.uniform(0.0, 50.0))
        azimuth = rng.uniform(0.0, 2.0 * np.pi)
        offset = np.array([rng.uniform(-0.3, 0.3) * distance, rng.uniform(-0.2, 0.2) * distance, distance])
        T = look_at_code(distance, tilt * np.cos(azimuth), tilt * np.sin(azimuth), rng.uniform(-np.pi, np.pi), offset)
        yield render_view(f"WRS-{trial:03d}-{seed}", rng.uniform(0.02, 0.06), T, K, rng,
                          blur_sigma_px=rng.uniform(0.5, 1.5), image_noise=rng.uniform(3.0, 9.0))


def _same(a, b) -> bool:
    return len(a) == len(b) and all(x.text == y.text and np.array_equal(x.corners_px, y.corners_px) for x, y in zip(a, b))


def test_flattened_detector_finds_the_same_quads_and_texts() -> None:
    found = 0
    for view in _views(seed=5, n=14):
        gray = view.color_rgb[..., 0]
        whole = detect_and_decode(gray)
        assert _same(detect_and_decode(gray, Flatten()), whole)
        found += len(whole)
    assert found >= 7  # the views hold codes OpenCV locates: the comparison is not of empty lists


def test_flattening_keeps_the_code_and_blurs_the_wall_far_from_it() -> None:
    view = next(_views(seed=2, n=1))
    gray = view.color_rgb[..., 0]
    flat = featureless_flattened(gray, Flatten(contrast=30, margin_px=64))
    assert flat is not None
    near = np.zeros(gray.shape, np.uint8)  # the code and 40 px around it (its corners are finder patterns: dark)
    cv2.fillConvexPoly(near, np.round(view.corners_px).astype(np.int32), 1)
    near = cv2.dilate(near, np.ones((81, 81), np.uint8)).astype(bool)
    assert np.array_equal(flat[near], gray[near])  # every pixel kept there
    assert np.mean(flat != gray) > 0.5  # most of the image is plain wall, replaced
    assert flat.std() < gray.std()
    blank = np.random.default_rng(0).normal(170.0, 4.0, gray.shape).clip(0, 255).astype(np.uint8)
    assert featureless_flattened(blank, Flatten()) is None  # noise alone is no structure
    assert detect_and_decode(blank, Flatten()) == []


def test_front_end_decodes_the_same_codes_with_and_without_flattening() -> None:
    on = QRConfig()
    off = on.model_copy(update={"decode": on.decode.model_copy(update={"opencv_flatten": False})})
    decoded = 0
    for view in _views(seed=9, n=8):
        a = detect_codes(view.color_rgb, K, view.depth, 0, on)
        b = detect_codes(view.color_rgb, K, view.depth, 0, off)
        assert [(o.text, o.decoder) for o in a.observations] == [(o.text, o.decoder) for o in b.observations]
        assert all(np.array_equal(x.corners_px, y.corners_px) for x, y in zip(a.observations, b.observations))
        decoded += len(a.observations)
    assert decoded >= 4
