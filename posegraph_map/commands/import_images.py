"""``posegraph-map import-images DIR SESSION``: board images with one hand pose each, no depth."""

from __future__ import annotations

import sys
from pathlib import Path

import typer

from posegraph_map.boards.targets import TARGET_HELP


def import_images_command(
    src_dir: Path = typer.Argument(..., metavar="DIR", help="Folder of images (png, jpg, ...) with their hand poses."),
    session_dir: Path = typer.Argument(..., metavar="SESSION", help="New session folder to write (must not exist)."),
    poses: str = typer.Option(
        ..., "--poses",
        help="Pose format: visp (ViSP vpPoseVector YAML per image, [t, theta-u], e.g. franka_pose_rPe_N.yaml), "
        "matrix (a 4x4 matrix text file per image, row by row), tum (one file, 'timestamp tx ty tz qx qy qz qw' "
        "per image in file-name order, or by timestamp when images are named by it).",
    ),
    intrinsics: Path = typer.Option(..., "--intrinsics", help="ViSP camera XML, OpenCV FileStorage YAML or ROS camera_info YAML."),
    target: str = typer.Option(..., "--target", help=f"The calibration board: {TARGET_HELP}."),
    pose_pattern: str | None = typer.Option(
        None, "--pose-pattern",
        help="Where each image's pose file is, as a glob in DIR with {n} = the last number in the image name and "
        "{stem} = its name without suffix. Defaults: visp '*rPe_{n}.yaml', matrix '{stem}.txt', tum '*.tum' (the one file).",
    ),
    mount: str = typer.Option(
        "eye-in-hand", "--mount", help="eye-in-hand (camera on the hand, board fixed) or eye-to-hand (camera fixed, board on the hand)."
    ),
    hand_eye: Path | None = typer.Option(None, "--hand-eye", help="Nominal T_hand_camera YAML for session.yaml. Default: the identity (calibrate starts from a closed form)."),
    orientation: str = typer.Option("kinova-euler-xyz", "--orientation", help="How captures.csv's rx, ry, rz are written: kinova-euler-xyz or rpy-zyx."),
) -> None:
    """Import a folder of calibration-board images with one hand pose each into a depth-less session.

    Every capture's depth is depth/none.png (all zero: no depth); session.yaml records the board
    (calibration_target) and the mount, so 'posegraph-map calibrate' runs the board workflow on it.

    Examples:

      posegraph-map import-images data-eye-in-hand /tmp/franka --poses visp --intrinsics data-eye-in-hand/franka_camera.xml --target chessboard:9x6:0.0236

      posegraph-map calibrate /tmp/franka --out /tmp/franka_hand_eye.yaml --easy-handeye /tmp/franka_easy_handeye.yaml

      posegraph-map import-images data-eye-to-hand /tmp/tag --poses visp --intrinsics data-eye-to-hand/franka_camera.xml --target apriltag:1x1:0.048:0:36h11:10 --mount eye-to-hand

      posegraph-map import-images shots/ /tmp/s --poses matrix --intrinsics cam.yaml --target charuco:7x5:0.04:0.03:DICT_4X4_50
    """
    from posegraph_map.progress import terminal_progress

    from posegraph_map.boards.targets import parse_target
    from posegraph_map.importers.images import import_images, list_images

    board = parse_target(target)
    kwargs = dict(poses=poses, intrinsics=intrinsics, target=board, pose_pattern=pose_pattern, mount=mount,
                  hand_eye_yaml=hand_eye, orientation=orientation)
    show_bar = sys.stderr.isatty() and src_dir.is_dir()
    with terminal_progress(show_bar).stage("importing images", total=len(list_images(src_dir)) if show_bar else None) as advance:
        session = import_images(src_dir, session_dir, progress=advance, **kwargs)
    cam = session.camera
    typer.echo(
        f"wrote {session.root}: {len(session.captures)} captures without depth, camera {cam.width}x{cam.height} "
        f"fx {cam.fx:.3f} fy {cam.fy:.3f} cx {cam.cx:.3f} cy {cam.cy:.3f}, target {board.spec}, {mount}"
    )


def register(app: typer.Typer) -> None:
    app.command("import-images")(import_images_command)
