"""Are two commits' outputs byte-identical? ``posegraph-map run`` with each commit's code on each session.

Each ref is checked out into a temporary git worktree (detached, removed afterwards) and run as
a fresh process with that worktree first on PYTHONPATH, in an empty front-end cache of its own
(a temporary XDG_CACHE_HOME), so neither run reads the other's results. The deliverables
``qr_map.csv``, ``cameras.csv`` and ``hand_eye.yaml`` are compared byte for byte; the table says
which are identical. Exit 0 when every file is identical, 1 when one differs, 2 when a run fails.

    python -m benchmarks.byte_identity --before main --after HEAD /tmp/sim/paper /tmp/sim/faults
    python -m benchmarks.byte_identity --before 9aaae3c^ --after 9aaae3c /tmp/sim/paper

Extra arguments after ``--`` go to every run, e.g. ``-- --set workers=1``. ``--numbers`` also prints, for a
deliverable that differs, the largest difference of its numbers, and for report.json the largest difference per
top-level section (timings left out): whether a change moved the estimates by rounding only.
"""

from __future__ import annotations

import argparse
import filecmp
import json
import math
import re
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

DELIVERABLES = ("qr_map.csv", "cameras.csv", "hand_eye.yaml")
_NUMBER = re.compile(r"[-+]?(?:\d+\.\d*|\.\d+|\d+)(?:[eE][-+]?\d+)?")
TIMING_KEYS = ("timings_s", "total_s", "front_end_per_capture_s", "cache")  # report.json sections that are clocks


def _git(repo: Path, *args: str) -> str:
    return subprocess.run(["git", "-C", str(repo), *args], check=True, capture_output=True, text=True).stdout.strip()


def checkout(repo: Path, ref: str, where: Path) -> str:
    """``ref`` as a detached worktree at ``where``; its full commit hash."""
    commit = _git(repo, "rev-parse", "--verify", f"{ref}^{{commit}}")
    _git(repo, "worktree", "add", "--detach", str(where), commit)
    return commit


def imported_from(code: Path) -> Path:
    """Where ``posegraph_map`` is imported from with the worktree ``code`` on PYTHONPATH (it must be that worktree)."""
    env = {**os.environ, "PYTHONPATH": str(code)}
    probe = "import posegraph_map; print(posegraph_map.__file__)"
    return Path(subprocess.run([sys.executable, "-c", probe], env=env, cwd=code, check=True, capture_output=True, text=True).stdout.strip())


def run(code: Path, session: Path, out: Path, cache: Path, extra: list[str]) -> subprocess.CompletedProcess:
    """``posegraph-map run session --out out`` with the code of the worktree ``code``."""
    env = {**os.environ, "PYTHONPATH": str(code), "XDG_CACHE_HOME": str(cache)}
    cmd = [sys.executable, "-m", "posegraph_map.cli", "run", str(session), "--out", str(out), "--quiet", *extra]
    return subprocess.run(cmd, env=env, cwd=code, capture_output=True, text=True)


def compare(before: Path, after: Path) -> dict[str, str]:
    """Per deliverable: ``identical``, ``DIFFERENT`` or which side lacks it."""
    verdict = {}
    for name in DELIVERABLES:
        a, b = before / name, after / name
        if not a.is_file() or not b.is_file():
            verdict[name] = "missing " + " and ".join(side for side, p in (("before", a), ("after", b)) if not p.is_file())
        else:
            verdict[name] = "identical" if filecmp.cmp(a, b, shallow=False) else "DIFFERENT"
    return verdict


def number_difference(a: Path, b: Path) -> str:
    """The largest absolute difference of the numbers of two text files with the same layout, and relative to the
    largest number there; or why they cannot be compared."""
    x = [float(v) for v in _NUMBER.findall(a.read_text())]
    y = [float(v) for v in _NUMBER.findall(b.read_text())]
    if len(x) != len(y):
        return f"{len(x)} vs {len(y)} numbers: another layout"
    if not x:
        return "no numbers"
    diff = max(abs(u - v) for u, v in zip(x, y))
    scale = max(max(abs(u) for u in x), 1e-300)
    return f"largest difference {diff:.3g} ({diff / scale:.3g} of the largest number, {scale:.3g})"


def _leaves(tree, path: str = ""):
    if isinstance(tree, dict):
        for k, v in tree.items():
            yield from _leaves(v, f"{path}/{k}")
    elif isinstance(tree, list):
        for i, v in enumerate(tree):
            yield from _leaves(v, f"{path}[{i}]")
    else:
        yield path, tree


def _segment(path: str, name: str) -> bool:
    """Whether ``name`` is one whole key of a leaf's path (``/a/b[3]/c``), not part of a longer key."""
    return name in re.split(r"[/\[\]]", path)


