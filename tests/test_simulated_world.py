"""The simulated world the estimator does not share: its own modules, and every planted error
really present in what it renders (the arm's geometry and joints, the camera, the depth)."""

from __future__ import annotations

import ast
import csv
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
import zxingcpp

from posegraph_map.geometry import invert, transform_points
from posegraph_map.kinematics import load_arm
from posegraph_map.session import load_session, load_truth
from posegraph_map.simulator import ScenarioConfig, simulate
from posegraph_map.simulator.arm_truth import as_built_arm, ideal_arm
from posegraph_map.simulator.config import ArmTruthConfig, RobotConfig, SensorTruthConfig
from posegraph_map.simulator.dh_chain import JACO2_NOMINAL
from posegraph_map.simulator.plan import _gravity_in_base, _move_direction, plan_scan
from posegraph_map.simulator.robot import SEED_CONFIGS_RAD
from posegraph_map.simulator.sensor_truth import TrueSensor, as_built_sensor, stated_camera

SIMULATOR_DIR = Path(__file__).resolve().parents[1] / "posegraph_map" / "simulator"
# The estimator's models, defaults and calibration: the simulated world must not use them.
FORBIDDEN_MODULES = ("posegraph_map.kinematics", "posegraph_map.qr", "posegraph_map.backend", "posegraph_map.arm_calibration",
                     "posegraph_map.clouds", "posegraph_map.config", "posegraph_map.pipeline", "posegraph_map.evaluation",
                     "benchmarks")
CALIB_FILE_NAMES = ("CALIB_DIR", "calib/", "d435_color", "jaco2_j2n6s300", "hand_eye_nominal")

TINY = {
    "name": "tiny-world",
    "wall": {"height_m": 1.2, "bottom_z_m": -0.3, "sections": [{"kind": "flat", "length_m": 0.8}, {"kind": "arc", "radius_m": 1.0, "angle_deg": 30}]},
    "stations": [{"u_m": 0.7}],
    "codes": [{"size_mm": 80, "u_m": 0.55, "v_m": 0.6}, {"size_mm": 80, "u_m": 0.85, "v_m": 0.75}, {"size_mm": 60, "u_m": 0.35, "v_m": 0.45}],
    "robot": {"wall_distance_m": 0.65},
    "captures": {"far_per_station": 6, "far_standoff_m": [0.4, 0.5], "near_per_code": 2},
    "imaging": {"resolution": "640x480", "jpeg_fraction": 0.0, "blur_sigma_px": [0.5, 0.6]},
}


@pytest.fixture(scope="module")
def as_built(tmp_path_factory):
    config = ScenarioConfig.model_validate(TINY)
    out = tmp_path_factory.mktemp("world") / "as-built"
    summary = simulate(config, out, seed=5, workers=1)
    return out, summary, plan_scan(config, seed=5)


# --------------------------------------------------------------------------- isolation


