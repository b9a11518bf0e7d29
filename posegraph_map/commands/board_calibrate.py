"""The board branch of ``posegraph-map calibrate`` and the export options it shares with the QR branch."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import typer

from posegraph_map.errors import InputError


def refuse_existing(*paths: Path | None) -> None:
    for path in paths:
        if path is not None and path.exists():
            raise InputError(path, "already exists; refusing to overwrite it")


def board_target_of(session_dir: Path, target: str | None):
    """The target to calibrate on (``--target`` first, then session.yaml's), and the loaded session; None without one."""
    from posegraph_map.boards.targets import parse_target
    from posegraph_map.importers.images import session_target
    from posegraph_map.session import load_session

    session = load_session(session_dir)
    board = parse_target(target) if target else session_target(session)
    return (board, session) if board is not None else (None, session)


def calibrate_on_board(session, board, out: Path, cfg, easy_handeye: Path | None, cameras_tum: Path | None,
                       report: Path | None, quiet: bool) -> None:
    """Run the board workflow and write hand_eye.yaml (+ the optional exports and report)."""
    from posegraph_map.boards.calibrate import calibrate_board_session, calibration_report
    from posegraph_map.exports import cameras_tum_text, easy_handeye_text
    from posegraph_map.importers.images import session_mount
    from posegraph_map.stages.report import json_default
    from posegraph_map.session import write_hand_eye_yaml

    mount = session_mount(session)
    cal = calibrate_board_session(session, board, mount, cfg.boards)
    g = cal.graph
    what = "T_hand_camera" if cal.eye_on_hand else "T_base_camera (eye-to-hand: the fixed camera in the arm's base frame)"
    out.parent.mkdir(parents=True, exist_ok=True)
    write_hand_eye_yaml(
        out, g.T_hand_camera, g.cov_hand_eye,
        comment=f"{what} by posegraph-map calibrate on the board {board.spec} ({len(cal.used)} views of {session.root.name});\n"
        "covariance: 6x6, rotation first (rad^2, m^2), tangent space of this estimate, sigmas re-estimated from the residuals.",
    )
    if easy_handeye is not None:
        easy_handeye.write_text(easy_handeye_text(g.T_hand_camera, cal.eye_on_hand))
    if cameras_tum is not None:
        times = {c.id: c.time_s for c in session.captures}
        T_cams = g.T_world_camera if cal.eye_on_hand else {cid: g.T_hand_camera for cid in g.T_world_camera}
        cameras_tum.write_text(cameras_tum_text(T_cams, times))
    if report is not None:
        report.write_text(json.dumps(calibration_report(cal), indent=2, default=json_default))
    sig = np.sqrt(np.clip(np.diag(g.cov_hand_eye), 0, None))
    t = g.T_hand_camera[:3, 3]
    typer.echo(
        f"wrote {out}: {len(cal.used)} views, translation [{t[0]:.5f}, {t[1]:.5f}, {t[2]:.5f}] m, 1-sigma "
        f"{np.linalg.norm(sig[3:]) * 1e3:.2f} mm, {np.degrees(np.linalg.norm(sig[:3])):.3f} deg; reprojection RMS "
        f"{np.sqrt(np.mean(np.square(list(g.reprojection_rms_px.values())))):.3f} px; arm residual median "
        f"{np.median([a for a, _ in g.arm_residual.values()]):.2f} mm, {np.median([b for _, b in g.arm_residual.values()]):.3f} deg"
    )
    for w in cal.warnings:
        typer.echo(f"warning: {w}", err=True)


def write_qr_exports(result, easy_handeye: Path | None, cameras_tum: Path | None) -> None:
    """The exports of the QR (wall scan) branch of calibrate."""
    from posegraph_map.exports import cameras_tum_text, easy_handeye_text

    if easy_handeye is not None:
        easy_handeye.write_text(easy_handeye_text(result.graph.T_hand_camera, True))
    if cameras_tum is not None:
        times = {c.id: c.time_s for c in result.session.captures}
        cameras_tum.write_text(cameras_tum_text(result.graph.T_world_camera, times))
