"""The unrolled wall map: the curve fit, the scale, and each QR square drawn where the map says."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from posegraph_map.viz.wall_map import (
    CODE_RGB,
    ORIGIN_RGB,
    WallCode,
    fit_wall_curve,
    nice_mm_per_px,
    render_wall_map,
)

GREY = np.array([150, 150, 150], np.uint8)
RADIUS_M = 2.0
ANGLES_RAD = (-0.7, 0.7)
HEIGHT_M = (0.0, 2.0)


def _flat_wall(step_m: float = 0.006):
    """Plane y = 1.5, x in [-1, 3], z in [0, 2]: u = x + 1 seen from the origin."""
    x, z = np.meshgrid(np.linspace(-1.0, 3.0, int(round(4.0 / step_m)) + 1),
                       np.linspace(HEIGHT_M[0], HEIGHT_M[1], int(round(2.0 / step_m)) + 1))
    points = np.stack([x.ravel(), np.full(x.size, 1.5), z.ravel()], axis=1)
    return points, lambda x_m: x_m + 1.0


def _arc_wall(concave: bool, step_m: float = 0.006):
    """A cylinder arc of radius 2 m; seen from the origin it is concave (centre behind the
    viewer) or convex (centre beyond the wall). u = R (a - a_min) in both cases."""
    n_a = int(round(RADIUS_M * (ANGLES_RAD[1] - ANGLES_RAD[0]) / step_m)) + 1
    a, z = np.meshgrid(np.linspace(*ANGLES_RAD, n_a), np.linspace(HEIGHT_M[0], HEIGHT_M[1], int(round(2.0 / step_m)) + 1))
    a, z = a.ravel(), z.ravel()
    if concave:
        xy = np.stack([RADIUS_M * np.sin(a), -0.5 + RADIUS_M * np.cos(a)], axis=1)
    else:
        xy = np.stack([RADIUS_M * np.sin(a), 2.5 - RADIUS_M * np.cos(a)], axis=1)
    return np.column_stack([xy, z]), a


def _arc_point(concave: bool, a: float, z: float) -> np.ndarray:
    y = -0.5 + RADIUS_M * np.cos(a) if concave else 2.5 - RADIUS_M * np.cos(a)
    return np.array([RADIUS_M * np.sin(a), y, z])


def _magenta_near(image_rgb: np.ndarray, col: float, row: float, radius: int = 1) -> bool:
    c, r = int(round(col)), int(round(row))
    patch = image_rgb[max(r - radius, 0) : r + radius + 1, max(c - radius, 0) : c + radius + 1]
    return bool(np.any(np.all(patch == CODE_RGB, axis=-1)))


def _read_rgb(path) -> np.ndarray:
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert bgr is not None
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _check_squares(image, info, expected_uv_m):
    """Each code's square is at the pixel its (u, v) gives at the stated scale, drawn in magenta."""
    px_per_m = 1000.0 / info.mm_per_px
    first_uv, first_px = np.asarray(expected_uv_m[0]), info.codes[0].pixel
    for code, uv in zip(info.codes, expected_uv_m):
        # Relative to the first code: the stated scale alone predicts where each one goes.
        expected = first_px + np.array([uv[0] - first_uv[0], -(uv[1] - first_uv[1])]) * px_per_m
        np.testing.assert_allclose(code.pixel, expected, atol=1.5, err_msg=code.text)
        h = round(code.half_size_px)
        cx, cy = np.rint(code.pixel)
        for dx, dy in ((h, 0), (-h, 0), (0, h), (0, -h)):
            assert _magenta_near(image, cx + dx, cy + dy), f"{code.text}: no square edge at ({dx}, {dy})"
        if h >= 8:
            assert not _magenta_near(image, cx, cy, radius=2), f"{code.text}: the square should be hollow"


