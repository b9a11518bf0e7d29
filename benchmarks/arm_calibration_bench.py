"""CPU time of the graph stage (arm self-calibration in the graph) on a session.

    python -m benchmarks.arm_calibration_bench SESSION [--before]

runs the front-end and the ICP edges first (not timed), then the graph stage
(``stages.graph.solve_graph``: the arm self-calibration's solves, variance components,
marginals, the consider parameters) and prints one JSON object with its CPU and wall
seconds and the cProfile's top entries. ``--before`` times it as it was before the analytic
identification Jacobian and the redundancy numbers by one forward substitution (central differences of
the forward kinematics; SuperLU's solve per whitened row), the same answer. Imports are done before
the clock starts.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import pstats
import sys
import time
from pathlib import Path


def measure(session_dir: Path, before: bool, top: int = 8) -> dict:
    import gtsam  # noqa: F401  (imports outside the clock)
    import scipy.sparse.linalg  # noqa: F401
    import scipy.stats  # noqa: F401

    from posegraph_map import arm_model as am
    from posegraph_map.backend import variance as vce
    from posegraph_map.config import PipelineConfig
    from posegraph_map.progress import Progress
    from posegraph_map.session import load_session
    from posegraph_map.stages.arm_priors import arm_priors
    from posegraph_map.stages.front_end import run_front_end
    from posegraph_map.stages.graph import solve_graph
    from posegraph_map.stages.icp_edges import icp_edges

    cfg = PipelineConfig(workers=1)
    session = load_session(session_dir)
    front = run_front_end(session, cfg, Progress())
    priors = arm_priors(session, cfg)
    edges = icp_edges(session, front, priors, cfg, Progress()).edges
    saved = (am.identification_jacobian, vce.LU_SOLVE_REDUNDANCY)
    if before:
        am.identification_jacobian = lambda arm, params, d, q, tau_nm=None: am.identification_jacobian_numeric(arm, params, d, q)
        vce.LU_SOLVE_REDUNDANCY = True
    try:
        profile = cProfile.Profile(time.process_time)
        cpu, wall = time.process_time(), time.perf_counter()
        profile.enable()
        solved = solve_graph(session, front, priors, edges, cfg, Progress())
        profile.disable()
        cpu, wall = time.process_time() - cpu, time.perf_counter() - wall
    finally:
        am.identification_jacobian, vce.LU_SOLVE_REDUNDANCY = saved
    text = io.StringIO()
    pstats.Stats(profile, stream=text).sort_stats("cumulative").print_stats(top)
    calib = solved.arm_calibration or {}
    return {"session": str(session_dir), "mode": "before" if before else "now", "graph_stage_cpu_s": round(cpu, 3),
            "graph_stage_wall_s": round(wall, 3), "identified": len(calib.get("identified", {})),
            "hand_eye_translation_m": [float(v) for v in solved.graph.T_hand_camera[:3, 3]],
            "profile_top": [line for line in text.getvalue().splitlines() if "(" in line][:top]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.arm_calibration_bench", description=__doc__.splitlines()[0])
    ap.add_argument("session", type=Path)
    ap.add_argument("--before", action="store_true", help="central-difference Jacobian and sparse redundancy numbers")
    args = ap.parse_args(argv)
    print(json.dumps(measure(args.session, args.before), indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
