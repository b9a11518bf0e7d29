"""Each stage of ``run`` against the floor, in one process, and optionally the top of its cProfile.

    python -m benchmarks.profile SESSION [--workers 2] [--executor local|ray] [--cprofile 25] [--json OUT.json]

First the floor (``benchmarks.point.measure_floor``: read every colour and depth image and run
zxing-cpp once on each, on ``--workers`` processes), then ``posegraph-map run`` end to end
(outputs to a temporary folder, deleted), each stage's wall and CPU seconds and its ratio to
the floor's wall time. CPU seconds count this process and its finished children (the local
pool's workers); Ray's workers are not our children, so with ``--executor ray`` the CPU column
is the driver's only. The load average (1 min) before and after is printed: the machine may be
shared, and then wall times say more about the others than about this code.

``--cprofile N`` profiles the driver process (with ``--workers 1`` that is every stage's code)
and prints the N functions with the most cumulative time.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import os
import pstats
import re
import shutil
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.monitor import MemorySampler, StageProgress, cpu_s
from benchmarks.point import measure_floor


def profile_run(session_dir: Path, workers: int, executor_name: str = "local", cprofile_top: int = 0,
                use_cache: bool = False) -> dict:
    """The floor, then the run with its stage table (and the cProfile's top lines when asked).

    The front-end cache is off unless ``use_cache``: a warm cache would skip the front-end.
    """
    from posegraph_map.config import PipelineConfig
    from posegraph_map.executors import make_executor
    from posegraph_map.pipeline import run

    load_before = os.getloadavg()[0]
    floor = measure_floor(session_dir, workers)
    cfg = PipelineConfig(workers=workers)
    cfg.cache.enabled = use_cache
    executor = make_executor(executor_name, workers)
    stages = StageProgress()
    tmp = Path(tempfile.mkdtemp(prefix="pgm-profile-"))
    profiler = cProfile.Profile() if cprofile_top else None
    try:
        with MemorySampler(pss_interval_s=1.0) as mem:
            t, c = time.perf_counter(), cpu_s()
            if profiler is not None:
                profiler.enable()
            result = run(session_dir, tmp / "out", cfg, stages, recorder_mode="save", executor=executor)
            if profiler is not None:
                profiler.disable()
            total_s, total_cpu_s = time.perf_counter() - t, cpu_s() - c
    finally:
        executor.close()
        shutil.rmtree(tmp, ignore_errors=True)
    top = ""
    if profiler is not None:
        buf = io.StringIO()
        pstats.Stats(profiler, stream=buf).sort_stats("cumulative").print_stats(cprofile_top)
        top = _trim_stats(buf.getvalue())
    return {
        "session": str(session_dir),
        "captures": floor["captures"],
        "workers": workers,
        "executor": executor_name,
        "floor": floor,
        "total_s": total_s,
        "total_cpu_s": total_cpu_s,
        "peak_rss_mb": mem.peak_mb(),
        "peak_pss_mb": mem.peak_pss_mb(),
        "stages": stages.table(mem),
        "timings_s": {k: float(v) for k, v in result.timings.items()},
        "icp_edges": len(result.edges),
        "cache": use_cache,
        "load_avg_1min": [load_before, os.getloadavg()[0]],
        "cprofile_top": top,
    }


def _trim_stats(text: str) -> str:
    """pstats' table without its preamble, the long paths shortened (site-packages/, checkout/)."""
    lines = text.splitlines()
    start = next((k for k, line in enumerate(lines) if line.strip().startswith("ncalls")), 0)
    out = []
    for line in lines[start:]:
        if line.strip():
            line = re.sub(r"\S*/site-packages/", "", line)
            out.append(re.sub(r"\S*/(posegraph_map|benchmarks)/", r"\1/", line).rstrip())
    return "\n".join(out)


def format_table(data: dict) -> str:
    """Stage rows: wall s, CPU s, wall / floor wall, CPU / floor CPU, peak RSS; then run's other timings."""
    floor_s, floor_cpu = data["floor"]["floor_s"], data["floor"]["floor_cpu_s"]
    rows = [
        f"session {data['session']}: {data['captures']} captures, executor {data['executor']}, {data['workers']} workers; "
        f"load average (1 min) {data['load_avg_1min'][0]:.1f} before, {data['load_avg_1min'][1]:.1f} after",
        f"floor (read every image + zxing-cpp once, {data['workers']} processes): {floor_s:.2f} s wall, {floor_cpu:.2f} s CPU",
        f"{'stage':<34} {'wall s':>8} {'CPU s':>8} {'wall/floor':>10} {'CPU/floor':>10} {'peak MB':>8}",
    ]

    def row(name: str, wall: float, cpu: float, mb: float) -> str:
        return f"{name:<34} {wall:8.2f} {cpu:8.2f} {wall / floor_s:10.2f} {cpu / floor_cpu:10.2f} {mb:8.0f}"

    for r in data["stages"]:
        rows.append(row(r["stage"], r["seconds"], r["cpu_s"], r.get("peak_rss_mb", float("nan"))))
    rows.append(row("run total", data["total_s"], data["total_cpu_s"], data["peak_rss_mb"]))
    if data.get("peak_pss_mb") == data.get("peak_pss_mb") and data.get("peak_pss_mb") is not None:
        rows.append(f"peak MB above: RSS of this process + its workers summed (shared pages once per process); "
                    f"peak PSS (shared pages split, sampled each 1 s): {data['peak_pss_mb']:.0f} MB")
    other = {k: v for k, v in data["timings_s"].items() if k not in ("front_end_s", "icp_s", "graph_s", "fusion_s", "total_s")}
    rows.append("other timings of run (wall s): " + ", ".join(f"{k} {v:.2f}" for k, v in other.items()))
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.profile", description=__doc__.splitlines()[0])
    ap.add_argument("session", type=Path)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--executor", choices=("local", "ray"), default="local")
    ap.add_argument("--cprofile", type=int, default=0, metavar="N", help="print the N functions with the most cumulative time")
    ap.add_argument("--json", type=Path, default=None, help="also write every figure as JSON")
    ap.add_argument("--cache", action="store_true", help="use the front-end cache (default: off, every capture computed)")
    args = ap.parse_args(argv)
    data = profile_run(args.session, args.workers, args.executor, args.cprofile, args.cache)
    sys.stdout.write(format_table(data) + "\n")
    if data["cprofile_top"]:
        sys.stdout.write("\ncProfile of the driver process, by cumulative time:\n" + data["cprofile_top"] + "\n")
    if args.json is not None:
        from posegraph_map.stages.report import json_default

        args.json.write_text(json.dumps(data, indent=2, default=json_default))
    return 0


if __name__ == "__main__":
    sys.exit(main())
