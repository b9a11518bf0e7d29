"""The ICP stage alone, in one process: candidate pairs, edges kept, CPU seconds, and the top of its cProfile.

    python -m benchmarks.icp_stage SESSION [--max-partners 4|none] [--cprofile 25] [--front-end FE.pkl]

The front-end runs first (``--workers`` processes, not timed here; ``--front-end FE.pkl`` keeps it in
a pickle and reads it back on the next call, so several settings or two checkouts compare the same
clouds), then ``stages.icp_edges.icp_edges`` on one process (``workers=1``): the CPU seconds are the
stage's own, without the pool. ``--max-partners`` overrides ``clouds.pairs.max_partners`` (``none``:
every proposed pair, the behaviour before the cap). ``--edges OUT.pkl`` writes the edges, e.g. to
compare two checkouts' edges bit for bit (``--compare A.pkl B.pkl``). ``--pairs-only`` skips the
front-end and ICP and counts the pairs the stage would register with and without the cap, each
capture's viewing depth the median of its depth image as the front-end computes it (cheap on the
1000-capture session: it reads the depth images only).
"""

from __future__ import annotations

import argparse
import cProfile
import io
import pickle
import pstats
import sys
import time
from pathlib import Path


def front_end(session_dir: Path, workers: int, cache: Path | None):
    """The session's front-end (computed, or read back from ``cache`` when it exists)."""
    from posegraph_map.config import PipelineConfig
    from posegraph_map.progress import Progress
    from posegraph_map.stages.front_end import run_front_end

    if cache is not None and cache.exists():
        return pickle.loads(cache.read_bytes())
    from posegraph_map.session import load_session

    cfg = PipelineConfig(workers=workers)
    cfg.cache.enabled = False
    front = run_front_end(load_session(session_dir), cfg, Progress())
    if cache is not None:
        cache.write_bytes(pickle.dumps(front))
    return front


def icp_stage(session_dir: Path, front, max_partners: int | None | str = "default", cprofile_top: int = 0) -> dict:
    """The ICP stage on one process: pairs tried, edges kept, CPU and wall seconds (and the cProfile top)."""
    from posegraph_map.config import PipelineConfig
    from posegraph_map.progress import Progress
    from posegraph_map.session import load_session
    from posegraph_map.stages.arm_priors import arm_priors
    from posegraph_map.stages.icp_edges import icp_edges

    session = load_session(session_dir)
    over = {} if max_partners == "default" else {"clouds": {"pairs": {"max_partners": max_partners}}}
    cfg = PipelineConfig.model_validate({"workers": 1, **over})
    priors = arm_priors(session, cfg)
    profiler = cProfile.Profile() if cprofile_top else None
    t, c = time.perf_counter(), time.process_time()
    if profiler is not None:
        profiler.enable()
    icp = icp_edges(session, front, priors, cfg, Progress())
    if profiler is not None:
        profiler.disable()
    out = {"pairs_tried": icp.pairs_tried, "edges_kept": len(icp.edges), "cpu_s": time.process_time() - c,
           "wall_s": time.perf_counter() - t, "edges": icp.edges}
    if profiler is not None:
        buf = io.StringIO()
        pstats.Stats(profiler, stream=buf).sort_stats("tottime").print_stats(cprofile_top)
        out["cprofile"] = buf.getvalue()
    return out


