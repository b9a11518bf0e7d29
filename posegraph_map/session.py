"""Scan sessions (``../shared/spec/session-format.md``, version 1): load, validate, write.

``load_session(path)`` reads ``session.yaml`` and ``captures.csv`` into typed objects and
checks everything that can be checked without opening an image (a 1000-capture session
opens in milliseconds). Images are read lazily, one capture at a time, with
``Session.read_color`` / ``Session.read_depth``; ``validate_session`` opens every image.

Every problem raises ``InputError`` with a one-line message naming the file, the row or key,
and what is wrong. ``write_session`` is the one writer the simulator, the importers and the
tests share; it writes whole files atomically and never overwrites an existing session.
"""

from __future__ import annotations

import csv
import difflib
import io
import logging
import math
import os
import stat
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np
import yaml

from posegraph_map.datatypes import CameraIntrinsics, Station
from posegraph_map.errors import InputError
from posegraph_map.geometry import (
    EULER_CONVENTIONS,
    T_from_xyz_euler,
    T_from_xyz_quat,
    compose_T_world_camera,
    make_T,
    rotation_problem,
    xyz_quat_from_T,
)

log = logging.getLogger(__name__)

FORMAT = "posegraph-map/session@1"
SESSION_YAML = "session.yaml"
CAPTURES_CSV = "captures.csv"
REQUIRED_COLUMNS = ("id", "station", "time", "color", "depth", "x", "y", "z", "rx", "ry", "rz")
JOINT_COLUMNS = ("q1", "q2", "q3", "q4", "q5", "q6")
TOP_KEYS = ("format", "name", "camera", "arm", "hand_eye", "stations")
# optional keys this project adds (kept in Session.extra_yaml): a board session's target and camera mount
OPTIONAL_TOP_KEYS = ("calibration_target", "mount")
# The depth of a capture recorded without depth (import-images, import-rosbag with no depth topic):
# one all-zero PNG every such row names (the spec's "0 = no depth").
NO_DEPTH = "depth/none.png"
CAMERA_KEYS = ("width", "height", "fx", "fy", "cx", "cy", "distortion", "depth_scale")
CAMERA_REQUIRED = ("width", "height", "fx", "fy", "cx", "cy", "depth_scale")
ARM_KEYS = ("model", "orientation")
POSE_KEYS = ("translation", "rotation")
STATION_KEYS = ("id", "translation", "rotation", "sigma_translation", "sigma_rotation")
MAX_HAND_REACH_M = 3.0  # |p| beyond this for a 1 m arm says the numbers are millimetres
MAX_HAND_ANGLE_RAD = 4 * math.pi  # Euler angles of the hand: controllers report them within one turn
# An accumulated joint angle may be many turns, but beyond this (about 160,000 turns) a float64 no
# longer holds the angle within a turn to 1e-10 rad, and no controller has turned that far.
MAX_JOINT_ANGLE_RAD = 1e6


# --------------------------------------------------------------------------- records


@dataclass
class Capture:
    """One row of captures.csv. Paths are relative to the session folder."""

    id: int
    station: int
    time_s: float
    color: str
    depth: str
    hand_xyz_m: np.ndarray
    hand_angles_rad: np.ndarray
    T_base_hand: np.ndarray  # the reported hand pose, read with arm.orientation
    joints_rad: np.ndarray | None = None
    extra: dict[str, str] = field(default_factory=dict)  # optional columns kept verbatim


