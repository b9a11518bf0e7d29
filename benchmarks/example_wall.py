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

from posegraph_map.testing import D435_COLOR_1280, look_at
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


def paint(u_m: np.ndarray, z_m: np.ndarray, codes=DEFAULT_CODES, length_m: float | None = None,
          color_noise: float = 5.0, seed: int = 0) -> np.ndarray:
    """Nx3 uint8 colour of the wall at arc length u and height z: grey paint and QR modules."""
    rng = np.random.default_rng(seed)
    length_m = wall_length_m("concave") if length_m is None else length_m
    u, z = np.asarray(u_m, dtype=float).ravel(), np.asarray(z_m, dtype=float).ravel()
    shade = 182 + 10 * np.sin(u * 2.1) * np.cos(z * 1.7) + rng.normal(0, color_noise, len(u))
    colors = np.stack([shade + 3, shade, shade - 6], axis=1)
    encoder = cv2.QRCodeEncoder.create()
    for i, (fraction, height, side) in enumerate(codes):
        modules = encoder.encode(f"QR-{i:02d}")  # includes a 2-module quiet zone
        u_c = fraction * length_m
        inside = np.flatnonzero((np.abs(u - u_c) < side * 0.6) & (np.abs(z - height) < side * 0.6))
        n_mod = modules.shape[0]
        core = n_mod - 4  # the printed side excludes the quiet zone
        col = np.floor((u[inside] - u_c) / side * core + n_mod / 2).astype(int)
        row = np.floor((height - z[inside]) / side * core + n_mod / 2).astype(int)
        ok = (col >= 0) & (col < n_mod) & (row >= 0) & (row < n_mod)
        value = np.full(len(col), 255.0)
        value[ok] = modules[row[ok], col[ok]]
        colors[inside] = (value * 0.85 + 15)[:, None]
    return np.clip(colors, 0, 255).astype(np.uint8)


def code_centres(shape: WallShape = "concave", codes=DEFAULT_CODES) -> list[WallCode]:
    """The true centre of every code (world frame) as ``WallCode`` records."""
    length = wall_length_m(shape)
    out = []
    for i, (fraction, height, side) in enumerate(codes):
        u_c = fraction * length
        param = (u_c - length / 2) if shape == "flat" else (u_c - length / 2) / RADIUS_M
        out.append(WallCode(f"QR-{i:02d}", np.append(_surface(shape, np.array([param]))[0], height), side))
    return out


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
    colors = paint(u, z, codes, length, color_noise, seed + 1)
    return np.column_stack([xy, z]), colors, code_centres(shape, codes)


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


def look_at_wall(angle_rad: float, height_m: float, distance_m: float = 0.9) -> np.ndarray:
    """T_world_camera of a camera ``distance_m`` in front of the concave wall, facing it (OpenCV axes)."""
    forward = np.array([np.sin(angle_rad), np.cos(angle_rad), 0.0])
    eye = np.array([0.0, WALL_DISTANCE_M - RADIUS_M, height_m]) + (RADIUS_M - distance_m) * forward
    return look_at(eye, eye + forward, up=np.array([0.0, 0.0, -1.0]))


def render_camera(T_world_camera: np.ndarray, intrinsics, color_noise: float = 2.0, seed: int = 0):
    """Ray-cast the concave wall: (HxWx3 uint8 colour, HxW uint16 depth in mm)."""
    h, w = intrinsics.height, intrinsics.width
    vv, uu = np.mgrid[0:h, 0:w]
    rays_c = np.stack([(uu.ravel() - intrinsics.cx) / intrinsics.fx, (vv.ravel() - intrinsics.cy) / intrinsics.fy,
                       np.ones(h * w)], axis=1)  # z = 1: the ray parameter is the depth
    R, o = T_world_camera[:3, :3], T_world_camera[:3, 3]
    d = rays_c @ R.T
    centre = np.array([0.0, WALL_DISTANCE_M - RADIUS_M])
    oc = o[:2] - centre
    a = np.sum(d[:, :2] ** 2, axis=1)
    b = 2 * d[:, :2] @ oc
    c = oc @ oc - RADIUS_M**2  # < 0: the camera is inside the circle, one positive root
    depth = (-b + np.sqrt(np.maximum(b * b - 4 * a * c, 0.0))) / (2 * a)
    hit = o + depth[:, None] * d
    angle = np.arctan2(hit[:, 0] - centre[0], hit[:, 1] - centre[1])
    u = RADIUS_M * angle + wall_length_m("concave") / 2
    on_wall = (np.abs(angle) <= HALF_ANGLE_RAD) & (hit[:, 2] >= 0) & (hit[:, 2] <= HEIGHT_M)
    colors = paint(u, hit[:, 2], color_noise=color_noise, seed=seed)
    colors[~on_wall] = (40, 40, 45)
    depth_mm = np.where(on_wall, np.round(depth * 1000.0), 0).astype(np.uint16)
    return colors.reshape(h, w, 3), depth_mm.reshape(h, w)


