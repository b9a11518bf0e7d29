"""``posegraph-map bench [--quick] [--out BENCHMARKS.md]``: the benchmark (the repo's ``benchmarks/`` package)."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Optional

import typer


def _import_benchmarks():
    try:
        import benchmarks.cli as cli
    except ImportError:
        repo = Path(__file__).resolve().parents[2]
        if not (repo / "benchmarks" / "cli.py").is_file():
            raise typer.BadParameter("the benchmarks/ package is not here: run from a source checkout of posegraph-map")
        sys.path.insert(0, str(repo))
        import benchmarks.cli as cli
    return cli


def bench_command(
    quick: bool = typer.Option(False, "--quick", help="Paper scenario only, scaling at 25 and 100 captures (minutes, not half an hour)."),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="Markdown file to write (default: BENCHMARKS.md in the repo)."),
    plots: Optional[Path] = typer.Option(None, "--plots", help="Folder for the PNG plots (default: docs/benchmarks beside --out)."),
    cache: Optional[Path] = typer.Option(None, "--cache", help="Simulated sessions and raw results (default /tmp/posegraph-map-bench)."),
    seed: int = typer.Option(0, "--seed", help="Simulator seed."),
    workers: int = typer.Option(2, "--workers", help="Worker processes of the pipeline."),
    scaling: Optional[str] = typer.Option(None, "--scaling", help="Capture counts of the scaling points, e.g. 25,100,400,1000."),
    extra_scaling: Optional[str] = typer.Option(
        None, "--extra-scaling", help="Extra scaling points at another colour resolution, e.g. 1000@640x480 (cheaper to simulate)."
    ),
) -> None:
    """Benchmark posegraph-map against the seed method, OpenCV hand-eye + merge and Open3D multiway registration.

    Simulates what it needs (cached), runs every method side by side, runs the scaling points in
    subprocesses, and writes BENCHMARKS.md with plots.

    Examples:

      posegraph-map bench --quick --out /tmp/BENCH.md

      posegraph-map bench                      # the full benchmark, about half an hour on 2 cores
    """
    cli = _import_benchmarks()
    from benchmarks.harness import run_benchmark

    run_benchmark(cli.options_from(quick, out, cache, plots, seed, workers, scaling, extra_scaling))


def register(app: typer.Typer) -> None:
    app.command("bench")(bench_command)
