"""The factor-graph stage alone, from a cached front-end and ICP edges: CPU seconds, cProfile, outputs.

    python -m benchmarks.graph_stage SESSION --cache DIR [--cprofile 30] [--dump OUT.pkl]
    python -m benchmarks.graph_stage --compare BEFORE.pkl AFTER.pkl

The first run of a session computes its front-end and ICP edges (``--workers`` processes, the
front-end cache off) and pickles them into ``DIR/<session name>.pkl``; every later run reads them
back, so only ``stages.graph.solve_graph`` (the arm self-calibration's solves, variance components,
marginals, consider terms, the identifiable and scale-free frames, the station pairs) and what
runs after it before fusion (``undecoded_views``, ``capture_flags``) are measured, the station submaps and
pair registrations on ``--workers`` forked processes. Prints one
JSON object: the stage's CPU seconds (this process and its finished workers) and wall seconds (imports
done before the clock starts), the graph's
own per-step timings of its last solve, and with ``--cprofile N`` the N functions with the most
cumulative CPU time. ``--dump`` writes every number the graph stage hands on (poses, covariances of
every frame, landmarks, variance components, arm and camera model, residuals) as a pickle;
``--compare`` prints, per field, the largest absolute and relative difference of two such dumps
(a solver-tolerance check of a cut against the code before it). The cache does not notice code
changes in the front-end or ICP: delete it after such a change.
"""

from __future__ import annotations

import argparse
import cProfile
import dataclasses
import io
import json
import pickle
import pstats
import sys
import time
from pathlib import Path

import numpy as np


def cached_inputs(session_dir: Path, cache_dir: Path, workers: int):
    """(session, config, priors, front-end, ICP edges), the last two from ``cache_dir`` when there."""
    from posegraph_map.config import PipelineConfig
    from posegraph_map.progress import Progress
    from posegraph_map.session import load_session
    from posegraph_map.stages.arm_priors import arm_priors
    from posegraph_map.stages.front_end import run_front_end
    from posegraph_map.stages.icp_edges import icp_edges

    session = load_session(session_dir)
    cfg = PipelineConfig(workers=workers)
    cfg.cache.enabled = False  # the shared front-end cache is capped: do not evict others' entries with ours
    priors = arm_priors(session, cfg)
    path = cache_dir / f"{session_dir.resolve().name}.pkl"
    if path.is_file():
        front, edges = pickle.loads(path.read_bytes())
    else:
        front = run_front_end(session, cfg, Progress(), None)
        edges = icp_edges(session, front, priors, cfg, Progress(), None).edges
        cache_dir.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        tmp.write_bytes(pickle.dumps((front, edges), protocol=pickle.HIGHEST_PROTOCOL))
        tmp.replace(path)
    return session, cfg, priors, front, edges


def graph_stage(session, cfg, priors, front, edges):
    """What ``pipeline.refine`` runs from the factor graph up to fusion; returns (solved graph, capture flags)."""
    from posegraph_map.progress import Progress
    from posegraph_map.stages.flags import capture_flags, undecoded_views
    from posegraph_map.stages.front_end import empty_depth_captures
    from posegraph_map.stages.graph import solve_graph

    solved = solve_graph(session, front, priors, edges, cfg, Progress())
    undecoded = undecoded_views(session, solved.graph, solved.observations, cfg.expected_px_per_module)
    flags = capture_flags(priors, empty_depth_captures(session, front), solved.graph.warnings, undecoded)
    return solved, flags


def measure(session_dir: Path, cache_dir: Path, workers: int, cprofile_top: int = 0, dump: Path | None = None) -> dict:
    from benchmarks.monitor import cpu_s
    import gtsam  # noqa: F401  (imports outside the clock)
    import scipy.sparse.linalg  # noqa: F401

    import posegraph_map.backend.graph  # noqa: F401
    import posegraph_map.backend.stations  # noqa: F401

    session, cfg, priors, front, edges = cached_inputs(session_dir, cache_dir, workers)
    profile = cProfile.Profile(time.process_time) if cprofile_top else None
    cpu, wall = cpu_s(), time.perf_counter()
    if profile is not None:
        profile.enable()
    solved, flags = graph_stage(session, cfg, priors, front, edges)
    if profile is not None:
        profile.disable()
    cpu, wall = cpu_s() - cpu, time.perf_counter() - wall
    if dump is not None:
        dump.write_bytes(pickle.dumps(outputs(solved, flags), protocol=pickle.HIGHEST_PROTOCOL))
    out = {"session": str(session_dir), "captures": len(session.captures), "icp_edges": len(edges),
           "graph_stage_cpu_s": round(cpu, 3), "graph_stage_wall_s": round(wall, 3),
           "last_refine_graph_timings_s": {k: round(v, 3) for k, v in solved.graph.timings.items()}}
    if profile is not None:
        text = io.StringIO()
        pstats.Stats(profile, stream=text).sort_stats("cumulative").print_stats(cprofile_top)
        out["cprofile_top"] = _trim(text.getvalue())
    return out