@dataclass
class Session:
    root: Path
    name: str
    camera: CameraIntrinsics
    arm_model: str
    orientation: str
    T_hand_camera: np.ndarray  # nominal hand-eye
    stations: dict[int, Station]
    captures: list[Capture]
    extra_yaml: dict[str, Any] = field(default_factory=dict)

    # -- poses ------------------------------------------------------------------------
    def T_world_camera_nominal(self, capture: Capture, T_hand_camera: np.ndarray | None = None) -> np.ndarray:
        """T_world_base[s] @ T_base_hand[i] @ T_hand_camera, with the nominal values."""
        X = self.T_hand_camera if T_hand_camera is None else T_hand_camera
        return compose_T_world_camera(self.stations[capture.station].T_world_base, capture.T_base_hand, X)

    @property
    def has_joints(self) -> bool:
        return bool(self.captures) and all(c.joints_rad is not None for c in self.captures)

    def T_base_hand_fk(self, capture: Capture, arm=None) -> np.ndarray:
        """Hand pose from forward kinematics of the joint columns (needs q1..q6)."""
        if capture.joints_rad is None:
            raise InputError(self.root / CAPTURES_CSV, "has no joint columns q1..q6", f"capture {capture.id}")
        if arm is None:
            arm = self.load_arm()
        return arm.forward(capture.joints_rad)

    def load_arm(self):
        """The DH arm named by ``arm.model``: a known model name, or a YAML path (relative to the session folder)."""
        from posegraph_map.kinematics import ARM_MODELS, load_arm

        model = self.arm_model
        if model not in ARM_MODELS and not Path(model).is_absolute() and (self.root / model).is_file():
            return load_arm(self.root / model)
        return load_arm(model)

    @property
    def fixed_station(self) -> int:
        return next(s.id for s in self.stations.values() if s.fixed)

    def capture_by_id(self, capture_id: int) -> Capture:
        for c in self.captures:
            if c.id == capture_id:
                return c
        raise KeyError(capture_id)

    # -- images -----------------------------------------------------------------------
    def read_color(self, capture: Capture) -> np.ndarray:
        """HxWx3 uint8 RGB colour image of a capture."""
        return read_color_image(self.root / capture.color, self.camera, f"capture {capture.id}")

    def read_depth(self, capture: Capture) -> np.ndarray:
        """HxW uint16 depth image of a capture (0 = no depth)."""
        return read_depth_image(self.root / capture.depth, self.camera, f"capture {capture.id}")

    def read_image_bytes(self, capture: Capture) -> tuple[bytes, bytes]:
        """(colour, depth) encoded bytes of a capture, to hash before decoding (``decode_images``)."""
        where = f"capture {capture.id}"
        return read_image_bytes(self.root / capture.color, "colour", where), read_image_bytes(self.root / capture.depth, "depth", where)

    def decode_images(self, capture: Capture, color_bytes: bytes, depth_bytes: bytes) -> tuple[np.ndarray, np.ndarray]:
        """(RGB uint8, depth uint16) of a capture from the bytes ``read_image_bytes`` returned."""
        where = f"capture {capture.id}"
        return (
            decode_color_image(color_bytes, self.root / capture.color, self.camera, where),
            decode_depth_image(depth_bytes, self.root / capture.depth, self.camera, where),
        )


# --------------------------------------------------------------------------- reading files


def file_problem(path: Path) -> str | None:
    """Why ``path`` is not a readable regular file (as text), or None when it is one."""
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        return "does not exist"
    except (OSError, ValueError) as err:  # a symlink loop, a name too long, a NUL byte in the name
        return f"cannot be opened ({_reason(err)})"
    if stat.S_ISDIR(mode):
        return "is a folder, not a file"
    if not stat.S_ISREG(mode):
        return "is not a regular file"
    return None


def read_input_bytes(path: Path, missing: str = "file is missing", where: str | None = None) -> bytes:
    """The bytes of a user's file; every way it can fail to be read becomes an InputError naming it."""
    problem = file_problem(path)
    if problem == "does not exist":
        raise InputError(path, missing, where)
    if problem is not None:
        raise InputError(path, problem, where)
    try:
        return path.read_bytes()
    except OSError as err:
        raise InputError(path, f"cannot be read ({_reason(err)})", where) from err


def read_input_text(path: Path, missing: str = "file is missing", where: str | None = None) -> str:
    """A user's text file: UTF-8, an optional byte-order mark dropped."""
    data = read_input_bytes(path, missing, where)
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        line = data[: err.start].count(b"\n") + 1
        raise InputError(path, f"is not UTF-8 text (byte 0x{data[err.start]:02x} at offset {err.start})", f"line {line}") from None


def _reason(err: BaseException) -> str:
    return getattr(err, "strerror", None) or str(err) or type(err).__name__


# --------------------------------------------------------------------------- images


def read_image_bytes(path: Path, kind: str, where: str | None = None) -> bytes:
    """The encoded bytes of a ``kind`` ('colour' or 'depth') image file (hashable for the front-end cache)."""
    data = read_input_bytes(path, f"{kind} image file is missing", where)
    if not data:
        raise InputError(path, f"{kind} image file is empty (0 bytes)", where)
    return data


def _decode(data: bytes, path: Path, where: str | None) -> np.ndarray:
    import cv2

    # imdecode, not imread: the same decoders, but no libpng/OpenCV noise on stderr for a broken file
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise InputError(path, "cannot be read as an image", where)
    return image