def code_quad_px(T_world_camera: np.ndarray, intrinsics, code: WallCode) -> np.ndarray | None:
    """The code's four corners in the image (OpenCV pixels), or None when not fully in view."""
    centre = np.asarray(code.p_world, dtype=float)
    radial = centre[:2] - np.array([0.0, WALL_DISTANCE_M - RADIUS_M])
    tangent = np.array([radial[1], -radial[0], 0.0]) / np.linalg.norm(radial)  # direction of increasing u
    up = np.array([0.0, 0.0, 1.0])
    half = code.size_m / 2
    corners = np.array([centre - half * tangent + half * up, centre + half * tangent + half * up,
                        centre + half * tangent - half * up, centre - half * tangent - half * up])
    p_c = (corners - T_world_camera[:3, 3]) @ T_world_camera[:3, :3]
    if np.any(p_c[:, 2] <= 0.05):
        return None
    px = intrinsics.project(p_c)
    inside = (px[:, 0] >= 0) & (px[:, 0] < intrinsics.width) & (px[:, 1] >= 0) & (px[:, 1] < intrinsics.height)
    return px if inside.all() else None


def write_example_recording(path, n_captures: int = 25, seed: int = 0) -> None:
    """A recording of a synthetic 25-capture scan of the concave wall, for the README screenshot."""
    from posegraph_map.geometry import invert, make_T, matrix_from_rotvec
    from posegraph_map.viz.sinks import make_recorder
    from posegraph_map.viz.summary import summary_markdown

    rng = np.random.default_rng(seed)
    K = D435_COLOR_1280
    T_hand_camera = make_T(np.diag([-1.0, -1.0, 1.0]), [0.0, 0.055, -0.065])
    recorder = make_recorder("save", path)
    recorder.log_setup("synthetic concave wall", K, {0: make_T(t=[0.0, 0.0, 0.0])})
    codes = code_centres("concave")
    angles = np.linspace(-0.6, 0.6, 9)
    poses = [look_at_wall(a, h) for h in (0.6, 1.3, 2.0) for a in angles][:n_captures]
    for i, T_world_camera in enumerate(poses):
        color, depth = render_camera(T_world_camera, K, seed=seed + i)
        quads = [(c.text, q) for c in codes if (q := code_quad_px(T_world_camera, K, c)) is not None]
        recorder.log_capture(i, T_world_camera, T_world_camera @ invert(T_hand_camera), color, depth, 0.001, quads)
    truth = np.array([c.p_world for c in codes])
    estimate = truth + rng.normal(0, 0.0015, truth.shape)
    cov = np.array([np.diag(rng.uniform(0.5e-3, 2e-3, 3) ** 2) for _ in codes])
    recorder.log_landmarks([c.text for c in codes], estimate, cov, truth)
    points, colors, _ = synthetic_wall("concave", 300_000, seed=seed)
    T_drift = make_T(matrix_from_rotvec([0.0, 0.0, 0.01]), [0.02, -0.015, 0.01])  # the unrefined map's drift
    before = points @ T_drift[:3, :3].T + T_drift[:3, 3]
    recorder.log_map("before", before, colors)
    recorder.log_map("after", points, colors)
    centres = np.array([T[:3, 3] for T in poses])
    pairs = [(i, i + 1) for i in range(len(poses) - 1) if (i + 1) % 9] + [(i, i + 9) for i in range(len(poses) - 9)]
    residual = np.abs(rng.normal(0, 1.0, len(pairs)))
    outlier = np.zeros(len(pairs), bool)
    outlier[3], residual[3] = True, 7.5
    recorder.log_edges("icp", np.array([(centres[i], centres[j]) for i, j in pairs]), residual, outlier)
    cost = 2e4 * np.exp(-np.arange(12) * 1.1) + 40.0
    recorder.log_optimizer(list(cost), {"qr": list(1 + 4 * np.exp(-np.arange(12))), "icp": list(1 + 2 * np.exp(-np.arange(12)))})
    report = {
        "session": "synthetic concave wall", "captures": {"total": n_captures, "used": n_captures},
        "codes": {"found": len(codes), "observations": 61, "bearing_only": 4},
        "hand_eye": {"change_translation_mm": 6.2, "change_rotation_deg": 0.41, "sigma_translation_mm": 1.4,
                     "sigma_rotation_deg": 0.09},
        "residuals": {"qr": {"count": 61, "rms_whitened": 0.97, "max_whitened": 2.8, "outliers": 0},
                      "icp": {"count": len(pairs), "rms_whitened": float(np.sqrt(np.mean(residual**2))),
                              "max_whitened": 7.5, "outliers": 1}},
        "warnings": ["illustrative numbers: this recording is synthetic"],
    }
    recorder.log_summary(summary_markdown(report))
    recorder.close()


if __name__ == "__main__":
    import sys

    if len(sys.argv) != 3 or sys.argv[1] not in ("map", "recording"):
        sys.exit("usage: python -m benchmarks.example_wall map|recording OUT_FILE")
    (write_example_map if sys.argv[1] == "map" else write_example_recording)(sys.argv[2])
