"""Session format v1: every validation error (library and `validate` command), round trips, scale."""

from __future__ import annotations

import csv
import io
import time
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import pytest
import yaml
from conftest import build_tiny_session, make_tiny_session, write_tiny_images

from posegraph_map import cli
from posegraph_map.errors import InputError
from posegraph_map.geometry import T_from_xyz_euler, make_T, matrix_from_rotvec, pose_error
from posegraph_map.session import (
    QRTruth,
    Station,
    Truth,
    cameras_csv_text,
    captures_csv_text,
    load_session,
    load_truth,
    read_cameras_csv,
    read_hand_eye_yaml,
    read_qr_truth,
    validate_session,
    write_hand_eye_yaml,
    write_session,
    write_truth,
)

# --------------------------------------------------------------------------- helpers to break a session


def edit_yaml(fn: Callable[[dict], None]) -> Callable[[Path], None]:
    def apply(root: Path) -> None:
        data = yaml.safe_load((root / "session.yaml").read_text())
        fn(data)
        (root / "session.yaml").write_text(yaml.safe_dump(data, sort_keys=False))

    return apply


def replace_text(name: str, old: str, new: str) -> Callable[[Path], None]:
    def apply(root: Path) -> None:
        text = (root / name).read_text()
        assert old in text, f"{old!r} not in {name}"
        (root / name).write_text(text.replace(old, new, 1))

    return apply


def edit_rows(fn: Callable[[list[str], list[list[str]]], None]) -> Callable[[Path], None]:
    """fn(header, rows) mutates captures.csv in place (rows exclude the header)."""

    def apply(root: Path) -> None:
        table = list(csv.reader(io.StringIO((root / "captures.csv").read_text())))
        header, rows = table[0], table[1:]
        fn(header, rows)
        out = io.StringIO()
        csv.writer(out, lineterminator="\n").writerows([header] + rows)
        (root / "captures.csv").write_text(out.getvalue())

    return apply


def set_cell(row: int, column: str, value: str) -> Callable[[Path], None]:
    return edit_rows(lambda h, rows: rows[row].__setitem__(h.index(column), value))


def rename_key(data: dict, old: str, new: str) -> None:
    items = list(data.items())
    data.clear()
    data.update({(new if k == old else k): v for k, v in items})


def write_image(rel: str, image: np.ndarray) -> Callable[[Path], None]:
    return lambda root: cv2.imwrite(str(root / rel), image)


def snapshot(folder: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(folder)): (p.stat().st_size, p.stat().st_mtime_ns) for p in sorted(folder.rglob("*"))}