def _imports(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
            names.update(f"{node.module}.{a.name}" for a in node.names)
    return names


def test_simulator_imports_nothing_of_the_estimators_models_or_calibration():
    modules = sorted(SIMULATOR_DIR.glob("*.py"))
    assert len(modules) >= 10
    for path in modules:
        for name in _imports(path):
            if name.startswith("posegraph_map."):
                assert not name.startswith(FORBIDDEN_MODULES), f"{path.name} imports {name}"
        source = path.read_text()
        for word in CALIB_FILE_NAMES:
            assert word not in source, f"{path.name} mentions {word!r}"
    # nor transitively: importing every simulator module loads none of the estimator's models
    code = ("import sys, pkgutil, importlib, posegraph_map.simulator as s\n"
            "[importlib.import_module('posegraph_map.simulator.' + m.name) for m in pkgutil.iter_modules(s.__path__)]\n"
            "print('\\n'.join(sorted(sys.modules)))")
    loaded = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert "posegraph_map.simulator.runner" in loaded
    assert not [m for m in loaded if m.startswith(FORBIDDEN_MODULES)]


# --------------------------------------------------------------------------- the arm


def test_every_dh_parameter_is_perturbed_twists_and_zero_entries_included():
    config = ArmTruthConfig()
    for seed in range(4):
        arm = as_built_arm(JACO2_NOMINAL, config, 0.01, np.random.default_rng(seed))
        diff = arm.geometry.minus(JACO2_NOMINAL)
        lengths_mm = np.abs(np.r_[diff["a_m"], diff["d_m"]]) * 1e3
        angles_deg = np.degrees(np.abs(np.r_[diff["alpha_rad"], diff["theta_offset_rad"]]))
        assert lengths_mm.size == 12 and angles_deg.size == 12
        assert np.all((config.dh_length_error_mm[0] <= lengths_mm) & (lengths_mm <= config.dh_length_error_mm[1]))
        assert np.all((config.dh_angle_error_deg[0] <= angles_deg) & (angles_deg <= config.dh_angle_error_deg[1]))
        assert 1.0 < lengths_mm.mean() < 2.0 and 0.1 < angles_deg.mean() < 0.2
    ideal = ideal_arm(JACO2_NOMINAL, RobotConfig(), np.random.default_rng(0)).geometry.minus(JACO2_NOMINAL)
    assert np.count_nonzero(np.r_[ideal["a_m"], ideal["d_m"], ideal["alpha_rad"], ideal["theta_offset_rad"]]) == 12  # the old world


def test_session_true_arm_differs_from_the_stated_model_in_all_24_parameters(as_built):
    out, _, _ = as_built
    true = load_arm(out / "truth" / "arm_true.yaml")
    stated = load_arm(load_session(out).arm_model)
    for t, s in zip(true.joints, stated.joints):
        assert abs(t.a_m - s.a_m) > 7e-4 and abs(t.d_m - s.d_m) > 7e-4
        assert abs(t.alpha_rad - s.alpha_rad) > math.radians(0.07) and abs(t.theta_offset_rad - s.theta_offset_rad) > math.radians(0.07)
        assert t.theta_sign == s.theta_sign
    planted = yaml.safe_load((out / "truth" / "arm_errors.yaml").read_text())
    assert planted["model"] == "as-built" and len(planted["dh_error"]["alpha_deg"]) == 6


def test_joint_error_terms_have_their_planted_shape():
    arm = as_built_arm(JACO2_NOMINAL, ArmTruthConfig(), 0.01, np.random.default_rng(3))
    j = arm.joints
    tilt = math.radians(0.5)
    g_tilted = 9.81 * np.array([0.0, -math.sin(tilt), -math.cos(tilt)])
    g_up = np.array([0.0, 0.0, -9.81])
    q = np.array(SEED_CONFIGS_RAD[0])
    up = arm.error_terms(q, np.ones(6), g_up)
    down = arm.error_terms(q, -np.ones(6), g_up)
    # backlash: moving up vs down differs by the full backlash, 0.01..0.03 deg, and nothing else does
    assert np.allclose(up["backlash"] - down["backlash"], j.backlash_rad, atol=1e-15)
    assert np.all((math.radians(0.01) <= j.backlash_rad) & (j.backlash_rad <= math.radians(0.03)))
    for name in ("compliance", "periodic", "eccentricity"):
        assert np.array_equal(up[name], down[name])
    # compliance: joints 2-5 deflect under gravity; joint 1 only when the base is tilted; joint 6 never
    comp_up, comp_tilted = up["compliance"], arm.error_terms(q, np.ones(6), g_tilted)["compliance"]
    assert np.all(np.abs(comp_up[1:5]) > math.radians(0.002)) and abs(comp_up[0]) < 1e-12 and comp_up[5] == 0
    assert abs(comp_tilted[0]) > 1e-6
    assert math.radians(0.05) < np.max(np.abs(comp_up)) < math.radians(1.0)
    # drive periodic error and eccentricity: a Fourier fit over each joint's turn finds the planted harmonics
    angles = np.linspace(0, 2 * math.pi, 72, endpoint=False)
    for k in range(6):
        per, ecc = [], []
        for a in angles:
            qk = q.copy()
            qk[k] = a
            terms = arm.error_terms(qk, np.ones(6), g_up)
            per.append(terms["periodic"][k])
            ecc.append(terms["eccentricity"][k])
        spectrum_p = np.abs(np.fft.rfft(per)) * 2 / len(angles)
        spectrum_e = np.abs(np.fft.rfft(ecc)) * 2 / len(angles)
        assert np.allclose(spectrum_p[1:3], j.periodic_amplitude_rad[k], rtol=1e-9)
        assert np.all(spectrum_p[3:] < 1e-12)
        assert math.isclose(spectrum_e[1], j.eccentricity_rad[k], rel_tol=1e-9) and np.all(spectrum_e[2:] < 1e-12)
        assert math.radians(0.005) <= min(j.periodic_amplitude_rad[k]) and max(j.periodic_amplitude_rad[k]) <= math.radians(0.015)


def test_session_encoder_readings_carry_the_planted_joint_errors(as_built):
    out, summary, plan = as_built
    with open(out / "truth" / "joints.csv") as fh:
        q_link = {int(r["id"]): np.array([float(r[f"q{k}"]) for k in range(1, 7)]) for r in csv.DictReader(fh)}
    session = load_session(out)
    noise = plan.arm_errors.joints.encoder_noise_rad
    raw, explained = [], []
    q_prev, direction = np.array(SEED_CONFIGS_RAD[0]), np.ones(6)
    gravity = _gravity_in_base(plan, 0)
    tilt_deg = math.degrees(math.asin(np.linalg.norm(gravity[:2]) / 9.81))
    assert 0.2 <= tilt_deg <= 0.6  # the start zone's floor is not level
    for c in session.captures:
        q = q_link[c.id]
        direction = _move_direction(q_prev, q, direction)
        q_prev = q
        d = c.joints_rad - q
        raw.append(d)
        explained.append(d - sum(plan.arm_errors.error_terms(q, direction, gravity).values()))
    raw, explained = np.array(raw), np.array(explained)
    # what remains after the planted terms is the encoder's white noise; the planted terms are far bigger
    assert np.sqrt(np.mean(explained**2)) < 1.4 * noise
    assert np.sqrt(np.mean(raw[:, 1:5] ** 2)) > 5 * noise
    # and the reported hand poses are off the truth like a real arm's
    t = summary.hand_error_translation_m
    assert 0.001 < np.median(t) < 0.012 and np.max(t) < 0.02


# --------------------------------------------------------------------------- the camera


def test_stated_camera_is_the_datasheet_and_the_true_one_is_off_by_the_planted_amounts(as_built):
    out, _, plan = as_built
    cam = load_session(out).camera
    assert (cam.fx, cam.fy, cam.cx, cam.cy, cam.depth_scale) == (612.4, 610.6, 314.3, 237.8, 0.001) and not cam.has_distortion
    s = plan.sensor
    cfg = SensorTruthConfig()
    for true, stated in ((s.fx, cam.fx), (s.fy, cam.fy)):
        assert cfg.focal_error_percent[0] <= abs(100 * (true / stated - 1)) <= cfg.focal_error_percent[1]
    for true, stated in ((s.cx, cam.cx), (s.cy, cam.cy)):
        assert cfg.principal_point_error_px[0] <= abs(true - stated) <= cfg.principal_point_error_px[1]
    assert cfg.radial_k1[0] <= abs(s.k1) <= cfg.radial_k1[1]
    assert cfg.depth_scale_error_percent[0] <= abs(100 * (s.depth_unit_m / cam.depth_scale - 1)) <= cfg.depth_scale_error_percent[1]
    planted = yaml.safe_load((out / "truth" / "sensor_errors.yaml").read_text())
    assert planted["as_built"]["fx"] == s.fx and 0.5 <= planted["misregistration_mm"] <= 1.0
    assert 0.08 <= planted["misregistration_deg"] <= 0.12


def _decoded_centres(rgb: np.ndarray) -> dict[str, np.ndarray]:
    """Decoded text -> centre pixel (diagonals' intersection, OpenCV pixel-centre convention)."""
    out = {}
    for r in zxingcpp.read_barcodes(rgb, formats=zxingcpp.BarcodeFormat.QRCode):
        if r.valid:
            p = r.position
            c = np.array([[q.x, q.y] for q in (p.top_left, p.top_right, p.bottom_right, p.bottom_left)], float) - 0.5
            d1, d2 = c[2] - c[0], c[3] - c[1]
            t = np.linalg.solve(np.column_stack([d1, -d2]), c[1] - c[0])[0]
            out[r.text] = c[0] + t * d1
    return out


def test_colour_images_follow_the_true_intrinsics_not_the_stated_ones(as_built):
    out, _, plan = as_built
    session, truth = load_session(out), load_truth(out)
    codes = {q.text: q.center_world for q in truth.qr_codes}
    err_stated, err_true = [], []
    for c in session.captures:
        for text, uv in _decoded_centres(session.read_color(c)).items():
            p_cam = transform_points(invert(truth.T_world_camera[c.id]), codes[text])
            err_stated.append(session.camera.project(p_cam[None])[0] - uv)
            err_true.append(plan.sensor.project(p_cam[None])[0] - uv)
    err_stated, err_true = np.array(err_stated), np.array(err_true)
    assert len(err_true) >= 8
    rms_true = float(np.sqrt(np.mean(np.sum(err_true**2, axis=1))))
    rms_stated = float(np.sqrt(np.mean(np.sum(err_stated**2, axis=1))))
    assert rms_true < 0.6, rms_true  # the true lens model explains where the codes are imaged
    assert rms_stated > 1.0 and rms_stated > 3 * rms_true, (rms_stated, rms_true)


def _true_depth(truth, sensor: TrueSensor, T_world_camera: np.ndarray, misregistered: bool) -> np.ndarray:
    import open3d as o3d

    mesh = o3d.t.geometry.TriangleMesh.from_legacy(o3d.io.read_triangle_mesh(str(truth.wall_ply)))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(mesh)
    T = T_world_camera @ (sensor.T_camera_depth if misregistered else np.eye(4))
    dirs = sensor.depth_rays().astype(np.float64) @ T[:3, :3].T
    rays = np.hstack([np.broadcast_to(T[:3, 3], dirs.shape), dirs]).astype(np.float32)
    return scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().reshape(sensor.height, sensor.width)


def test_depth_has_the_planted_scale_bias_and_is_seen_from_the_misregistered_frame(as_built):
    out, _, plan = as_built
    session, truth = load_session(out), load_truth(out)
    s = plan.sensor
    ratios, mean_with, mean_without = [], [], []
    for c in session.captures[:6]:
        measured = session.read_depth(c).astype(float) * session.camera.depth_scale
        z_mis = _true_depth(truth, s, truth.T_world_camera[c.id], True)
        z_plain = _true_depth(truth, s, truth.T_world_camera[c.id], False)
        ok = (measured > 0) & np.isfinite(z_mis) & np.isfinite(z_plain)
        ratios.append(np.median(measured[ok] / z_mis[ok]))
        rescaled = measured[ok] * s.depth_unit_m / session.camera.depth_scale
        mean_with.append(np.mean(rescaled - z_mis[ok]))
        mean_without.append(np.mean(rescaled - z_plain[ok]))
    expected = session.camera.depth_scale / s.depth_unit_m
    assert abs(np.median(ratios) - expected) < 4e-4, (np.median(ratios), expected)
    assert abs(expected - 1) > 0.0019
    # per capture, the mean depth offset is explained by the misregistered frame, not by the colour camera's
    rms_with, rms_without = np.sqrt(np.mean(np.square(mean_with))), np.sqrt(np.mean(np.square(mean_without)))
    assert rms_with < 0.5 * rms_without, (mean_with, mean_without)


def test_as_built_sensor_draws_are_seeded_and_in_range():
    stated = stated_camera("1280x720")
    a = as_built_sensor(stated, SensorTruthConfig(), np.random.default_rng(1))
    b = as_built_sensor(stated, SensorTruthConfig(), np.random.default_rng(1))
    assert a.describe() == b.describe()
    uv = np.array([[5.0, 7.0], [640.0, 360.0], [1270.0, 710.0]])
    xy = np.column_stack([(uv[:, 0] - a.cx) / a.fx, (uv[:, 1] - a.cy) / a.fy])
    assert np.allclose(a.distort(a.undistort(xy)), xy, atol=1e-12)  # both ways
    assert 0.3 < a.describe()["distortion_at_top_left_corner_px"] < 15


def test_cli_ideal_switch_simulates_the_old_world(tmp_path):
    from posegraph_map.cli import main

    scenario = tmp_path / "one-shot.yaml"
    scenario.write_text(yaml.safe_dump({**TINY, "captures": {"far_per_station": 1, "near_per_code": 0}}))
    assert main(["simulate", str(scenario), str(tmp_path / "ideal"), "--ideal", "--workers", "1"]) == 0
    arm = yaml.safe_load((tmp_path / "ideal" / "truth" / "arm_errors.yaml").read_text())
    sensor = yaml.safe_load((tmp_path / "ideal" / "truth" / "sensor_errors.yaml").read_text())
    assert arm["model"] == "ideal" and sensor["model"] == "ideal"
    assert sensor["as_built"]["fx"] == sensor["stated"]["fx"] and sensor["misregistration_mm"] == 0.0
    assert np.count_nonzero(arm["dh_error"]["alpha_deg"]) == 0  # the old world never touched a twist
    resolved = yaml.safe_load((tmp_path / "ideal" / "truth" / "scenario.yaml").read_text())
    assert resolved["scenario"]["ideal"] is True
