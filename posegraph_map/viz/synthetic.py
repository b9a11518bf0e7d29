"""A synthetic wall cloud with printed QR codes, for the wall map's examples and benchmark.

The wall is a vertical cylinder arc (``concave`` or ``convex`` as seen from the start
zone at the origin) or a plane (``flat``), painted concrete grey with each code's real
module pattern (OpenCV's QR encoder) where the code sits. Points are uniform on the
surface; world z is up; lengths in metres.
"""

from __future__ import annotations

from typing import Literal

import cv2
import numpy as np

from posegraph_map.viz.wall_map import WallCode

WallShape = Literal["flat", "concave", "convex"]
RADIUS_M = 2.5
HALF_ANGLE_RAD = 0.75
HEIGHT_M = 2.4
WALL_DISTANCE_M = 1.2  # from the origin to the wall's middle, along +y

# (u from the left end as a fraction of the length, height in metres, side in metres)
DEFAULT_CODES = [(0.08, 0.45, 0.14), (0.2, 1.6, 0.10), (0.33, 0.9, 0.05), (0.42, 2.05, 0.14), (0.5, 1.3, 0.03),
                 (0.58, 0.35, 0.10), (0.66, 1.75, 0.02), (0.75, 1.0, 0.14), (0.86, 2.1, 0.007), (0.93, 0.6, 0.07)]


def _surface(shape: WallShape, a_or_x: np.ndarray) -> np.ndarray:
    """Nx2 footprint points for the angle (arcs) or x (flat) parameter."""
    if shape == "flat":
        return np.stack([a_or_x, np.full_like(a_or_x, WALL_DISTANCE_M)], axis=1)
    if shape == "concave":  # centre of the circle on the viewer's side
        centre_y = WALL_DISTANCE_M - RADIUS_M
        return np.stack([RADIUS_M * np.sin(a_or_x), centre_y + RADIUS_M * np.cos(a_or_x)], axis=1)
    centre_y = WALL_DISTANCE_M + RADIUS_M
    return np.stack([RADIUS_M * np.sin(a_or_x), centre_y - RADIUS_M * np.cos(a_or_x)], axis=1)


def wall_length_m(shape: WallShape) -> float:
    return 2 * RADIUS_M * HALF_ANGLE_RAD


def synthetic_wall(
    shape: WallShape = "concave", n_points: int = 300_000, seed: int = 0, codes=DEFAULT_CODES,
    color_noise: float = 5.0,
) -> tuple[np.ndarray, np.ndarray, list[WallCode]]:
    """(Nx3 points, Nx3 uint8 colours, the codes with their true centres) of a painted wall.

    ``color_noise`` is the 1-sigma sensor noise of the grey paint, in 8-bit levels.
    """
    rng = np.random.default_rng(seed)
    length = wall_length_m(shape)
    u = rng.uniform(0.0, length, n_points)  # arc length from the left end (viewer's left = -x)
    z = rng.uniform(0.0, HEIGHT_M, n_points)
    param = (u - length / 2) if shape == "flat" else (u - length / 2) / RADIUS_M
    xy = _surface(shape, param) + rng.normal(0, 0.0015, (n_points, 2))
    points = np.column_stack([xy, z])
    shade = 182 + 10 * np.sin(u * 2.1) * np.cos(z * 1.7) + rng.normal(0, color_noise, n_points)
    colors = np.stack([shade + 3, shade, shade - 6], axis=1)
    wall_codes = []
    encoder = cv2.QRCodeEncoder.create()
    for i, (fraction, height, side) in enumerate(codes):
        text = f"QR-{i:02d}"
        modules = encoder.encode(text)  # includes a quiet zone
        u_c = fraction * length
        inside = (np.abs(u - u_c) < side * 0.6) & (np.abs(z - height) < side * 0.6)
        n_mod = modules.shape[0]
        core = n_mod - 4  # the printed side excludes the 2-module quiet zone on each side
        col = np.floor((u[inside] - u_c) / side * core + n_mod / 2).astype(int)
        row = np.floor((height - z[inside]) / side * core + n_mod / 2).astype(int)
        ok = (col >= 0) & (col < n_mod) & (row >= 0) & (row < n_mod)
        value = np.full(len(col), 255.0)
        value[ok] = modules[row[ok], col[ok]]
        colors[np.flatnonzero(inside)] = (value * 0.85 + 15)[:, None]
        centre_param = (u_c - length / 2) if shape == "flat" else (u_c - length / 2) / RADIUS_M
        centre = np.append(_surface(shape, np.array([centre_param]))[0], height)
        wall_codes.append(WallCode(text, centre, side))
    return points, np.clip(colors, 0, 255).astype(np.uint8), wall_codes


def write_example_map(out_png, width_px: int = 1200) -> None:
    """The README's example wall map: 1M points of a concave wall, resized and palettised (< 300 KB)."""
    import tempfile
    from pathlib import Path

    from PIL import Image

    from posegraph_map.viz.wall_map import render_wall_map

    points, colors, codes = synthetic_wall("concave", 1_000_000, color_noise=1.0)
    with tempfile.TemporaryDirectory() as tmp:
        full = Path(tmp) / "wall_map.png"
        render_wall_map(points, colors, codes, full, title="posegraph-map wall map (synthetic concave wall, true code positions)")
        image = Image.open(full).convert("RGB")
    image = image.resize((width_px, round(image.height * width_px / image.width)), Image.LANCZOS)
    image.quantize(colors=64, method=Image.Quantize.FASTOCTREE, dither=Image.Dither.NONE).save(out_png, optimize=True)


if __name__ == "__main__":  # python -m posegraph_map.viz.synthetic docs/images/wall_map_example.png
    import sys

    write_example_map(sys.argv[1] if len(sys.argv) > 1 else "wall_map_example.png")