def test_flat_wall_codes_are_drawn_at_their_scaled_positions(tmp_path):
    points, u_of_x = _flat_wall()
    colors = np.tile(GREY, (len(points), 1))
    codes = [
        WallCode("QR-A", np.array([0.0, 1.5, 1.0]), 0.14),
        WallCode("QR-B", np.array([2.25, 1.5, 0.4]), 0.05),
        WallCode("QR-C", np.array([-0.6, 1.5, 1.8]), 0.007),  # smaller than a pixel: minimum size drawn
    ]
    out = tmp_path / "wall_map.png"
    info = render_wall_map(points, colors, codes, out, mm_per_px=2.0)
    image = _read_rgb(out)
    assert image.shape == (info.height_px, info.width_px, 3)
    assert info.mm_per_px == 2.0
    assert info.curve.length_m == pytest.approx(4.0, abs=0.002)

    expected_uv = [(u_of_x(c.p_world[0]), c.p_world[2]) for c in codes]
    for code, (u, v) in zip(info.codes, expected_uv):
        assert code.uvw_m[0] == pytest.approx(u, abs=0.002)
        assert code.uvw_m[1] == pytest.approx(v, abs=1e-9)
        assert abs(code.uvw_m[2]) < 0.001
    _check_squares(image, info, expected_uv)
    assert info.codes[0].half_size_px == pytest.approx(35.0)  # 140 mm at 2 mm/px
    assert info.codes[2].half_size_px >= 4

    # Absolute placement: the wall's left edge (u = 0) is where the mapping puts it.
    row = int(round(info.uv_to_pixel([[0.0, 0.7]])[0, 1]))
    wall_cols = np.flatnonzero(np.all(image[row] == GREY, axis=-1))
    assert wall_cols.min() == pytest.approx(info.uv_to_pixel([[0.0, 0.7]])[0, 0], abs=1.5)
    assert wall_cols.max() == pytest.approx(info.uv_to_pixel([[4.0, 0.7]])[0, 0], abs=1.5)
    # world_to_pixel agrees with the drawn positions
    np.testing.assert_allclose(info.world_to_pixel(np.array([c.p_world for c in codes])),
                               np.array([c.pixel for c in info.codes]), atol=1e-9)


@pytest.mark.parametrize("concave", [True, False], ids=["concave", "convex"])
def test_curved_wall_is_unrolled_by_arc_length(tmp_path, concave):
    points, _ = _arc_wall(concave)
    colors = np.tile(GREY, (len(points), 1))
    placements = [(-0.5, 0.5, 0.10), (0.0, 1.2, 0.05), (0.45, 1.7, 0.14), (0.65, 0.3, 0.02)]
    codes = [WallCode(f"QR-{i}", _arc_point(concave, a, z), size) for i, (a, z, size) in enumerate(placements)]
    out = tmp_path / "curved.png"
    info = render_wall_map(points, colors, codes, out, mm_per_px=2.0)
    image = _read_rgb(out)

    assert info.curve.length_m == pytest.approx(RADIUS_M * (ANGLES_RAD[1] - ANGLES_RAD[0]), abs=0.005)
    expected_uv = [(RADIUS_M * (a - ANGLES_RAD[0]), z) for a, z, _ in placements]
    for code, (u, v) in zip(info.codes, expected_uv):
        assert code.uvw_m[0] == pytest.approx(u, abs=0.004), code.text
        assert abs(code.uvw_m[2]) < 0.003, code.text
    _check_squares(image, info, expected_uv)
    # The start zone is in front of the wall in both cases, and marked.
    assert info.origin_uvw_m[2] > 0.4
    assert info.origin_on_map
    o = np.rint(info.origin_pixel).astype(int)
    patch = image[o[1] - 15 : o[1] + 16, o[0] - 15 : o[0] + 16]
    assert np.any(np.all(patch == ORIGIN_RGB, axis=-1))


def test_projection_matches_the_cylinder_off_the_wall():
    points, _ = _arc_wall(concave=True, step_m=0.01)
    curve = fit_wall_curve(points, viewpoint_world=np.zeros(3))
    rng = np.random.default_rng(3)
    a = rng.uniform(-0.65, 0.65, 200)
    offset = rng.uniform(-0.1, 0.1, 200)  # towards the viewer is towards the centre (concave)
    r = RADIUS_M - offset
    p = np.stack([r * np.sin(a), -0.5 + r * np.cos(a), rng.uniform(0, 2, 200)], axis=1)
    uvw = curve.project(p)
    np.testing.assert_allclose(uvw[:, 0], RADIUS_M * (a - ANGLES_RAD[0]), atol=0.003)
    np.testing.assert_allclose(uvw[:, 2], offset, atol=0.002)
    np.testing.assert_allclose(uvw[:, 1], p[:, 2])


