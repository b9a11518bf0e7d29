"""``posegraph-map import-pcd DIR SESSION``: the seed paper's layout (organized PCD + pose text files)."""

from __future__ import annotations

import sys
from pathlib import Path

import typer


def import_pcd(
    src_dir: Path = typer.Argument(..., metavar="DIR", help="Folder of organized coloured .pcd files, each with a STEM.txt pose file."),
    session_dir: Path = typer.Argument(..., metavar="SESSION", help="New session folder to write (must not exist)."),
    angles: str = typer.Option(
        "kinova-euler-xyz", "--angles",
        help="How the three angles of a 6-number pose file are read: kinova-euler-xyz (R = Rx Ry Rz, Kinova SDK) "
        "or rpy-zyx (R = Rz Ry Rx, the seed paper's eq. 5). Also the session's arm.orientation.",
    ),
    station_yaml: Path | None = typer.Option(
        None, "--station-yaml",
        help="Stations in session.yaml's schema (a list, or under 'stations:'); with several, add "
        "'capture_stations: {STEM: id}'. Default: one fixed station at the identity.",
    ),
    hand_eye: Path | None = typer.Option(None, "--hand-eye", help="Nominal T_hand_camera YAML. Default: calib/hand_eye_nominal.yaml."),
    depth_scale: float = typer.Option(0.001, "--depth-scale", help="Metres per depth unit of the depth PNGs written."),
) -> None:
    """Import a folder of organized PCD clouds with one hand-pose file each into a session.

    Each STEM.txt holds T_base_hand in metres and radians: 6 numbers (x y z and three angles read with --angles), 12 (x y z then a 3x3 rotation row by row) or 16 (a 4x4 matrix row by row). Colour, depth and the camera intrinsics are recovered from the clouds. The session is written whole, or not at all.

    Examples:

      posegraph-map import-pcd scans/ /tmp/wall

      posegraph-map import-pcd scans/ /tmp/wall --angles rpy-zyx --hand-eye my_hand_eye.yaml

      posegraph-map import-pcd scans/ /tmp/wall && posegraph-map validate /tmp/wall
    """
    from posegraph_map.progress import terminal_progress

    from posegraph_map.importers.pcd_folder import import_pcd_folder, list_clouds

    n_clouds = len(list_clouds(src_dir))
    kwargs = dict(angles=angles, station_yaml=station_yaml, hand_eye_yaml=hand_eye, depth_scale_m=depth_scale)
    with terminal_progress(sys.stderr.isatty()).stage("importing clouds", total=n_clouds) as advance:
        session = import_pcd_folder(src_dir, session_dir, progress=advance, **kwargs)
    cam = session.camera
    typer.echo(
        f"wrote {session.root}: {len(session.captures)} captures, camera {cam.width}x{cam.height} "
        f"fx {cam.fx:.3f} fy {cam.fy:.3f} cx {cam.cx:.3f} cy {cam.cy:.3f}, orientation {session.orientation}"
    )


def register(app: typer.Typer) -> None:
    app.command("import-pcd")(import_pcd)
