"""The front-end cache's speed-up: ``posegraph-map run`` twice on one session with an empty cache.

The first run computes every capture's front-end and stores it; the second (the same command,
as after a crash or with another back-end setting) reads it back. Each run is a fresh process,
as a user would start it; the cache lives in a temporary XDG_CACHE_HOME, removed afterwards.

    python -m benchmarks.cache_rerun /tmp/sim/paper
    posegraph-map simulate large /tmp/large400 --scale 2 --resolution 640x480
    python -m benchmarks.cache_rerun /tmp/large400

Extra arguments after ``--`` go to both runs, e.g. ``-- --set workers=1``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def timed_run(session: Path, out: Path, env: dict, extra: list[str]) -> dict:
    cmd = [sys.executable, "-m", "posegraph_map.cli", "run", str(session), "--out", str(out), "--quiet", *extra]
    start = time.perf_counter()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall_s = time.perf_counter() - start
    if proc.returncode != 0:
        raise SystemExit(f"run failed (exit {proc.returncode}):\n{proc.stderr}")
    report = json.loads((out / "report.json").read_text())
    return {"wall_s": wall_s, "front_end_s": report["timings_s"].get("front_end_s"), "cache": report.get("cache", {}),
            "captures": report["captures"]["total"]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.cache_rerun", description=__doc__.splitlines()[0])
    ap.add_argument("session", type=Path)
    ap.add_argument("extra", nargs="*", help="arguments for both runs (after --)")
    args = ap.parse_args(argv)
    work = Path(tempfile.mkdtemp(prefix="cache-rerun-"))
    try:
        env = {**os.environ, "XDG_CACHE_HOME": str(work / "cache")}
        first = timed_run(args.session, work / "out1", env, args.extra)
        second = timed_run(args.session, work / "out2", env, args.extra)
        same = all((work / "out1" / n).read_bytes() == (work / "out2" / n).read_bytes()
                   for n in ("qr_map.csv", "cameras.csv", "hand_eye.yaml"))
        cache_mb = sum(p.stat().st_size for p in (work / "cache").rglob("*") if p.is_file()) / 1e6
    finally:
        shutil.rmtree(work, ignore_errors=True)
    print(f"session {args.session} ({first['captures']} captures), extra args {args.extra or 'none'}")
    print(f"first run  (empty cache): {first['wall_s']:7.1f} s wall, front-end {first['front_end_s']:6.1f} s, cache {first['cache']}")
    print(f"second run (warm cache):  {second['wall_s']:7.1f} s wall, front-end {second['front_end_s']:6.1f} s, cache {second['cache']}")
    print(f"speed-up: {first['wall_s'] / second['wall_s']:.2f}x wall, front-end {first['front_end_s'] / max(second['front_end_s'], 1e-9):.1f}x; "
          f"cache {cache_mb:.1f} MB; qr_map.csv, cameras.csv, hand_eye.yaml identical: {same}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
