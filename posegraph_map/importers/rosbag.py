"""``posegraph-map import-rosbag BAG SESSION``: a ROS recording of the arm and the camera into a session.

Reads ROS 1 bags (a RealSense ``.bag`` is one) and ROS 2 bags (a folder with metadata.yaml,
sqlite3 or MCAP storage) through ``rosbags`` (the one module that calls it):

* colour ``sensor_msgs/Image`` (rgb8, bgr8, rgba8, bgra8, mono8) or ``CompressedImage``;
* depth aligned to colour, ``sensor_msgs/Image`` 16UC1 (millimetres, or ``--depth-scale``) or 32FC1 (metres);
* the colour ``CameraInfo`` (plumb_bob / rational_polynomial with zero k4.., or no distortion);
* ``JointState`` with the arm's joint names (JACO2: ``j2n6s300_joint_1`` .. ``_6``), radians as published;
* the hand pose from a ``geometry_msgs/PoseStamped`` topic (kinova_driver's ``tool_pose``) or from
  tf (``/tf`` + ``/tf_static``, chained from ``base_frame`` to ``hand_frame``).

A capture is taken where the arm is still: every joint slower than ``still_speed_rad_s`` for at
least ``still_min_s``; its colour frame is the one nearest the middle of that still period, and
depth, joints and hand pose are the messages nearest that frame's stamp within
``max_offset_s`` (header stamps, not record times). One fixed station at the identity.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import cv2
import numpy as np

from posegraph_map.datatypes import CameraIntrinsics
from posegraph_map.errors import InputError
from posegraph_map.geometry import T_from_xyz_quat, euler_from_matrix
from posegraph_map.importers.writing import new_session_folder
from posegraph_map.session import NO_DEPTH, Capture, Session, Station, load_session, read_hand_eye_yaml, write_session

log = logging.getLogger(__name__)

JACO2_JOINTS = tuple(f"j2n6s300_joint_{k}" for k in range(1, 7))
NOMINAL_HAND_EYE = Path(__file__).resolve().parents[2] / "calib" / "hand_eye_nominal.yaml"


@dataclass(frozen=True)
class RosbagOptions:
    """Topic names, frames and matching rules (defaults: kinova-ros JACO2 + realsense2_camera)."""

    color_topic: str = "/camera/color/image_raw"
    depth_topic: str | None = "/camera/aligned_depth_to_color/image_raw"  # None: no depth (depth/none.png)
    camera_info_topic: str = "/camera/color/camera_info"
    joint_topic: str | None = "/j2n6s300_driver/out/joint_state"  # None: stillness from the hand pose
    joint_names: tuple[str, ...] = JACO2_JOINTS
    hand_from: Literal["pose", "tf"] = "pose"
    pose_topic: str = "/j2n6s300_driver/out/tool_pose"
    base_frame: str = "j2n6s300_link_base"
    hand_frame: str = "j2n6s300_end_effector"
    max_offset_s: float = 0.05  # colour, depth, joints and pose matched within this
    still_speed_rad_s: float = 0.01  # joints slower than this: the arm is still
    still_speed_m_s: float = 0.002  # without joints: the hand slower than this
    still_min_s: float = 0.3  # a still period shorter than this is no capture
    depth_scale_m: float = 0.001  # metres per unit of a 16UC1 depth image


@dataclass
class _Stream:
    stamps: np.ndarray  # seconds
    items: list

    def nearest(self, t: float, max_offset_s: float) -> int | None:
        if len(self.stamps) == 0:
            return None
        k = int(np.argmin(np.abs(self.stamps - t)))
        return k if abs(self.stamps[k] - t) <= max_offset_s else None


@dataclass
class RosbagImport:
    """What was read, before writing: per capture colour, depth, hand pose, joints, stamp."""

    camera: CameraIntrinsics
    captures: list[dict] = field(default_factory=list)
    still_periods: list[tuple[float, float]] = field(default_factory=list)


def _stamp(msg) -> float:
    return float(msg.header.stamp.sec) + 1e-9 * float(msg.header.stamp.nanosec)


def _bag_paths(bag: Path) -> list[Path]:
    if not bag.exists():
        raise InputError(bag, "bag does not exist")
    if bag.is_file() and bag.suffix in (".mcap", ".db3"):
        if (bag.parent / "metadata.yaml").is_file():
            return [bag.parent]  # a ROS 2 storage file: read its bag folder
        raise InputError(bag, "a ROS 2 storage file needs its bag folder with metadata.yaml (pass the folder)")
    return [bag]


def decode_color(msg, path: Path) -> np.ndarray:
    """HxWx3 uint8 RGB from an Image or CompressedImage."""
    if hasattr(msg, "format"):  # CompressedImage
        img = cv2.imdecode(np.frombuffer(bytes(msg.data), np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            raise InputError(path, f"cannot decode a compressed colour image (format {msg.format!r})", f"stamp {_stamp(msg)}")
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    channels = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1}
    enc = msg.encoding
    if enc not in channels:
        raise InputError(path, f"colour encoding {enc!r} is not supported (rgb8, bgr8, rgba8, bgra8, mono8)", f"stamp {_stamp(msg)}")
    c = channels[enc]
    data = np.frombuffer(bytes(msg.data), np.uint8).reshape(msg.height, msg.step)[:, : msg.width * c]
    img = data.reshape(msg.height, msg.width, c)
    conv = {"rgb8": None, "bgr8": cv2.COLOR_BGR2RGB, "rgba8": cv2.COLOR_RGBA2RGB, "bgra8": cv2.COLOR_BGRA2RGB, "mono8": cv2.COLOR_GRAY2RGB}[enc]
    return np.ascontiguousarray(img if conv is None else cv2.cvtColor(img, conv))


def decode_depth(msg, depth_scale_m: float, path: Path) -> np.ndarray:
    """HxW uint16 depth in units of ``depth_scale_m`` (0 = no depth)."""
    enc = msg.encoding
    if enc in ("16UC1", "mono16"):
        dt = np.dtype(">u2" if msg.is_bigendian else "<u2")
        data = np.frombuffer(bytes(msg.data), np.uint8).reshape(msg.height, msg.step)[:, : msg.width * 2]
        return np.ascontiguousarray(data).view(dt).reshape(msg.height, msg.width).astype(np.uint16)
    if enc == "32FC1":
        dt = np.dtype(">f4" if msg.is_bigendian else "<f4")
        data = np.frombuffer(bytes(msg.data), np.uint8).reshape(msg.height, msg.step)[:, : msg.width * 4]
        metres = np.ascontiguousarray(data).view(dt).reshape(msg.height, msg.width)
        units = np.where(np.isfinite(metres) & (metres > 0), np.round(metres / depth_scale_m), 0)
        return np.clip(units, 0, 65535).astype(np.uint16)
    raise InputError(path, f"depth encoding {enc!r} is not supported (16UC1 or 32FC1)", f"stamp {_stamp(msg)}")


def camera_from_info(msg, path: Path, depth_scale_m: float) -> CameraIntrinsics:
    K = np.asarray(getattr(msg, "k", None) if hasattr(msg, "k") else msg.K, dtype=float).reshape(3, 3)
    D = [float(v) for v in (getattr(msg, "d", None) if hasattr(msg, "d") else msg.D)]
    if len(D) > 5 and any(abs(v) > 0 for v in D[5:]):
        raise InputError(path, f"camera_info has {len(D)} distortion coefficients with non-zero k4..; only k1 k2 p1 p2 k3 are supported")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(path, f"camera_info has no focal length (K = {K.reshape(-1).tolist()})")
    return CameraIntrinsics(int(msg.width), int(msg.height), K[0, 0], K[1, 1], K[0, 2], K[1, 2], tuple((D + [0.0] * 5)[:5]), depth_scale_m)


def _T_from_msg_pose(p) -> np.ndarray:
    return T_from_xyz_quat([p.position.x, p.position.y, p.position.z], [p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w])


def _T_from_transform(t) -> np.ndarray:
    return T_from_xyz_quat([t.translation.x, t.translation.y, t.translation.z], [t.rotation.x, t.rotation.y, t.rotation.z, t.rotation.w])


class _TfTree:
    """tf edges parent -> child: static ones and time-stamped dynamic ones."""

    def __init__(self):
        self.static: dict[str, tuple[str, np.ndarray]] = {}
        self.dynamic: dict[str, tuple[str, list[float], list[np.ndarray]]] = {}

    def add(self, msg, static: bool) -> None:
        for tr in msg.transforms:
            parent, child = tr.header.frame_id.lstrip("/"), tr.child_frame_id.lstrip("/")
            T = _T_from_transform(tr.transform)
            if static:
                self.static[child] = (parent, T)
            else:
                entry = self.dynamic.setdefault(child, (parent, [], []))
                entry[1].append(_stamp(tr))
                entry[2].append(T)

    def lookup(self, base: str, hand: str, t: float, max_offset_s: float) -> np.ndarray | None:
        """T_base_hand at time t (the nearest dynamic transform of each link), or None."""
        T = np.eye(4)
        frame = hand.lstrip("/")
        for _ in range(64):
            if frame == base.lstrip("/"):
                return T
            if frame in self.static:
                parent, T_pc = self.static[frame]
            elif frame in self.dynamic:
                parent, stamps, Ts = self.dynamic[frame]
                k = int(np.argmin(np.abs(np.asarray(stamps) - t)))
                if abs(stamps[k] - t) > max_offset_s:
                    return None
                T_pc = Ts[k]
            else:
                return None
            T = T_pc @ T
            frame = parent
        return None

    def frames(self) -> list[str]:
        return sorted(set(self.static) | set(self.dynamic) | {p for p, *_ in self.static.values()} | {v[0] for v in self.dynamic.values()})


def still_periods(stamps: np.ndarray, values: np.ndarray, speed_limit: float, min_s: float) -> list[tuple[float, float]]:
    """[start, end] of each period where every column of ``values`` moves slower than ``speed_limit``."""
    if len(stamps) < 2:
        return []
    dt = np.diff(stamps)
    dt[dt <= 0] = np.inf
    speed = np.max(np.abs(np.diff(values, axis=0)), axis=1) / dt
    still = speed < speed_limit  # the interval between sample k and k+1
    periods, start = [], None
    for k, s in enumerate(still):
        if s and start is None:
            start = stamps[k]
        if (not s or k == len(still) - 1) and start is not None:
            end = stamps[k + 1] if s else stamps[k]
            if end - start >= min_s:
                periods.append((float(start), float(end)))
            start = None
    return periods


def read_rosbag(bag: str | Path, options: RosbagOptions | None = None) -> RosbagImport:
    """Read the captures of a bag (nothing written). Raises InputError naming a missing topic, frame or joint."""
    try:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore
    except ImportError:
        raise InputError(None, "reading bags needs the rosbags package: pip install 'posegraph-map[ros]'", "import-rosbag") from None

    opt = options or RosbagOptions()
    bag = Path(bag)
    paths = _bag_paths(bag)
    typestore = get_typestore(Stores.ROS2_HUMBLE)
    try:
        reader_cm = AnyReader(paths, default_typestore=typestore)
        reader = reader_cm.__enter__()
    except Exception as err:  # rosbags raises several types for an unreadable bag
        raise InputError(bag, f"cannot be read as a ROS 1 or ROS 2 bag ({err})") from None
    try:
        topics = {c.topic: c for c in reader.connections}
        wanted = {"--color-topic": opt.color_topic, "--camera-info-topic": opt.camera_info_topic}
        if opt.depth_topic:
            wanted["--depth-topic"] = opt.depth_topic
        if opt.joint_topic:
            wanted["--joint-topic"] = opt.joint_topic
        if opt.hand_from == "pose":
            wanted["--pose-topic"] = opt.pose_topic
        elif "/tf" not in topics and "/tf_static" not in topics:
            raise InputError(bag, f"has no /tf or /tf_static topic for the hand pose (topics: {', '.join(sorted(topics))})", "--hand-from tf")
        for option, topic in wanted.items():
            if topic not in topics:
                raise InputError(bag, f"topic '{topic}' is not in the bag (topics: {', '.join(sorted(topics))})", option)
        streams: dict[str, list] = {name: [] for name in ("color", "depth", "info", "joints", "pose")}
        tf = _TfTree()
        role = {opt.color_topic: "color", opt.camera_info_topic: "info"}
        if opt.depth_topic:
            role[opt.depth_topic] = "depth"
        if opt.joint_topic:
            role[opt.joint_topic] = "joints"
        if opt.hand_from == "pose":
            role[opt.pose_topic] = "pose"
        conns = [c for c in reader.connections if c.topic in role or (opt.hand_from == "tf" and c.topic in ("/tf", "/tf_static"))]
        for conn, _, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.topic in ("/tf", "/tf_static") and opt.hand_from == "tf":
                tf.add(msg, static=conn.topic == "/tf_static")
                continue
            name = role[conn.topic]
            if name == "info":
                if not streams["info"]:
                    streams["info"].append(msg)
                continue
            streams[name].append((_stamp(msg), conn, raw) if name in ("color", "depth") else (_stamp(msg), msg))
    finally:
        reader_cm.__exit__(None, None, None)
    if not streams["info"]:
        raise InputError(bag, f"topic '{opt.camera_info_topic}' has no message", "--camera-info-topic")
    camera = camera_from_info(streams["info"][0], bag, opt.depth_scale_m)
    if not streams["color"]:
        raise InputError(bag, f"topic '{opt.color_topic}' has no message", "--color-topic")

    # hand poses and joints as time series
    hand = None
    if opt.hand_from == "pose":
        if not streams["pose"]:
            raise InputError(bag, f"topic '{opt.pose_topic}' has no message", "--pose-topic")
        frame_ids = {m.header.frame_id.lstrip("/") for _, m in streams["pose"]}
        if frame_ids - {opt.base_frame, ""}:
            log.warning("%s: pose topic frame %s, not the base frame %s", bag, sorted(frame_ids), opt.base_frame)
        hand = _Stream(np.array([s for s, _ in streams["pose"]]), [_T_from_msg_pose(m.pose) for _, m in streams["pose"]])
    joints = None
    if opt.joint_topic:
        if not streams["joints"]:
            raise InputError(bag, f"topic '{opt.joint_topic}' has no message", "--joint-topic")
        rows, stamps = [], []
        for s, m in streams["joints"]:
            names = list(m.name)
            missing = [n for n in opt.joint_names if n not in names]
            if missing:
                raise InputError(bag, f"joint state has no joint {missing[0]!r} (names: {', '.join(names)})", "--joint-names")
            pos = np.asarray(m.position, dtype=float)
            rows.append([pos[names.index(n)] for n in opt.joint_names])
            stamps.append(s)
        order = np.argsort(stamps, kind="stable")
        joints = _Stream(np.asarray(stamps)[order], [np.asarray(rows[k]) for k in order])

    # still periods: from the joints, else from the hand position
    if joints is not None:
        periods = still_periods(joints.stamps, np.array(joints.items), opt.still_speed_rad_s, opt.still_min_s)
    elif hand is not None:
        periods = still_periods(hand.stamps, np.array([T[:3, 3] for T in hand.items]), opt.still_speed_m_s, opt.still_min_s)
    else:
        raise InputError(bag, "needs a joint topic to find where the arm is still when the hand pose comes from tf", "--joint-topic")
    if not periods:
        raise InputError(bag, f"the arm is never still for {opt.still_min_s} s (joint speed under {opt.still_speed_rad_s} rad/s)", "--still-min-s")

    color = _Stream(np.array([s for s, *_ in streams["color"]]), streams["color"])
    depth = _Stream(np.array([s for s, *_ in streams["depth"]]), streams["depth"]) if opt.depth_topic else None
    out = RosbagImport(camera=camera, still_periods=periods)
    reader2 = AnyReader(paths, default_typestore=typestore)  # to deserialize the kept images
    with reader2:
        for start, end in periods:
            mid = 0.5 * (start + end)
            inside = np.flatnonzero((color.stamps >= start) & (color.stamps <= end))
            if len(inside) == 0:
                log.warning("%s: no colour frame in the still period %.3f-%.3f s; skipped", bag, start, end)
                continue
            k = int(inside[np.argmin(np.abs(color.stamps[inside] - mid))])
            t = float(color.stamps[k])
            _, cconn, craw = color.items[k]
            rgb = decode_color(reader2.deserialize(craw, cconn.msgtype), bag)
            if rgb.shape[:2] != (camera.height, camera.width):
                raise InputError(bag, f"colour frame is {rgb.shape[1]}x{rgb.shape[0]}, camera_info says {camera.width}x{camera.height}", f"stamp {t}")
            if depth is not None:
                kd = depth.nearest(t, opt.max_offset_s)
                if kd is None:
                    log.warning("%s: no depth within %.3f s of the colour frame at %.3f s; skipped", bag, opt.max_offset_s, t)
                    continue
                _, dconn, draw = depth.items[kd]
                dimg = decode_depth(reader2.deserialize(draw, dconn.msgtype), opt.depth_scale_m, bag)
                if dimg.shape != (camera.height, camera.width):
                    raise InputError(bag, f"depth frame is {dimg.shape[1]}x{dimg.shape[0]}, colour is {camera.width}x{camera.height}: "
                                     "is it aligned to colour?", opt.depth_topic)
            else:
                dimg = None
            if opt.hand_from == "pose":
                kp = hand.nearest(t, opt.max_offset_s)  # type: ignore[union-attr]
                T_base_hand = None if kp is None else hand.items[kp]  # type: ignore[union-attr]
            else:
                T_base_hand = tf.lookup(opt.base_frame, opt.hand_frame, t, opt.max_offset_s)
                if T_base_hand is None and not tf.frames():
                    raise InputError(bag, "has no tf transforms", "--hand-from tf")
                if T_base_hand is None and (opt.hand_frame not in tf.frames() or opt.base_frame not in tf.frames()):
                    raise InputError(bag, f"tf has no chain {opt.base_frame} -> {opt.hand_frame} (frames: {', '.join(tf.frames())})",
                                     "--base-frame/--hand-frame")
            if T_base_hand is None:
                log.warning("%s: no hand pose within %.3f s of the colour frame at %.3f s; skipped", bag, opt.max_offset_s, t)
                continue
            q = None
            if joints is not None:
                kj = joints.nearest(t, opt.max_offset_s)
                if kj is None:
                    log.warning("%s: no joint state within %.3f s of the colour frame at %.3f s; skipped", bag, opt.max_offset_s, t)
                    continue
                q = joints.items[kj]
            out.captures.append({"stamp": t, "color": rgb, "depth": dimg, "T_base_hand": T_base_hand, "joints": q})
    if not out.captures:
        raise InputError(bag, f"none of the {len(periods)} still periods has colour, depth and a hand pose within {opt.max_offset_s} s")
    return out


def import_rosbag(
    bag: str | Path, session_dir: str | Path, options: RosbagOptions | None = None, hand_eye_yaml: str | Path | None = None,
    orientation: str = "kinova-euler-xyz", arm_model: str = "kinova-j2n6s300",
) -> Session:
    """Read ``bag`` and write the session (whole or not at all); returns the loaded session."""
    opt = options or RosbagOptions()
    session_dir = Path(session_dir)
    if session_dir.exists():
        raise InputError(session_dir, "already exists; refusing to overwrite (choose a new SESSION folder)")
    data = read_rosbag(bag, opt)
    T_hand_camera, _ = read_hand_eye_yaml(Path(hand_eye_yaml) if hand_eye_yaml is not None else NOMINAL_HAND_EYE)
    cam = data.camera
    with new_session_folder(session_dir) as tmp:
        if opt.depth_topic is None:
            cv2.imwrite(str(tmp / NO_DEPTH), np.zeros((cam.height, cam.width), np.uint16))
        captures = []
        for k, c in enumerate(data.captures):
            color_rel = f"color/{k:06d}.png"
            depth_rel = f"depth/{k:06d}.png" if c["depth"] is not None else NO_DEPTH
            if not cv2.imwrite(str(tmp / color_rel), cv2.cvtColor(c["color"], cv2.COLOR_RGB2BGR)):
                raise OSError(f"cannot write {tmp / color_rel}")
            if c["depth"] is not None and not cv2.imwrite(str(tmp / depth_rel), c["depth"]):
                raise OSError(f"cannot write {tmp / depth_rel}")
            T = c["T_base_hand"]
            captures.append(Capture(
                id=k, station=0, time_s=c["stamp"], color=color_rel, depth=depth_rel, hand_xyz_m=T[:3, 3].copy(),
                hand_angles_rad=euler_from_matrix(T[:3, :3], orientation), T_base_hand=T, joints_rad=c["joints"],
                extra={"source": f"{Path(bag).name}@{c['stamp']!r}"},
            ))
        session = Session(root=tmp, name=Path(bag).stem, camera=cam, arm_model=arm_model, orientation=orientation,
                          T_hand_camera=T_hand_camera, stations={0: Station(0, np.eye(4))}, captures=captures)
        write_session(session, tmp)
        load_session(tmp)
    return load_session(session_dir)