def pair_counts(session_dir: Path, max_partners: int | None | str = "default") -> dict:
    """Pairs proposed (no cap) and kept (the cap) from the arm priors and each depth image's median depth."""
    import numpy as np

    from posegraph_map.clouds.pairs import candidate_pairs
    from posegraph_map.config import PipelineConfig
    from posegraph_map.depth_codes import valid_depth_median
    from posegraph_map.geometry import compose_T_world_camera
    from posegraph_map.session import load_session
    from posegraph_map.stages.arm_priors import arm_priors

    session = load_session(session_dir)
    over = {} if max_partners == "default" else {"clouds": {"pairs": {"max_partners": max_partners}}}
    cfg = PipelineConfig.model_validate(over)
    prep = cfg.clouds.prepare
    depth = {}
    for c in session.captures:
        d = session.read_depth(c)
        m = valid_depth_median(d[:: prep.stride_px, :: prep.stride_px], session.camera.depth_scale, prep.min_range_m,
                               prep.max_range_m)
        if np.isfinite(m):
            depth[c.id] = m
    priors = arm_priors(session, cfg)
    poses = {c.id: compose_T_world_camera(session.stations[c.station].T_world_base, priors.T_base_hand[c.id],
                                          session.T_hand_camera) for c in session.captures if c.id in depth}
    groups = {c.id: c.station for c in session.captures} if cfg.stations.enabled and len(session.stations) > 1 else None
    uncapped = cfg.clouds.model_copy(update={"pairs": cfg.clouds.pairs.model_copy(update={"max_partners": None})})
    return {"captures_with_depth": len(depth), "max_partners": cfg.clouds.pairs.max_partners,
            "proposed": len(candidate_pairs(poses, session.camera, uncapped, depth, groups=groups)),
            "kept": len(candidate_pairs(poses, session.camera, cfg.clouds, depth, groups=groups))}


def compare(a_path: Path, b_path: Path) -> str:
    """How two ``--edges`` pickles differ: pairs only in one, and the largest change of the common edges."""
    import numpy as np

    a = {(e.i, e.j): e for e in pickle.loads(a_path.read_bytes())}
    b = {(e.i, e.j): e for e in pickle.loads(b_path.read_bytes())}
    common = sorted(set(a) & set(b))
    same = sum(np.array_equal(a[k].T_i_j, b[k].T_i_j) and np.array_equal(a[k].information, b[k].information)
               for k in common)
    return (f"edges {len(a)} / {len(b)}; only in the first {len(set(a) - set(b))}, only in the second "
            f"{len(set(b) - set(a))}; common {len(common)}, bit for bit identical {same}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.icp_stage", description=__doc__.splitlines()[0])
    ap.add_argument("session", type=Path, nargs="?")
    ap.add_argument("--workers", type=int, default=2, help="processes of the (untimed) front-end")
    ap.add_argument("--front-end", type=Path, default=None, help="pickle of the front-end: read when it exists, else written")
    ap.add_argument("--max-partners", default="default", help="clouds.pairs.max_partners for this run ('none': no cap)")
    ap.add_argument("--cprofile", type=int, default=0, metavar="N", help="print the N functions with the most own time")
    ap.add_argument("--edges", type=Path, default=None, help="write the edges to this pickle")
    ap.add_argument("--pairs-only", action="store_true", help="count the pairs with and without the cap, no ICP")
    ap.add_argument("--compare", type=Path, nargs=2, default=None, metavar=("A", "B"), help="compare two --edges pickles")
    args = ap.parse_args(argv)
    if args.compare:
        print(compare(*args.compare))
        return 0
    if args.session is None:
        ap.error("SESSION is required unless --compare")
    mp = args.max_partners
    mp = None if mp.lower() == "none" else (mp if mp == "default" else int(mp))
    if args.pairs_only:
        c = pair_counts(args.session, mp)
        print(f"session {args.session}: {c['captures_with_depth']} captures with depth, {c['proposed']} pairs proposed, "
              f"{c['kept']} kept with max_partners {c['max_partners']}")
        return 0
    res = icp_stage(args.session, front_end(args.session, args.workers, args.front_end), mp, args.cprofile)
    print(f"session {args.session}: ICP stage on 1 process, max_partners {mp}: {res['pairs_tried']} pairs tried, "
          f"{res['edges_kept']} edges kept, {res['cpu_s']:.2f} CPU s ({res['wall_s']:.2f} s wall), "
          f"{1e3 * res['cpu_s'] / max(res['pairs_tried'], 1):.1f} CPU ms a pair")
    if args.edges is not None:
        args.edges.write_bytes(pickle.dumps(res["edges"]))
    if "cprofile" in res:
        print(res["cprofile"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