def decode_color_image(data: bytes, path: Path, camera: CameraIntrinsics | None = None, where: str | None = None) -> np.ndarray:
    """HxWx3 uint8 RGB from encoded bytes. Grey, grey+alpha and RGBA 8-bit images are read as RGB (alpha dropped)."""
    import cv2

    image = _decode(data, path, where)
    if image.dtype != np.uint8:
        raise InputError(path, f"colour image must be 8-bit, got {image.dtype} (is this a depth image?)", where)
    channels = 1 if image.ndim == 2 else image.shape[2]
    if camera is not None and image.shape[:2] != (camera.height, camera.width):
        raise InputError(
            path, f"colour image is {image.shape[1]}x{image.shape[0]}, session.yaml camera says {camera.width}x{camera.height}", where
        )
    if channels == 1:
        return cv2.cvtColor(image, cv2.COLOR_GRAY2RGB)
    if channels == 2:  # grey + alpha
        return cv2.cvtColor(np.ascontiguousarray(image[:, :, 0]), cv2.COLOR_GRAY2RGB)
    if channels == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    if channels == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2RGB)
    raise InputError(path, f"colour image has {channels} channels", where)


def decode_depth_image(data: bytes, path: Path, camera: CameraIntrinsics | None = None, where: str | None = None) -> np.ndarray:
    """HxW uint16 depth from encoded bytes (0 = no depth)."""
    depth = _decode(data, path, where)
    if depth.ndim != 2 or depth.dtype != np.uint16:
        raise InputError(path, f"depth must be a single-channel 16-bit PNG, got dtype {depth.dtype} with shape {depth.shape}", where)
    if camera is not None and depth.shape != (camera.height, camera.width):
        raise InputError(
            path, f"depth image is {depth.shape[1]}x{depth.shape[0]}, session.yaml camera says {camera.width}x{camera.height}", where
        )
    return depth


def read_color_image(path: Path, camera: CameraIntrinsics | None = None, where: str | None = None) -> np.ndarray:
    return decode_color_image(read_image_bytes(path, "colour", where), path, camera, where)


def read_depth_image(path: Path, camera: CameraIntrinsics | None = None, where: str | None = None) -> np.ndarray:
    return decode_depth_image(read_image_bytes(path, "depth", where), path, camera, where)


# --------------------------------------------------------------------------- parsing helpers


def _check_keys(path: Path, where: str, mapping: Any, allowed: Iterable[str], required: Iterable[str]) -> dict:
    if not isinstance(mapping, dict):
        raise InputError(path, f"must be a mapping, got {type(mapping).__name__}", where or None)
    allowed = tuple(allowed)
    # misspellings first, so 'camra' says "did you mean 'camera'" rather than "missing 'camera'"
    for key in mapping:
        if key in allowed:
            continue
        close = difflib.get_close_matches(str(key), allowed, n=1, cutoff=0.7)
        if close:
            raise InputError(path, f"unknown key '{key}' (did you mean '{close[0]}'?)", where or None)
        log.warning("%s: %s: ignoring unknown key '%s'", path, where or "top level", key)
    for key in required:
        if key not in mapping:
            raise InputError(path, f"missing key '{key}'", where or None)
    return mapping


