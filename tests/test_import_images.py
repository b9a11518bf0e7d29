"""``import-images`` (ViSP, matrix and TUM poses; ViSP XML, OpenCV and ROS intrinsics) and the board ``calibrate``."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import yaml

from board_render import chessboard_image, look_at
from posegraph_map.cli import main
from posegraph_map.exports import easy_handeye_dict
from posegraph_map.geometry import T_from_xyz_quat, angle_between_rad, invert, make_T, matrix_from_rotvec
from posegraph_map.importers.intrinsics import read_intrinsics
from posegraph_map.importers.poses import read_tum, read_visp_pose, tum_line, visp_pose_text
from posegraph_map.session import load_session, read_hand_eye_yaml

K = np.array([[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1]])
X_TRUE = make_T(matrix_from_rotvec([0.0, 0.0, np.pi / 2]), [0.05, -0.03, -0.04])
B_TRUE = make_T(matrix_from_rotvec([np.pi, 0.0, 0.0]), [0.5, 0.1, 0.0])
VISP_XML = """<?xml version="1.0"?>
<root><camera><name>Camera</name><image_width>640</image_width><image_height>480</image_height>
<model><type>perspectiveProjWithDistortion</type><px>600</px><py>600</py><u0>319.5</u0><v0>239.5</v0><kud>0</kud><kdu>0</kdu></model>
</camera></root>
"""


def make_visp_folder(root, n=7, seed=1, arm_noise=(0.0005, np.radians(0.05))):
    """A ViSP-style eye-in-hand folder: franka_image-N.png, franka_pose_rPe_N.yaml, franka_camera.xml."""
    rng = np.random.default_rng(seed)
    root.mkdir()
    hands = []
    for i in range(1, n + 1):
        eye = np.array([0.1, 0.06, -0.38]) + rng.uniform(-0.1, 0.1, 3) * [1, 1, 0.3]
        T_board_camera = look_at(eye, [0.1, 0.0625, 0.0]) @ make_T(matrix_from_rotvec([0, 0, rng.uniform(-0.5, 0.5)]))
        cv2.imwrite(str(root / f"franka_image-{i}.png"), chessboard_image(9, 6, 0.025, K, invert(T_board_camera)))
        T_base_hand = B_TRUE @ T_board_camera @ invert(X_TRUE)
        T_base_hand = T_base_hand @ make_T(matrix_from_rotvec(rng.normal(0, arm_noise[1], 3)), rng.normal(0, arm_noise[0], 3))
        (root / f"franka_pose_rPe_{i}.yaml").write_text(visp_pose_text(T_base_hand))
        hands.append(T_base_hand)
    (root / "franka_camera.xml").write_text(VISP_XML)
    return hands


def test_visp_pose_text_round_trip():
    T = make_T(matrix_from_rotvec([0.3, -2.9, 0.4]), [0.33, -0.03, 0.31])
    path = __import__("pathlib").Path
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        p = path(d) / "p.yaml"
        p.write_text(visp_pose_text(T))
        assert np.allclose(read_visp_pose(p), T, atol=1e-12)


def test_import_then_calibrate_recovers_the_hand_eye(tmp_path):
    src = tmp_path / "visp"
    hands = make_visp_folder(src)
    session_dir = tmp_path / "session"
    assert main(["import-images", str(src), str(session_dir), "--poses", "visp", "--intrinsics", str(src / "franka_camera.xml"),
                 "--target", "chessboard:9x6:0.025"]) == 0
    s = load_session(session_dir)
    assert len(s.captures) == 7 and {c.depth for c in s.captures} == {"depth/none.png"}
    assert not s.read_depth(s.captures[0]).any() and s.read_color(s.captures[0]).shape == (480, 640, 3)
    assert s.extra_yaml["calibration_target"] == {"type": "chessboard", "cols": 9, "rows": 6, "square_m": 0.025}
    for c, T in zip(s.captures, hands):
        assert np.allclose(c.T_base_hand, T, atol=1e-12)
    assert s.camera.fx == 600.0 and s.camera.cx == 319.5

    out = tmp_path / "he.yaml"
    args = ["calibrate", str(session_dir), "--out", str(out), "--easy-handeye", str(tmp_path / "eh.yaml"),
            "--cameras-tum", str(tmp_path / "c.tum"), "--report", str(tmp_path / "r.json")]
    assert main(args) == 0
    X, cov = read_hand_eye_yaml(out)
    assert np.linalg.norm(X[:3, 3] - X_TRUE[:3, 3]) < 3e-3
    assert np.degrees(angle_between_rad(X[:3, :3], X_TRUE[:3, :3])) < 0.3
    assert cov.shape == (6, 6) and np.all(np.linalg.eigvalsh(cov) > 0)
    eh = yaml.safe_load((tmp_path / "eh.yaml").read_text())
    assert eh == easy_handeye_dict(X, True)
    t = eh["transformation"]
    assert np.allclose(T_from_xyz_quat([t["x"], t["y"], t["z"]], [t["qx"], t["qy"], t["qz"], t["qw"]]), X, atol=1e-9)
    traj = read_tum(tmp_path / "c.tum")
    assert [stamp for stamp, _ in traj] == [c.time_s for c in s.captures]
    report = json.loads((tmp_path / "r.json").read_text())
    for stamp, T in traj:  # refined camera = board pose seen from that camera: within a few mm of the arm's
        assert np.linalg.norm(T[:3, 3] - (hands[int(stamp)] @ X_TRUE)[:3, 3]) < 5e-3
    assert report["views_used"] == list(range(7)) and report["target"] == "chessboard:9x6:0.025"
    assert main(args) == 2  # the outputs exist now: never overwritten


def test_matrix_and_tum_poses_give_the_same_session(tmp_path):
    src = tmp_path / "visp"
    hands = make_visp_folder(src, n=3)
    mat = tmp_path / "mat"
    mat.mkdir()
    tum = tmp_path / "tum"
    tum.mkdir()
    lines = []
    for i, T in enumerate(hands, start=1):
        img = (src / f"franka_image-{i}.png").read_bytes()
        (mat / f"shot_{i}.png").write_bytes(img)
        (mat / f"shot_{i}.txt").write_text("\n".join(" ".join(repr(float(v)) for v in row) for row in T))
        (tum / f"{10.0 + i:.3f}.png").write_bytes(img)
        lines.append(tum_line(10.0 + i, T))
    (tum / "hand.tum").write_text("# t x y z qx qy qz qw\n" + "\n".join(lines) + "\n")
    intr = tmp_path / "cam.yaml"  # ROS camera_info YAML
    intr.write_text(yaml.safe_dump({"image_width": 640, "image_height": 480, "camera_matrix": {"rows": 3, "cols": 3, "data": K.reshape(-1).tolist()},
                                    "distortion_coefficients": {"rows": 1, "cols": 5, "data": [0.0] * 5}}))
    for folder, fmt in ((mat, "matrix"), (tum, "tum")):
        out = tmp_path / f"s_{fmt}"
        assert main(["import-images", str(folder), str(out), "--poses", fmt, "--intrinsics", str(intr), "--target", "chessboard:9x6:0.025"]) == 0
        s = load_session(out)
        for c, T in zip(s.captures, hands):
            assert np.allclose(c.T_base_hand, T, atol=1e-9)
    assert [c.time_s for c in load_session(tmp_path / "s_tum").captures] == [11.0, 12.0, 13.0]


def test_intrinsics_readers_agree(tmp_path):
    xml = tmp_path / "c.xml"
    xml.write_text(VISP_XML.replace("<kud>0</kud>", "<kud>-0.05</kud>"))
    fs_path = tmp_path / "cv.yaml"
    fs = cv2.FileStorage(str(fs_path), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 640)
    fs.write("image_height", 480)
    fs.write("camera_matrix", K)
    fs.write("distortion_coefficients", np.array([[-0.05, 0, 0, 0, 0]]))
    fs.release()
    a, b = read_intrinsics(xml), read_intrinsics(fs_path)
    assert a == b and a.distortion == (-0.05, 0.0, 0.0, 0.0, 0.0)
    with pytest.raises(Exception) as err:
        read_intrinsics(xml, 1280, 720)
    assert "640x480" in str(err.value)


@pytest.mark.parametrize("breakage, needle", [
    ("missing_pose", "pose file of franka_image-2.png not found"),
    ("millimetres", "millimetres"),
    ("bad_target", "--target"),
    ("exists", "already exists"),
])
def test_bad_input_is_one_line_exit_2_and_writes_nothing(tmp_path, capsys, breakage, needle):
    src = tmp_path / "visp"
    make_visp_folder(src, n=3)
    session_dir = tmp_path / "session"
    target = "chessboard:9x6:0.025"
    if breakage == "missing_pose":
        (src / "franka_pose_rPe_2.yaml").unlink()
    elif breakage == "millimetres":
        (src / "franka_pose_rPe_3.yaml").write_text("rows: 6\ncols: 1\ndata:\n  - [335.0]\n  - [-32.1]\n  - [308.5]\n  - [0.1]\n  - [0.2]\n  - [0.3]\n")
    elif breakage == "bad_target":
        target = "chessboard:9x6:25"
    else:
        session_dir.mkdir()
    code = main(["import-images", str(src), str(session_dir), "--poses", "visp", "--intrinsics", str(src / "franka_camera.xml"), "--target", target])
    err = capsys.readouterr().err.strip()
    assert code == 2 and needle in err and len(err.splitlines()) == 1
    leftovers = [p.name for p in tmp_path.iterdir() if p.name not in ("visp",)]
    assert leftovers == (["session"] if breakage == "exists" else [])
