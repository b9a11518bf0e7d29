"""Organized PCD reader/writer and the seed paper's layout importer (`import-pcd`)."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest
import yaml

from posegraph_map import cli
from posegraph_map.errors import InputError
from posegraph_map.geometry import T_from_xyz_euler, euler_from_matrix, make_T, matrix_from_rotvec, pose_error
from posegraph_map.importers.pcd import lzf_decompress, pack_rgb_float, read_organized_pcd, read_pcd_table, write_organized_pcd
from posegraph_map.importers.pcd_folder import fit_intrinsics, import_pcd_folder, read_pose_file
from posegraph_map.session import load_session, read_hand_eye_yaml, validate_session

W, H = 40, 30
FX, FY, CX, CY = 33.3, 32.9, 19.7, 14.2
DEPTH_SCALE = 0.001
SEED = 42


def synthetic_rgbd(index: int, seed: int = SEED) -> tuple[np.ndarray, np.ndarray]:
    """(rgb HxWx3 uint8, depth HxW uint16 mm): a tilted plane with a hole of no depth."""
    rng = np.random.default_rng(seed + index)
    rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    v, u = np.mgrid[0:H, 0:W]
    depth = np.round(700 + 50 * index + 4.0 * (u - W / 2) + 2.5 * (v - H / 2) + rng.normal(0, 3, (H, W))).astype(np.uint16)
    depth[5:9, 10:16] = 0  # no depth here
    depth[0, :3] = 0
    return rgb, depth


def cloud_from_depth(depth: np.ndarray, fx=FX, fy=FY, cx=CX, cy=CY) -> np.ndarray:
    v, u = np.mgrid[0 : depth.shape[0], 0 : depth.shape[1]]
    z = depth.astype(np.float64) * DEPTH_SCALE
    pts = np.stack([(u - cx) * z / fx, (v - cy) * z / fy, z], axis=2).astype(np.float32)
    pts[depth == 0] = np.nan
    return pts


def random_pose(index: int) -> np.ndarray:
    rng = np.random.default_rng(100 + index)
    return make_T(matrix_from_rotvec(rng.normal(0, 1.0, 3)), np.array([0.3, -0.2, 0.5]) + rng.normal(0, 0.05, 3))


def pose_text(T: np.ndarray, form: int, angles: str = "kinova-euler-xyz") -> str:
    if form == 6:
        a = euler_from_matrix(T[:3, :3], angles)  # type: ignore[arg-type]
        return " ".join(repr(float(x)) for x in [*T[:3, 3], *a]) + "\n"
    if form == 12:
        return " ".join(repr(float(x)) for x in T[:3, 3]) + "\n" + "\n".join(" ".join(repr(float(x)) for x in row) for row in T[:3, :3]) + "\n"
    return "\n".join(", ".join(repr(float(x)) for x in row) for row in T) + "\n"


def make_scan_folder(folder: Path, forms=(6, 12, 16), binary=(True, False, True), angles="kinova-euler-xyz") -> list[np.ndarray]:
    folder.mkdir(parents=True)
    poses = []
    for k, (form, is_binary) in enumerate(zip(forms, binary)):
        rgb, depth = synthetic_rgbd(k)
        write_organized_pcd(folder / f"scan_{k:03d}.pcd", cloud_from_depth(depth), rgb, binary=is_binary)
        T = random_pose(k)
        (folder / f"scan_{k:03d}.txt").write_text(pose_text(T, form, angles))
        poses.append(T)
    return poses


def snapshot(folder: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(folder)): (p.stat().st_size, p.stat().st_mtime_ns) for p in sorted(folder.rglob("*"))}


# --------------------------------------------------------------------------- PCD reader/writer


@pytest.mark.parametrize("binary", [True, False])
def test_pcd_round_trip(tmp_path, binary):
    rgb, depth = synthetic_rgbd(0)
    pts = cloud_from_depth(depth)
    path = tmp_path / "c.pcd"
    write_organized_pcd(path, pts, rgb, binary=binary)
    pts2, rgb2 = read_organized_pcd(path)
    assert pts2.dtype == np.float32 and pts2.shape == (H, W, 3)
    assert rgb2.dtype == np.uint8
    np.testing.assert_array_equal(np.isnan(pts2), np.isnan(pts))
    np.testing.assert_array_equal(pts2[~np.isnan(pts)], pts[~np.isnan(pts)])  # bit-exact, also in ASCII
    np.testing.assert_array_equal(rgb2, rgb)
    head = path.read_bytes()[:400].decode("ascii", errors="replace")
    assert f"WIDTH {W}\nHEIGHT {H}\n" in head and "FIELDS x y z rgb" in head
    assert not list(tmp_path.glob(".*tmp*"))


def test_pcd_is_read_by_open3d(tmp_path):
    o3d = pytest.importorskip("open3d")
    rgb, depth = synthetic_rgbd(1)
    pts = cloud_from_depth(depth)
    write_organized_pcd(tmp_path / "c.pcd", pts, rgb, binary=True)
    cloud = o3d.io.read_point_cloud(str(tmp_path / "c.pcd"), remove_nan_points=False)
    np.testing.assert_allclose(np.asarray(cloud.points), pts.reshape(-1, 3), atol=1e-7)
    np.testing.assert_allclose(np.asarray(cloud.colors) * 255, rgb.reshape(-1, 3), atol=1e-6)


def test_pcd_reads_open3d_compressed_and_ascii(tmp_path):
    o3d = pytest.importorskip("open3d")
    rng = np.random.default_rng(SEED)
    p = rng.normal(size=(500, 3))
    c = rng.integers(0, 256, (500, 3)) / 255.0
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
    cloud.colors = o3d.utility.Vector3dVector(c)
    for name, kwargs in (("z.pcd", {"compressed": True}), ("a.pcd", {"write_ascii": True})):
        assert o3d.io.write_point_cloud(str(tmp_path / name), cloud, **kwargs)
        header, table = read_pcd_table(tmp_path / name)
        assert header.points == 500
        np.testing.assert_allclose(np.stack([table[k] for k in "xyz"], axis=1), p, atol=1e-5)
        packed = np.asarray(table["rgb"]).view(np.uint32)
        rgb = np.stack([(packed >> 16) & 255, (packed >> 8) & 255, packed & 255], axis=1)
        np.testing.assert_allclose(rgb, np.round(c * 255), atol=1)
    # an unorganized cloud is not an image
    with pytest.raises(InputError, match="not an organized cloud"):
        read_organized_pcd(tmp_path / "z.pcd")


def _pcd_header(fields, sizes, types, w, h, data):
    return (
        f"VERSION 0.7\nFIELDS {' '.join(fields)}\nSIZE {' '.join(map(str, sizes))}\nTYPE {' '.join(types)}\n"
        f"COUNT {' '.join('1' for _ in fields)}\nWIDTH {w}\nHEIGHT {h}\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {w * h}\nDATA {data}\n"
    ).encode()


def test_pcd_rgba_and_separate_rgb_fields_and_doubles(tmp_path):
    rgb = np.array([[[255, 0, 10], [1, 2, 3]], [[200, 100, 50], [0, 0, 0]]], np.uint8)
    pts = np.arange(12, dtype=np.float64).reshape(2, 2, 3) / 10 + 0.1
    # rgba: uint32 0xAARRGGBB
    rgba = (0xFF << 24) | (rgb[..., 0].astype(np.uint32) << 16) | (rgb[..., 1].astype(np.uint32) << 8) | rgb[..., 2]
    table = np.zeros(4, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgba", "<u4")])
    for k, c in enumerate("xyz"):
        table[c] = pts.reshape(4, 3)[:, k]
    table["rgba"] = rgba.reshape(4)
    (tmp_path / "rgba.pcd").write_bytes(_pcd_header(["x", "y", "z", "rgba"], [4] * 4, ["F", "F", "F", "U"], 2, 2, "binary") + table.tobytes())
    p, c = read_organized_pcd(tmp_path / "rgba.pcd")
    np.testing.assert_array_equal(c, rgb)
    np.testing.assert_allclose(p, pts, atol=1e-7)
    # doubles and r g b bytes, ASCII, with a padding field '_'
    lines = [f"{x} {y} {z} 0 {r} {g} {b}" for (x, y, z), (r, g, b) in zip(pts.reshape(4, 3), rgb.reshape(4, 3))]
    (tmp_path / "rgb.pcd").write_bytes(
        _pcd_header(["x", "y", "z", "_", "r", "g", "b"], [8, 8, 8, 4, 1, 1, 1], ["F", "F", "F", "F", "U", "U", "U"], 2, 2, "ascii")
        + ("\n".join(lines) + "\n").encode()
    )
    p, c = read_organized_pcd(tmp_path / "rgb.pcd")
    np.testing.assert_array_equal(c, rgb)
    np.testing.assert_allclose(p, pts, atol=1e-7)


def test_pcd_ascii_rgb_written_as_float_is_read(tmp_path):
    # older PCL and other tools print the packed float itself (a tiny number) in ASCII
    rgb = np.array([[[255, 255, 255], [10, 20, 30]], [[0, 0, 0], [127, 1, 200]]], np.uint8)
    packed = pack_rgb_float(rgb.reshape(4, 3))
    lines = [f"0.1 0.2 1.0 {np.format_float_scientific(v, unique=True)}" for v in packed]
    (tmp_path / "f.pcd").write_bytes(_pcd_header(list("xyz") + ["rgb"], [4] * 4, ["F"] * 4, 2, 2, "ascii") + ("\n".join(lines) + "\n").encode())
    _, c = read_organized_pcd(tmp_path / "f.pcd")
    np.testing.assert_array_equal(c, rgb)


def test_lzf_back_references():
    # literal "abc", then a back-reference of length 5 at distance 3 (overlapping copy)
    data = bytes([2]) + b"abc" + bytes([(3 << 5) | 0, 2])
    assert lzf_decompress(data, 8) == b"abcabcab"
    with pytest.raises(ValueError):
        lzf_decompress(data, 9)


def test_binary_compressed_organized(tmp_path):
    rgb, depth = synthetic_rgbd(2)
    pts = cloud_from_depth(depth)
    n = H * W
    # structure of arrays, LZF with literal runs only (a valid LZF stream)
    soa = b"".join(np.ascontiguousarray(a).tobytes() for a in (pts[..., 0], pts[..., 1], pts[..., 2], pack_rgb_float(rgb.reshape(n, 3))))
    lzf = b"".join(bytes([len(soa[i : i + 32]) - 1]) + soa[i : i + 32] for i in range(0, len(soa), 32))
    body = struct.pack("<II", len(lzf), len(soa)) + lzf
    (tmp_path / "c.pcd").write_bytes(_pcd_header(list("xyz") + ["rgb"], [4] * 4, ["F"] * 4, W, H, "binary_compressed") + body)
    p, c = read_organized_pcd(tmp_path / "c.pcd")
    np.testing.assert_array_equal(np.isnan(p), np.isnan(pts))
    np.testing.assert_array_equal(c, rgb)


@pytest.mark.parametrize(
    "content, words",
    [
        (b"hello world\n", "unknown header line"),
        (b"VERSION 0.7\nFIELDS x y z\n", "header ends before its DATA line"),
        (b"FIELDS x y z rgb\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH 2\nHEIGHT 2\nPOINTS 5\nDATA ascii\n", "POINTS 5 is not WIDTH x HEIGHT"),
        (b"FIELDS x y z rgb\nSIZE 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH 2\nHEIGHT 2\nDATA ascii\n", "disagree in length"),
        (b"FIELDS x y z rgb\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH 2\nHEIGHT 2\nDATA lzma\n", "unknown DATA"),
        (b"FIELDS x y z rgb\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH 2\nHEIGHT 2\nDATA binary\n\x00\x00", "binary data is 2 bytes"),
        (b"FIELDS x y z rgb\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH 1\nHEIGHT 2\nDATA ascii\n1 2 3 0\n1 2\n", "ASCII data has 6 values"),
        (b"FIELDS x y z rgb\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH 1\nHEIGHT 2\nDATA ascii\n1 2 3 0\n1 2 x 0\n", "non-numeric"),
        (b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 1\nHEIGHT 2\nDATA ascii\n1 2 3\n1 2 3\n", "no colour field"),
        (b"FIELDS x y rgb\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 1\nHEIGHT 2\nDATA ascii\n1 2 3\n1 2 3\n", "no 'z' field"),
        (b"FIELDS x y z rgb\nSIZE 4 4 4 3\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH 1\nHEIGHT 2\nDATA ascii\n", "unsupported TYPE F SIZE 3"),
    ],
)
def test_bad_pcd_files(tmp_path, content, words):
    path = tmp_path / "bad.pcd"
    path.write_bytes(content)
    with pytest.raises(InputError) as info:
        read_organized_pcd(path)
    assert "bad.pcd" in str(info.value) and words in str(info.value)
    assert "\n" not in str(info.value)


def test_writer_rejects_bad_arrays(tmp_path):
    with pytest.raises(ValueError, match="HxWx3"):
        write_organized_pcd(tmp_path / "x.pcd", np.zeros((4, 3)), np.zeros((4, 3), np.uint8))
    with pytest.raises(ValueError, match="uint8"):
        write_organized_pcd(tmp_path / "x.pcd", np.zeros((2, 2, 3)), np.zeros((2, 2, 3)))
    assert not (tmp_path / "x.pcd").exists()


# --------------------------------------------------------------------------- pose files


@pytest.mark.parametrize("form", [6, 12, 16])
@pytest.mark.parametrize("angles", ["kinova-euler-xyz", "rpy-zyx"])
def test_pose_file_forms(tmp_path, form, angles):
    T = random_pose(3)
    path = tmp_path / "p.txt"
    path.write_text(pose_text(T, form, angles))
    reading = read_pose_file(path, angles)  # type: ignore[arg-type]
    assert reading.form == form
    np.testing.assert_allclose(reading.T_base_hand, T, atol=1e-12)
    np.testing.assert_allclose(T_from_xyz_euler(reading.xyz_m, reading.angles_rad, angles), T, atol=1e-12)  # type: ignore[arg-type]


def test_pose_file_six_numbers_are_kept_verbatim_and_comments_skipped(tmp_path):
    path = tmp_path / "p.txt"
    path.write_text("# Kinova home\n0.2123, -0.2572, 0.5096  # metres\n1.6377 1.1132 0.1341\n")
    reading = read_pose_file(path)
    np.testing.assert_array_equal(reading.xyz_m, [0.2123, -0.2572, 0.5096])
    np.testing.assert_array_equal(reading.angles_rad, [1.6377, 1.1132, 0.1341])


@pytest.mark.parametrize(
    "text, words",
    [
        ("212.3 -257.2 509.6 1.6 1.1 0.1", "millimetres"),
        ("0.2 -0.25 0.5 93.8 63.8 7.7", "degrees"),
        ("0.2 -0.25 0.5 -1 0 0 0 -1 0 0 0 -1", "determinant -1"),  # the paper's diag(-1, -1, -1)
        ("0.2 -0.25 0.5 1 0.01 0 0 1 0 0 0 1", "not orthonormal"),
        ("1 0 0 0.2  0 1 0 0.1  0 0 1 0.3  0 0 1 1", "last row"),
        ("0.2 -0.25 0.5 1.6 1.1", "has 5 numbers"),
        ("0.2 -0.25 0.5 1.6 1.1 0.1 0.0", "has 7 numbers"),
        ("0.2 -0.25 zero 1.6 1.1 0.1", "'zero' is not a number"),
        ("0.2 -0.25 nan 1.6 1.1 0.1", "NaN or infinite"),
        ("", "has 0 numbers"),
    ],
)
def test_bad_pose_files(tmp_path, text, words):
    path = tmp_path / "scan_007.txt"
    path.write_text(text)
    with pytest.raises(InputError) as info:
        read_pose_file(path)
    assert "scan_007.txt" in str(info.value) and words in str(info.value)


def test_pose_rotation_printed_with_six_decimals_is_accepted(tmp_path):
    T = random_pose(4)
    path = tmp_path / "p.txt"
    path.write_text(" ".join(f"{v:.6f}" for v in [*T[:3, 3], *T[:3, :3].reshape(9)]))
    reading = read_pose_file(path)
    dt, dr = pose_error(reading.T_base_hand, T)
    assert dt < 1e-6 and dr < 3e-6
    np.testing.assert_allclose(reading.T_base_hand[:3, :3] @ reading.T_base_hand[:3, :3].T, np.eye(3), atol=1e-12)


# --------------------------------------------------------------------------- intrinsics


def test_fit_intrinsics_recovers_the_camera():
    _, depth = synthetic_rgbd(0)
    fit = fit_intrinsics(cloud_from_depth(depth), Path("x.pcd"))
    assert fit is not None
    for got, want in ((fit.fx, FX), (fit.fy, FY), (fit.cx, CX), (fit.cy, CY)):
        assert got == pytest.approx(want, abs=1e-3)
    assert fit.rms_px < 1e-3 and fit.valid_points == int((depth > 0).sum())


def test_fit_intrinsics_rejects_a_non_pinhole_cloud():
    rng = np.random.default_rng(SEED)
    pts = rng.normal(size=(H, W, 3)).astype(np.float32)
    pts[..., 2] = np.abs(pts[..., 2]) + 0.5
    with pytest.raises(InputError, match="not a pinhole projection"):
        fit_intrinsics(pts, Path("x.pcd"))
    assert fit_intrinsics(np.full((H, W, 3), np.nan, np.float32), Path("x.pcd")) is None


# --------------------------------------------------------------------------- the importer end to end


def test_import_pcd_end_to_end(tmp_path, capsys):
    poses = make_scan_folder(tmp_path / "scans")
    session_dir = tmp_path / "out" / "session"
    assert cli.main(["import-pcd", str(tmp_path / "scans"), str(session_dir)]) == 0
    assert "wrote" in capsys.readouterr().out
    s = load_session(session_dir)
    assert [c.extra["source"] for c in s.captures] == ["scan_000.pcd", "scan_001.pcd", "scan_002.pcd"]
    assert [c.id for c in s.captures] == [0, 1, 2] and [c.time_s for c in s.captures] == [0.0, 1.0, 2.0]
    assert s.orientation == "kinova-euler-xyz" and list(s.stations) == [0] and s.stations[0].fixed
    np.testing.assert_array_equal(s.stations[0].T_world_base, np.eye(4))
    cam = s.camera
    assert (cam.width, cam.height, cam.depth_scale) == (W, H, DEPTH_SCALE)
    for got, want in ((cam.fx, FX), (cam.fy, FY), (cam.cx, CX), (cam.cy, CY)):
        assert got == pytest.approx(want, abs=1e-3)
    T_nominal, _ = read_hand_eye_yaml(Path(__file__).resolve().parents[1] / "calib" / "hand_eye_nominal.yaml")
    np.testing.assert_array_equal(s.T_hand_camera, T_nominal)
    for k, c in enumerate(s.captures):
        rgb, depth = synthetic_rgbd(k)
        np.testing.assert_array_equal(s.read_color(c), rgb)
        np.testing.assert_array_equal(s.read_depth(c), depth)
        np.testing.assert_allclose(c.T_base_hand, poses[k], atol=1e-12)
    assert validate_session(s)["captures"] == 3
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["session"]  # no temporary folder left


def test_import_pcd_rpy_angles_station_and_hand_eye_files(tmp_path):
    poses = make_scan_folder(tmp_path / "scans", forms=(6, 6, 12), binary=(True, True, True), angles="rpy-zyx")
    stations = {
        "stations": [
            {"id": 3, "translation": [0.0, 0.0, 0.0], "rotation": np.eye(3).tolist(), "sigma_translation": 0.0, "sigma_rotation": 0.0},
            {"id": 4, "translation": [1.2, 0.0, 0.0], "rotation": np.eye(3).tolist(), "sigma_translation": 0.05, "sigma_rotation": 0.02},
        ],
        "capture_stations": {"scan_000": 3, "scan_001": 4, "scan_002": 4},
    }
    (tmp_path / "stations.yaml").write_text(yaml.safe_dump(stations))
    (tmp_path / "he.yaml").write_text("translation: [0.01, 0.05, -0.06]\nrotation: [[-1, 0, 0], [0, -1, 0], [0, 0, 1]]\n")
    s = import_pcd_folder(tmp_path / "scans", tmp_path / "s", angles="rpy-zyx", station_yaml=tmp_path / "stations.yaml", hand_eye_yaml=tmp_path / "he.yaml")
    assert s.orientation == "rpy-zyx"
    assert [c.station for c in s.captures] == [3, 4, 4] and s.fixed_station == 3
    np.testing.assert_array_equal(s.T_hand_camera[:3, 3], [0.01, 0.05, -0.06])
    for c, T in zip(load_session(tmp_path / "s").captures, poses):
        np.testing.assert_allclose(c.T_base_hand, T, atol=1e-12)


def _break(kind: str, scans: Path, tmp_path: Path) -> list[str]:
    """Damage a good scan folder; return extra CLI arguments."""
    if kind == "mm":
        (scans / "scan_001.txt").write_text("212.3 -257.2 509.6 1.6 1.1 0.1\n")
    elif kind == "degrees":
        (scans / "scan_000.txt").write_text("0.2 -0.25 0.5 93.8 63.8 7.7\n")
    elif kind == "improper":
        (scans / "scan_001.txt").write_text("0.2 -0.25 0.5 -1 0 0 0 -1 0 0 0 -1\n")
    elif kind == "count":
        (scans / "scan_002.txt").write_text("0.2 -0.25 0.5 1 2 3 4 5\n")
    elif kind == "missing-pose":
        (scans / "scan_002.txt").unlink()
    elif kind == "inconsistent-intrinsics":
        rgb, depth = synthetic_rgbd(2)
        write_organized_pcd(scans / "scan_002.pcd", cloud_from_depth(depth, fx=FX * 1.01), rgb)
    elif kind == "size":
        rgb, depth = synthetic_rgbd(1)
        write_organized_pcd(scans / "scan_001.pcd", cloud_from_depth(depth[:, :-2]), np.ascontiguousarray(rgb[:, :-2]))
    elif kind == "bad-pcd":
        (scans / "scan_002.pcd").write_bytes(b"garbage\n")
    elif kind == "no-clouds":
        for p in scans.glob("*.pcd"):
            p.unlink()
    elif kind == "bad-angles-flag":
        return ["--angles", "euler-zyz"]
    elif kind == "bad-hand-eye":
        (tmp_path / "he.yaml").write_text("translation: [0, 0.055, -0.065]\nrotation: [[-1, 0, 0], [0, -1, 0], [0, 0, -1]]\n")
        return ["--hand-eye", str(tmp_path / "he.yaml")]
    elif kind == "station-not-fixed":
        (tmp_path / "st.yaml").write_text("- {id: 0, translation: [0, 0, 0], rotation: [[1, 0, 0], [0, 1, 0], [0, 0, 1]], sigma_translation: 0.1}\n")
        return ["--station-yaml", str(tmp_path / "st.yaml")]
    elif kind == "station-unassigned":
        (tmp_path / "st.yaml").write_text(
            "stations:\n- {id: 0, translation: [0, 0, 0], rotation: [[1, 0, 0], [0, 1, 0], [0, 0, 1]]}\n"
            "- {id: 1, translation: [1, 0, 0], rotation: [[1, 0, 0], [0, 1, 0], [0, 0, 1]], sigma_translation: 0.1}\n"
            "capture_stations: {scan_000: 0, scan_001: 1}\n"
        )
        return ["--station-yaml", str(tmp_path / "st.yaml")]
    return []


IMPORT_ERRORS = [
    ("mm", "scan_001.txt", "millimetres"),
    ("degrees", "scan_000.txt", "degrees"),
    ("improper", "scan_001.txt", "determinant -1"),
    ("count", "scan_002.txt", "has 8 numbers"),
    ("missing-pose", "scan_002.txt", "pose file is missing"),
    ("inconsistent-intrinsics", "scan_002.pcd", "fx = 33.6"),
    ("size", "scan_001.pcd", "is 38x30, the first cloud (scan_000.pcd) is 40x30"),
    ("bad-pcd", "scan_002.pcd", "unknown header line"),
    ("no-clouds", "scans", "has no .pcd files"),
    ("bad-angles-flag", "--angles", "unknown angle convention 'euler-zyz'"),
    ("bad-hand-eye", "he.yaml", "determinant -1"),
    ("station-not-fixed", "st.yaml", "nothing fixes the map frame"),
    ("station-unassigned", "st.yaml", "no station given for capture 'scan_002'"),
    ("exists", "session", "already exists"),
]


@pytest.mark.parametrize("kind, named, words", IMPORT_ERRORS, ids=[e[0] for e in IMPORT_ERRORS])
def test_import_pcd_errors_exit_2_and_write_nothing(tmp_path, capsys, kind, named, words):
    scans = tmp_path / "scans"
    make_scan_folder(scans)
    extra = _break(kind, scans, tmp_path)
    target = tmp_path / "new" / "session"
    if kind == "exists":
        target.mkdir(parents=True)
    before = snapshot(tmp_path)
    capsys.readouterr()
    assert cli.main(["import-pcd", str(scans), str(target), *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err
    assert named in err and words in err
    assert snapshot(tmp_path) == before  # nothing written, no temporary folder left


# --------------------------------------------------------------------------- real frames


SLAMBOOK = Path(__file__).resolve().parents[2] / "shared" / "data" / "slambook2_rgbd_5frames"


def test_import_real_rgbd_frames(tmp_path):
    """Two real 640x480 RGB-D frames (slambook2 ch5, fx 518 fy 519 cx 325.5 cy 253.5) through PCD and back."""
    if not (SLAMBOOK / "pose.txt").is_file():
        pytest.skip(f"{SLAMBOOK} is not available")
    import cv2

    from posegraph_map.geometry import T_from_xyz_quat

    scans = tmp_path / "scans"
    scans.mkdir()
    lines = (SLAMBOOK / "pose.txt").read_text().split("\n")
    frames = []
    for k in (1, 2):
        rgb = cv2.cvtColor(cv2.imread(str(SLAMBOOK / "color" / f"{k}.png")), cv2.COLOR_BGR2RGB)
        depth = cv2.imread(str(SLAMBOOK / "depth" / f"{k}.pgm"), cv2.IMREAD_UNCHANGED)
        write_organized_pcd(scans / f"frame{k}.pcd", cloud_from_depth(depth, 518.0, 519.0, 325.5, 253.5), rgb)
        v = [float(x) for x in lines[k - 1].split()]
        T = T_from_xyz_quat(v[:3], v[3:])  # a camera pose standing in for T_base_hand
        (scans / f"frame{k}.txt").write_text(pose_text(T, 16))
        frames.append((rgb, depth, T))
    s = import_pcd_folder(scans, tmp_path / "session")
    assert (s.camera.width, s.camera.height) == (640, 480)
    for got, want in ((s.camera.fx, 518.0), (s.camera.fy, 519.0), (s.camera.cx, 325.5), (s.camera.cy, 253.5)):
        assert got == pytest.approx(want, abs=1e-3)
    for c, (rgb, depth, T) in zip(s.captures, frames):
        np.testing.assert_array_equal(s.read_color(c), rgb)
        np.testing.assert_array_equal(s.read_depth(c), depth)
        np.testing.assert_allclose(c.T_base_hand, T, atol=1e-9)


def test_captures_are_in_natural_file_name_order(tmp_path):
    scans = tmp_path / "scans"
    scans.mkdir()
    for k, stem in enumerate(["scan_10", "scan_2", "scan_1"]):
        rgb, depth = synthetic_rgbd(k)
        write_organized_pcd(scans / f"{stem}.pcd", cloud_from_depth(depth), rgb)
        (scans / f"{stem}.txt").write_text(f"0.{k + 1} 0.2 0.3 0 0 0\n")
    s = import_pcd_folder(scans, tmp_path / "s")
    assert [c.extra["source"] for c in s.captures] == ["scan_1.pcd", "scan_2.pcd", "scan_10.pcd"]
    assert [c.hand_xyz_m[0] for c in s.captures] == [0.3, 0.2, 0.1]
