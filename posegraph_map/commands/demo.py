"""``posegraph-map demo``: simulate the ``paper`` wall once (cached) and map it."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Optional

import typer


def default_cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "posegraph-map"


def demo_command(
    out: Path = typer.Option(Path("out/demo"), "--out", "-o", help="Output folder (an earlier demo output there is replaced)."),
    scenario: str = typer.Option("paper", "--scenario", help="Scenario name under datasets/ or a YAML path."),
    seed: int = typer.Option(0, "--seed", help="Simulator seed."),
    cache: Optional[Path] = typer.Option(None, "--cache", help="Where the simulated session is kept (default ~/.cache/posegraph-map)."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bars and no summary table."),
) -> None:
    """Simulate a wall scan (once; cached) and run the full pipeline on it.

    Example:

      posegraph-map demo --out out/demo && rerun out/demo/recording.rrd
    """
    from rich.console import Console

    from posegraph_map.config import PipelineConfig
    from posegraph_map.pipeline import run
    from posegraph_map.progress import make_progress
    from posegraph_map.simulator import simulate
    from posegraph_map.viz.summary import print_run_summary

    console = Console(stderr=False)
    session = (cache or default_cache_dir()) / f"{Path(scenario).stem}-seed{seed}"
    if not (session / "session.yaml").is_file():
        if not quiet:
            console.print(f"simulating the '{scenario}' scenario into {session} (once) ...")
        simulate(scenario, session, seed=seed)
    result = run(session, out, PipelineConfig(), make_progress(quiet), overwrite=True)
    if not quiet:
        print_run_summary(result.report, console)
        console.print(f"\nOutputs in {out}/ (qr_map.csv, map.ply, wall_map.png, report.json, ...)")
        console.print(f"Open the recording with:  rerun {out / 'recording.rrd'}")


def register(app: typer.Typer) -> None:
    app.command("demo")(demo_command)
