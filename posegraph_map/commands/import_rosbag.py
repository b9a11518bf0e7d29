"""``posegraph-map import-rosbag BAG SESSION``: a ROS 1 / ROS 2 (sqlite3, MCAP) recording into a session."""

from __future__ import annotations

from pathlib import Path

import typer

from posegraph_map.importers.rosbag import JACO2_JOINTS, RosbagOptions

_D = RosbagOptions()


def import_rosbag_command(
    bag: Path = typer.Argument(..., metavar="BAG", help="A ROS 1 .bag file (RealSense .bag too) or a ROS 2 bag folder (sqlite3 or MCAP)."),
    session_dir: Path = typer.Argument(..., metavar="SESSION", help="New session folder to write (must not exist)."),
    color_topic: str = typer.Option(_D.color_topic, "--color-topic", help="Colour sensor_msgs/Image or CompressedImage topic."),
    depth_topic: str = typer.Option(_D.depth_topic, "--depth-topic", help="Depth aligned to colour (16UC1 or 32FC1); '' for none."),
    camera_info_topic: str = typer.Option(_D.camera_info_topic, "--camera-info-topic", help="The colour camera's CameraInfo topic."),
    joint_topic: str = typer.Option(_D.joint_topic, "--joint-topic", help="sensor_msgs/JointState topic; '' to find stillness from the hand pose."),
    joint_names: str = typer.Option(",".join(JACO2_JOINTS), "--joint-names", help="The six joints, comma-separated, in q1..q6 order."),
    hand_from: str = typer.Option(_D.hand_from, "--hand-from", help="Hand pose from a PoseStamped topic ('pose') or from tf ('tf')."),
    pose_topic: str = typer.Option(_D.pose_topic, "--pose-topic", help="geometry_msgs/PoseStamped of the hand in the base frame."),
    base_frame: str = typer.Option(_D.base_frame, "--base-frame", help="tf frame of the arm's base (with --hand-from tf)."),
    hand_frame: str = typer.Option(_D.hand_frame, "--hand-frame", help="tf frame of the hand (with --hand-from tf)."),
    max_offset_s: float = typer.Option(_D.max_offset_s, "--max-offset-s", help="Colour, depth, joints and hand pose matched by header stamp within this, seconds."),
    still_speed: float = typer.Option(_D.still_speed_rad_s, "--still-speed", help="Joints slower than this (rad/s) count as still."),
    still_min_s: float = typer.Option(_D.still_min_s, "--still-min-s", help="Still periods shorter than this (seconds) are no capture."),
    depth_scale: float = typer.Option(_D.depth_scale_m, "--depth-scale", help="Metres per unit of a 16UC1 depth image (RealSense: 0.001)."),
    hand_eye: Path | None = typer.Option(None, "--hand-eye", help="Nominal T_hand_camera YAML. Default: calib/hand_eye_nominal.yaml."),
) -> None:
    """Import a ROS recording of the arm and the camera: one capture per still period of the arm.

    Colour, aligned depth, the colour CameraInfo, the JACO2's JointState and the hand pose (a pose
    topic, or tf) are matched by header stamp; a missing topic, joint or tf frame is a one-line error.

    Examples:

      posegraph-map import-rosbag scan.bag /tmp/wall

      posegraph-map import-rosbag scan_ros2/ /tmp/wall --hand-from tf --base-frame j2n6s300_link_base --hand-frame j2n6s300_end_effector

      posegraph-map import-rosbag d435.bag /tmp/wall --color-topic /camera/color/image_raw/compressed --max-offset-s 0.03
    """
    from posegraph_map.errors import InputError
    from posegraph_map.importers.rosbag import import_rosbag

    names = tuple(n.strip() for n in joint_names.split(",") if n.strip())
    if len(names) != 6:
        raise InputError(None, f"needs six joint names, got {len(names)}: {joint_names!r}", "--joint-names")
    if hand_from not in ("pose", "tf"):
        raise InputError(None, f"must be 'pose' or 'tf', got {hand_from!r}", "--hand-from")
    options = RosbagOptions(
        color_topic=color_topic, depth_topic=depth_topic or None, camera_info_topic=camera_info_topic, joint_topic=joint_topic or None,
        joint_names=names, hand_from=hand_from, pose_topic=pose_topic, base_frame=base_frame, hand_frame=hand_frame,  # type: ignore[arg-type]
        max_offset_s=max_offset_s, still_speed_rad_s=still_speed, still_min_s=still_min_s, depth_scale_m=depth_scale,
    )
    session = import_rosbag(bag, session_dir, options, hand_eye_yaml=hand_eye)
    cam = session.camera
    typer.echo(f"wrote {session.root}: {len(session.captures)} captures (one per still period), camera {cam.width}x{cam.height} "
               f"fx {cam.fx:.3f} fy {cam.fy:.3f} cx {cam.cx:.3f} cy {cam.cy:.3f}, joints {'yes' if session.has_joints else 'no'}")


def register(app: typer.Typer) -> None:
    app.command("import-rosbag")(import_rosbag_command)
