"""The QR front-end on synthetic D435 views with exact truth (seeded)."""

from __future__ import annotations

import numpy as np
import pytest

from posegraph_map.datatypes import CameraIntrinsics
from posegraph_map.qr import QRConfig, detect_codes, locate_code
from posegraph_map.qr import detect as detect_module
from posegraph_map.qr.corners import is_convex, quad_center, refine_corners_by_edges
from posegraph_map.qr.opencv_decoder import OpenCvResult
from posegraph_map.testing import D435_COLOR_1280 as K
from posegraph_map.testing.qr_views import look_at_code, render_view
from posegraph_map.qr.zxing_decoder import read_qr, render_qr_modules


def _random_view(rng: np.random.Generator, trial: int, max_distance_m: float = 0.5):
    distance = rng.uniform(0.2, max_distance_m)
    size = rng.uniform(0.03, 0.08)
    tilt = np.deg2rad(rng.uniform(0.0, 45.0))
    azimuth = rng.uniform(0.0, 2.0 * np.pi)
    offset = np.array([rng.uniform(-0.3, 0.3) * distance, rng.uniform(-0.2, 0.2) * distance, distance])
    T = look_at_code(distance, tilt * np.cos(azimuth), tilt * np.sin(azimuth), rng.uniform(-np.pi, np.pi), offset)
    text = f"WRS-{trial:03d}" if trial % 2 else f"https://example.org/wall/{trial}"
    return text, render_view(text, size, T, K, rng)


def test_corners_follow_opencv_convention_and_code_orientation() -> None:
    rng = np.random.default_rng(3)
    # rolled by 90 deg: the code's own top-left is then at the image's top-right
    view = render_view("ORIENT-1", 0.05, look_at_code(0.3, 0.35, -0.2, np.pi / 2), K, rng)
    gray = view.color_rgb[..., 0]
    raw = read_qr(gray)
    assert len(raw) == 1
    raw_err = np.linalg.norm(raw[0].corners_px - view.corners_px, axis=1)
    assert raw_err[[0, 1, 3]].max() < 1.5  # zxing's integer finder corners (TL, TR, BL), shifted by -0.5 px
    refined = refine_corners_by_edges(gray, raw[0].corners_px, 17 + 4 * raw[0].version)
    err = np.linalg.norm(refined - view.corners_px, axis=1)
    assert err.max() < 0.3, err
    assert err.mean() < raw_err.mean()
    # centre from the diagonals is the projection of the true centre
    assert np.linalg.norm(quad_center(view.corners_px) - K.project(view.center_camera)[0]) < 1e-9


def test_edge_refinement_beats_decoder_corners_over_many_views() -> None:
    rng = np.random.default_rng(11)
    raw_errors, refined_errors = [], []
    for trial in range(12):
        _, view = _random_view(rng, trial)
        gray = view.color_rgb[..., 0]
        raw = read_qr(gray)
        assert raw, f"trial {trial} not decoded"
        refined = refine_corners_by_edges(gray, raw[0].corners_px, 17 + 4 * raw[0].version)
        raw_errors.append(np.linalg.norm(raw[0].corners_px - view.corners_px, axis=1))
        refined_errors.append(np.linalg.norm(refined - view.corners_px, axis=1))
    raw_errors, refined_errors = np.concatenate(raw_errors), np.concatenate(refined_errors)
    assert np.median(refined_errors) < 0.15
    assert np.percentile(refined_errors, 90) < 0.5
    assert np.median(refined_errors) < 0.3 * np.median(raw_errors)