def _number(path: Path, where: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputError(path, f"{value!r} is not a number", where)
    if not math.isfinite(float(value)):
        raise InputError(path, f"{value!r} is not a finite number", where)
    return float(value)


def _vector(path: Path, where: str, value: Any, n: int) -> np.ndarray:
    if not isinstance(value, (list, tuple)) or len(value) != n:
        raise InputError(path, f"must be a list of {n} numbers, got {value!r}", where)
    return np.array([_number(path, f"{where}[{k}]", v) for k, v in enumerate(value)])


def _rotation(path: Path, where: str, value: Any) -> np.ndarray:
    if not isinstance(value, (list, tuple)) or len(value) != 3:
        raise InputError(path, "must be a 3x3 matrix written row by row", where)
    R = np.stack([_vector(path, f"{where}[{r}]", row, 3) for r, row in enumerate(value)])
    problem = rotation_problem(R)
    if problem is not None:
        raise InputError(path, f"{problem}: {R.tolist()}", where)
    return R


def parse_pose(path: Path, where: str, value: Any, extra_keys: Iterable[str] = ()) -> np.ndarray:
    """A ``{translation: [x, y, z], rotation: [[...], [...], [...]]}`` block as a 4x4 pose."""
    _check_keys(path, where, value, POSE_KEYS + tuple(extra_keys), POSE_KEYS)
    t = _vector(path, f"{where}.translation", value["translation"], 3)
    R = _rotation(path, f"{where}.rotation", value["rotation"])
    return make_T(R, t)


def pose_to_yaml(T: np.ndarray) -> dict:
    return {"translation": [float(v) for v in T[:3, 3]], "rotation": [[float(v) for v in row] for row in T[:3, :3]]}


def parse_stations(path: Path, value: Any, key: str = "stations") -> dict[int, Station]:
    if not isinstance(value, list) or not value:
        raise InputError(path, "must be a non-empty list of stations", key)
    stations: dict[int, Station] = {}
    for k, entry in enumerate(value):
        where = f"{key}[{k}]"
        _check_keys(path, where, entry, STATION_KEYS, ("id", "translation", "rotation"))
        sid = entry["id"]
        if isinstance(sid, bool) or not isinstance(sid, int):
            raise InputError(path, f"station id {sid!r} is not an integer", f"{where}.id")
        if sid in stations:
            raise InputError(path, f"duplicate station id {sid}", f"{where}.id")
        T = parse_pose(path, where, {kk: entry[kk] for kk in POSE_KEYS})
        sig_t = _number(path, f"{where}.sigma_translation", entry.get("sigma_translation", 0.0))
        sig_r = _number(path, f"{where}.sigma_rotation", entry.get("sigma_rotation", 0.0))
        if sig_t < 0 or sig_r < 0:
            raise InputError(path, "sigmas must not be negative", where)
        stations[sid] = Station(sid, T, sig_t, sig_r)
    return stations


def _stations_to_yaml(stations: dict[int, Station]) -> list[dict]:
    return [
        {"id": s.id, **pose_to_yaml(s.T_world_base), "sigma_translation": s.sigma_translation_m, "sigma_rotation": s.sigma_rotation_rad}
        for s in stations.values()
    ]


def _read_yaml(path: Path) -> Any:
    text = read_input_text(path)
    if not text.strip():
        raise InputError(path, "is empty")
    try:
        return yaml.safe_load(text)
    except RecursionError:
        raise InputError(path, "is not valid YAML (nested too deeply)") from None
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f"line {mark.line + 1}" if mark is not None else None
        raise InputError(path, f"is not valid YAML ({getattr(err, 'problem', err)})", where) from err


# --------------------------------------------------------------------------- session.yaml


def _parse_camera(path: Path, value: Any) -> CameraIntrinsics:
    _check_keys(path, "camera", value, CAMERA_KEYS, CAMERA_REQUIRED)
    nums = {k: _number(path, f"camera.{k}", value[k]) for k in CAMERA_REQUIRED}
    for k in ("width", "height"):
        if nums[k] != int(nums[k]) or nums[k] <= 0:
            raise InputError(path, f"must be a positive integer, got {value[k]!r}", f"camera.{k}")
    for k in ("fx", "fy", "depth_scale"):
        if nums[k] <= 0:
            raise InputError(path, f"must be positive, got {value[k]!r}", f"camera.{k}")
    if nums["depth_scale"] > 0.1:
        raise InputError(path, f"{nums['depth_scale']} metres per depth unit is implausible (D435: 0.001)", "camera.depth_scale")
    distortion = value.get("distortion", [0.0] * 5)
    distortion = tuple(_vector(path, "camera.distortion", distortion, 5).tolist())
    return CameraIntrinsics(
        int(nums["width"]), int(nums["height"]), nums["fx"], nums["fy"], nums["cx"], nums["cy"], distortion, nums["depth_scale"]
    )


def _parse_session_yaml(path: Path) -> dict:
    data = _read_yaml(path)
    _check_keys(path, "", data, TOP_KEYS + OPTIONAL_TOP_KEYS, ("format", "camera", "arm", "hand_eye", "stations"))
    if data["format"] != FORMAT:
        raise InputError(path, f"unknown format {data['format']!r} (this version reads {FORMAT!r})", "format")
    camera = _parse_camera(path, data["camera"])
    _check_keys(path, "arm", data["arm"], ARM_KEYS, ("orientation",))
    orientation = data["arm"]["orientation"]
    if orientation not in EULER_CONVENTIONS:
        raise InputError(path, f"unknown orientation {orientation!r} (use one of {', '.join(EULER_CONVENTIONS)})", "arm.orientation")
    arm_model = str(data["arm"].get("model", "kinova-j2n6s300"))
    T_hand_camera = parse_pose(path, "hand_eye", data["hand_eye"], extra_keys=("covariance",))
    stations = parse_stations(path, data["stations"])
    if not any(s.fixed for s in stations.values()):
        raise InputError(path, "no station has both sigmas 0, so nothing fixes the map frame", "stations")
    extra = {k: v for k, v in data.items() if k not in TOP_KEYS}
    return dict(
        name=str(data.get("name", path.parent.name)), camera=camera, arm_model=arm_model, orientation=orientation,
        T_hand_camera=T_hand_camera, stations=stations, extra_yaml=extra,
    )


# --------------------------------------------------------------------------- captures.csv


def _parse_captures(path: Path, root: Path, stations: dict[int, Station], orientation: str, check_files: bool) -> tuple[list[Capture], list[str]]:
    text = read_input_text(path)
    reader = csv.reader(io.StringIO(text))
    try:
        header = [h.strip() for h in next(reader)]
    except StopIteration:
        raise InputError(path, "is empty (expected a header row)") from None
    except csv.Error as err:
        raise InputError(path, f"is not a readable CSV file ({err})", "line 1") from None
    for col in REQUIRED_COLUMNS:
        if col not in header:
            close = difflib.get_close_matches(col, header, n=1, cutoff=0.6)
            hint = f" (found '{close[0]}')" if close else ""
            raise InputError(path, f"missing required column '{col}'{hint}", "header")
    if len(set(header)) != len(header):
        dup = next(h for h in header if header.count(h) > 1)
        raise InputError(path, f"column '{dup}' appears twice", "header")
    present_joints = [c for c in JOINT_COLUMNS if c in header]
    if present_joints and len(present_joints) != 6:
        missing = [c for c in JOINT_COLUMNS if c not in header]
        raise InputError(path, f"joint columns must be all of q1..q6; missing {', '.join(missing)}", "header")
    col = {h: k for k, h in enumerate(header)}
    known = set(REQUIRED_COLUMNS) | set(JOINT_COLUMNS)
    extra_cols = [h for h in header if h not in known]

    captures: list[Capture] = []
    rows_where: list[str] = []  # "line N (id I)" of each capture, for errors found after parsing
    seen: dict[int, int] = {}
    last_time = -math.inf
    for line_no, row in _csv_rows(path, reader):
        if not row or all(not v.strip() for v in row):
            continue
        where_row = f"line {line_no}"
        if len(row) != len(header):
            raise InputError(path, f"has {len(row)} fields, the header has {len(header)}", where_row)

        def cell(name: str) -> str:
            return row[col[name]].strip()

        def number(name: str) -> float:
            raw = cell(name)
            try:
                value = float(raw)
            except ValueError:
                raise InputError(path, f"{raw!r} is not a number", f"{where_row}, column '{name}'") from None
            if not math.isfinite(value):
                raise InputError(path, f"{raw!r} is not a finite number", f"{where_row}, column '{name}'")
            return value

        def integer(name: str) -> int:
            raw = cell(name)
            try:
                return int(raw)
            except ValueError:
                raise InputError(path, f"{raw!r} is not an integer", f"{where_row}, column '{name}'") from None

        cid = integer("id")
        where = f"{where_row} (id {cid})"
        if cid in seen:
            raise InputError(path, f"duplicate capture id {cid} (first on line {seen[cid]})", where)
        seen[cid] = line_no
        station = integer("station")
        if station not in stations:
            raise InputError(path, f"station {station} is not in session.yaml (known: {sorted(stations)})", where)
        time_s = number("time")
        if time_s < last_time:
            raise InputError(path, f"time {time_s} s goes backwards (previous row: {last_time} s)", where)
        last_time = time_s
        xyz = np.array([number(c) for c in ("x", "y", "z")])
        reach = math.hypot(*xyz)  # no overflow warning for 1e308
        if reach > MAX_HAND_REACH_M:
            raise InputError(
                path, f"hand position |p| = {reach:.4g} m is beyond any arm's reach: are these millimetres? (the spec wants metres)", where
            )
        angles = np.array([number(c) for c in ("rx", "ry", "rz")])
        if np.any(np.abs(angles) > MAX_HAND_ANGLE_RAD):
            raise InputError(
                path, f"hand angles {angles.tolist()} are beyond two turns, more than any controller reports for the hand's "
                "orientation: are these degrees? (the spec wants radians)", where,
            )
        joints = None
        if present_joints:
            # any finite value: a continuous joint reports its accumulated angle (check_joint_units tells degrees)
            joints = np.array([number(c) for c in JOINT_COLUMNS])
            if np.any(np.abs(joints) > MAX_JOINT_ANGLE_RAD):
                k = int(np.argmax(np.abs(joints)))
                raise InputError(
                    path, f"q{k + 1} = {joints[k]:g} rad is beyond {MAX_JOINT_ANGLE_RAD:g} rad (160,000 turns): no joint turns "
                    "that far, and a number that large no longer holds an angle", where,
                )
        files = {}
        for kind in ("color", "depth"):
            rel = cell(kind)
            if not rel:
                raise InputError(path, f"empty {kind} path", where)
            problem = file_problem(root / rel) if check_files else None
            if problem is not None:
                raise InputError(path, f"{kind} image '{rel}' {problem}", where)
            files[kind] = rel
        captures.append(
            Capture(
                id=cid, station=station, time_s=time_s, color=files["color"], depth=files["depth"], hand_xyz_m=xyz,
                hand_angles_rad=angles, T_base_hand=T_from_xyz_euler(xyz, angles, orientation), joints_rad=joints,
                extra={h: row[col[h]] for h in extra_cols},
            )
        )
        rows_where.append(where)
    if not captures:
        raise InputError(path, "has no capture rows")
    return captures, rows_where


def _csv_rows(path: Path, reader) -> Iterable[tuple[int, list[str]]]:
    """(line number, row) of each data row; a malformed CSV line (a NUL byte, a runaway quote) is an InputError."""
    while True:
        try:
            row = next(reader)
        except StopIteration:
            return
        except csv.Error as err:
            raise InputError(path, f"is not a readable CSV file ({err})", f"line {reader.line_num}") from None
        yield reader.line_num, row


def check_joint_units(path: Path, arm, captures: list[Capture], rows_where: list[str]) -> None:
    """Refuse joint angles that cannot be radians (``joint_units``: joint limits, then forward kinematics)."""
    from posegraph_map.joint_units import degrees_problem, fk_mismatch_rows

    with_joints = [k for k, c in enumerate(captures) if c.joints_rad is not None]
    if not with_joints:
        return
    q = np.array([captures[k].joints_rad for k in with_joints])
    T = np.array([captures[k].T_base_hand for k in with_joints])
    fk_missed = {with_joints[k] for k in fk_mismatch_rows(arm, q, T)}
    for k in with_joints:
        problem = degrees_problem(arm, captures[k].joints_rad, captures[k].T_base_hand, check_fk=k in fk_missed)
        if problem is not None:
            raise InputError(path, problem, rows_where[k])


def load_session(root: str | Path, check_files: bool = True) -> Session:
    """Read a session folder. Raises InputError on the first problem found."""
    root = Path(root)
    if not root.is_dir():
        raise InputError(root, "session folder does not exist")
    meta = _parse_session_yaml(root / SESSION_YAML)
    captures, rows_where = _parse_captures(root / CAPTURES_CSV, root, meta["stations"], meta["orientation"], check_files)
    session = Session(root=root, captures=captures, **meta)
    if session.has_joints:
        arm = _session_arm(session)
        check_joint_units(root / CAPTURES_CSV, arm, captures, rows_where)
    return session


def _session_arm(session: Session):
    """The arm model named in session.yaml, with an error that names session.yaml when it cannot be used."""
    try:
        arm = session.load_arm()
    except InputError as err:
        if Path(str(session.arm_model)).suffix.lower() in (".yaml", ".yml") and err.path is not None and err.path.is_file():
            raise  # a DH file that exists but is broken: the error names that file
        raise InputError(session.root / SESSION_YAML, err.problem, "arm.model") from err
    if arm.dof != len(JOINT_COLUMNS):
        raise InputError(session.root / SESSION_YAML, f"arm model {session.arm_model!r} has {arm.dof} joints, captures.csv has 6", "arm.model")
    return arm


def without_depth_by_design(session: Session, capture: Capture) -> bool:
    """The capture was recorded without depth: a board session's (``calibration_target`` in
    session.yaml: hand-eye calibration from images) or one whose depth is ``depth/none.png``."""
    return "calibration_target" in session.extra_yaml or capture.depth == NO_DEPTH


def validate_session(session: Session, progress=None) -> dict:
    """Open every image of the session; return a summary. Raises InputError on the first bad one.

    ``empty_depth_captures`` lists the captures whose depth image has no valid pixel although
    they should have depth; those recorded without depth by design are counted apart.
    """
    if session.has_joints:
        _session_arm(session)  # the joint columns need a readable arm model
    empty_depth = []
    valid_fraction = []
    no_depth = 0
    for capture in session.captures:
        session.read_color(capture)
        depth = session.read_depth(capture)
        frac = float(np.count_nonzero(depth)) / depth.size
        valid_fraction.append(frac)
        if without_depth_by_design(session, capture):
            no_depth += 1
        elif frac == 0.0:
            empty_depth.append(capture.id)
        if progress is not None:
            progress()
    return {
        "name": session.name,
        "captures": len(session.captures),
        "stations": len(session.stations),
        "camera": f"{session.camera.width}x{session.camera.height}",
        "joint_columns": session.has_joints,
        "orientation": session.orientation,
        "empty_depth_captures": empty_depth,
        "captures_without_depth_by_design": no_depth,
        "median_valid_depth_fraction": float(np.median(valid_fraction)) if valid_fraction else 0.0,
    }


# --------------------------------------------------------------------------- writing


class _ReadableDumper(yaml.SafeDumper):
    """Safe YAML with vectors and matrix rows on one line each: ``translation: [0.0, 0.055, -0.065]``."""

    def increase_indent(self, flow: bool = False, indentless: bool = False):  # noqa: D102
        return super().increase_indent(flow, False)  # indent lists under their key


def _represent_list(dumper: yaml.SafeDumper, data: list) -> yaml.Node:
    flat = all(isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool) for v in data)
    return dumper.represent_sequence("tag:yaml.org,2002:seq", data, flow_style=bool(data) and flat)