def report_differences(a: Path, b: Path) -> list[tuple[str, str]]:
    """Per top-level section of two report.json files (timings left out): ``identical`` or its largest relative
    difference of a number (|x - y| / max(|x|, |y|)) with where, or what else differs."""
    ra, rb = json.loads(a.read_text()), json.loads(b.read_text())
    rows = []
    for key in sorted(set(ra) | set(rb)):
        if key in TIMING_KEYS:
            continue
        if key not in ra or key not in rb:
            rows.append((key, "only in " + ("after" if key in rb else "before")))
            continue
        la, lb = ({path: v for path, v in _leaves(r[key]) if not any(_segment(path, t) for t in TIMING_KEYS)} for r in (ra, rb))
        if la.keys() != lb.keys():
            rows.append((key, "another layout"))
            continue
        worst, where, other = 0.0, "", []
        for path, u in la.items():
            v = lb[path]
            if isinstance(u, (int, float)) and isinstance(v, (int, float)) and not isinstance(u, bool):
                if u == v or (isinstance(u, float) and isinstance(v, float) and math.isnan(u) and math.isnan(v)):
                    continue
                if not (math.isfinite(u) and math.isfinite(v)):  # a NaN or an infinity on one side: no ratio says it
                    other.append(path)
                    continue
                rel = abs(u - v) / max(abs(u), abs(v))
                if rel > worst:
                    worst, where = rel, f"{path} {u!r} -> {v!r}"
            elif u != v:
                other.append(path)
        if not worst and not other:
            rows.append((key, "identical"))
        else:
            text = f"largest relative difference {worst:.3g} at {where}" if worst else ""
            rows.append((key, "; ".join(t for t in (text, f"{len(other)} non-numbers differ ({other[0]})" if other else "") if t)))
    return rows


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    extra = argv[argv.index("--") + 1 :] if "--" in argv else []
    argv = argv[: argv.index("--")] if "--" in argv else argv
    ap = argparse.ArgumentParser(prog="python -m benchmarks.byte_identity", description=__doc__.splitlines()[0])
    ap.add_argument("--before", required=True, help="Git ref of the code before (e.g. main, 9aaae3c^).")
    ap.add_argument("--after", default="HEAD", help="Git ref of the code after (default HEAD; commit your changes first).")
    ap.add_argument("--repo", type=Path, default=Path(__file__).resolve().parents[1], help="The git repository (default: this one).")
    ap.add_argument("--keep", type=Path, default=None, help="Keep the outputs under this folder (default: removed).")
    ap.add_argument("--numbers", action="store_true", help="Also the largest differences of the numbers (see above).")
    ap.add_argument("sessions", type=Path, nargs="+", help="Session folders to run.")
    args = ap.parse_args(argv)
    for s in args.sessions:
        if not (s / "session.yaml").is_file():
            print(f"{s}: not a session folder (no session.yaml)", file=sys.stderr)
            return 2
    work = Path(tempfile.mkdtemp(prefix="byte-identity-"))
    outs = args.keep.resolve() if args.keep else work / "out"
    status = 0
    rows: list[tuple[str, str, str]] = []
    numbers: list[tuple[str, str, str]] = []
    try:
        commits = {}
        for side in ("before", "after"):
            commits[side] = checkout(args.repo, getattr(args, side), work / side)
            if not imported_from(work / side).is_relative_to(work / side):
                print(f"posegraph_map is not imported from the {side} worktree (an installed copy shadows PYTHONPATH)", file=sys.stderr)
                return 2
        print(f"before: {args.before} = {commits['before'][:10]}\nafter:  {args.after} = {commits['after'][:10]}")
        for s in args.sessions:
            done = {}
            for side in ("before", "after"):
                out = outs / side / s.name
                shutil.rmtree(out, ignore_errors=True)
                out.parent.mkdir(parents=True, exist_ok=True)
                proc = run(work / side, s.resolve(), out, work / f"cache-{side}", extra)
                if proc.returncode != 0:
                    last = (proc.stderr.strip().splitlines() or ["(no message)"])[-1]
                    print(f"{s.name}: the {side} run failed (exit {proc.returncode}): {last}", file=sys.stderr)
                    status = 2
                done[side] = out
            for name, verdict in compare(done["before"], done["after"]).items():
                if verdict == "DIFFERENT" and args.numbers:
                    verdict += ": " + number_difference(done["before"] / name, done["after"] / name)
                rows.append((s.name, name, verdict))
                if verdict != "identical" and status == 0:
                    status = 1
            if args.numbers and all((done[side] / "report.json").is_file() for side in done):
                for section, verdict in report_differences(done["before"] / "report.json", done["after"] / "report.json"):
                    numbers.append((s.name, section, verdict))
    finally:
        for side in ("before", "after"):
            if (work / side).exists():
                subprocess.run(["git", "-C", str(args.repo), "worktree", "remove", "--force", str(work / side)], capture_output=True)
        shutil.rmtree(work, ignore_errors=True)
    width = max([len(r[0]) for r in rows] + [7])
    print(f"{'session':<{width}}  {'file':<13}  result")
    for session, name, verdict in rows:
        print(f"{session:<{width}}  {name:<13}  {verdict}")
    if numbers:
        print("\nreport.json, per section (timings left out):")
        for session, section, verdict in numbers:
            print(f"{session:<{width}}  {section:<32}  {verdict}")
    print("all identical" if status == 0 else ("outputs differ" if status == 1 else "a run failed"))
    return status


if __name__ == "__main__":
    sys.exit(main())