def test_viewpoint_behind_the_wall_mirrors_u():
    points, u_of_x = _flat_wall(step_m=0.02)
    front = fit_wall_curve(points, viewpoint_world=np.array([0.0, 0.0, 0.0]))
    back = fit_wall_curve(points, viewpoint_world=np.array([0.0, 3.0, 0.0]))
    p = np.array([[0.5, 1.5, 1.0], [2.0, 1.4, 1.0]])
    np.testing.assert_allclose(front.project(p)[:, 0], u_of_x(p[:, 0]), atol=0.002)
    np.testing.assert_allclose(back.project(p)[:, 0], 4.0 - u_of_x(p[:, 0]), atol=0.002)
    assert front.project(p)[1, 2] == pytest.approx(0.1, abs=1e-6)  # y = 1.4 is towards the origin
    assert back.project(p)[1, 2] == pytest.approx(-0.1, abs=1e-6)


def test_automatic_scale_is_round_and_sized(tmp_path):
    points, _ = _flat_wall(step_m=0.01)
    info = render_wall_map(points, np.tile(GREY, (len(points), 1)), [], tmp_path / "auto.png")
    assert 1500 <= info.width_px <= 3000
    mantissa = info.mm_per_px / 10 ** np.floor(np.log10(info.mm_per_px))
    assert any(abs(mantissa - m) < 1e-9 for m in (1, 1.25, 1.5, 2, 2.5, 3, 4, 5, 6, 8))
    assert nice_mm_per_px(4.0, 2000) == 2.0
    assert nice_mm_per_px(0.4, 2000) == 0.2


def test_holes_are_filled_but_the_background_stays(tmp_path):
    points, _ = _flat_wall(step_m=0.008)  # 8 mm spacing at 2 mm/px: 3 empty pixels between points
    info = render_wall_map(points, np.tile(GREY, (len(points), 1)), [], tmp_path / "holes.png", mm_per_px=2.0)
    image = _read_rgb(tmp_path / "holes.png")
    c0, r0 = np.rint(info.uv_to_pixel([[0.5, 1.5]])[0]).astype(int)
    c1, r1 = np.rint(info.uv_to_pixel([[3.5, 0.5]])[0]).astype(int)
    inner = image[r0:r1, c0:c1]
    assert np.mean(np.all(inner == GREY, axis=-1)) > 0.999
    far = np.rint(info.uv_to_pixel([[-0.2, 1.0]])[0]).astype(int)  # left of the wall
    assert not np.all(image[far[1], far[0]] == GREY)


def test_far_origin_is_marked_at_the_edge_and_the_png_is_written_atomically(tmp_path):
    points, _ = _flat_wall(step_m=0.02)
    out = tmp_path / "maps" / "far.png"
    info = render_wall_map(points, np.tile(GREY, (len(points), 1)), [WallCode("A", np.array([1.0, 1.5, 1.0]), 0.1)],
                           out, mm_per_px=4.0, origin_world=(20.0, -5.0, 0.0), viewpoint_world=np.zeros(3))
    assert not info.origin_on_map
    assert info.width_px < 1400  # the far origin did not blow up the picture
    assert out.exists() and [p.name for p in out.parent.iterdir()] == ["far.png"]


def test_float_colours_and_no_points_errors(tmp_path):
    points, _ = _flat_wall(step_m=0.02)
    colors = np.tile(GREY / 255.0, (len(points), 1))
    render_wall_map(points, colors, [], tmp_path / "f.png", mm_per_px=5.0)
    image = _read_rgb(tmp_path / "f.png")
    assert np.any(np.all(image == GREY, axis=-1))
    with pytest.raises(ValueError, match="colours"):
        render_wall_map(points, colors[:-1], [], tmp_path / "g.png")
    with pytest.raises(ValueError, match="no points"):
        render_wall_map(np.zeros((0, 3)), np.zeros((0, 3)), [], tmp_path / "h.png")


def test_a_few_stray_points_do_not_stretch_the_picture(tmp_path):
    points, _ = _flat_wall(step_m=0.02)
    colors = np.tile(GREY, (len(points), 1))
    clean = render_wall_map(points, colors, [], tmp_path / "clean.png", mm_per_px=5.0)
    stray = np.array([[1.0, 1.5, 4.0 + 0.1 * i] for i in range(10)])  # on the wall's curve, far above it
    noisy = render_wall_map(np.vstack([points, stray]), np.vstack([colors, np.tile(GREY, (10, 1))]), [],
                            tmp_path / "noisy.png", mm_per_px=5.0)
    assert noisy.height_px == pytest.approx(clean.height_px, abs=3)
    assert noisy.width_px == pytest.approx(clean.width_px, abs=3)
