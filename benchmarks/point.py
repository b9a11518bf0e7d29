"""One measurement in its own process, so that its memory peak is its own.

    python -m benchmarks.point run SESSION --json OUT.json [--workers 2]
    python -m benchmarks.point floor SESSION --json OUT.json [--workers 2]
    python -m benchmarks.point accuracy SESSION --json OUT.json [--methods a,b] [--ablations x,y]

``run`` is ``posegraph-map run`` end to end (every output written to a temporary folder, then
deleted) with wall-clock time and peak RSS per stage; ``floor`` only reads every colour and
depth image and runs zxing-cpp once on it (the pipeline's settings), on as many worker processes: the least any
pipeline over these images must spend; ``accuracy`` runs every method side by side
(``harness.run_accuracy``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import multiprocessing
import shutil
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from benchmarks.monitor import MemorySampler, StageProgress, cpu_s, maxrss_mb

@dataclass(frozen=True)
class _FloorWorker:
    """Reads one capture's images and runs zxing-cpp once on its colour image, with the pipeline's own
    zxing settings (``session`` without its captures list): issue 16's floor. Not the whole QR cascade
    (``qr.detect.decode_image``: zxing again on the masked image, OpenCV, the candidates), which is the
    front-end's own work and was, until this was mended, counted in the floor."""

    session: object

    def __call__(self, capture) -> int:
        from posegraph_map.qr.config import QRConfig
        from posegraph_map.qr.detect import to_gray
        from posegraph_map.qr.zxing_decoder import read_qr

        color = self.session.read_color(capture)
        self.session.read_depth(capture)
        d = QRConfig().decode
        results = read_qr(to_gray(color), text_mode=d.text_mode, try_rotate=d.try_rotate,
                          try_downscale=d.try_downscale, try_invert=d.try_invert)
        return sum(r.valid for r in results)


def measure_floor(session_dir: Path, workers: int) -> dict:
    from posegraph_map.session import load_session

    t0 = time.perf_counter()
    session = load_session(session_dir)
    n = len(session.captures)
    with MemorySampler() as mem:
        t = time.perf_counter()
        cpu0 = cpu_s()
        worker = _FloorWorker(dataclasses.replace(session, captures=[]))
        if workers <= 1:
            decoded = sum(map(worker, session.captures))
        else:
            ctx = multiprocessing.get_context("fork")
            with ProcessPoolExecutor(workers, mp_context=ctx) as pool:
                decoded = sum(pool.map(worker, session.captures, chunksize=max(1, min(8, n // (4 * workers)))))
        floor_s = time.perf_counter() - t
        floor_cpu_s = cpu_s() - cpu0
    return {"captures": n, "floor_s": floor_s, "floor_cpu_s": floor_cpu_s, "load_s": t - t0, "codes_decoded": decoded, "workers": workers,
            "peak_rss_mb": mem.peak_mb(), **maxrss_mb()}


def measure_run(session_dir: Path, workers: int) -> dict:
    from posegraph_map.config import PipelineConfig
    from posegraph_map.pipeline import run

    cfg = PipelineConfig(workers=workers)
    stages = StageProgress()
    tmp = Path(tempfile.mkdtemp(prefix="pgm-bench-"))
    try:
        with MemorySampler() as mem:
            t = time.perf_counter()
            cpu0 = cpu_s()
            result = run(session_dir, tmp / "out", cfg, stages, recorder_mode="save")
            total_s = time.perf_counter() - t
            total_cpu_s = cpu_s() - cpu0
        out_mb = sum(p.stat().st_size for p in (tmp / "out").rglob("*") if p.is_file()) / 2**20
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    report = result.report
    return {
        "captures": len(result.session.captures),
        "total_s": total_s,
        "total_cpu_s": total_cpu_s,
        "timings_s": {k: float(v) for k, v in result.timings.items() if k.endswith("_s")},
        "stages": stages.table(mem),
        "peak_rss_mb": mem.peak_mb(),
        **maxrss_mb(),
        "output_mb": out_mb,
        "icp_edges": len(result.edges),
        "qr_observations": report["codes"]["observations"],
        "accuracy": report.get("accuracy", {}),
        "warnings": len(result.warnings),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.point", description=__doc__.splitlines()[0])
    ap.add_argument("what", choices=("run", "floor", "accuracy"))
    ap.add_argument("session", type=Path)
    ap.add_argument("--json", type=Path, required=True, help="where to write the measurement")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--methods", default=None, help="comma-separated method names (accuracy only; default all)")
    ap.add_argument("--ablations", default=None, help="comma-separated ablations (accuracy only; default all)")
    args = ap.parse_args(argv)
    if args.what == "accuracy":
        from benchmarks.harness import run_accuracy
        from posegraph_map.stages.report import json_default

        split = lambda s: None if s is None else tuple(x for x in s.split(",") if x)  # noqa: E731
        with MemorySampler() as mem:
            data = run_accuracy(args.session, args.workers, split(args.methods), split(args.ablations))
        data.update(peak_rss_mb=mem.peak_mb(), **maxrss_mb())
    else:
        from posegraph_map.stages.report import json_default

        data = (measure_run if args.what == "run" else measure_floor)(args.session, args.workers)
    args.json.write_text(json.dumps(data, indent=2, default=json_default))
    return 0


if __name__ == "__main__":
    sys.exit(main())