@pytest.mark.slow
def test_3d_centre_size_normal_and_covariance_are_honest() -> None:
    rng = np.random.default_rng(2026)
    # the default centre-pixel sigma is calibrated on the simulator's images; these ideal
    # renders have 0.015 px median 2D centre error (measured), i.e. 0.013 px per axis, so the
    # propagation is checked with that
    cfg = QRConfig()
    cfg.locate.center_sigma_px = 0.013
    errors, sizes, normals, chi2 = [], [], [], []
    n_trials, missed = 60, 0
    for trial in range(n_trials):
        text, view = _random_view(rng, trial)
        result = detect_codes(view.color_rgb, K, view.depth, capture_id=trial, config=cfg)
        texts = [o.text for o in result.observations]
        assert texts in ([text], []), texts  # never a wrong text
        if not texts:  # steep views of 2 px modules are sometimes unreadable
            missed += 1
            continue
        obs = result.observations[0]
        assert not obs.bearing_only
        e = obs.p_camera - view.center_camera
        errors.append(np.linalg.norm(e))
        chi2.append(e**2 / np.diag(obs.cov_p_camera))
        sizes.append(obs.size_m / view.size_m - 1.0)
        normals.append(np.degrees(np.arccos(np.clip(obs.normal_camera @ view.normal_camera, -1, 1))))
        assert abs(np.linalg.det(obs.R_camera_code) - 1.0) < 1e-9
        assert obs.R_camera_code[:, 2] @ obs.normal_camera == pytest.approx(-1.0)
    assert missed <= 0.05 * n_trials
    errors, sizes, normals, chi2 = map(np.asarray, (errors, sizes, normals, chi2))
    assert np.median(errors) < 0.001
    assert np.max(np.abs(sizes)) < 0.03
    assert np.median(np.abs(sizes)) < 0.01
    assert np.max(normals) < 2.0
    mean_chi2 = chi2.mean(axis=0)
    assert np.all(mean_chi2 > 0.3) and np.all(mean_chi2 < 3.0), mean_chi2
    # the simulator-calibrated default is conservative here, never overconfident
    assert np.all(mean_chi2 < 3.0)


def test_frontal_code_frame_is_camera_aligned() -> None:
    rng = np.random.default_rng(5)
    view = render_view("FRAME", 0.06, look_at_code(0.35), K, rng)
    obs = detect_codes(view.color_rgb, K, view.depth).observations[0]
    assert np.allclose(obs.R_camera_code, np.eye(3), atol=0.02)
    assert np.allclose(obs.normal_camera, [0, 0, -1], atol=0.02)
    assert obs.p_camera[2] == pytest.approx(0.35, abs=0.002)
    assert obs.size_m == pytest.approx(0.06, rel=0.02)


def test_small_code_closer_than_depth_minimum_is_bearing_only() -> None:
    rng = np.random.default_rng(7)
    view = render_view("7MM", 0.007, look_at_code(0.1, 0.2, 0.1), K, rng, min_depth_m=0.17)
    assert not view.depth.any()  # the whole wall is under the D435 minimum range
    result = detect_codes(view.color_rgb, K, view.depth)
    assert len(result.observations) == 1
    obs = result.observations[0]
    assert obs.bearing_only and obs.p_camera is None and obs.size_m is None
    truth_ray = view.center_camera / np.linalg.norm(view.center_camera)
    assert np.linalg.norm(obs.ray_camera) == pytest.approx(1.0)
    assert np.degrees(np.arccos(obs.ray_camera @ truth_ray)) < 0.05
    assert obs.bearing_sigma_rad > 0


def test_plane_fit_ignores_depth_outliers_and_holes() -> None:
    rng = np.random.default_rng(9)
    view = render_view("ROBUST", 0.06, look_at_code(0.4, 0.3, 0.1), K, rng)
    depth = view.depth.copy()
    cx, cy = K.project(view.center_camera)[0].astype(int)
    depth[cy - 20 : cy + 5, cx - 25 : cx] = 0  # a hole
    depth[cy : cy + 12, cx : cx + 30] = 250  # a blob 15 cm in front (an occluder edge)
    loc = locate_code(view.corners_px, quad_center(view.corners_px), K, depth, QRConfig().locate)
    assert loc.p_camera is not None
    assert np.linalg.norm(loc.p_camera - view.center_camera) < 0.002
    assert np.degrees(np.arccos(-loc.normal_camera @ (-view.normal_camera))) < 2.0


