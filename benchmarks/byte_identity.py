"""Are two commits' outputs byte-identical? ``posegraph-map run`` with each commit's code on each session.

Each ref is checked out into a temporary git worktree (detached, removed afterwards) and run as
a fresh process with that worktree first on PYTHONPATH, in an empty front-end cache of its own
(a temporary XDG_CACHE_HOME), so neither run reads the other's results. The deliverables
``qr_map.csv``, ``cameras.csv`` and ``hand_eye.yaml`` are compared byte for byte; the table says
which are identical. Exit 0 when every file is identical, 1 when one differs, 2 when a run fails.

    python -m benchmarks.byte_identity --before main --after HEAD /tmp/sim/paper /tmp/sim/faults
    python -m benchmarks.byte_identity --before 9aaae3c^ --after 9aaae3c /tmp/sim/paper

Extra arguments after ``--`` go to every run, e.g. ``-- --set workers=1``.
"""

from __future__ import annotations

import argparse
import filecmp
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

DELIVERABLES = ("qr_map.csv", "cameras.csv", "hand_eye.yaml")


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


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    extra = argv[argv.index("--") + 1 :] if "--" in argv else []
    argv = argv[: argv.index("--")] if "--" in argv else argv
    ap = argparse.ArgumentParser(prog="python -m benchmarks.byte_identity", description=__doc__.splitlines()[0])
    ap.add_argument("--before", required=True, help="Git ref of the code before (e.g. main, 9aaae3c^).")
    ap.add_argument("--after", default="HEAD", help="Git ref of the code after (default HEAD; commit your changes first).")
    ap.add_argument("--repo", type=Path, default=Path(__file__).resolve().parents[1], help="The git repository (default: this one).")
    ap.add_argument("--keep", type=Path, default=None, help="Keep the outputs under this folder (default: removed).")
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
                rows.append((s.name, name, verdict))
                if verdict != "identical" and status == 0:
                    status = 1
    finally:
        for side in ("before", "after"):
            if (work / side).exists():
                subprocess.run(["git", "-C", str(args.repo), "worktree", "remove", "--force", str(work / side)], capture_output=True)
        shutil.rmtree(work, ignore_errors=True)
    width = max([len(r[0]) for r in rows] + [7])
    print(f"{'session':<{width}}  {'file':<13}  result")
    for session, name, verdict in rows:
        print(f"{session:<{width}}  {name:<13}  {verdict}")
    print("all identical" if status == 0 else ("outputs differ" if status == 1 else "a run failed"))
    return status


if __name__ == "__main__":
    sys.exit(main())
