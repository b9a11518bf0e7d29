"""Timing and accuracy of ``refine_graph`` on a seeded synthetic scene.

    python -m benchmarks.graph_bench --stations 5 --captures-per-station 200 --landmarks 80

prints one JSON object: counts, wall and CPU seconds per stage, iterations, and errors
against the scene's ground truth (hand-eye, landmarks, cameras, stations).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from posegraph_map.backend.association import associate
from posegraph_map.backend.config import BackendConfig
from posegraph_map.backend.graph import refine_graph
from posegraph_map.testing.graph_scene import make_scene
from posegraph_map.geometry import pose_error


def run(args: argparse.Namespace) -> dict:
    scene = make_scene(
        seed=args.seed, n_stations=args.stations, captures_per_station=args.captures_per_station,
        n_landmarks=args.landmarks, icp_neighbours=args.icp_neighbours, bearing_only_fraction=args.bearing_only_fraction,
        max_tilt_rad=np.radians(args.max_tilt_deg), max_roll_rad=np.radians(args.max_roll_deg),
    )
    config = BackendConfig(robust_kernel=args.kernel)
    wall, cpu = time.perf_counter(), time.process_time()
    result = refine_graph(scene.captures, scene.stations, scene.T_hand_camera_nominal, scene.qr, scene.edges, config)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu

    stations = {s.id: s for s in scene.stations}
    nominal_T = {c.id: stations[c.station].T_world_base @ c.T_base_hand @ scene.T_hand_camera_nominal for c in scene.captures}
    groups, _ = associate(scene.qr, nominal_T, config)
    lm_nominal = [np.linalg.norm(g.p_world_init - scene.truth_landmarks[g.text]) for g in groups]
    lm_refined = [np.linalg.norm(lm.p_world - scene.truth_landmarks[lm.text]) for lm in result.landmarks]
    cam_nominal = [pose_error(nominal_T[i], scene.truth_T_world_camera[i])[0] for i in nominal_T]
    cam_refined = [pose_error(result.T_world_camera[i], scene.truth_T_world_camera[i])[0] for i in result.T_world_camera]
    he_t0, he_r0 = pose_error(scene.T_hand_camera_nominal, scene.truth_T_hand_camera)
    he_t, he_r = pose_error(result.T_hand_camera, scene.truth_T_hand_camera)
    return {
        "captures": len(scene.captures), "qr_observations": len(scene.qr), "icp_edges": len(scene.edges),
        "landmarks": len(result.landmarks),
        "wall_s": round(wall, 3), "cpu_s": round(cpu, 3),
        "stages_wall_s": {k: round(v, 3) for k, v in result.timings.items()},
        "iterations": len(result.cost_per_iteration) - 1,
        "hand_eye_error_mm_deg": {"nominal": [he_t0 * 1e3, np.degrees(he_r0)], "refined": [he_t * 1e3, np.degrees(he_r)]},
        "hand_eye_sigma_mm_deg": [float(np.sqrt(np.max(np.diag(result.cov_hand_eye)[3:]))) * 1e3,
                                  float(np.degrees(np.sqrt(np.max(np.diag(result.cov_hand_eye)[:3]))))],
        "landmark_error_mm": {"nominal_mean": np.mean(lm_nominal) * 1e3, "refined_mean": np.mean(lm_refined) * 1e3,
                              "refined_max": np.max(lm_refined) * 1e3},
        "camera_error_mm": {"nominal_median": np.median(cam_nominal) * 1e3, "refined_median": np.median(cam_refined) * 1e3},
        "outliers": len(result.outliers), "unobservable": result.hand_eye_observability.get("unobservable", []),
        "warnings": result.warnings[:5],
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--stations", type=int, default=5)
    parser.add_argument("--captures-per-station", type=int, default=200)
    parser.add_argument("--landmarks", type=int, default=80)
    parser.add_argument("--icp-neighbours", type=int, default=1)
    parser.add_argument("--bearing-only-fraction", type=float, default=0.0)
    parser.add_argument("--max-tilt-deg", type=float, default=30.0)
    parser.add_argument("--max-roll-deg", type=float, default=90.0)
    parser.add_argument("--kernel", default="huber", choices=["huber", "cauchy", "none"])
    report = run(parser.parse_args(argv))
    sys.stdout.write(json.dumps(report, indent=1, default=float) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
