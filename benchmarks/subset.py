"""A session of every k-th capture of another one (same world, camera and stations), for scaling ratios.

    python -m benchmarks.subset SESSION OUT --every 10

OUT gets ``session.yaml`` and ``truth/`` copied, the kept rows of ``captures.csv`` (ids
unchanged) and symbolic links to their colour and depth images (nothing is re-encoded). Every
station keeps its share of captures, so a 1000-capture session gives a 100-capture one of the
same scene: ``time(1000) / time(100)`` compares like with like (the kept captures overlap less,
so the subset registers fewer pairs per capture). OUT must not exist or be empty.
"""

from __future__ import annotations

import argparse
import csv
import shutil
import sys
from pathlib import Path


def write_subset(session: Path, out: Path, every: int) -> int:
    """Write the subset into ``out``; returns the number of captures kept."""
    if every < 1:
        raise ValueError(f"--every must be at least 1, got {every}")
    if out.exists() and any(out.iterdir()):
        raise FileExistsError(f"{out} exists and is not empty")
    with (session / "captures.csv").open(newline="") as fh:
        reader = csv.DictReader(fh)
        fields = list(reader.fieldnames or [])
        rows = list(reader)
    kept = rows[::every]
    out.mkdir(parents=True, exist_ok=True)
    shutil.copy2(session / "session.yaml", out / "session.yaml")
    if (session / "truth").is_dir():
        shutil.copytree(session / "truth", out / "truth")
    for row in kept:
        for column in ("color", "depth"):
            link = out / row[column]
            link.parent.mkdir(parents=True, exist_ok=True)
            link.symlink_to((session / row[column]).resolve())
    with (out / "captures.csv").open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=fields, lineterminator="\n")
        writer.writeheader()
        writer.writerows(kept)
    return len(kept)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.subset", description=__doc__.splitlines()[0])
    ap.add_argument("session", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--every", type=int, default=10, help="keep captures 0, k, 2k, ... of captures.csv (default 10)")
    args = ap.parse_args(argv)
    try:
        n = write_subset(args.session, args.out, args.every)
    except (OSError, ValueError) as err:
        sys.stderr.write(f"error: {err}\n")
        return 2
    sys.stdout.write(f"{args.out}: {n} captures (every {args.every}th of {args.session})\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