# (id, breaker, file named in the message, key/row named, words of the problem, needs the images opened)
LOAD_ERRORS = [
    ("format", replace_text("session.yaml", "posegraph-map/session@1", "posegraph-map/session@2"), "session.yaml", "format", "unknown format", False),
    ("misspelt-camera", edit_yaml(lambda d: rename_key(d, "camera", "camra")), "session.yaml", "camra", "did you mean 'camera'", False),
    ("misspelt-width", edit_yaml(lambda d: rename_key(d["camera"], "width", "widht")), "session.yaml", "camera", "did you mean 'width'", False),
    ("missing-arm", edit_yaml(lambda d: d.pop("arm")), "session.yaml", "'arm'", "missing key", False),
    ("missing-fx", edit_yaml(lambda d: d["camera"].pop("fx")), "session.yaml", "camera", "missing key 'fx'", False),
    ("missing-station-rotation", edit_yaml(lambda d: d["stations"][0].pop("rotation")), "session.yaml", "stations[0]", "missing key 'rotation'", False),
    ("paper-T67-reflection", edit_yaml(lambda d: d["hand_eye"].__setitem__("rotation", np.diag([-1.0, -1, -1]).tolist())),
     "session.yaml", "hand_eye.rotation", "determinant -1", False),
    ("station-not-orthonormal", edit_yaml(lambda d: d["stations"][1].__setitem__("rotation", [[1, 0.1, 0], [0, 1, 0], [0, 0, 1]])),
     "session.yaml", "stations[1].rotation", "not orthonormal", False),
    ("rotation-not-3x3", edit_yaml(lambda d: d["hand_eye"].__setitem__("rotation", [[1, 0, 0], [0, 1, 0]])),
     "session.yaml", "hand_eye.rotation", "3x3", False),
    ("nan-fx", replace_text("session.yaml", "fx: 23.04", "fx: .nan"), "session.yaml", "camera.fx", "not a finite number", False),
    ("inf-translation", replace_text("session.yaml", "translation: [0.0, 0.055, -0.065]", "translation: [.inf, 0.055, -0.065]"),
     "session.yaml", "hand_eye.translation[0]", "not a finite number", False),
    ("text-cy", replace_text("session.yaml", "cy: 11.5", "cy: centre"), "session.yaml", "camera.cy", "not a number", False),
    ("width-not-integer", replace_text("session.yaml", "width: 32", "width: 32.5"), "session.yaml", "camera.width", "positive integer", False),
    ("depth-scale-metres", replace_text("session.yaml", "depth_scale: 0.001", "depth_scale: 1.0"), "session.yaml", "camera.depth_scale", "implausible", False),
    ("no-fixed-station", edit_yaml(lambda d: d["stations"][0].__setitem__("sigma_translation", 0.01)), "session.yaml", "stations", "fixes the map frame", False),
    ("duplicate-station", edit_yaml(lambda d: d["stations"][1].__setitem__("id", 0)), "session.yaml", "stations[1].id", "duplicate station id 0", False),
    ("negative-sigma", edit_yaml(lambda d: d["stations"][1].__setitem__("sigma_rotation", -0.1)), "session.yaml", "stations[1]", "negative", False),
    ("orientation", edit_yaml(lambda d: d["arm"].__setitem__("orientation", "euler-zyz")), "session.yaml", "arm.orientation", "unknown orientation", False),
    ("yaml-syntax", replace_text("session.yaml", "fy: 23.04", "fy: [23.04"), "session.yaml", "line", "not valid YAML", False),
    ("no-session-yaml", lambda root: (root / "session.yaml").unlink(), "session.yaml", "session.yaml", "file is missing", False),
    ("missing-colour-file", lambda root: (root / "color/0001.png").unlink(), "captures.csv", "line 3 (id 1)", "color image 'color/0001.png' does not exist", False),
    ("missing-depth-file", lambda root: (root / "depth/0002.png").unlink(), "captures.csv", "line 4 (id 2)", "depth image 'depth/0002.png' does not exist", False),
    ("duplicate-id", set_cell(2, "id", "0"), "captures.csv", "line 4 (id 0)", "duplicate capture id 0 (first on line 2)", False),
    ("unknown-station", set_cell(1, "station", "7"), "captures.csv", "line 3 (id 1)", "station 7 is not in session.yaml", False),
    ("time-backwards", set_cell(2, "time", "0.1"), "captures.csv", "line 4 (id 2)", "goes backwards", False),
    ("nan-x", set_cell(1, "x", "nan"), "captures.csv", "line 3, column 'x'", "not a finite number", False),
    ("inf-rz", set_cell(0, "rz", "-inf"), "captures.csv", "line 2, column 'rz'", "not a finite number", False),
    ("millimetres", edit_rows(lambda h, rows: [rows[1].__setitem__(h.index(c), v) for c, v in zip("xyz", ("412.3", "-201.0", "503.9"))]),
     "captures.csv", "line 3 (id 1)", "millimetres", False),
    ("degrees", set_cell(0, "ry", "63.0"), "captures.csv", "line 2 (id 0)", "degrees", False),
    ("joint-degrees", set_cell(0, "q3", "180.0"), "captures.csv", "line 2 (id 0)", "degrees", False),
    ("field-count", edit_rows(lambda h, rows: rows[1].pop()), "captures.csv", "line 3", "has 16 fields, the header has 17", False),
    ("non-numeric", set_cell(2, "y", "abc"), "captures.csv", "line 4, column 'y'", "'abc' is not a number", False),
    ("non-integer-id", set_cell(0, "id", "1.5"), "captures.csv", "line 2, column 'id'", "not an integer", False),
    ("misspelt-column", edit_rows(lambda h, rows: h.__setitem__(h.index("time"), "tme")), "captures.csv", "header", "missing required column 'time' (found 'tme')", False),
    ("partial-joints", edit_rows(lambda h, rows: [r.pop(h.index("q6")) for r in rows] and h.remove("q6")), "captures.csv", "header", "missing q6", False),
    ("duplicate-column", edit_rows(lambda h, rows: h.__setitem__(h.index("q6"), "q5")), "captures.csv", "header", "appears twice", False),
    ("empty-colour-path", set_cell(0, "color", ""), "captures.csv", "line 2 (id 0)", "empty color path", False),
    ("no-rows", edit_rows(lambda h, rows: rows.clear()), "captures.csv", "captures.csv", "has no capture rows", False),
    ("empty-csv", lambda root: (root / "captures.csv").write_text(""), "captures.csv", "captures.csv", "is empty", False),
    ("depth-8-bit", write_image("depth/0001.png", np.full((24, 32), 80, np.uint8)), "depth/0001.png", "capture 1", "16-bit", True),
    ("depth-rgb", write_image("depth/0001.png", np.full((24, 32, 3), 800, np.uint16)), "depth/0001.png", "capture 1", "single-channel", True),
    ("depth-resolution", write_image("depth/0002.png", np.full((12, 16), 800, np.uint16)), "depth/0002.png", "capture 2", "depth image is 16x12, session.yaml camera says 32x24", True),
    ("colour-resolution", write_image("color/0000.png", np.zeros((24, 31, 3), np.uint8)), "color/0000.png", "capture 0", "colour image is 31x24", True),
    ("colour-not-an-image", lambda root: (root / "color/0001.png").write_bytes(b"not a png"), "color/0001.png", "capture 1", "cannot be read as an image", True),
]


