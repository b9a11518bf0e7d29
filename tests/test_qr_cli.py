"""``posegraph-map detect-qr`` end to end on images written to tmp_path."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from posegraph_map.cli import main
from posegraph_map.testing import D435_COLOR_1280 as K
from posegraph_map.testing.qr_views import look_at_code, render_view


def _write_view(folder: Path, name: str, text: str, seed: int, distance_m: float = 0.3):
    view = render_view(text, 0.05, look_at_code(distance_m, 0.2, -0.1, 0.3), K, np.random.default_rng(seed))
    color = folder / f"{name}.png"
    depth = folder / f"{name}_depth.png"
    assert cv2.imwrite(str(color), cv2.cvtColor(view.color_rgb, cv2.COLOR_RGB2BGR))
    assert cv2.imwrite(str(depth), view.depth)
    return view, color, depth


def _write_session(folder: Path, color: Path, depth: Path) -> Path:
    session = folder / "session"
    session.mkdir()
    (session / "session.yaml").write_text(
        "format: posegraph-map/session@1\nname: qr-cli-test\n"
        f"camera: {{width: {K.width}, height: {K.height}, fx: {K.fx}, fy: {K.fy}, cx: {K.cx}, cy: {K.cy}, depth_scale: 0.001}}\n"
        "arm: {model: kinova-j2n6s300, orientation: kinova-euler-xyz}\n"
        "hand_eye: {translation: [0.0, 0.055, -0.065], rotation: [[-1, 0, 0], [0, -1, 0], [0, 0, 1]]}\n"
        "stations:\n  - {id: 0, translation: [0, 0, 0], rotation: [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "
        "sigma_translation: 0.0, sigma_rotation: 0.0}\n"
    )
    (session / "captures.csv").write_text(
        "id,station,time,color,depth,x,y,z,rx,ry,rz\n" f"0,0,0.0,{color},{depth},0.2,-0.25,0.5,1.6,1.1,0.1\n"
    )
    return session


def test_json_lines_in_the_given_order(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    view_a, color_a, _ = _write_view(tmp_path, "a", "FIRST", 1)
    _, color_b, _ = _write_view(tmp_path, "b", "SECOND", 2)
    assert main(["detect-qr", str(color_b), str(color_a), "--json"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    records = [json.loads(line) for line in lines]
    assert [r["image"] for r in records] == [str(color_b), str(color_a)]
    assert [[c["text"] for c in r["codes"]] for r in records] == [["SECOND"], ["FIRST"]]
    corners = np.array(records[1]["codes"][0]["corners"])
    assert corners.shape == (4, 2)
    assert np.abs(corners - view_a.corners_px).max() < 0.5
    assert "p_camera" not in records[1]["codes"][0]  # no depth, no 3D


def test_with_depth_and_session_prints_3d(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    view, color, depth = _write_view(tmp_path, "c", "THREE-D", 3, distance_m=0.35)
    session = _write_session(tmp_path, color, depth)
    assert main(["detect-qr", str(color), "--depth", str(depth), "--session", str(session), "--json"]) == 0
    code = json.loads(capsys.readouterr().out)["codes"][0]
    assert code["text"] == "THREE-D" and not code["bearing_only"]
    assert np.linalg.norm(np.array(code["p_camera"]) - view.center_camera) < 0.002
    assert code["size_m"] == pytest.approx(0.05, rel=0.03)
    assert main(["detect-qr", str(color), "--depth", str(depth), "--session", str(session)]) == 0
    human = capsys.readouterr().out
    assert "'THREE-D'" in human and "centre (" in human and "side 5" in human


def test_plain_output_lists_text_and_corners(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    _, color, _ = _write_view(tmp_path, "d", "PLAIN", 4)
    assert main(["detect-qr", str(color)]) == 0
    out = capsys.readouterr().out
    assert "1 code(s)" in out and "'PLAIN'" in out and "corners (" in out


def test_missing_or_unreadable_image_is_one_line_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    missing = tmp_path / "nope.png"
    assert main(["detect-qr", str(missing)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(missing) in err
    garbage = tmp_path / "garbage.png"
    garbage.write_bytes(b"not an image")
    assert main(["detect-qr", str(garbage)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(garbage) in err


def test_depth_without_session_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    _, color, depth = _write_view(tmp_path, "e", "NOSESSION", 5)
    assert main(["detect-qr", str(color), "--depth", str(depth)]) == 2
    assert "--session" in capsys.readouterr().err