_ReadableDumper.add_representer(list, _represent_list)
_ReadableDumper.add_representer(tuple, _represent_list)
_ReadableDumper.add_multi_representer(np.floating, lambda d, v: d.represent_float(float(v)))
_ReadableDumper.add_multi_representer(np.integer, lambda d, v: d.represent_int(int(v)))
_ReadableDumper.add_representer(np.ndarray, lambda d, v: _represent_list(d, v.tolist()))


def dump_yaml(data: Any) -> str:
    """YAML text the way this package writes it (loadable by any safe loader)."""
    return yaml.dump(data, Dumper=_ReadableDumper, sort_keys=False, allow_unicode=True, width=120)


def _atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def session_yaml_dict(session: Session) -> dict:
    cam = session.camera
    return {
        "format": FORMAT,
        "name": session.name,
        "camera": {
            "width": cam.width, "height": cam.height, "fx": cam.fx, "fy": cam.fy, "cx": cam.cx, "cy": cam.cy,
            "distortion": list(cam.distortion), "depth_scale": cam.depth_scale,
        },
        "arm": {"model": session.arm_model, "orientation": session.orientation},
        "hand_eye": pose_to_yaml(session.T_hand_camera),
        "stations": _stations_to_yaml(session.stations),
        **session.extra_yaml,
    }