def _trim(text: str) -> list[str]:
    from benchmarks.profile import _trim_stats

    return _trim_stats(text).splitlines()


def outputs(solved, flags) -> dict:
    """Every number the graph stage hands on, as plain dicts / arrays (timings left out)."""
    g = solved.graph
    keep = {f.name: getattr(g, f.name) for f in dataclasses.fields(g) if f.name not in ("timings",)}
    keep["landmarks"] = {lm.key: dataclasses.asdict(lm) for lm in g.landmarks}
    for name in ("identifiable", "scale_free"):
        frame = keep[name]
        keep[name] = None if frame is None else dataclasses.asdict(frame)
    return {"graph": _plain(keep), "arm_calibration": _plain(solved.arm_calibration),
            "station_links": _plain(_without_timings(solved.station_links.as_report())) if solved.station_links is not None else None,
            "capture_flags": _plain(flags.flags), "flag_warnings": list(flags.warnings)}


def _without_timings(report: dict) -> dict:
    return {k: v for k, v in report.items() if k != "timings_s"}


def _plain(x):
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return _plain(dataclasses.asdict(x))
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, np.ndarray):
        return np.array(x)
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        return x.item()
    return x


def compare(a, b, path: str = "") -> list[tuple[str, float, float, str]]:
    """(path, largest |a - b|, largest |a - b| / max(|a|, |b|), note) for every numeric leaf that differs or mismatches."""
    rows: list[tuple[str, float, float, str]] = []
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if k not in a or k not in b:
                rows.append((f"{path}/{k}", float("nan"), float("nan"), "only in " + ("after" if k in b else "before")))
            else:
                rows += compare(a[k], b[k], f"{path}/{k}")
        return rows
    if isinstance(a, list) and isinstance(b, list) and not _numeric_list(a) and not _numeric_list(b):
        if len(a) != len(b):
            return [(path, float("nan"), float("nan"), f"length {len(a)} vs {len(b)}")]
        for k, (u, v) in enumerate(zip(a, b)):
            rows += compare(u, v, f"{path}[{k}]")
        return rows
    if _is_number(a) and _is_number(b):
        u, v = np.asarray(a, float), np.asarray(b, float)
        if u.shape != v.shape:
            return [(path, float("nan"), float("nan"), f"shape {u.shape} vs {v.shape}")]
        both_nan = np.isnan(u) & np.isnan(v)
        d = np.where(both_nan, 0.0, np.abs(u - v))
        if d.size and (np.any(d > 0) or np.any(np.isnan(d))):
            scale = np.maximum(np.abs(u), np.abs(v))
            rel = np.where(scale > 0, d / np.where(scale > 0, scale, 1.0), 0.0)
            rows.append((path, float(np.nanmax(d)), float(np.nanmax(rel)), "nan mismatch" if np.any(np.isnan(d)) else ""))
        return rows
    if a != b:
        rows.append((path, float("nan"), float("nan"), f"{str(a)[:60]!r} vs {str(b)[:60]!r}"))
    return rows


def _is_number(x) -> bool:
    if isinstance(x, np.ndarray):
        return x.dtype.kind in "fiub"
    if isinstance(x, bool) or x is None:
        return False
    if isinstance(x, (int, float)):
        return True
    return isinstance(x, list) and _numeric_list(x)


def _numeric_list(x) -> bool:
    return bool(x) and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in x) or (
        bool(x) and all(isinstance(v, list) and _numeric_list(v) for v in x))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.graph_stage", description=__doc__.splitlines()[0])
    ap.add_argument("session", type=Path, nargs="?")
    ap.add_argument("--cache", type=Path, default=Path("/tmp/posegraph-map-bench/graph-stage"))
    ap.add_argument("--workers", type=int, default=2, help="processes for the front-end and ICP of a first run, and for "
                    "the stage's station submaps and pair registrations")
    ap.add_argument("--cprofile", type=int, default=0, metavar="N")
    ap.add_argument("--dump", type=Path, default=None, help="write the stage's outputs (pickle) for --compare")
    ap.add_argument("--compare", type=Path, nargs=2, metavar=("BEFORE", "AFTER"))
    args = ap.parse_args(argv)
    if args.compare:
        a, b = (pickle.loads(p.read_bytes()) for p in args.compare)
        rows = compare(a, b)
        for path, d, r, note in sorted(rows, key=lambda row: -(row[2] if row[2] == row[2] else np.inf)):
            sys.stdout.write(f"{path:<70} abs {d:10.3g} rel {r:10.3g} {note}\n")
        sys.stdout.write(f"{len(rows)} field(s) differ\n")
        return 0
    if args.session is None:
        ap.error("SESSION is required without --compare")
    sys.stdout.write(json.dumps(measure(args.session, args.cache, args.workers, args.cprofile, args.dump), indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