@pytest.fixture
def good_session(tiny_session) -> Path:
    return tiny_session("bad", n_captures=3, n_stations=2, with_joints=True)


@pytest.mark.parametrize("case", LOAD_ERRORS, ids=[c[0] for c in LOAD_ERRORS])
def test_bad_session_gives_a_one_line_error(good_session, case, capsys):
    _, breaker, filename, where, words, needs_images = case
    breaker(good_session)
    with pytest.raises(InputError) as info:
        session = load_session(good_session)
        if needs_images:
            validate_session(session)
    message = str(info.value)
    assert "\n" not in message
    assert filename in message
    assert where in message
    assert words in message
    # the command says the same thing, exits 2 and writes nothing
    before = snapshot(good_session.parent)
    capsys.readouterr()
    assert cli.main(["validate", str(good_session)]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"error: {message}"
    assert snapshot(good_session.parent) == before


def test_missing_session_folder(tmp_path, capsys):
    with pytest.raises(InputError, match="session folder does not exist"):
        load_session(tmp_path / "nope")
    assert cli.main(["validate", str(tmp_path / "nope")]) == 2
    assert "nope: session folder does not exist" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_unknown_keys_without_a_close_match_are_kept(good_session):
    edit_yaml(lambda d: d.__setitem__("operator", "A. Person"))(good_session)
    session = load_session(good_session)
    assert session.extra_yaml == {"operator": "A. Person"}


def test_extra_capture_columns_are_kept(good_session):
    edit_rows(lambda h, rows: [h.append("exposure_us")] + [r.append(str(100 + k)) for k, r in enumerate(rows)])(good_session)
    session = load_session(good_session)
    assert [c.extra["exposure_us"] for c in session.captures] == ["100", "101", "102"]


def test_check_files_false_skips_missing_images(good_session):
    (good_session / "color/0001.png").unlink()
    assert len(load_session(good_session, check_files=False).captures) == 3


# --------------------------------------------------------------------------- what a session means


def test_loaded_values_and_poses(tiny_session):
    root = tiny_session(n_captures=4, n_stations=2, with_joints=True)
    s = load_session(root)
    assert [c.id for c in s.captures] == [0, 1, 2, 3]
    assert [c.station for c in s.captures] == [0, 1, 0, 1]
    assert s.fixed_station == 0 and not s.stations[1].fixed
    assert s.stations[1].sigma_translation_m == 0.05 and s.stations[1].sigma_rotation_rad == 0.02
    assert s.has_joints
    assert s.camera.width == 32 and s.camera.fx == pytest.approx(23.04)
    for c in s.captures:
        np.testing.assert_allclose(c.T_base_hand, T_from_xyz_euler(c.hand_xyz_m, c.hand_angles_rad, "kinova-euler-xyz"), atol=1e-15)
        # the tiny session's reported pose is its forward kinematics
        np.testing.assert_allclose(s.T_base_hand_fk(c), c.T_base_hand, atol=1e-12)
        expected = s.stations[c.station].T_world_base @ c.T_base_hand @ s.T_hand_camera
        np.testing.assert_allclose(s.T_world_camera_nominal(c), expected, atol=1e-15)
    X = make_T(matrix_from_rotvec([0.01, 0, 0]), [0, 0.05, -0.06])
    c = s.capture_by_id(2)
    np.testing.assert_allclose(s.T_world_camera_nominal(c, X), c.T_base_hand @ X, atol=1e-15)
    with pytest.raises(KeyError):
        s.capture_by_id(99)


def test_rpy_orientation_is_read_as_rpy(tiny_session):
    s = load_session(tiny_session(orientation="rpy-zyx"))
    assert s.orientation == "rpy-zyx"
    for c in s.captures:
        np.testing.assert_allclose(c.T_base_hand, T_from_xyz_euler(c.hand_xyz_m, c.hand_angles_rad, "rpy-zyx"), atol=1e-15)
        assert pose_error(c.T_base_hand, T_from_xyz_euler(c.hand_xyz_m, c.hand_angles_rad, "kinova-euler-xyz"))[1] > 1e-3


def test_fk_without_joints_is_an_input_error(tiny_session):
    s = load_session(tiny_session())
    assert not s.has_joints
    with pytest.raises(InputError, match="capture 0: has no joint columns"):
        s.T_base_hand_fk(s.captures[0])


def test_validate_session_reads_images_and_reports_empty_depth(tiny_session):
    s = load_session(tiny_session(n_captures=4, empty_depth_ids=(1, 3)))
    ticks = []
    summary = validate_session(s, progress=lambda: ticks.append(1))
    assert len(ticks) == 4
    assert summary["captures"] == 4 and summary["stations"] == 1 and summary["camera"] == "32x24"
    assert summary["empty_depth_captures"] == [1, 3]
    assert summary["median_valid_depth_fraction"] == pytest.approx(0.5)
    rgb, depth = s.read_color(s.captures[0]), s.read_depth(s.captures[0])
    assert rgb.shape == (24, 32, 3) and rgb.dtype == np.uint8
    assert depth.dtype == np.uint16 and abs(int(depth[12, 16]) - 800) <= 2


def test_colour_is_rgb_not_bgr(tiny_session):
    from conftest import tiny_images

    s = load_session(tiny_session())
    expected_rgb, expected_depth = tiny_images(s.camera, 1)
    np.testing.assert_array_equal(s.read_color(s.captures[1]), expected_rgb)
    np.testing.assert_array_equal(s.read_depth(s.captures[1]), expected_depth)


# --------------------------------------------------------------------------- round trips


def test_write_load_write_is_byte_identical(tmp_path):
    session = build_tiny_session(tmp_path / "a", n_captures=5, n_stations=3, with_joints=True)
    session.extra_yaml["operator"] = "A. Person"
    session.captures[2].extra["note"] = "blurred, retaken"
    write_tiny_images(session)
    write_session(session, tmp_path / "a")
    loaded = load_session(tmp_path / "a")
    write_session(loaded, tmp_path / "b")
    for name in ("session.yaml", "captures.csv"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()
    # and the values survived exactly
    for c0, c1 in zip(session.captures, loaded.captures):
        np.testing.assert_array_equal(c0.hand_xyz_m, c1.hand_xyz_m)
        np.testing.assert_array_equal(c0.joints_rad, c1.joints_rad)
        assert c0.time_s == c1.time_s and c0.extra.get("note", "") == c1.extra["note"]  # absent cells read as ""
    np.testing.assert_array_equal(loaded.T_hand_camera, session.T_hand_camera)
    assert loaded.camera == session.camera


def test_written_yaml_is_readable_and_safe(tmp_path):
    session = build_tiny_session(tmp_path / "s")
    session.extra_yaml["numpy_values"] = {"scale": np.float64(0.5), "count": np.int64(3), "vector": np.array([1.0, 2.0])}
    write_session(session, tmp_path / "s")
    text = (tmp_path / "s" / "session.yaml").read_text()
    assert "translation: [0.0, 0.055, -0.065]" in text
    assert "    - [-1.0, 0.0, 0.0]\n" in text  # one matrix row per line
    assert "distortion: [0.0, 0.0, 0.0, 0.0, 0.0]" in text
    assert "!!" not in text and "np." not in text  # no python tags
    data = yaml.safe_load(text)
    assert data["numpy_values"] == {"scale": 0.5, "count": 3, "vector": [1.0, 2.0]}
    assert data["hand_eye"]["rotation"] == [[-1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]]


def test_write_session_refuses_to_overwrite(tiny_session):
    root = tiny_session()
    before = (root / "session.yaml").read_bytes()
    session = load_session(root)
    with pytest.raises(InputError, match="already exists"):
        write_session(session, root)
    assert (root / "session.yaml").read_bytes() == before
    write_session(session, root, overwrite=True)
    assert (root / "session.yaml").read_bytes() == before


def test_cameras_csv_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    poses = {int(i): make_T(matrix_from_rotvec(rng.normal(0, 1, 3)), rng.normal(0, 2, 3)) for i in (5, 0, 17)}
    path = tmp_path / "cameras.csv"
    path.write_text(cameras_csv_text(poses))
    assert path.read_text().splitlines()[0] == "id,x,y,z,qx,qy,qz,qw"
    back = read_cameras_csv(path)
    assert sorted(back) == [0, 5, 17]
    for i in poses:
        np.testing.assert_allclose(back[i], poses[i], atol=1e-12)
    assert cameras_csv_text(back) == cameras_csv_text(poses) or all(
        np.allclose(a, b, atol=1e-15) for a, b in zip(read_cameras_csv(path).values(), back.values())
    )


def test_cameras_csv_bad_row(tmp_path):
    path = tmp_path / "cameras.csv"
    path.write_text("id,x,y,z,qx,qy,qz,qw\n0,1,2,3,0,0,0,1\n1,1,2,three,0,0,0,1\n")
    with pytest.raises(InputError, match=r"cameras.csv: line 3: malformed row"):
        read_cameras_csv(path)
    path.write_text("id,x,y,z,qx,qy,qz\n")
    with pytest.raises(InputError, match=r"cameras.csv: header: missing column 'qw'"):
        read_cameras_csv(path)


def test_qr_codes_csv_round_trip(tmp_path):
    from posegraph_map.session import qr_truth_csv_text

    codes = [
        QRTruth("WRS-001", np.float64(0.14), np.array([0.5, 1.0, 1.2]), np.array([0.0, -1.0, 0.0])),
        QRTruth("code, with comma", 0.007, np.array([-0.1, 2.0, 0.3]), np.array([0.6, -0.8, 0.0])),
    ]
    path = tmp_path / "qr_codes.csv"
    path.write_text(qr_truth_csv_text(codes))
    assert path.read_text().splitlines()[0] == "text,size,x,y,z,nx,ny,nz"
    back = read_qr_truth(path)
    assert [q.text for q in back] == ["WRS-001", "code, with comma"]
    assert [q.size_m for q in back] == [0.14, 0.007]
    for a, b in zip(codes, back):
        np.testing.assert_array_equal(a.center_world, b.center_world)
        np.testing.assert_array_equal(a.normal_world, b.normal_world)
    assert qr_truth_csv_text(back) == path.read_text()
    path.write_text("text,size,x,y,z,nx,ny,nz\nA,big,0,0,0,0,0,1\n")
    with pytest.raises(InputError, match=r"qr_codes.csv: line 2: malformed row"):
        read_qr_truth(path)


def test_hand_eye_yaml_round_trip(tmp_path):
    T = make_T(matrix_from_rotvec([0.1, -3.0, 0.2]), [0.01, 0.055, -0.065])
    rng = np.random.default_rng(5)
    A = rng.normal(0, 1e-3, (6, 6))
    cov = A @ A.T
    path = tmp_path / "hand_eye.yaml"
    write_hand_eye_yaml(path, T, cov, comment="refined T_hand_camera\nrotation first")
    text = path.read_text()
    assert text.startswith("# refined T_hand_camera\n# rotation first\n")
    T2, cov2 = read_hand_eye_yaml(path)
    np.testing.assert_array_equal(T2, T)
    np.testing.assert_array_equal(cov2, cov)
    write_hand_eye_yaml(tmp_path / "no_cov.yaml", T)
    assert read_hand_eye_yaml(tmp_path / "no_cov.yaml")[1] is None
    # the nominal calib file reads as the paper's T67 made proper
    T_nominal, _ = read_hand_eye_yaml(Path(__file__).resolve().parents[1] / "calib" / "hand_eye_nominal.yaml")
    np.testing.assert_array_equal(T_nominal[:3, :3], np.diag([-1.0, -1.0, 1.0]))
    np.testing.assert_array_equal(T_nominal[:3, 3], [0.0, 0.055, -0.065])


@pytest.mark.parametrize(
    "text, words",
    [
        ("translation: [0, 0, 0]\nrotation: [[-1, 0, 0], [0, -1, 0], [0, 0, -1]]\n", "determinant -1"),
        ("translation: [0, 0, 0]\nrotaton: [[1, 0, 0], [0, 1, 0], [0, 0, 1]]\n", "did you mean 'rotation'"),
        ("translation: [0, 0, 0]\nrotation: [[1, 0, 0], [0, 1, 0], [0, 0, 1]]\ncovariance: [[1, 2], [3, 4]]\n", "covariance must be 6x6"),
        ("translation: [0, 0, 0]\nrotation: [[1, 0, 0], [0, 1, 0], [0, 0, 1]]\ncovariance: [[a, b]]\n", "covariance must be a 6x6 matrix"),
        ("translation: [0, 0]\nrotation: [[1, 0, 0], [0, 1, 0], [0, 0, 1]]\n", "list of 3 numbers"),
    ],
)
def test_bad_hand_eye_yaml(tmp_path, text, words):
    path = tmp_path / "hand_eye.yaml"
    path.write_text(text)
    with pytest.raises(InputError) as info:
        read_hand_eye_yaml(path)
    assert "hand_eye.yaml" in str(info.value) and words in str(info.value)


def test_truth_round_trip(tmp_path):
    truth = Truth(
        T_hand_camera=make_T(np.diag([-1.0, -1.0, 1.0]), [0.001, 0.056, -0.064]),
        stations={0: Station(0, np.eye(4)), 1: Station(1, make_T(matrix_from_rotvec([0, 0, 0.1]), [1.2, 0.01, 0.0]), 0.05, 0.02)},
        T_world_camera={0: make_T(t=[1, 2, 3]), 1: make_T(matrix_from_rotvec([0.3, 0.2, 0.1]), [0.5, 0.5, 1.0])},
        qr_codes=[QRTruth("A", 0.05, np.array([1.0, 2.0, 1.0]), np.array([0.0, -1.0, 0.0]))],
        wall_ply=tmp_path / "truth" / "wall.ply",
    )
    assert load_truth(tmp_path) is None
    write_truth(tmp_path, truth)
    back = load_truth(tmp_path)
    assert back is not None
    np.testing.assert_array_equal(back.T_hand_camera, truth.T_hand_camera)
    assert sorted(back.stations) == [0, 1] and back.stations[1].sigma_rotation_rad == 0.02
    np.testing.assert_array_equal(back.stations[1].T_world_base, truth.stations[1].T_world_base)
    for i in truth.T_world_camera:
        np.testing.assert_allclose(back.T_world_camera[i], truth.T_world_camera[i], atol=1e-12)
    assert back.qr_codes[0].text == "A" and back.wall_ply == truth.wall_ply


# --------------------------------------------------------------------------- scale


def test_thousand_capture_session_opens(tmp_path):
    session = build_tiny_session(tmp_path / "big", n_captures=1000, width=8, height=6, n_stations=4, with_joints=True)
    write_session(session, tmp_path / "big")
    start = time.perf_counter()
    loaded = load_session(tmp_path / "big", check_files=False)
    csv_only_s = time.perf_counter() - start
    assert len(loaded.captures) == 1000 and loaded.has_joints
    assert captures_csv_text(loaded.captures) == (tmp_path / "big" / "captures.csv").read_text()
    with pytest.raises(InputError, match="does not exist"):
        load_session(tmp_path / "big")  # the images are not there yet
    write_tiny_images(session)
    start = time.perf_counter()
    loaded = load_session(tmp_path / "big")
    with_files_s = time.perf_counter() - start
    assert len(loaded.captures) == 1000
    start = time.perf_counter()
    summary = validate_session(loaded)
    validate_s = time.perf_counter() - start
    assert summary["captures"] == 1000 and summary["empty_depth_captures"] == []
    print(f"\n1000 captures: load_session(check_files=False) {csv_only_s * 1e3:.1f} ms, "
          f"with files {with_files_s * 1e3:.1f} ms, validate_session (2000 8x6 PNGs) {validate_s * 1e3:.1f} ms")


def test_arm_model_path_is_relative_to_the_session(tiny_session):
    root = tiny_session(with_joints=True)
    s = load_session(root)
    (root / "my_arm.yaml").write_text((Path(__file__).resolve().parents[1] / "calib" / "jaco2_j2n6s300.yaml").read_text())
    replace_text("session.yaml", "model: kinova-j2n6s300", "model: my_arm.yaml")(root)
    s = load_session(root)
    assert s.load_arm().dof == 6
    np.testing.assert_allclose(s.T_base_hand_fk(s.captures[0]), s.captures[0].T_base_hand, atol=1e-12)
    assert validate_session(s)["joint_columns"] is True


@pytest.mark.parametrize(
    "model, arm_text, words",
    [
        ("kinova-j9", None, "unknown arm model 'kinova-j9'"),
        ("planar.yaml", "joints:\n  - {a_m: 1.0, d_m: 0.0, alpha_rad: 0.0}\n", "has 1 joints, captures.csv has 6"),
        ("broken.yaml", "joints: [1, 2]\n", "broken.yaml: not a DH arm file"),
    ],
)
def test_joint_columns_need_a_readable_arm(tiny_session, capsys, model, arm_text, words):
    root = tiny_session(with_joints=True)
    if arm_text is not None:
        (root / model).write_text(arm_text)
    replace_text("session.yaml", "model: kinova-j2n6s300", f"model: {model}")(root)
    with pytest.raises(InputError) as info:  # load_session needs the arm to tell degrees from radians
        load_session(root)
    assert words in str(info.value)
    assert cli.main(["validate", str(root)]) == 2
    assert words in capsys.readouterr().err
