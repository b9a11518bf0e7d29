"""Hand-pose files of calibration tools: ViSP pose vectors, 4x4 matrices, TUM trajectories.

All return ``T_base_hand`` (4x4, metres) and raise ``InputError`` naming the file:

* ``visp``: ViSP's ``vpPoseVector`` YAML (``franka_pose_rPe_N.yaml``): ``data`` holds
  [tx, ty, tz, tux, tuy, tuz], metres and a theta-u rotation vector (axis times angle, radians);
* ``matrix``: a text file of 16 numbers (a 4x4 matrix row by row) or 12 (x y z, then a 3x3
  rotation row by row), metres;
* ``tum``: one file, one line per pose ``timestamp tx ty tz qx qy qz qw`` (seconds, metres,
  unit quaternion in x, y, z, w order), ``#`` comments allowed.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import yaml

from posegraph_map.errors import InputError
from posegraph_map.geometry import T_from_xyz_quat, make_T, matrix_from_rotvec, rotation_problem, rotvec_from_matrix, xyz_quat_from_T

POSE_FORMATS = ("visp", "matrix", "tum")
MAX_REACH_M = 3.0
QUATERNION_NORM_TOLERANCE = 1e-3


def _check_reach(path: Path, t: np.ndarray, where: str | None = None) -> None:
    reach = float(np.linalg.norm(t))
    if reach > MAX_REACH_M:
        raise InputError(path, f"hand position |p| = {reach:.4g} m is beyond any arm's reach: are these millimetres? (metres wanted)", where)


def read_visp_pose(path: str | Path) -> np.ndarray:
    """T_base_hand from a ViSP pose-vector YAML ([t, theta-u])."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "pose file is missing")
    try:
        data = yaml.safe_load(path.read_text())
        v = np.asarray(data["data"], dtype=float).reshape(-1)
    except yaml.YAMLError as err:
        raise InputError(path, f"is not valid YAML ({str(err).splitlines()[0]})") from None
    except (KeyError, TypeError):
        raise InputError(path, "has no 'data' list (not a ViSP vpPoseVector file?)", "data") from None
    except ValueError:
        raise InputError(path, "its data are not numbers", "data") from None
    if v.size != 6 or not np.all(np.isfinite(v)):
        raise InputError(path, f"must hold 6 finite numbers [tx ty tz tux tuy tuz], got {v.tolist()}", "data")
    if np.linalg.norm(v[3:]) > math.pi + 1e-6:
        raise InputError(path, f"theta-u angle {np.linalg.norm(v[3:]):.4g} rad exceeds pi: are these degrees? (radians wanted)", "data")
    _check_reach(path, v[:3], "data")
    return make_T(matrix_from_rotvec(v[3:]), v[:3])


def visp_pose_text(T_base_hand: np.ndarray) -> str:
    """The ViSP pose-vector YAML of a pose (the inverse of ``read_visp_pose``)."""
    v = np.concatenate([T_base_hand[:3, 3], rotvec_from_matrix(T_base_hand[:3, :3])])
    return "rows: 6\ncols: 1\ndata:\n" + "".join(f"  - [{x!r}]\n" for x in v.tolist())


def read_matrix_pose(path: str | Path) -> np.ndarray:
    """T_base_hand from 16 (4x4 row by row) or 12 (x y z, then 3x3 row by row) numbers."""
    from posegraph_map.importers.pcd_folder import read_pose_file

    path = Path(path)
    reading = read_pose_file(path)
    if reading.form == 6:
        raise InputError(path, "has 6 numbers; a matrix pose file needs 16 (4x4 row by row) or 12 (x y z, then a 3x3 rotation)")
    return reading.T_base_hand


def read_tum(path: str | Path) -> list[tuple[float, np.ndarray]]:
    """(timestamp seconds, T) per line of a TUM trajectory file."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "TUM trajectory file is missing")
    out: list[tuple[float, np.ndarray]] = []
    for line_no, raw in enumerate(path.read_text(errors="replace").splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.replace(",", " ").split()
        where = f"line {line_no}"
        if len(parts) != 8:
            raise InputError(path, f"has {len(parts)} values; a TUM line is 'timestamp tx ty tz qx qy qz qw'", where)
        try:
            v = np.array([float(p) for p in parts])
        except ValueError:
            raise InputError(path, "has a value that is not a number", where) from None
        if not np.all(np.isfinite(v)):
            raise InputError(path, "has NaN or infinite values", where)
        q = v[4:]
        if abs(np.linalg.norm(q) - 1.0) > QUATERNION_NORM_TOLERANCE:
            raise InputError(path, f"quaternion (qx qy qz qw) {q.tolist()} is not unit (norm {np.linalg.norm(q):.6g})", where)
        _check_reach(path, v[1:4], where)
        if out and v[0] < out[-1][0]:
            raise InputError(path, f"timestamp {v[0]} goes backwards (previous {out[-1][0]})", where)
        out.append((float(v[0]), T_from_xyz_quat(v[1:4], q / np.linalg.norm(q))))
    if not out:
        raise InputError(path, "has no poses")
    return out


def tum_line(timestamp_s: float, T: np.ndarray) -> str:
    """``timestamp tx ty tz qx qy qz qw`` (quaternion x, y, z, w; w >= 0)."""
    t, q = xyz_quat_from_T(T)
    return " ".join(repr(float(v)) for v in (timestamp_s, *t, *q))


def read_opencv_pose_pairs(path: str | Path) -> list[tuple[np.ndarray, np.ndarray]]:
    """(T1_i, T2_i) pairs from handeye_calib_camodocal's OpenCV YAML (``frameCount``, ``T1_0``, ``T2_0``, ...).

    There T1 is the robot tip in the base (``T_base_hand``) and T2 the marker in the camera
    (``T_camera_marker``), metres.
    """
    import cv2

    path = Path(path)
    if not path.is_file():
        raise InputError(path, "pose-pair file is missing")
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    try:
        count = fs.getNode("frameCount")
        if count.empty():
            raise InputError(path, "has no frameCount", "frameCount")
        pairs = []
        for i in range(int(count.real())):
            Ts = []
            for name in (f"T1_{i}", f"T2_{i}"):
                node = fs.getNode(name)
                M = None if node.empty() else node.mat()
                if M is None or M.shape != (4, 4):
                    raise InputError(path, "missing or not a 4x4 matrix", name)
                problem = rotation_problem(M[:3, :3], 1e-4)
                if problem is not None:
                    raise InputError(path, problem, name)
                U, _, Vt = np.linalg.svd(M[:3, :3])
                Ts.append(make_T(U @ Vt, M[:3, 3]))
            pairs.append((Ts[0], Ts[1]))
        return pairs
    finally:
        fs.release()
