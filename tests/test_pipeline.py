"""The pipeline's contract: outputs of the spec, atomic writing, config, bad input -> exit 2."""

from __future__ import annotations

import csv
import dataclasses
import json

import numpy as np
import pytest
import yaml

from posegraph_map import cli
from posegraph_map.config import PipelineConfig, load_config
from posegraph_map.errors import InputError
from posegraph_map.geometry import rotation_problem
from posegraph_map.pipeline import run

SPEC_OUTPUTS = {"qr_map.csv", "cameras.csv", "hand_eye.yaml", "map.ply", "report.json", "recording.rrd", "wall_map.png"}


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    from conftest import make_tiny_session

    base = tmp_path_factory.mktemp("pipeline")
    session = make_tiny_session(base / "session", images=True, n_captures=5, width=160, height=120)
    out = base / "out"
    result = run(session, out, PipelineConfig(workers=1))
    return session, out, result


def test_run_writes_every_spec_output_with_the_spec_columns(tiny_run):
    session, out, result = tiny_run
    names = {p.name for p in out.iterdir()}
    assert SPEC_OUTPUTS <= names
    with open(out / "cameras.csv") as f:
        rows = list(csv.reader(f))
    assert rows[0] == ["id", "x", "y", "z", "qx", "qy", "qz", "qw"]
    assert len(rows) - 1 == len(result.session.captures)
    q = np.array([[float(v) for v in r[4:8]] for r in rows[1:]])
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-9)
    with open(out / "qr_map.csv") as f:
        header = next(csv.reader(f))
    assert header == ["text", "x", "y", "z", "sigma_x", "sigma_y", "sigma_z", "views", "size"]
    he = yaml.safe_load((out / "hand_eye.yaml").read_text())
    assert rotation_problem(np.array(he["rotation"])) is None
    cov = np.array(he["covariance"])
    assert cov.shape == (6, 6) and np.allclose(cov, cov.T, atol=1e-12)
    assert np.all(np.linalg.eigvalsh(cov) > -1e-12)
    report = json.loads((out / "report.json").read_text())
    assert report["captures"]["total"] == 5 and report["captures"]["used"] == 5
    assert set(report["timings_s"]) >= {"front_end_s", "graph_s", "fusion_s"}
    assert report["total_s"] >= sum(report["timings_s"].values()) * 0.5
    resolved = yaml.safe_load((out / "config.yaml").read_text())
    assert PipelineConfig.model_validate(resolved) == result.config
    assert not any(p.name.startswith(".out.tmp") for p in out.parent.iterdir())


def test_run_refuses_a_non_empty_out_and_changes_nothing(tiny_run, tmp_path):
    session, _, _ = tiny_run
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("my notes")
    with pytest.raises(InputError, match="not empty"):
        run(session, out, PipelineConfig(workers=1))
    # --overwrite still refuses a folder that is not an earlier output
    with pytest.raises(InputError, match="not an earlier posegraph-map output"):
        run(session, out, PipelineConfig(workers=1), overwrite=True)
    assert [p.name for p in out.iterdir()] == ["notes.txt"]
    assert (out / "notes.txt").read_text() == "my notes"
    assert [p.name for p in tmp_path.iterdir()] == ["mine"]


