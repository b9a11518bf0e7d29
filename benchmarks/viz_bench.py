"""Time the inspection outputs on a synthetic run of the demo's size.

    python -m benchmarks.viz_bench [--captures 25] [--points 300000] [--out DIR]

Logs N captures of 1280x720 colour + depth, two 300k-point maps, landmarks, edges and
the optimizer trace to a .rrd file, then renders the wall map of the same cloud, and
prints the seconds each part took (JSON on stdout), plus the CPU seconds of the whole (on
a busy machine the wall time inflates, the CPU time much less). Rerun's import is timed
apart: a run pays it once.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from posegraph_map.geometry import make_T, matrix_from_rotvec
from posegraph_map.testing import D435_COLOR_1280 as D435


def synthetic_inputs(n_captures: int, n_points: int, seed: int = 0) -> dict:
    """Camera images with smooth texture and sensor noise, and a 4 m x 2.5 m wall cloud."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0 : D435.height, 0 : D435.width]
    base = np.stack([128 + 60 * np.sin(xx / 97.0), 128 + 60 * np.sin(yy / 53.0), 128 + 40 * np.sin((xx + yy) / 71.0)], -1)
    noise = rng.integers(-6, 7, base.shape).astype(np.float32)  # sensor noise, shifted per capture
    base = base.astype(np.float32)
    depth_base = (800 + 0.1 * xx).astype(np.int32)
    depth_noise = rng.integers(-2, 3, xx.shape).astype(np.int32)
    images, depths, poses = [], [], []
    for i in range(n_captures):
        images.append(np.clip(base + np.roll(noise, 37 * i, axis=1) + 3 * i, 0, 255).astype(np.uint8))
        depths.append((depth_base + np.roll(depth_noise, 23 * i, axis=0)).astype(np.uint16))
        T_world_hand = make_T(matrix_from_rotvec([-np.pi / 2, 0.05 * i, 0.0]), [0.15 * i - 1.5, 0.6, 1.2])
        poses.append((T_world_hand @ make_T(t=[0.0, 0.055, -0.065]), T_world_hand))
    u, z = rng.uniform(0, 4, n_points), rng.uniform(0, 2.5, n_points)
    points = np.stack([u - 2.0, 1.5 + rng.normal(0, 0.002, n_points), z], axis=1)
    colors = np.clip(np.stack([128 + 60 * np.sin(u * 7), 128 + 60 * np.sin(z * 5), np.full(n_points, 150.0)], 1)
                     + rng.normal(0, 4, (n_points, 3)), 0, 255).astype(np.uint8)
    return {"images": images, "depths": depths, "poses": poses, "points": points, "colors": colors}


def run_benchmark(out_dir: Path, n_captures: int = 25, n_points: int = 300_000) -> dict:
    t = time.perf_counter()
    import rerun  # noqa: F401  (timed on its own: paid once per process)

    from posegraph_map.viz.sinks import make_recorder
    from posegraph_map.viz.wall_map import WallCode, render_wall_map

    import_s = time.perf_counter() - t
    data = synthetic_inputs(n_captures, n_points)
    rng = np.random.default_rng(1)
    quad = np.array([[600.0, 300.0], [680.0, 300.0], [680.0, 380.0], [600.0, 380.0]])

    cpu0 = time.process_time()
    t = time.perf_counter()
    recorder = make_recorder("save", out_dir / "recording.rrd")
    recorder.log_setup("benchmark", D435, {0: np.eye(4)})
    for i, (color, depth, (T_wc, T_wh)) in enumerate(zip(data["images"], data["depths"], data["poses"])):
        recorder.log_capture(i, T_wc, T_wh, color, depth, 0.001, [("QR-%02d" % i, quad)])
    captures_s = time.perf_counter() - t
    t = time.perf_counter()
    codes_p = data["points"][rng.choice(n_points, 20, replace=False)]
    recorder.log_landmarks([f"QR-{i:02d}" for i in range(20)], codes_p, np.tile(np.eye(3) * 1e-6, (20, 1, 1)), codes_p)
    recorder.log_map("before", data["points"], data["colors"])
    recorder.log_map("after", data["points"], data["colors"])
    segments = np.stack([codes_p[:-1], codes_p[1:]], axis=1)
    recorder.log_edges("icp", segments, rng.normal(0, 1.5, len(segments)), rng.random(len(segments)) < 0.1)
    recorder.log_optimizer(list(1000.0 / (1 + np.arange(30)) ** 2), {"qr": list(np.linspace(3, 1, 30))})
    recorder.log_summary("# benchmark\n")
    recorder.close()
    results_s = time.perf_counter() - t

    t = time.perf_counter()
    codes = [WallCode(f"QR-{i:02d}", p, 0.05) for i, p in enumerate(codes_p)]
    info = render_wall_map(data["points"], data["colors"], codes, out_dir / "wall_map.png")
    wall_map_s = time.perf_counter() - t
    cpu_s = time.process_time() - cpu0  # CPU seconds: close to the wall time of an idle machine
    return {
        "captures": n_captures, "points": n_points, "rerun_import_s": round(import_s, 3),
        "recording_captures_s": round(captures_s, 3), "recording_results_s": round(results_s, 3),
        "wall_map_s": round(wall_map_s, 3),
        "total_s": round(captures_s + results_s + wall_map_s, 3), "total_cpu_s": round(cpu_s, 3),
        "recording_mb": round((out_dir / "recording.rrd").stat().st_size / 1e6, 2),
        "wall_map_px": [info.width_px, info.height_px], "mm_per_px": info.mm_per_px,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--captures", type=int, default=25)
    parser.add_argument("--points", type=int, default=300_000)
    parser.add_argument("--out", type=Path, default=None, help="Keep the outputs here (default: a temp dir).")
    args = parser.parse_args()
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        result = run_benchmark(args.out, args.captures, args.points)
    else:
        with tempfile.TemporaryDirectory() as tmp:
            result = run_benchmark(Path(tmp), args.captures, args.points)
    print(json.dumps(result, indent=2))  # a command-line tool: its report is its output


if __name__ == "__main__":
    main()
