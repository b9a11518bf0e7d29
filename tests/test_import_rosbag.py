"""``import-rosbag``: a session written as a bag by this test (rosbags' writers) imports back to the same session.

The bag plays the session the way a robot records it: the arm still at each capture for a
second, moving in between; colour and depth at 10 Hz (images change while moving), joint
states at 50 Hz, the hand pose at 20 Hz on a pose topic or on /tf, stamps offset by a few ms.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

pytest.importorskip("rosbags")

from posegraph_map.cli import main  # noqa: E402
from posegraph_map.geometry import invert, make_T, matrix_from_rotvec, xyz_quat_from_T
from posegraph_map.importers.rosbag import JACO2_JOINTS, RosbagOptions, import_rosbag, still_periods
from posegraph_map.session import load_session

STILL_S, MOVE_S, T0 = 1.0, 1.0, 1_700_000_000.0
HAND_TO_EE = make_T(matrix_from_rotvec([0.0, 0.0, 0.3]), [0.0, 0.0, 0.05])  # a static tf link in the chain


def _typestore(kind):
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    if kind == "ros1":
        ts = get_typestore(Stores.ROS1_NOETIC)
        ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
        return ts
    return get_typestore(Stores.ROS2_HUMBLE)


class _BagWriter:
    def __init__(self, kind, path):
        from rosbags.rosbag1 import Writer as Writer1
        from rosbags.rosbag2 import StoragePlugin, Writer as Writer2

        self.kind, self.ts = kind, _typestore(kind)
        if kind == "ros1":
            self.writer = Writer1(path)
        else:
            plugin = StoragePlugin.MCAP if kind == "ros2-mcap" else StoragePlugin.SQLITE3
            self.writer = Writer2(path, version=9, storage_plugin=plugin)
        self.conns = {}
        self.seq = 0

    def __enter__(self):
        self.writer.open()
        return self

    def __exit__(self, *exc):
        self.writer.close()

    def T(self, name):
        return self.ts.types[name]

    def header(self, t, frame=""):
        stamp = self.T("builtin_interfaces/msg/Time")(sec=int(t), nanosec=int(round((t - int(t)) * 1e9)))
        if self.kind == "ros1":
            self.seq += 1
            return self.T("std_msgs/msg/Header")(seq=self.seq, stamp=stamp, frame_id=frame)
        return self.T("std_msgs/msg/Header")(stamp=stamp, frame_id=frame)

    def write(self, topic, msgtype, msg, t):
        if topic not in self.conns:
            self.conns[topic] = self.writer.add_connection(topic, msgtype, typestore=self.ts)
        data = self.ts.serialize_ros1(msg, msgtype) if self.kind == "ros1" else self.ts.serialize_cdr(msg, msgtype)
        self.writer.write(self.conns[topic], int(t * 1e9), data)

    def image(self, t, rgb_or_depth, encoding):
        h, w = rgb_or_depth.shape[:2]
        data = np.ascontiguousarray(rgb_or_depth).view(np.uint8).reshape(-1)
        return self.T("sensor_msgs/msg/Image")(header=self.header(t, "camera_color_optical_frame"), height=h, width=w, encoding=encoding,
                                               is_bigendian=0, step=data.size // h, data=data)

    def compressed(self, t, rgb):
        ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        return self.T("sensor_msgs/msg/CompressedImage")(header=self.header(t), format="png", data=buf.reshape(-1))

    def pose_msg(self, T):
        t, q = xyz_quat_from_T(T)
        P = self.T("geometry_msgs/msg/Point")(x=t[0], y=t[1], z=t[2])
        Q = self.T("geometry_msgs/msg/Quaternion")(x=q[0], y=q[1], z=q[2], w=q[3])
        return self.T("geometry_msgs/msg/Pose")(position=P, orientation=Q)

    def transform(self, t, parent, child, T):
        tr, q = xyz_quat_from_T(T)
        V = self.T("geometry_msgs/msg/Vector3")(x=tr[0], y=tr[1], z=tr[2])
        Q = self.T("geometry_msgs/msg/Quaternion")(x=q[0], y=q[1], z=q[2], w=q[3])
        return self.T("geometry_msgs/msg/TransformStamped")(header=self.header(t, parent), child_frame_id=child,
                                                           transform=self.T("geometry_msgs/msg/Transform")(translation=V, rotation=Q))

    def camera_info(self, t, cam):
        K = np.array([cam.fx, 0, cam.cx, 0, cam.fy, cam.cy, 0, 0, 1], float)
        P = np.array([cam.fx, 0, cam.cx, 0, 0, cam.fy, cam.cy, 0, 0, 0, 1, 0], float)
        roi = self.T("sensor_msgs/msg/RegionOfInterest")(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        fields = dict(header=self.header(t), height=cam.height, width=cam.width, distortion_model="plumb_bob", binning_x=0,
                      binning_y=0, roi=roi)
        keys = ("D", "K", "R", "P") if self.kind == "ros1" else ("d", "k", "r", "p")
        fields.update(zip(keys, (np.array(cam.distortion, float), K, np.eye(3).reshape(-1), P)))
        return self.T("sensor_msgs/msg/CameraInfo")(**fields)


def write_session_as_bag(session, path, kind="ros1", hand_from="pose", compressed=False, image_hz=10.0):
    """Play ``session`` as a recording (see the module docstring)."""
    caps = session.captures
    with _BagWriter(kind, path) as w:
        w.write("/camera/color/camera_info", "sensor_msgs/msg/CameraInfo", w.camera_info(T0, session.camera), T0)
        if hand_from == "tf":
            static = w.T("tf2_msgs/msg/TFMessage")(transforms=[w.transform(T0, "j2n6s300_link_6", "j2n6s300_end_effector", HAND_TO_EE)])
            w.write("/tf_static", "tf2_msgs/msg/TFMessage", static, T0)
        end = T0 + len(caps) * (STILL_S + MOVE_S)
        for t in np.arange(T0, end, 0.02):  # joints at 50 Hz, the hand pose at 20 Hz
            k = min(int((t - T0) // (STILL_S + MOVE_S)), len(caps) - 1)
            phase = (t - T0) - k * (STILL_S + MOVE_S)
            nxt = caps[min(k + 1, len(caps) - 1)]
            a = 0.0 if phase < STILL_S else (phase - STILL_S) / MOVE_S
            q = (1 - a) * caps[k].joints_rad + a * nxt.joints_rad
            T_hand = caps[k].T_base_hand.copy()
            T_hand[:3, 3] = (1 - a) * caps[k].T_base_hand[:3, 3] + a * nxt.T_base_hand[:3, 3]
            js = w.T("sensor_msgs/msg/JointState")(header=w.header(t), name=list(reversed(JACO2_JOINTS)) + ["finger_1"],
                                                   position=np.concatenate([q[::-1], [0.3]]), velocity=np.zeros(0), effort=np.zeros(0))
            w.write("/j2n6s300_driver/out/joint_state", "sensor_msgs/msg/JointState", js, t)
            if round((t - T0) / 0.02) % 5 == 0:
                ts = t + 0.003
                if hand_from == "pose":
                    msg = w.T("geometry_msgs/msg/PoseStamped")(header=w.header(ts, "j2n6s300_link_base"), pose=w.pose_msg(T_hand))
                    w.write("/j2n6s300_driver/out/tool_pose", "geometry_msgs/msg/PoseStamped", msg, ts)
                else:
                    tr = w.transform(ts, "j2n6s300_link_base", "j2n6s300_link_6", T_hand @ invert(HAND_TO_EE))
                    w.write("/tf", "tf2_msgs/msg/TFMessage", w.T("tf2_msgs/msg/TFMessage")(transforms=[tr]), ts)
        for t in np.arange(T0 + 0.01, end, 1.0 / image_hz):  # colour and depth at 10 Hz
            k = min(int((t - T0) // (STILL_S + MOVE_S)), len(caps) - 1)
            moving = (t - T0) - k * (STILL_S + MOVE_S) >= STILL_S and k < len(caps) - 1  # the arm stays at the last one
            rgb = session.read_color(caps[k])
            depth = session.read_depth(caps[k])
            if moving:
                rgb, depth = 255 - rgb, depth // 2
            if compressed:
                w.write("/camera/color/image_raw/compressed", "sensor_msgs/msg/CompressedImage", w.compressed(t, rgb), t)
            else:
                w.write("/camera/color/image_raw", "sensor_msgs/msg/Image", w.image(t, rgb, "rgb8"), t)
            w.write("/camera/aligned_depth_to_color/image_raw", "sensor_msgs/msg/Image", w.image(t + 0.005, depth, "16UC1"), t + 0.005)


@pytest.mark.parametrize("kind, hand_from, compressed", [("ros1", "pose", False), ("ros2-mcap", "tf", True), ("ros2-sqlite", "pose", False)])
def test_a_session_played_as_a_bag_imports_back_to_the_same_session(tiny_session, tmp_path, kind, hand_from, compressed):
    original = load_session(tiny_session("orig", n_captures=4, width=40, height=30, with_joints=True))
    bag = tmp_path / ("rec.bag" if kind == "ros1" else "rec")
    write_session_as_bag(original, bag, kind, hand_from, compressed)
    args = ["import-rosbag", str(bag), str(tmp_path / "imported"), "--hand-from", hand_from]
    if compressed:
        args += ["--color-topic", "/camera/color/image_raw/compressed"]
    assert main(args) == 0
    s = load_session(tmp_path / "imported")
    assert s.camera == original.camera
    assert len(s.captures) == len(original.captures)
    for a, b in zip(s.captures, original.captures):
        assert np.array_equal(s.read_color(a), original.read_color(b))
        assert np.array_equal(s.read_depth(a), original.read_depth(b))
        assert np.allclose(a.T_base_hand, b.T_base_hand, atol=1e-9)
        assert np.allclose(a.joints_rad, b.joints_rad, atol=1e-12)
    times = [c.time_s for c in s.captures]
    assert times == sorted(times) and times[0] > T0


def test_a_missing_topic_is_named(tiny_session, tmp_path, capsys):
    original = load_session(tiny_session("orig", n_captures=2, with_joints=True))
    write_session_as_bag(original, tmp_path / "rec.bag")
    code = main(["import-rosbag", str(tmp_path / "rec.bag"), str(tmp_path / "s"), "--depth-topic", "/camera/depth/nope"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "'/camera/depth/nope' is not in the bag" in err and "--depth-topic" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "s").exists()
    code = main(["import-rosbag", str(tmp_path / "rec.bag"), str(tmp_path / "s"), "--joint-names", "a,b,c,d,e,f"])
    assert code == 2 and "no joint 'a'" in capsys.readouterr().err


def test_a_broken_tf_chain_is_named(tiny_session, tmp_path, capsys):
    original = load_session(tiny_session("orig", n_captures=2, with_joints=True))
    write_session_as_bag(original, tmp_path / "rec", "ros2-mcap", hand_from="tf")
    code = main(["import-rosbag", str(tmp_path / "rec"), str(tmp_path / "s"), "--hand-from", "tf", "--hand-frame", "tool0"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "tf has no chain j2n6s300_link_base -> tool0" in err and "j2n6s300_link_6" in err
    assert not (tmp_path / "s").exists()


def test_still_periods():
    t = np.arange(0, 3, 0.1)
    q = np.where(t < 1.0, 0.0, np.where(t < 1.5, (t - 1.0) * 2, 1.0))[:, None]
    periods = still_periods(t, q, 0.01, 0.3)
    assert len(periods) == 2
    assert periods[0][0] == 0.0 and abs(periods[0][1] - 1.0) < 0.11
    assert abs(periods[1][0] - 1.5) < 0.11 and abs(periods[1][1] - 2.9) < 1e-9
    assert still_periods(t, q, 0.01, 2.0) == []


SLAMBOOK = __import__("benchmarks.real_data", fromlist=["DATA"]).DATA / "slambook2_rgbd_5frames"


@pytest.mark.skipif(not SLAMBOOK.is_dir(), reason="slambook2 RGB-D frames not present")
def test_real_rgbd_frames_survive_the_bag_round_trip(tmp_path):
    """Five real 640x480 RGB-D frames (slambook2, MIT) with their poses, played as a ROS 1 bag, import back unchanged."""
    from posegraph_map.datatypes import CameraIntrinsics
    from posegraph_map.geometry import T_from_xyz_quat, euler_from_matrix
    from posegraph_map.session import Capture, Session, Station, write_session

    root = tmp_path / "orig"
    (root / "color").mkdir(parents=True)
    (root / "depth").mkdir()
    caps = []
    for k, line in enumerate((SLAMBOOK / "pose.txt").read_text().split("\n")[:5]):
        v = [float(x) for x in line.split()]
        T = T_from_xyz_quat(v[:3], v[3:])  # T_world_camera; here the "hand" is the camera itself
        bgr = cv2.imread(str(SLAMBOOK / "color" / f"{k + 1}.png"), cv2.IMREAD_COLOR)
        depth = cv2.imread(str(SLAMBOOK / "depth" / f"{k + 1}.pgm"), cv2.IMREAD_UNCHANGED)
        assert depth.dtype == np.uint16 and depth.any()
        cv2.imwrite(str(root / f"color/{k}.png"), bgr)
        cv2.imwrite(str(root / f"depth/{k}.png"), depth)
        caps.append(Capture(k, 0, float(k), f"color/{k}.png", f"depth/{k}.png", T[:3, 3], euler_from_matrix(T[:3, :3], "kinova-euler-xyz"),
                            T, joints_rad=np.full(6, 0.1 * k)))
    cam = CameraIntrinsics(640, 480, 518.0, 519.0, 325.5, 253.5)
    original = Session(root, "slambook", cam, "kinova-j2n6s300", "kinova-euler-xyz", np.eye(4), {0: Station(0, np.eye(4))}, caps)
    write_session(original, root)
    original = load_session(root)
    write_session_as_bag(original, tmp_path / "rgbd.bag", image_hz=3.0)
    s = import_rosbag(tmp_path / "rgbd.bag", tmp_path / "imported", RosbagOptions())
    assert len(s.captures) == 5 and s.camera == cam
    for a, b in zip(s.captures, original.captures):
        assert np.array_equal(s.read_color(a), original.read_color(b))
        assert np.array_equal(s.read_depth(a), original.read_depth(b))
        assert np.allclose(a.T_base_hand, b.T_base_hand, atol=1e-9)