def captures_csv_text(captures: list[Capture]) -> str:
    with_joints = bool(captures) and all(c.joints_rad is not None for c in captures)
    extra_cols = sorted({k for c in captures for k in c.extra})
    header = list(REQUIRED_COLUMNS) + (list(JOINT_COLUMNS) if with_joints else []) + extra_cols
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(header)
    for c in captures:
        row = [c.id, c.station, repr(float(c.time_s)), c.color, c.depth]
        row += [repr(float(v)) for v in c.hand_xyz_m] + [repr(float(v)) for v in c.hand_angles_rad]
        if with_joints:
            row += [repr(float(v)) for v in c.joints_rad]
        row += [c.extra.get(k, "") for k in extra_cols]
        writer.writerow(row)
    return out.getvalue()


def write_session(session: Session, root: str | Path, overwrite: bool = False) -> None:
    """Write session.yaml and captures.csv into ``root`` (images are the caller's).

    Refuses to replace an existing session.yaml unless ``overwrite`` is True.
    """
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    if not overwrite and (root / SESSION_YAML).exists():
        raise InputError(root / SESSION_YAML, "already exists; refusing to overwrite a session")
    _atomic_write_text(root / CAPTURES_CSV, captures_csv_text(session.captures))
    _atomic_write_text(root / SESSION_YAML, dump_yaml(session_yaml_dict(session)))


