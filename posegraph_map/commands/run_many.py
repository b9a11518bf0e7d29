"""``posegraph-map run-many SESSION... --out-root DIR``: a fleet of sessions, each as ``run``."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from posegraph_map.commands.run import CONFIG_HELP, EXECUTOR_HELP, RAY_ADDRESS_HELP, SET_HELP


def out_dirs_of(sessions: list[Path], out_root: Path) -> list[Path]:
    """OUT-ROOT/<session folder name> for each session; two sessions of the same name are refused."""
    from posegraph_map.errors import InputError

    seen: dict[str, Path] = {}
    for s in sessions:
        name = Path(s).resolve().name
        if name in seen:
            raise InputError(s, f"has the same folder name as {seen[name]}: both would write {out_root / name}")
        seen[name] = Path(s)
    return [out_root / Path(s).resolve().name for s in sessions]


def run_many_command(
    sessions: list[Path] = typer.Argument(..., help="Session folders; each one's outputs go to OUT-ROOT/<folder name>."),
    out_root: Path = typer.Option(..., "--out-root", help="Folder for the outputs, one sub-folder per session."),
    config: Optional[Path] = typer.Option(None, "--config", "-c", help=CONFIG_HELP),
    set_: list[str] = typer.Option([], "--set", help=SET_HELP),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace sub-folders holding an earlier run's output."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bars."),
    executor: str = typer.Option("local", "--executor", help=EXECUTOR_HELP),
    ray_address: Optional[str] = typer.Option(None, "--ray-address", help=RAY_ADDRESS_HELP),
) -> None:
    """Run every session, one after another, each one's stages on the same executor (one Ray for all).

    Every OUT-ROOT/<name> is checked before the first session starts; each is written whole
    or not at all. The first session with bad input stops the fleet (exit 2, one line naming
    the file); the sessions before it keep their complete outputs.

    Examples:

      posegraph-map run-many /data/wall_a /data/wall_b --out-root /data/maps --executor ray

      posegraph-map run-many /data/wall_* --out-root /data/maps --executor ray --ray-address auto
    """
    from posegraph_map.config import load_config
    from posegraph_map.executors import make_executor
    from posegraph_map.pipeline import run
    from posegraph_map.progress import make_progress
    from posegraph_map.stages.outputs import check_out_dir

    cfg = load_config(config, set_)
    outs = out_dirs_of(sessions, out_root)
    for out in outs:
        check_out_dir(out, overwrite)
    pool = make_executor(executor, cfg.workers, ray_address)
    try:
        for session, out in zip(sessions, outs):
            result = run(session, out, cfg, make_progress(quiet), overwrite=overwrite, executor=pool)
            t = result.report.get("timings_s", {}).get("total_s", float("nan"))
            typer.echo(f"{session} -> {out} ({len(result.graph.landmarks)} codes, {t:.1f} s)")
    finally:
        pool.close()


def register(app: typer.Typer) -> None:
    app.command("run-many")(run_many_command)
