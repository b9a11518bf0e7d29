"""The simulator: rendered codes decode where the truth says, depth matches, kinematics is
exact, arm errors look like a real arm's, output is deterministic and readable."""

from __future__ import annotations

import csv
import hashlib
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
import zxingcpp

from posegraph_map.errors import InputError
from posegraph_map.geometry import invert, pose_error, transform_points
from posegraph_map.kinematics import load_arm
from posegraph_map.session import load_session, load_truth, validate_session
from posegraph_map.simulator import ScenarioConfig, load_scenario, simulate
from posegraph_map.simulator.config import RobotConfig
from posegraph_map.simulator.plan import plan_scan
from posegraph_map.simulator.render import DEPTH_MODES
from posegraph_map.simulator.arm_truth import as_built_arm, ideal_arm
from posegraph_map.simulator.config import ArmTruthConfig
from posegraph_map.simulator.dh_chain import JACO2_NOMINAL
from posegraph_map.simulator.robot import FastChain, body_jacobian

TINY = {
    "name": "tiny",
    "wall": {"height_m": 1.2, "bottom_z_m": -0.3, "sections": [{"kind": "flat", "length_m": 0.8}, {"kind": "arc", "radius_m": 1.0, "angle_deg": 30}]},
    "stations": [{"u_m": 0.7}],
    "codes": [{"size_mm": 60, "u_m": 0.55, "v_m": 0.6}, {"size_mm": 30, "u_m": 0.8, "v_m": 0.75}, {"size_mm": 20, "u_m": 0.9, "v_m": 0.45}],
    "robot": {"wall_distance_m": 0.65},
    "captures": {"far_per_station": 2, "far_standoff_m": [0.6, 0.8], "near_per_code": 1},
    "imaging": {"resolution": "640x480", "jpeg_fraction": 0.5},
}


def tiny_config(**changes) -> ScenarioConfig:
    return ScenarioConfig.model_validate(TINY).with_overrides(**changes)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """The ideal world: exact camera, arm errors only in the estimator's parameters (tests of the machinery)."""
    out = tmp_path_factory.mktemp("sim") / "tiny"
    summary = simulate(tiny_config(ideal=True), out, seed=3, workers=1)
    return out, summary


@pytest.fixture(scope="module")
def tiny_as_built(tmp_path_factory):
    """The default world: arm and camera as built, unlike what the session states."""
    out = tmp_path_factory.mktemp("sim") / "tiny-as-built"
    summary = simulate(tiny_config(), out, seed=3, workers=1)
    return out, summary


def zxing_quads(rgb: np.ndarray) -> dict[str, np.ndarray]:
    """Decoded text -> 4x2 corners on OpenCV's pixel-centre convention (zxing is +0.5 px)."""
    out = {}
    for r in zxingcpp.read_barcodes(rgb, formats=zxingcpp.BarcodeFormat.QRCode):
        if r.valid:
            p = r.position
            corners = [p.top_left, p.top_right, p.bottom_right, p.bottom_left]
            out[r.text] = np.array([[c.x, c.y] for c in corners], np.float32) - 0.5
    return out


def file_hashes(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(root.rglob("*")) if p.is_file()}


# --------------------------------------------------------------------------- images vs truth


def test_true_qr_centre_lands_inside_the_decoded_code_and_depth_agrees(tiny):
    out, _ = tiny
    session = load_session(out)
    truth = load_truth(out)
    codes = {q.text: q for q in truth.qr_codes}
    cam = session.camera
    f_depth, _, _ = DEPTH_MODES["848x480"]
    decoded, depth_checked = set(), 0
    for capture in session.captures:
        rgb = session.read_color(capture)
        depth = session.read_depth(capture)
        T_camera_world = invert(truth.T_world_camera[capture.id])
        for text, quad in zxing_quads(rgb).items():
            assert text in codes, f"decoded an unknown text {text!r}"
            p_camera = transform_points(T_camera_world, codes[text].center_world)
            uv = cam.project(p_camera[None])[0]
            assert cv2.pointPolygonTest(quad, (float(uv[0]), float(uv[1])), True) > 1.0, (capture.id, text)
            decoded.add(text)
            iu, iv = int(round(uv[0])), int(round(uv[1]))
            if depth[iv, iu] == 0:  # below the minimum range, in the left band or a dropout
                continue
            z = depth[iv, iu] * cam.depth_scale
            p_measured = cam.ray(np.array([[iu, iv]]))[0] / cam.ray(np.array([[iu, iv]]))[0][2] * z
            sigma = p_camera[2] ** 2 * 0.08 / (f_depth * 0.05)
            lateral = 0.75 * p_camera[2] / cam.fx  # the centre pixel is up to ~0.7 px off the true centre
            assert np.linalg.norm(p_measured - p_camera) < 4 * sigma + 0.001 + 2 * lateral, (capture.id, text)
            depth_checked += 1
    assert decoded == set(codes), f"codes never decoded: {set(codes) - decoded}"
    assert depth_checked >= 3