def test_cli_bad_session_is_exit_2_and_writes_nothing(tiny_run, tmp_path, capsys):
    session, _, _ = tiny_run
    bad = tmp_path / "bad"
    bad.mkdir()
    for name in ("session.yaml", "captures.csv"):
        (bad / name).write_text((session / name).read_text())
    (bad / "color").symlink_to(session / "color")
    (bad / "depth").symlink_to(session / "depth")
    lines = (bad / "captures.csv").read_text().splitlines()
    header = lines[0].split(",")
    row = lines[2].split(",")
    row[header.index("x")] = "812.0"  # millimetres
    lines[2] = ",".join(row)
    (bad / "captures.csv").write_text("\n".join(lines) + "\n")
    out = tmp_path / "out"
    assert cli.main(["run", str(bad), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "captures.csv" in err[0] and "millimetres" in err[0]
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad"]


def test_config_file_and_dotted_overrides(tmp_path):
    path = tmp_path / "cfg.yaml"
    path.write_text("arm:\n  sigma_translation_m: 0.01\nuse_icp_edges: false\n")
    cfg = load_config(path, ["arm.sigma_rotation_rad=0.02", "workers=1"])
    assert cfg.arm.sigma_translation_m == 0.01 and cfg.arm.sigma_rotation_rad == 0.02
    assert cfg.use_icp_edges is False and cfg.workers == 1
    with pytest.raises(InputError, match="arm.sigma_translatoin_m"):
        load_config(None, ["arm.sigma_translatoin_m=0.01"])
    with pytest.raises(InputError, match="section.key=value"):
        load_config(None, ["nonsense"])


def test_calibrate_writes_only_the_hand_eye_and_never_overwrites(tiny_run, tmp_path, capsys):
    session, _, _ = tiny_run
    out = tmp_path / "hand_eye.yaml"
    assert cli.main(["calibrate", str(session), "--out", str(out), "--quiet", "--set", "workers=1"]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["hand_eye.yaml"]
    data = yaml.safe_load(out.read_text())
    assert rotation_problem(np.array(data["rotation"])) is None
    assert np.array(data["covariance"]).shape == (6, 6)
    assert "change from nominal" in capsys.readouterr().out
    before = out.read_text()
    assert cli.main(["calibrate", str(session), "--out", str(out), "--quiet"]) == 2
    assert "refusing to overwrite" in capsys.readouterr().err
    assert out.read_text() == before


def test_bearing_only_code_is_placed_where_its_ray_meets_a_sparse_fused_wall():
    from types import SimpleNamespace

    from posegraph_map.backend.graph import Landmark
    from posegraph_map.datatypes import QRObservation
    from posegraph_map.geometry import Rx, make_T
    from posegraph_map.backend.bearing import place_bearing_landmarks

    rng = np.random.default_rng(4)
    # wall: the plane y = 0.5 m sampled every 7 mm (sparser than the 4 mm search radius), 0.5 mm noise
    u, v = np.meshgrid(np.arange(-0.3, 0.3, 0.007), np.arange(0.0, 0.6, 0.007))
    wall = np.c_[u.ravel(), np.full(u.size, 0.5), v.ravel()] + rng.normal(0, 0.0005, (u.size, 3))
    # a camera 0.12 m from the wall (inside the depth minimum) looking at it 25 deg off the normal
    T = make_T(Rx(-np.pi / 2) @ Rx(np.radians(25)), np.array([0.01, 0.38, 0.3]))
    ray = np.array([0.0, 0.0, 1.0])
    d = T[:3, :3] @ ray
    s_true = (0.5 - T[1, 3]) / d[1]
    p_true = T[:3, 3] + s_true * d
    obs = QRObservation(7, "CODE", np.zeros((4, 2)), np.zeros(2), ray, True, bearing_sigma_rad=0.001)
    far = QRObservation(8, "LOST", np.zeros((4, 2)), np.zeros(2), np.array([0.0, -1.0, 0.0]) @ T[:3, :3], True)
    start = p_true + np.array([0.2, 0.0, 0.1])
    landmarks = [
        Landmark("CODE", "CODE", start.copy(), np.eye(3), 1, None, [7], bearing_only=True, weakly_determined=True),
        Landmark("LOST", "LOST", start.copy(), np.eye(3), 1, None, [8], bearing_only=True, weakly_determined=True),
        Landmark("DEPTH", "DEPTH", p_true, 1e-6 * np.eye(3), 2, 0.05, [7, 9]),
    ]
    graph = SimpleNamespace(landmarks=landmarks, T_world_camera={7: T, 8: T})
    placed = place_bearing_landmarks(graph, [obs, far], wall, radius_m=0.004)
    assert list(placed) == ["CODE"]  # the ray pointing away from the wall meets nothing: left where it was
    code, lost = placed["CODE"], landmarks[1]
    assert np.array_equal(landmarks[0].p_world, start)  # new landmarks are returned, the graph's are not changed
    assert np.linalg.norm(code.p_world - p_true) < 0.001
    assert not code.weakly_determined and lost.weakly_determined
    assert np.array_equal(lost.p_world, start)
    sig = np.sqrt(np.linalg.eigvalsh(code.cov_world))
    assert 0.0009 < sig.min() and sig.max() < 0.01  # lateral at least the depth landmarks' 1 mm, along-ray a few mm


def test_most_poses_disagreeing_with_fk_blames_the_arm_model_not_the_captures(tiny_session):
    from posegraph_map.geometry import make_T
    from posegraph_map.stages.arm_priors import arm_model_mismatch, hand_pose_mismatches
    from posegraph_map.session import load_session

    session = load_session(tiny_session(n_captures=6, with_joints=True))
    arm = session.load_arm()
    cfg = PipelineConfig()
    assert hand_pose_mismatches(session, arm, cfg) == {}  # the fixture's poses are FK of the joints
    # one glitched capture is a capture problem ...
    glitch = make_T(np.eye(3), np.array([0.05, 0.0, 0.0]))
    session.captures[2] = dataclasses.replace(session.captures[2], T_base_hand=session.captures[2].T_base_hand @ glitch)
    one = hand_pose_mismatches(session, arm, cfg)
    assert list(one) == [session.captures[2].id] and arm_model_mismatch(session, one, cfg) is None
    # ... every capture off by the same hand-frame offset is an arm-model problem
    for k, c in enumerate(session.captures):
        session.captures[k] = dataclasses.replace(c, T_base_hand=arm.forward(c.joints_rad) @ glitch)
    every = hand_pose_mismatches(session, arm, cfg)
    assert len(every) == 6
    warning = arm_model_mismatch(session, every, cfg)
    assert warning is not None and "6 of 6 captures" in warning and "50.0 mm" in warning and "reported poses" in warning


@pytest.mark.slow
def test_rejected_arm_model_means_reported_poses_even_for_source_auto(tiny_session):
    from posegraph_map.geometry import make_T
    from posegraph_map.pipeline import refine
    from posegraph_map.session import load_session

    session = load_session(tiny_session(n_captures=5, with_joints=True, width=160, height=120))
    arm = session.load_arm()
    offset = make_T(np.eye(3), np.array([0.0, 0.0, 0.06]))  # another hand frame, 6 cm down the flange
    for k, c in enumerate(session.captures):
        session.captures[k] = dataclasses.replace(c, T_base_hand=arm.forward(c.joints_rad) @ offset)
    cfg = PipelineConfig(workers=1).model_copy(deep=True)
    cfg.arm.source, cfg.arm.self_calibrate = "auto", "on"
    result = refine(session, cfg, fuse_map=False)
    assert result.arm_priors.source == "reported" and not result.arm_priors.fk_trusted
    assert result.config.arm.source == "auto"  # the decision is returned, the configuration left as given
    assert result.arm_calibration is None
    assert result.capture_flags == {}  # no capture is blamed
    assert any("does not describe this arm" in w and "using the reported poses" in w for w in result.warnings)


def test_run_writes_the_tum_and_easy_handeye_exports(tiny_run):
    from posegraph_map.geometry import T_from_xyz_quat
    from posegraph_map.importers.poses import read_tum
    from posegraph_map.session import read_cameras_csv, read_hand_eye_yaml

    session, out, result = tiny_run
    cams = read_cameras_csv(out / "cameras.csv")
    traj = read_tum(out / "cameras.tum")
    times = {c.id: c.time_s for c in result.session.captures}
    assert [t for t, _ in traj] == sorted(times[cid] for cid in cams)
    for (t, T), cid in zip(traj, sorted(cams, key=lambda c: times[c])):
        assert np.allclose(T, cams[cid], atol=1e-12)
    eh = yaml.safe_load((out / "hand_eye.easy_handeye.yaml").read_text())
    tr = eh["transformation"]
    X, _ = read_hand_eye_yaml(out / "hand_eye.yaml")
    assert eh["parameters"]["eye_on_hand"] is True
    assert np.allclose(T_from_xyz_quat([tr["x"], tr["y"], tr["z"]], [tr["qx"], tr["qy"], tr["qz"], tr["qw"]]), X, atol=1e-12)
