"""``posegraph-map run SESSION --out OUT`` and ``posegraph-map calibrate SESSION --out FILE``."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

CONFIG_HELP = "YAML file with config sections (see OUT/config.yaml of any run for every key)."
SET_HELP = "Override one setting, e.g. --set backend.robust_kernel=cauchy (repeatable; value read as YAML)."
EXECUTOR_HELP = (
    "Where the per-capture front-end, the per-pair ICP and fusion's image reading run: 'local' (config 'workers' "
    "processes) or 'ray' (Ray tasks; needs pip install 'posegraph-map[ray]'). The outputs are the same."
)
RAY_ADDRESS_HELP = "With --executor ray: join this Ray cluster (e.g. 'auto', 'HEAD:6379', 'ray://HEAD:10001') instead of starting a local Ray."
NO_CACHE_HELP = "Neither read nor write the front-end cache (~/.cache/posegraph-map, or $XDG_CACHE_HOME/posegraph-map)."


def _with_no_cache(set_: list[str], no_cache: bool) -> list[str]:
    return [*set_, "cache.enabled=false"] if no_cache else list(set_)


def _sink(spawn: bool, connect: Optional[str], serve: bool) -> tuple[str, Optional[str]]:
    chosen = [name for name, on in (("spawn", spawn), ("connect", connect is not None), ("serve", serve)) if on]
    if len(chosen) > 1:
        raise typer.BadParameter("choose at most one of --spawn, --connect, --serve")
    if not chosen:
        return "save", None
    return chosen[0], connect


def run_command(
    session: Path = typer.Argument(..., help="Session folder (session.yaml, captures.csv, color/, depth/)."),
    out: Path = typer.Option(..., "--out", "-o", help="Output folder; written whole or not at all."),
    config: Optional[Path] = typer.Option(None, "--config", "-c", help=CONFIG_HELP),
    set_: list[str] = typer.Option([], "--set", help=SET_HELP),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace OUT when it holds an earlier run's output."),
    spawn: bool = typer.Option(False, "--spawn", help="Send the recording to a newly spawned rerun viewer instead of OUT/recording.rrd."),
    connect: Optional[str] = typer.Option(None, "--connect", help="Send the recording to a running viewer at this URL."),
    serve: bool = typer.Option(False, "--serve", help="Serve the recording to a web viewer."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bars and no summary table."),
    executor: str = typer.Option("local", "--executor", help=EXECUTOR_HELP),
    ray_address: Optional[str] = typer.Option(None, "--ray-address", help=RAY_ADDRESS_HELP),
    no_cache: bool = typer.Option(False, "--no-cache", help=NO_CACHE_HELP),
) -> None:
    """Refine a scan session and write the map, QR map, cameras, hand-eye, report, recording and wall map.

    Examples:

      posegraph-map run /tmp/paper --out /tmp/paper-map

      posegraph-map run SESSION --out OUT --set arm.sigma_translation_m=0.01 --set use_icp_edges=false

      posegraph-map run SESSION --out OUT --executor ray --ray-address auto

    A rerun of the same session (after a crash, or with other back-end settings) reads each capture's
    QR codes and cloud back from the front-end cache; --no-cache turns it off.
    """
    from posegraph_map.config import load_config
    from posegraph_map.executors import make_executor
    from posegraph_map.pipeline import run
    from posegraph_map.progress import make_progress

    cfg = load_config(config, _with_no_cache(set_, no_cache))
    mode, url = _sink(spawn, connect, serve)
    pool = make_executor(executor, cfg.workers, ray_address)
    try:
        result = run(session, out, cfg, make_progress(quiet), recorder_mode=mode, recorder_url=url, overwrite=overwrite,
                     executor=pool)
    finally:
        pool.close()
    if not quiet:
        from rich.console import Console

        from posegraph_map.viz.summary import print_run_summary

        console = Console()
        print_run_summary(result.report, console)
        if mode == "save" and cfg.output.recording:
            console.print(f"Open the recording with:  rerun {out / 'recording.rrd'}")


def calibrate_command(
    session: Path = typer.Argument(..., help="Session folder."),
    out: Path = typer.Option(..., "--out", "-o", help="hand_eye.yaml to write (refuses to overwrite an existing file)."),
    config: Optional[Path] = typer.Option(None, "--config", "-c", help=CONFIG_HELP),
    set_: list[str] = typer.Option([], "--set", help=SET_HELP),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bars."),
    target: Optional[str] = typer.Option(
        None, "--target", help="Calibrate on this board instead of the wall's QR codes (default: session.yaml's "
        "calibration_target, when present): chessboard:COLSxROWS:SQUARE_M, charuco:..., apriltag:... (see import-images).",
    ),
    easy_handeye: Optional[Path] = typer.Option(None, "--easy-handeye", help="Also write the hand-eye as easy_handeye's calibration YAML."),
    cameras_tum: Optional[Path] = typer.Option(None, "--cameras-tum", help="Also write the refined cameras as a TUM trajectory (for evo)."),
    report: Optional[Path] = typer.Option(None, "--report", help="Board workflow: also write a JSON report (per-view residuals, sigmas, observability)."),
    no_cache: bool = typer.Option(False, "--no-cache", help=NO_CACHE_HELP),
) -> None:
    """Hand-eye calibration: run the graph, write only T_hand_camera with its covariance.

    On a wall scan the graph uses the QR codes; on a session with a calibration board (from
    import-images, or --target) it uses the board's corners (the classical workflow, no depth needed).

    Examples:

      posegraph-map calibrate /tmp/paper --out hand_eye.yaml

      posegraph-map calibrate /tmp/franka --out hand_eye.yaml --easy-handeye easy_handeye.yaml --cameras-tum cameras.tum --report calib.json
    """
    import numpy as np

    from posegraph_map.config import load_config
    from posegraph_map.geometry import angle_between_rad, invert
    from posegraph_map.pipeline import calibrate
    from posegraph_map.progress import make_progress

    from posegraph_map.commands.board_calibrate import board_target_of, calibrate_on_board, refuse_existing, write_qr_exports

    refuse_existing(out, easy_handeye, cameras_tum, report)
    cfg = load_config(config, _with_no_cache(set_, no_cache))
    board, loaded = board_target_of(session, target)
    if board is not None:
        calibrate_on_board(loaded, board, out, cfg, easy_handeye, cameras_tum, report, quiet)
        return
    result = calibrate(session, out, cfg, make_progress(quiet))
    write_qr_exports(result, easy_handeye, cameras_tum)
    g = result.graph
    d = invert(result.session.T_hand_camera) @ g.T_hand_camera
    sig = np.sqrt(np.clip(np.diag(g.cov_hand_eye), 0, None))
    typer.echo(
        f"wrote {out}: change from nominal {np.linalg.norm(d[:3, 3]) * 1e3:.2f} mm, "
        f"{np.degrees(angle_between_rad(np.eye(3), d[:3, :3])):.3f} deg; 1-sigma "
        f"{np.linalg.norm(sig[3:]) * 1e3:.2f} mm, {np.degrees(np.linalg.norm(sig[:3])):.3f} deg"
    )
    for w in g.warnings:
        typer.echo(f"warning: {w}", err=True)


def register(app: typer.Typer) -> None:
    app.command("run")(run_command)
    app.command("calibrate")(calibrate_command)