def _canvas_with_codes(texts: list[str], module_px: int = 6) -> np.ndarray:
    canvas = np.full((720, 1280), 200, np.uint8)
    for k, text in enumerate(texts):
        modules = render_qr_modules(text)
        tile = np.kron(np.where(modules, 20, 235).astype(np.uint8), np.ones((module_px, module_px), np.uint8))
        tile = np.pad(tile, 2 * module_px, constant_values=235)
        y, x = 40 + (k // 3) * 330, 40 + (k % 3) * 400
        canvas[y : y + tile.shape[0], x : x + tile.shape[1]] = tile
    return np.repeat(canvas[..., None], 3, axis=2)


def test_many_codes_in_one_capture_are_all_read() -> None:
    texts = [f"CODE-{k}" for k in range(6)]
    result = detect_codes(_canvas_with_codes(texts))
    assert sorted(o.text for o in result.observations) == texts
    for obs in result.observations:
        assert is_convex(obs.corners_px)
        assert np.all(np.isnan(obs.ray_camera))  # no intrinsics given


def test_second_decoder_never_overrides_zxing_text(monkeypatch: pytest.MonkeyPatch) -> None:
    image = _canvas_with_codes(["TRUE-TEXT"])
    zxing_corners = read_qr(image[..., 0])[0].corners_px

    def fake_opencv(gray, flatten=None):  # a disagreeing read at the same place, and a new code elsewhere
        far = zxing_corners + np.array([600.0, 0.0])
        return [OpenCvResult("WRONG-TEXT", zxing_corners + 1.0), OpenCvResult("ONLY-OPENCV", far)]

    monkeypatch.setattr(detect_module.opencv_decoder, "detect_and_decode", fake_opencv)
    result = detect_codes(image)
    by_text = {o.text: o.decoder for o in result.observations}
    assert by_text == {"TRUE-TEXT": "zxing", "ONLY-OPENCV": "opencv"}


def test_implausible_results_are_rejected() -> None:
    rng = np.random.default_rng(4)
    view = render_view("BIG", 0.06, look_at_code(0.35, 0.1, 0.0), K, rng)
    cfg = QRConfig()
    cfg.plausibility.max_side_m = 0.05  # a 60 mm code is then implausible
    result = detect_codes(view.color_rgb, K, view.depth, config=cfg)
    assert result.observations == []
    assert len(result.rejected) == 1 and "outside" in result.rejected[0].reason
    non_convex = np.array([[0, 0], [100, 0], [20, 20], [0, 100]], float)
    assert detect_module._plausibility_problem(non_convex, cfg) == "quad is not convex"
    tiny = np.array([[0, 0], [8, 0], [8, 8], [0, 8]], float)
    assert "area" in detect_module._plausibility_problem(tiny, cfg)


def test_depth_of_other_shape_is_refused() -> None:
    with pytest.raises(ValueError, match="depth shape"):
        detect_codes(np.zeros((720, 1280, 3), np.uint8), K, np.zeros((480, 848), np.uint16))


def test_intrinsics_scaling_keeps_results_consistent() -> None:
    small = K.scaled(640, 360)
    assert isinstance(small, CameraIntrinsics)
    rng = np.random.default_rng(8)
    view = render_view("SCALED", 0.05, look_at_code(0.25, 0.2, 0.0), small, rng)
    obs = detect_codes(view.color_rgb, small, view.depth).observations[0]
    assert np.linalg.norm(obs.p_camera - view.center_camera) < 0.002


def test_quadric_location_skips_the_plane_covariance_it_replaces(monkeypatch) -> None:
    # the plane's centre covariance is computed only when the quadric fails (it is discarded otherwise):
    # one correlated-noise factor a code with the quadric, one with the plane alone
    import posegraph_map.qr.locate as locate

    rng = np.random.default_rng(9)
    view = render_view("QUADRIC", 0.06, look_at_code(0.4, 0.3, 0.1), K, rng)
    calls = []
    real = locate.correlated_variance_factor
    monkeypatch.setattr(locate, "correlated_variance_factor", lambda *a: calls.append(len(a[0])) or real(*a))
    quadric = locate_code(view.corners_px, quad_center(view.corners_px), K, view.depth, QRConfig().locate)
    assert len(calls) == 1 and quadric.p_camera is not None
    plane_cfg = QRConfig().locate.model_copy(update={"surface": "plane"})
    plane = locate_code(view.corners_px, quad_center(view.corners_px), K, view.depth, plane_cfg)
    assert len(calls) == 2
    assert np.linalg.norm(quadric.p_camera - plane.p_camera) < 0.002
    assert quadric.depth_residual_m == plane.depth_residual_m  # the plane fit's residual, kept in both
