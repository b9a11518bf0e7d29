"""CPU seconds of each part of the per-capture front-end, summed over a session's captures, in one process.

    python -m benchmarks.front_end_parts SESSION [--repeat 3] [--every 1]

For every capture (or every ``--every``-th) the parts ``stages.front_end.FrontEndWorker`` runs are
timed as a whole (``worker``) and one by one on the same decoded images: decoding the colour and depth images, the QR cascade
(``qr.detect.detect_codes``), the cloud (``clouds.prepare.prepare_cloud``: its image blocks also on
their own, and the rest, the normals, as the difference) and the fusion frame (``backend.fusion_frame.fusion_frame``). Each part's
time for a capture is the least CPU time (``time.process_time``) of ``--repeat`` runs: on a shared
machine the least is the figure that moves least with the others' load. Run it with two commits'
code on PYTHONPATH, one after the other, to compare them; the load average is printed.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path


def _least_cpu_s(fn, repeat: int):
    best, out = float("inf"), None
    for _ in range(max(1, repeat)):
        t = time.process_time()
        out = fn()
        best = min(best, time.process_time() - t)
    return best, out


def _cloud_blocks(depth, color, camera, prep):
    """The cloud's median depth and image blocks, as ``prepare_cloud`` computes them before the normals."""
    from posegraph_map.clouds.prepare import image_blocks

    return image_blocks(depth, camera, color, prep)


def measure(session_dir: Path, repeat: int = 3, every: int = 1) -> dict:
    from posegraph_map.backend.fusion_frame import fusion_frame
    from posegraph_map.clouds.prepare import prepare_cloud
    from posegraph_map.config import PipelineConfig
    from posegraph_map.qr.detect import detect_codes
    from posegraph_map.session import load_session
    from posegraph_map.stages.front_end import FrontEndWorker

    session = load_session(session_dir)
    cfg = PipelineConfig()
    prep = cfg.clouds.prepare
    worker = FrontEndWorker(session, cfg)  # no cache
    parts = dict.fromkeys(("worker", "decode", "qr", "cloud", "cloud_blocks", "cloud_normals", "fusion_frame"), 0.0)
    captures = session.captures[:: max(1, every)]
    for k in range(0, len(session.captures), max(1, every)):
        capture = session.captures[k]
        parts["worker"] += _least_cpu_s(lambda: worker(k), repeat)[0]
        data = session.read_image_bytes(capture)
        s, (color, depth) = _least_cpu_s(lambda: session.decode_images(capture, *data), repeat)
        parts["decode"] += s
        parts["qr"] += _least_cpu_s(lambda: detect_codes(color, session.camera, depth, capture.id, cfg.qr), repeat)[0]
        parts["cloud"] += _least_cpu_s(lambda: prepare_cloud(depth, session.camera, color, cfg.clouds), repeat)[0]
        parts["cloud_blocks"] += _least_cpu_s(lambda: _cloud_blocks(depth, color, session.camera, prep), repeat)[0]
        parts["fusion_frame"] += _least_cpu_s(lambda: fusion_frame(color, depth, session.camera, cfg.fusion), repeat)[0]
    parts["cloud_normals"] = parts["cloud"] - parts["cloud_blocks"]  # the normals (and the cap), as the difference
    return {"session": str(session_dir), "captures": len(captures), "repeat": repeat, "cpu_s": parts}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("session", type=Path)
    parser.add_argument("--repeat", type=int, default=3, help="runs of each part per capture; the least CPU time counts")
    parser.add_argument("--every", type=int, default=1, help="time every N-th capture only")
    args = parser.parse_args(argv)
    load_before = os.getloadavg()[0]
    out = measure(args.session, args.repeat, args.every)
    print(f"session {out['session']}: {out['captures']} captures, least CPU of {out['repeat']} runs each; "
          f"load average (1 min) {load_before:.1f} before, {os.getloadavg()[0]:.1f} after")
    print("part                 CPU s")
    for name, s in out["cpu_s"].items():
        print(f"{name:<18} {s:8.2f}")
    print("(worker: a whole capture as the front-end runs it, reading the files included; the parts below it on their own:\n"
          " cloud_normals = cloud - cloud_blocks; cloud and fusion_frame each with their own depth histogram)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
