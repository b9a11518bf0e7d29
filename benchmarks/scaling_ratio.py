"""Issue 16's scaling figures from two ``benchmarks.profile --json`` files: a large point and a small one.

    python -m benchmarks.profile BIG_SESSION --workers 2 --json big.json
    python -m benchmarks.subset BIG_SESSION SMALL_SESSION --every 10
    python -m benchmarks.profile SMALL_SESSION --workers 2 --json small.json
    python -m benchmarks.scaling_ratio big.json small.json

Prints, for each point, the run's wall and CPU seconds against its floor (measured in the same
process just before it) and its peak memory, then time(big) / time(small) for the run and for each
stage, in wall and in CPU seconds, with the load averages the two were measured under (the
machine may be shared: CPU seconds depend on the others' load much less than wall seconds).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def point_summary(data: dict) -> dict:
    """The figures of one ``benchmarks.profile`` JSON that issue 16's targets are about."""
    floor = data["floor"]
    return {
        "session": data["session"],
        "captures": data["captures"],
        "executor": data["executor"],
        "workers": data["workers"],
        "wall_s": data["total_s"],
        "cpu_s": data["total_cpu_s"],
        "floor_wall_s": floor["floor_s"],
        "floor_cpu_s": floor["floor_cpu_s"],
        "x_floor_wall": data["total_s"] / floor["floor_s"],
        "x_floor_cpu": data["total_cpu_s"] / floor["floor_cpu_s"],
        "peak_rss_mb": data["peak_rss_mb"],
        "peak_pss_mb": data.get("peak_pss_mb", float("nan")),
        "load": data["load_avg_1min"],
        "stages": {r["stage"]: (r["seconds"], r["cpu_s"]) for r in data["stages"]},
    }


def ratios(big: dict, small: dict) -> dict:
    """time(big) / time(small) for the run and for each stage both have, wall and CPU."""
    out = {"run": (big["wall_s"] / small["wall_s"], big["cpu_s"] / small["cpu_s"])}
    for name, (wall, cpu) in big["stages"].items():
        if name in small["stages"]:
            s_wall, s_cpu = small["stages"][name]
            out[name] = (wall / s_wall if s_wall else float("nan"), cpu / s_cpu if s_cpu else float("nan"))
    return out


def format_report(big: dict, small: dict) -> str:
    lines = []
    for p in (big, small):
        lines.append(
            f"{p['session']}: {p['captures']} captures, {p['executor']} executor, {p['workers']} workers; "
            f"load (1 min) {p['load'][0]:.1f} before, {p['load'][1]:.1f} after"
        )
        lines.append(
            f"  run {p['wall_s']:.1f} s wall, {p['cpu_s']:.1f} s CPU; floor {p['floor_wall_s']:.1f} s wall, "
            f"{p['floor_cpu_s']:.1f} s CPU; run / floor {p['x_floor_wall']:.2f} (wall), {p['x_floor_cpu']:.2f} (CPU); "
            f"peak RSS sum {p['peak_rss_mb']:.0f} MB, peak PSS sum {p['peak_pss_mb']:.0f} MB"
        )
    lines.append(f"time({big['captures']}) / time({small['captures']}), wall and CPU:")
    for name, (wall, cpu) in ratios(big, small).items():
        lines.append(f"  {name:<34} {wall:7.2f} {cpu:7.2f}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.scaling_ratio", description=__doc__.splitlines()[0])
    ap.add_argument("big", type=Path, help="benchmarks.profile --json of the large point (e.g. 1000 captures)")
    ap.add_argument("small", type=Path, help="the same of the small point (e.g. its every-10th subset)")
    args = ap.parse_args(argv)
    big, small = (point_summary(json.loads(p.read_text())) for p in (args.big, args.small))
    sys.stdout.write(format_report(big, small) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