def write_hand_eye_yaml(path: Path, T_hand_camera: np.ndarray, covariance: np.ndarray | None = None, comment: str = "") -> None:
    data = pose_to_yaml(T_hand_camera)
    if covariance is not None:
        data["covariance"] = [[float(v) for v in row] for row in covariance]
    head = "".join(f"# {line}\n" for line in comment.splitlines()) if comment else ""
    _atomic_write_text(Path(path), head + dump_yaml(data))


def read_hand_eye_yaml(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    data = _read_yaml(path)
    T = parse_pose(path, "", data, extra_keys=("covariance",))
    cov = None
    if "covariance" in data:
        try:
            cov = np.array(data["covariance"], dtype=float)
        except (TypeError, ValueError) as err:
            raise InputError(path, f"covariance must be a 6x6 matrix of numbers ({err})", "covariance") from err
        if cov.shape != (6, 6):
            raise InputError(path, f"covariance must be 6x6, got {cov.shape}", "covariance")
        if not np.all(np.isfinite(cov)):
            raise InputError(path, "covariance has NaN or infinite entries", "covariance")
    return T, cov


# --------------------------------------------------------------------------- cameras.csv and truth


CAMERAS_COLUMNS = ("id", "x", "y", "z", "qx", "qy", "qz", "qw")
QR_TRUTH_COLUMNS = ("text", "size", "x", "y", "z", "nx", "ny", "nz")


def cameras_csv_text(T_world_camera: dict[int, np.ndarray]) -> str:
    """``id,x,y,z,qx,qy,qz,qw``: T_world_camera, quaternion in (x, y, z, w) order."""
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(CAMERAS_COLUMNS)
    for cid in sorted(T_world_camera):
        t, q = xyz_quat_from_T(T_world_camera[cid])
        writer.writerow([cid, *(repr(float(v)) for v in t), *(repr(float(v)) for v in q)])
    return out.getvalue()


def read_cameras_csv(path: Path) -> dict[int, np.ndarray]:
    rows = _read_table(path, CAMERAS_COLUMNS)
    out = {}
    for line_no, r in rows:
        try:
            out[int(r["id"])] = T_from_xyz_quat([float(r[c]) for c in "xyz"], [float(r[c]) for c in ("qx", "qy", "qz", "qw")])
        except (TypeError, ValueError) as err:
            raise InputError(path, f"malformed row ({err})", f"line {line_no}") from err
    return out


@dataclass
class QRTruth:
    text: str
    size_m: float
    center_world: np.ndarray
    normal_world: np.ndarray


@dataclass
class Truth:
    """The simulator's ground truth (never read by the pipeline itself)."""

    T_hand_camera: np.ndarray
    stations: dict[int, Station]
    T_world_camera: dict[int, np.ndarray]
    qr_codes: list[QRTruth]
    wall_ply: Path
    arm_yaml: Path | None = None  # the simulator's true DH table (truth/arm_true.yaml), when written


def _read_table(path: Path, required: Iterable[str]) -> list[tuple[int, dict[str, str]]]:
    reader = csv.DictReader(io.StringIO(read_input_text(path)))
    try:
        for c in required:
            if reader.fieldnames is None or c not in reader.fieldnames:
                raise InputError(path, f"missing column '{c}'", "header")
        return [(k + 2, row) for k, row in enumerate(reader)]
    except csv.Error as err:
        raise InputError(path, f"is not a readable CSV file ({err})", f"line {reader.line_num}") from None


def qr_truth_csv_text(codes: list[QRTruth]) -> str:
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(QR_TRUTH_COLUMNS)
    for q in codes:
        writer.writerow([q.text, repr(float(q.size_m)), *(repr(float(v)) for v in q.center_world), *(repr(float(v)) for v in q.normal_world)])
    return out.getvalue()


def read_qr_truth(path: Path) -> list[QRTruth]:
    codes = []
    for line_no, r in _read_table(path, QR_TRUTH_COLUMNS):
        try:
            codes.append(
                QRTruth(r["text"], float(r["size"]), np.array([float(r[c]) for c in "xyz"]), np.array([float(r[c]) for c in ("nx", "ny", "nz")]))
            )
        except (TypeError, ValueError) as err:
            raise InputError(path, f"malformed row ({err})", f"line {line_no}") from err
    return codes


def load_truth(root: str | Path) -> Truth | None:
    """Read SESSION/truth/ when it exists (simulator sessions), else None."""
    folder = Path(root) / "truth"
    if not (folder / "cameras.csv").is_file():
        return None
    T_hand_camera, _ = read_hand_eye_yaml(folder / "hand_eye.yaml")
    stations_data = _read_yaml(folder / "stations.yaml")
    stations = parse_stations(folder / "stations.yaml", stations_data.get("stations") if isinstance(stations_data, dict) else stations_data)
    return Truth(
        T_hand_camera=T_hand_camera, stations=stations, T_world_camera=read_cameras_csv(folder / "cameras.csv"),
        qr_codes=read_qr_truth(folder / "qr_codes.csv"), wall_ply=folder / "wall.ply",
        arm_yaml=(folder / "arm_true.yaml") if (folder / "arm_true.yaml").is_file() else None,
    )


def write_truth(root: str | Path, truth: Truth) -> None:
    """Write SESSION/truth/ (hand_eye.yaml, stations.yaml, cameras.csv, qr_codes.csv); wall.ply is the caller's."""
    folder = Path(root) / "truth"
    folder.mkdir(parents=True, exist_ok=True)
    write_hand_eye_yaml(folder / "hand_eye.yaml", truth.T_hand_camera, comment="true T_hand_camera (simulator)")
    _atomic_write_text(folder / "stations.yaml", dump_yaml({"stations": _stations_to_yaml(truth.stations)}))
    _atomic_write_text(folder / "cameras.csv", cameras_csv_text(truth.T_world_camera))
    _atomic_write_text(folder / "qr_codes.csv", qr_truth_csv_text(truth.qr_codes))
