"""``posegraph-map validate SESSION``: check a whole session against the spec."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import typer


def _summary_lines(summary: dict, session) -> list[str]:
    stations = ", ".join(
        f"{s.id} ({'fixed' if s.fixed else f'sigma {s.sigma_translation_m:g} m / {s.sigma_rotation_rad:g} rad'})"
        for s in session.stations.values()
    )
    cam = session.camera
    return [
        f"session   {summary['name']}  ({session.root})",
        f"captures  {summary['captures']}",
        f"stations  {summary['stations']}: {stations}",
        f"camera    {summary['camera']}  fx {cam.fx:g} fy {cam.fy:g} cx {cam.cx:g} cy {cam.cy:g}  depth scale {cam.depth_scale:g} m",
        f"arm       {session.arm_model}, orientation {summary['orientation']}, joint columns q1..q6: "
        f"{'yes' if summary['joint_columns'] else 'no'}",
        f"depth     median valid fraction {summary['median_valid_depth_fraction']:.3f}"
        + (f" ({summary['captures_without_depth_by_design']} captures recorded without depth)"
           if summary["captures_without_depth_by_design"] else ""),
    ]


def validate(
    session_dir: Path = typer.Argument(..., metavar="SESSION", help="Session folder (session.yaml, captures.csv, color/, depth/)."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON instead of text."),
) -> None:
    """Check a scan session: every key, row and image. Exit status 2 with a one-line error if anything is wrong.

    Examples:

      posegraph-map validate /tmp/paper

      posegraph-map validate /tmp/paper --json | jq .captures
    """
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from posegraph_map.session import load_truth, load_session, validate_session

    session = load_session(session_dir)
    truth = load_truth(session_dir)  # simulator sessions only; a bad truth/ file is an error too
    show_bar = sys.stderr.isatty() and not as_json
    if show_bar:
        columns = (TextColumn("opening images"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn())
        with Progress(*columns, transient=True) as bar:
            task = bar.add_task("images", total=len(session.captures))
            summary = validate_session(session, progress=lambda: bar.advance(task))
    else:
        summary = validate_session(session)
    empty = summary["empty_depth_captures"]
    truth_text = "absent" if truth is None else f"present ({len(truth.T_world_camera)} true camera poses, {len(truth.qr_codes)} QR codes)"
    if as_json:
        typer.echo(json.dumps({**summary, "root": str(session.root), "truth": truth is not None, "ok": True}, indent=2))
    else:
        for line in _summary_lines(summary, session) + [f"truth     {truth_text}"]:
            typer.echo(line)
    if empty:
        shown = ", ".join(str(i) for i in empty[:20]) + (" ..." if len(empty) > 20 else "")
        typer.echo(f"warning: {len(empty)} capture(s) have an empty depth image (no valid pixel): ids {shown}", err=True)
    if not as_json:
        typer.echo("ok")


def register(app: typer.Typer) -> None:
    app.command("validate")(validate)
