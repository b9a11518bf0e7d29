"""The command line: discovery, `validate` output and exit codes, the installed console script."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from posegraph_map import cli

REPO = Path(__file__).resolve().parents[1]


def test_help_lists_the_foundation_commands(capsys):
    assert cli.main(["--help"]) == 0
    out = capsys.readouterr().out
    for name in ("validate", "import-pcd"):
        assert name in out


def test_unknown_command_is_a_usage_error(capsys):
    assert cli.main(["no-such-command"]) == 2
    assert "no-such-command" in capsys.readouterr().err


def test_validate_prints_a_summary(tiny_session, capsys):
    root = tiny_session(n_captures=4, n_stations=2, with_joints=True)
    assert cli.main(["validate", str(root)]) == 0
    captured = capsys.readouterr()
    out = captured.out
    assert "captures  4" in out
    assert "stations  2: 0 (fixed), 1 (sigma 0.05 m / 0.02 rad)" in out
    assert "camera    32x24" in out
    assert "joint columns q1..q6: yes" in out
    assert out.rstrip().endswith("ok")
    assert "warning" not in captured.err


def test_validate_warns_about_empty_depth(tiny_session, capsys):
    root = tiny_session(n_captures=3, empty_depth_ids=(0, 2))
    assert cli.main(["validate", str(root)]) == 0
    captured = capsys.readouterr()
    assert "warning: 2 capture(s) have an empty depth image" in captured.err
    assert "ids 0, 2" in captured.err
    assert "joint columns q1..q6: no" in captured.out


def _as_board_session(root):
    """A session import-images would write: session.yaml names the board and the mount, no capture has depth."""
    import yaml

    from posegraph_map.boards.targets import parse_target

    meta = yaml.safe_load((root / "session.yaml").read_text())
    meta.update(calibration_target=parse_target("chessboard:9x6:0.025").to_yaml(), mount="eye-in-hand")
    (root / "session.yaml").write_text(yaml.safe_dump(meta, sort_keys=False))
    return root


def test_validate_does_not_warn_about_the_depth_a_board_session_never_had(tiny_session, capsys):
    root = _as_board_session(tiny_session(n_captures=3, empty_depth_ids=(0, 1, 2)))
    assert cli.main(["validate", str(root)]) == 0
    captured = capsys.readouterr()
    assert "warning" not in captured.err
    assert "(3 captures recorded without depth)" in captured.out
    assert cli.main(["validate", str(root), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["empty_depth_captures"] == [] and summary["captures_without_depth_by_design"] == 3


def test_validate_does_not_warn_about_captures_recorded_without_depth(tiny_session, capsys):
    """A scan imported without a depth topic: its rows name depth/none.png; an empty depth elsewhere still warns."""
    import csv

    import cv2
    import numpy as np

    from posegraph_map.session import NO_DEPTH

    root = tiny_session(n_captures=3, empty_depth_ids=(0, 2))
    rows = list(csv.DictReader((root / "captures.csv").open()))
    rows[0]["depth"] = NO_DEPTH
    cv2.imwrite(str(root / NO_DEPTH), np.zeros((24, 32), np.uint16))
    with (root / "captures.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    assert cli.main(["validate", str(root)]) == 0
    captured = capsys.readouterr()
    assert "warning: 1 capture(s) have an empty depth image (no valid pixel): ids 2" in captured.err
    assert "(1 captures recorded without depth)" in captured.out


def test_validate_json(tiny_session, capsys):
    root = tiny_session(n_captures=2, empty_depth_ids=(1,))
    assert cli.main(["validate", str(root), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["ok"] is True and summary["captures"] == 2
    assert summary["empty_depth_captures"] == [1]
    assert summary["median_valid_depth_fraction"] == pytest.approx(0.5)


def test_validate_error_is_one_line_with_exit_2(tiny_session, capsys):
    root = tiny_session()
    (root / "depth" / "0001.png").unlink()
    assert cli.main(["validate", str(root)]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1
    assert "captures.csv: line 3 (id 1): depth image 'depth/0001.png' does not exist" in lines[0]


def test_installed_console_script(tiny_session):
    script = Path(sys.executable).parent / "posegraph-map"
    if not script.exists():
        pytest.skip(f"console script not installed beside {sys.executable}")
    root = tiny_session()
    env = {**os.environ, "COLUMNS": "120"}
    ok = subprocess.run([str(script), "validate", str(root)], capture_output=True, text=True, timeout=120, env=env)
    assert ok.returncode == 0, ok.stderr
    assert "captures  3" in ok.stdout
    (root / "session.yaml").write_text((root / "session.yaml").read_text().replace("camera:", "camra:"))
    bad = subprocess.run([str(script), "validate", str(root)], capture_output=True, text=True, timeout=120, env=env)
    assert bad.returncode == 2
    assert bad.stderr.strip() == f"error: {root / 'session.yaml'}: unknown key 'camra' (did you mean 'camera'?)"


def test_validate_reports_and_checks_truth(tiny_session, capsys):
    import numpy as np

    from posegraph_map.session import QRTruth, Station, Truth, write_truth

    root = tiny_session()
    truth = Truth(np.eye(4), {0: Station(0, np.eye(4))}, {0: np.eye(4), 1: np.eye(4)},
                  [QRTruth("A", 0.05, np.zeros(3), np.array([0.0, 0.0, 1.0]))], root / "truth" / "wall.ply")
    write_truth(root, truth)
    assert cli.main(["validate", str(root)]) == 0
    assert "truth     present (2 true camera poses, 1 QR codes)" in capsys.readouterr().out
    (root / "truth" / "qr_codes.csv").write_text("text,size,x,y,z,nx,ny,nz\nA,0.05,0,0,zero,0,0,1\n")
    assert cli.main(["validate", str(root)]) == 2
    assert "qr_codes.csv: line 2: malformed row" in capsys.readouterr().err