def test_depth_is_z_not_ray_length_and_invalid_where_a_d435_has_none(tiny):
    out, summary = tiny
    session = load_session(out)
    truth = load_truth(out)
    import open3d as o3d

    mesh = o3d.t.geometry.TriangleMesh.from_legacy(o3d.io.read_triangle_mesh(str(truth.wall_ply)))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(mesh)
    capture = next(c for c in session.captures if c.id in {i for i, k in _kinds(out).items() if k == "far"})
    depth = session.read_depth(capture).astype(float) * session.camera.depth_scale
    T = truth.T_world_camera[capture.id]
    cam = session.camera
    # A few pixels away from the left band: depth equals the z of the true hit.
    rng = np.random.default_rng(0)
    checked = 0
    for _ in range(200):
        u, v = int(rng.integers(cam.width // 3, cam.width)), int(rng.integers(0, cam.height))
        if depth[v, u] == 0:
            continue
        d_cam = np.array([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, 1.0])
        d_world = T[:3, :3] @ d_cam
        ray = np.concatenate([T[:3, 3], d_world]).astype(np.float32)[None]
        t = scene.cast_rays(o3d.core.Tensor(ray))["t_hit"].numpy()[0]
        z_true = t  # d_cam has z = 1, so t is the z coordinate
        sigma = z_true**2 * 0.08 / (427.3 * 0.05)
        assert abs(depth[v, u] - z_true) < 5 * sigma + 0.0006
        checked += 1
    assert checked > 100
    assert np.all(depth[:, :5] == 0), "the left-edge band must be invalid"
    assert 0.5 < np.count_nonzero(depth) / depth.size < 0.99


def _kinds(out: Path) -> dict[int, str]:
    with open(out / "truth" / "joints.csv") as fh:
        return {int(r["id"]): r["kind"] for r in csv.DictReader(fh)}


# --------------------------------------------------------------------------- kinematics


@pytest.mark.parametrize("world", ["tiny", "tiny_as_built"])
def test_fk_of_true_joints_with_true_arm_reproduces_true_camera_to_1e9(world, request):
    out, summary = request.getfixturevalue(world)
    truth = load_truth(out)
    arm = load_arm(out / "truth" / "arm_true.yaml")
    with open(out / "truth" / "joints.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == summary.captures
    session = load_session(out)
    station_of = {c.id: c.station for c in session.captures}
    for r in rows:
        q = np.array([float(r[f"q{k}"]) for k in range(1, 7)])
        T = truth.stations[station_of[int(r["id"])]].T_world_base @ arm.forward(q) @ truth.T_hand_camera
        assert np.max(np.abs(T - truth.T_world_camera[int(r["id"])])) < 1e-9
    # and the Python API agrees with the files
    for cid, q in summary.q_true_rad.items():
        T = summary.T_world_base_true[summary.capture_station[cid]] @ summary.true_arm.forward(q) @ summary.T_hand_camera_true
        assert np.max(np.abs(T - summary.T_world_camera_true[cid])) < 1e-9


@pytest.mark.parametrize("world", ["tiny", "tiny_as_built"])
def test_reported_pose_is_fk_of_reported_joints_with_the_nominal_arm(world, request):
    out, _ = request.getfixturevalue(world)
    session = load_session(out)
    estimator_model = load_arm("kinova-j2n6s300")  # the same public table, rounded to 1 um in calib/
    for c in session.captures:
        assert np.max(np.abs(JACO2_NOMINAL.forward(c.joints_rad) - c.T_base_hand)) < 1e-9
        assert np.max(np.abs(estimator_model.forward(c.joints_rad) - c.T_base_hand)) < 2e-6


def test_analytic_jacobians_match_numerical():
    arm = JACO2_NOMINAL
    chain = FastChain(arm)
    rng = np.random.default_rng(1)
    estimator_model = load_arm("kinova-j2n6s300")
    for _ in range(5):
        q = rng.uniform(0, 2 * math.pi, 6)
        J_num = estimator_model.jacobian(q)
        assert np.max(np.abs(body_jacobian(arm, q) - J_num)) < 1e-5
        _, J_fast = chain.error_and_jacobian(q, arm.forward(q))
        assert np.max(np.abs(J_fast - body_jacobian(arm, q))) < 1e-12
        assert np.max(np.abs(J_fast - J_num)) < 1e-5
        assert np.max(np.abs(chain.frames(q)[-1] - arm.forward(q))) < 1e-12


@pytest.mark.parametrize("world", ["ideal", "as-built"])
def test_arm_error_has_the_size_and_correlation_of_a_real_arm(world):
    nominal = JACO2_NOMINAL
    rng = np.random.default_rng(5)
    if world == "ideal":
        arm = ideal_arm(nominal, RobotConfig(), rng)
    else:
        arm = as_built_arm(nominal, ArmTruthConfig(), 0.0, rng)
    gravity = np.array([0.0, 0.0, -9.81])

    def error_vector(q_link):
        q_enc = q_link + sum(arm.error_terms(q_link, np.ones(6), gravity).values())
        T_rep, T_true = nominal.forward(q_enc), arm.geometry.forward(q_link)
        return T_rep[:3, 3] - T_true[:3, 3]

    base = np.array([4.8, 2.92, 1.0, 4.2, 1.45, 1.32])
    errs, diffs = [], []
    for _ in range(30):
        q = base + rng.uniform(-0.6, 0.6, 6)
        e = error_vector(q)
        e_near = error_vector(q + rng.normal(0, 0.03, 6))  # a nearby pose, ~2 deg per joint away
        errs.append(np.linalg.norm(e))
        diffs.append(np.linalg.norm(e - e_near))
    errs, diffs = np.array(errs), np.array(diffs)
    assert 0.002 < np.median(errs) < 0.012
    assert np.max(errs) < 0.02
    assert np.median(diffs) < 0.2 * np.median(errs), "nearby poses must have similar (correlated) errors"


@pytest.mark.parametrize("world", ["tiny", "tiny_as_built"])
def test_session_arm_error_magnitude(world, request):
    _, summary = request.getfixturevalue(world)
    t = summary.hand_error_translation_m
    assert 0.001 < np.median(t) < 0.012 and np.max(t) < 0.02
    assert 0.02 < np.degrees(np.median(summary.hand_error_rotation_rad)) < 1.5


def test_station_zero_is_exact_and_hand_eye_is_off_by_mm_and_a_degree(tiny):
    out, _ = tiny
    session = load_session(out)
    truth = load_truth(out)
    assert session.stations[0].fixed and np.allclose(truth.stations[0].T_world_base, np.eye(4))
    dt, dr = pose_error(session.T_hand_camera, truth.T_hand_camera)
    assert 0.003 < dt < 0.01 and 0.5 < math.degrees(dr) < 1.5


# --------------------------------------------------------------------------- files


def test_load_session_and_truth_read_what_is_written(tiny):
    out, summary = tiny
    session = load_session(out)
    info = validate_session(session)
    truth = load_truth(out)
    assert info["captures"] == summary.captures == len(truth.T_world_camera)
    assert session.has_joints and session.orientation == "kinova-euler-xyz"
    assert {c.color.rsplit(".", 1)[1] for c in session.captures} <= {"png", "jpg"}
    assert len(truth.qr_codes) == 3 and len({q.text for q in truth.qr_codes}) == 3
    for q in truth.qr_codes:  # normals point towards the robot (station 0 at the origin)
        assert np.dot(q.normal_world, -q.center_world) > 0 and abs(np.linalg.norm(q.normal_world) - 1) < 1e-9
    assert (out / "truth" / "wall.ply").stat().st_size > 0
    assert yaml.safe_load((out / "truth" / "faults.yaml").read_text()) == {}


def test_refuses_a_non_empty_out_and_leaves_nothing_half_written(tmp_path):
    out = tmp_path / "busy"
    out.mkdir()
    (out / "x.txt").write_text("keep")
    with pytest.raises(InputError, match="not empty"):
        simulate(tiny_config(), out)
    assert [p.name for p in out.iterdir()] == ["x.txt"]
    assert [p.name for p in tmp_path.iterdir()] == ["busy"]


def test_bad_scenario_yaml_names_the_field(tmp_path):
    bad = tmp_path / "bad.yaml"
    data = dict(TINY, captures={"far_per_station": -1})
    bad.write_text(yaml.safe_dump(data))
    with pytest.raises(InputError, match="captures.far_per_station"):
        load_scenario(bad)
    with pytest.raises(InputError, match="no such scenario"):
        load_scenario("does-not-exist")


@pytest.mark.parametrize("name", ["paper", "large", "faults", "degenerate", "large_flat", "large_no_overlap", "five_station", "three_station"])
def test_shipped_scenarios_validate(name):
    config = load_scenario(name)
    assert config.name == name and config.description


@pytest.mark.slow
def test_same_seed_same_bytes_regardless_of_workers(tmp_path, tiny_as_built):
    out1, _ = tiny_as_built
    out2 = tmp_path / "again"
    simulate(tiny_config(), out2, seed=3, workers=2)
    assert file_hashes(out1) == file_hashes(out2)
    out3 = tmp_path / "other-seed"
    simulate(tiny_config(), out3, seed=4, workers=1)
    assert file_hashes(out3)["captures.csv"] != file_hashes(out1)["captures.csv"]


def test_pcd_layout_round_trips_through_the_pcd_reader(tmp_path):
    from posegraph_map.importers.pcd import read_organized_pcd

    config = tiny_config(**{"captures.far_per_station": 1, "captures.near_per_code": 0})
    out = tmp_path / "pcd"
    summary = simulate(config, out, seed=1, layout="pcd", workers=1)
    clouds = sorted(out.glob("scan_*.pcd"))
    assert len(clouds) == summary.captures >= 1
    pts, rgb = read_organized_pcd(clouds[0])
    assert pts.shape == (480, 640, 3) and rgb.shape == (480, 640, 3)
    valid = np.isfinite(pts[..., 2])
    assert 0.3 < valid.mean() < 1.0 and np.all(pts[valid, 2] > 0.1)
    pose = np.array(clouds[0].with_suffix(".txt").read_text().split(), float)
    assert pose.shape == (6,)
    assert (out / "truth" / "cameras.csv").is_file() and (out / "stations.yaml").is_file()
    # the other engineer's importer turns it into a session with the same intrinsics and poses
    from posegraph_map.importers.pcd_folder import import_pcd_folder

    session = import_pcd_folder(out, tmp_path / "imported", station_yaml=out / "stations.yaml")
    assert len(session.captures) == summary.captures
    assert abs(session.camera.fx - 612.4) < 0.5 and abs(session.camera.cx - 314.3) < 0.5
    for c in session.captures:
        assert np.max(np.abs(c.T_base_hand - JACO2_NOMINAL.forward(summary.q_reported_rad[c.id]))) < 1e-9


def test_cli_refuses_non_empty_out_and_unknown_scenario(tmp_path):
    from posegraph_map.cli import main

    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "f").write_text("x")
    assert main(["simulate", "paper", str(busy)]) == 2
    assert main(["simulate", "no-such-scenario", str(tmp_path / "new")]) == 2
    assert main(["simulate", "paper", str(tmp_path / "new2"), "--resolution", "800x600"]) == 2
    assert not (tmp_path / "new").exists() and not (tmp_path / "new2").exists()


def test_planned_faults_are_listed_and_present(tmp_path):
    config = tiny_config(**{"faults.empty_depth": 1, "faults.corrupted_pose": 1, "faults.motion_blur": 1, "faults.duplicate_texts": 1,
                            "captures.far_per_station": 3})
    plan = plan_scan(config, seed=2)
    f = plan.faults
    assert len(f["empty_depth"]) == 1 and len(f["corrupted_pose"]) == 1 and len(f["motion_blur"]) == 1
    assert len(f["duplicate_texts"]) == 1 and len(f["duplicate_texts"][0]["centres_world"]) == 2
    bad = plan.captures[f["corrupted_pose"][0]["id"]]
    dt, dr = pose_error(bad.T_base_hand_reported, bad.T_base_hand_true)
    assert 0.04 < dt < 0.06 and 4.0 < math.degrees(dr) < 6.0
    ids = {f["empty_depth"][0], f["corrupted_pose"][0]["id"], f["motion_blur"][0]["id"]}
    assert len(ids) == 3


def test_degenerate_scenario_keeps_one_hand_orientation():
    config = load_scenario("degenerate").with_overrides(**{"captures.far_per_station": 4})
    plan = plan_scan(config, seed=0)
    R0 = plan.captures[0].T_base_hand_true[:3, :3]
    assert len(plan.captures) >= 8
    for c in plan.captures:
        assert np.max(np.abs(c.T_base_hand_true[:3, :3] - R0)) < 1e-8
    spread = np.ptp(np.array([c.T_base_hand_true[:3, 3] for c in plan.captures]), axis=0)
    assert np.all(spread[[0, 2]] > 0.2), "the hand must still translate"


def test_wall_mesh_and_uv_parametrisation_agree():
    import open3d as o3d

    from posegraph_map.simulator.wall import build_wall, make_open3d_mesh

    config = load_scenario("large")
    wall = build_wall(config.wall, config.stations[0].u_m, config.robot.wall_distance_m)
    assert 30 < wall.area_m2 < 40
    mesh = make_open3d_mesh(wall)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    rng = np.random.default_rng(0)
    u, v = rng.uniform(0, wall.length_m, 300), rng.uniform(0, wall.height_m, 300)
    p = wall.point(u, v)
    closest = scene.compute_closest_points(o3d.core.Tensor(p.astype(np.float32)))
    assert np.max(np.linalg.norm(closest["points"].numpy() - p, axis=1)) < 1e-5  # points lie on the mesh (no slivers)
    n = wall.normal(u)
    assert np.min(np.sum(closest["primitive_normals"].numpy() * n, axis=1)) > 0.999  # normals agree, towards the robot
    origins = p + 0.4 * n
    rays = np.hstack([origins, p - origins]).astype(np.float32)
    ans = scene.cast_rays(o3d.core.Tensor(rays))
    hits = origins + ans["t_hit"].numpy()[:, None] * (p - origins)
    u2, v2 = wall.uv_of_hits(hits, ans["primitive_ids"].numpy())
    assert np.max(np.abs(u2 - u)) < 1e-5 and np.max(np.abs(v2 - v)) < 1e-5


@pytest.mark.slow
def test_rendered_faults_are_on_disk(tmp_path):
    config = tiny_config(**{"faults.empty_depth": 1, "faults.motion_blur": 1, "captures.far_per_station": 2, "imaging.jpeg_fraction": 0.0})
    out = tmp_path / "faults"
    simulate(config, out, seed=2, workers=1)
    faults = yaml.safe_load((out / "truth" / "faults.yaml").read_text())
    session = load_session(out)
    empty = session.capture_by_id(faults["empty_depth"][0])
    assert not np.any(session.read_depth(empty))
    far = [i for i, k in _kinds(out).items() if k == "far" and i != empty.id]
    assert far and all(np.any(session.read_depth(session.capture_by_id(i))) for i in far)
    # the motion-blurred shot has much less detail than a clean re-render of it
    blurred = session.capture_by_id(faults["motion_blur"][0]["id"])
    clean_config = config.with_overrides(**{"faults.motion_blur": 0})
    clean_out = tmp_path / "clean"
    simulate(clean_config, clean_out, seed=2, workers=1)
    clean = load_session(clean_out).capture_by_id(blurred.id)

    def detail(rgb):  # band-pass energy: code edges, not pixel noise
        g = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(float)
        return float(np.abs(cv2.GaussianBlur(g, (0, 0), 1.5) - cv2.GaussianBlur(g, (0, 0), 6.0)).mean())

    assert detail(session.read_color(blurred)) < 0.7 * detail(load_session(clean_out).read_color(clean))
    assert np.array_equal(session.read_depth(blurred), load_session(clean_out).read_depth(clean))  # only the colour is blurred


@pytest.mark.slow
def test_far_overlap_makes_adjacent_stations_sweep_a_common_band():
    import open3d as o3d

    from posegraph_map.simulator.wall import make_open3d_mesh

    def far_hits_u(overlap_m):
        config = load_scenario("large").with_overrides(
            **{"captures.far_per_station": 8, "captures.near_per_code": 0, "captures.far_overlap_m": overlap_m}
        )
        plan = plan_scan(config, seed=0)
        scene = o3d.t.geometry.RaycastingScene()
        ids = scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(make_open3d_mesh(plan.wall)))
        assert ids == 0
        far = [c for c in plan.captures if c.kind == "far"]
        rays = np.array([np.r_[c.T_world_camera[:3, 3], c.T_world_camera[:3, 2]] for c in far], np.float32)
        ans = scene.cast_rays(o3d.core.Tensor(rays))
        t = ans["t_hit"].numpy()
        hits = rays[:, :3] + t[:, None] * rays[:, 3:]
        u, _ = plan.wall.uv_of_hits(hits, ans["primitive_ids"].numpy())
        by_station = {}
        for c, ui in zip(far, u):
            by_station.setdefault(c.station, []).append(float(ui))
        return config, by_station

    config, own = far_hits_u(0.0)
    _, shared = far_hits_u(0.8)
    us = [s.u_m for s in config.stations]
    boundary = 0.5 * (us[1] + us[2])  # between stations 1 and 2
    assert max(own[1]) < boundary + 0.1 and min(own[2]) > boundary - 0.1  # each sweeps its own share
    assert max(shared[1]) > boundary + 0.2 and min(shared[2]) < boundary - 0.2  # now they overlap


@pytest.mark.slow
def test_shared_band_codes_are_shot_near_from_both_stations():
    """large as a careful operator scans: codes between adjacent stations, each shot from both of them."""
    config = load_scenario("large").with_overrides(**{
        "stations": [{"u_m": 0.9}, {"u_m": 2.5}, {"u_m": 4.1}], "random_codes.count": 4,
        "captures.far_per_station": 4, "captures.near_per_code": 1,
    })
    plan = plan_scan(config, seed=0)
    assert plan.shared_codes, "no shared-band code could be placed"
    cam = plan.camera
    for k, (a, b) in plan.shared_codes.items():
        code = plan.codes[k]
        mid = 0.5 * (config.stations[a].u_m + config.stations[b].u_m)
        assert abs(code.u_center_m - mid) <= config.random_codes.shared_band_m + 1e-9
        p = plan.wall.point([code.u_center_m], [code.v_center_m])[0]
        shooters = set()
        for c in plan.captures:
            if c.kind == "near" and c.target_code == k:
                q = transform_points(invert(c.T_world_camera), p)
                assert q[2] > 0.05
                u, v = cam.fx * q[0] / q[2] + cam.cx, cam.fy * q[1] / q[2] + cam.cy
                assert 0 <= u < cam.width and 0 <= v < cam.height  # the code is in the picture
                shooters.add(c.station)
        assert shooters == {a, b}
    # large spreads each band's codes in height (one in the lower, one in the upper half of the arm's reach)
    # and prints a code bigger when its size cannot be shot from both stations: every band keeps both codes
    assert config.random_codes.shared_spread_heights and config.random_codes.shared_grow_size
    for a in range(len(config.stations) - 1):
        band = sorted((k for k, p in plan.shared_codes.items() if p[0] == a))
        assert len(band) == 2
        assert plan.codes[band[0]].v_center_m < plan.codes[band[1]].v_center_m
    # without shared codes asked for, none is placed and the random codes are the same
    plain = plan_scan(config.with_overrides(**{"random_codes.shared_per_pair": 0}), seed=0)
    assert plain.shared_codes == {}
    assert [c.text for c in plain.codes] == [c.text for c in plan.codes[: len(plain.codes)]]
