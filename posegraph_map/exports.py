"""Outputs in other tools' formats, beside the spec's own.

* ``cameras.tum``: the refined ``T_world_camera`` of every capture as a TUM trajectory,
  ``timestamp tx ty tz qx qy qz qw`` (seconds from captures.csv ``time``, metres, unit
  quaternion x, y, z, w with w >= 0), for ``evo_traj tum cameras.tum`` / ``evo_ape``;
* ``hand_eye.easy_handeye.yaml``: the hand-eye as easy_handeye saves it
  (``parameters`` + ``transformation: {x, y, z, qx, qy, qz, qw}``), loadable by its
  ``HandeyeCalibration.from_dict`` and its publisher. Eye-in-hand it is
  ``T_effector_camera`` (frame ``robot_effector_frame`` -> ``tracking_base_frame``);
  eye-on-base ``T_base_camera``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from posegraph_map.geometry import xyz_quat_from_T
from posegraph_map.importers.poses import tum_line
from posegraph_map.session import dump_yaml

CAMERAS_TUM = "cameras.tum"
EASY_HANDEYE_YAML = "hand_eye.easy_handeye.yaml"


def cameras_tum_text(T_world_camera: dict[int, np.ndarray], time_s: dict[int, float]) -> str:
    """TUM trajectory of the cameras, ordered by time (then id); a ``#`` header line names the columns."""
    order = sorted(T_world_camera, key=lambda cid: (time_s[cid], cid))
    lines = ["# timestamp tx ty tz qx qy qz qw  (T_world_camera; seconds, metres, quaternion x y z w)"]
    lines += [tum_line(time_s[cid], T_world_camera[cid]) for cid in order]
    return "\n".join(lines) + "\n"


@dataclass(frozen=True)
class EasyHandeyeFrames:
    """The tf frame names easy_handeye records with a calibration."""

    namespace: str = "/posegraph_map_eye_on_hand/"
    move_group_namespace: str = "/"
    move_group: str = "manipulator"
    robot_base_frame: str = "j2n6s300_link_base"
    robot_effector_frame: str = "j2n6s300_end_effector"
    tracking_base_frame: str = "camera_color_optical_frame"
    tracking_marker_frame: str = "calibration_target"


def easy_handeye_dict(T: np.ndarray, eye_on_hand: bool = True, frames: EasyHandeyeFrames | None = None) -> dict:
    """easy_handeye's calibration dict of ``T`` (T_hand_camera eye-in-hand, T_base_camera eye-on-base)."""
    frames = frames or EasyHandeyeFrames()
    params = asdict(frames)
    if not eye_on_hand and params["namespace"] == EasyHandeyeFrames.namespace:
        params["namespace"] = "/posegraph_map_eye_on_base/"
    params["eye_on_hand"] = bool(eye_on_hand)
    t, q = xyz_quat_from_T(T)
    return {
        "parameters": params,
        "transformation": {
            "x": float(t[0]), "y": float(t[1]), "z": float(t[2]),
            "qx": float(q[0]), "qy": float(q[1]), "qz": float(q[2]), "qw": float(q[3]),
        },
    }


def easy_handeye_text(T: np.ndarray, eye_on_hand: bool = True, frames: EasyHandeyeFrames | None = None) -> str:
    what = "T_effector_camera (hand-eye)" if eye_on_hand else "T_base_camera (eye on base)"
    return f"# easy_handeye calibration written by posegraph-map: {what}; metres, quaternion x y z w\n" + dump_yaml(
        easy_handeye_dict(T, eye_on_hand, frames)
    )


def write_exports(folder: Path, T_world_camera: dict[int, np.ndarray], time_s: dict[int, float], T_hand_camera: np.ndarray,
                  eye_on_hand: bool = True) -> None:
    """Write ``cameras.tum`` and ``hand_eye.easy_handeye.yaml`` into ``folder``."""
    (folder / CAMERAS_TUM).write_text(cameras_tum_text(T_world_camera, time_s))
    (folder / EASY_HANDEYE_YAML).write_text(easy_handeye_text(T_hand_camera, eye_on_hand))
