"""The Recorder interface, the null recorder and the rerun recording read back with rerun's reader."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from posegraph_map.datatypes import CameraIntrinsics
from posegraph_map.geometry import make_T, matrix_from_quat_xyzw, matrix_from_rotvec
from posegraph_map.viz import NullRecorder, Recorder, make_recorder

INTRINSICS = CameraIntrinsics(width=160, height=120, fx=115.0, fy=114.0, cx=79.2, cy=59.6)


def _log_small_run(recorder: Recorder, n_captures: int = 3, seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    recorder.log_setup("synthetic", INTRINSICS, {0: np.eye(4), 1: make_T(t=[1.2, 0.0, 0.0])})
    for i in range(n_captures):
        T_world_hand = make_T(matrix_from_rotvec([0.0, 0.1 * i, 0.0]), [0.1 * i, 0.0, 0.5])
        T_world_camera = T_world_hand @ make_T(t=[0.0, 0.055, -0.065])
        color = rng.integers(0, 255, (INTRINSICS.height, INTRINSICS.width, 3), dtype=np.uint8)
        depth = rng.integers(500, 900, (INTRINSICS.height, INTRINSICS.width)).astype(np.uint16)
        quad = np.array([[10.0, 10.0], [40.0, 10.0], [40.0, 40.0], [10.0, 40.0]])
        recorder.log_capture(i, T_world_camera, T_world_hand, color, depth if i != 1 else None, 0.001, [("QR-A", quad)])
    recorder.log_landmarks(
        ["QR-A", "QR-B"], rng.normal(size=(2, 3)), np.stack([np.diag([1e-6, 4e-6, 9e-6])] * 2), rng.normal(size=(2, 3))
    )
    recorder.log_map("before", rng.normal(size=(500, 3)), rng.integers(0, 255, (500, 3), dtype=np.uint8))
    recorder.log_map("after", rng.normal(size=(500, 3)), rng.random((500, 3)))  # float colours in [0, 1]
    recorder.log_edges("icp", rng.normal(size=(6, 2, 3)), np.array([0.1, 0.5, 1.0, 2.0, 4.0, 9.0]),
                       np.array([0, 0, 0, 0, 1, 1], bool))
    recorder.log_optimizer([1000.0, 50.0, 12.0, 11.9], {"qr": [3.0, 1.2, 1.0, 1.0], "icp": [2.0, 1.1, 1.0, 1.0]})
    recorder.log_summary("# Run\n\n- captures: 3\n")
    recorder.close()


def _read_back(path: Path):
    from rerun.chunk import RrdReader

    store = RrdReader(path).store()
    schema = store.schema()
    entities = {str(e).lstrip("/") for e in schema.entity_paths()}
    timelines = {c.name for c in schema.index_columns()}
    return store, entities, timelines


def test_null_recorder_is_a_recorder_and_accepts_every_call():
    recorder = make_recorder("none")
    assert isinstance(recorder, NullRecorder)
    assert isinstance(recorder, Recorder)
    _log_small_run(recorder)  # nothing to check but that it raises nothing


def test_make_recorder_rejects_unknown_mode_and_save_without_path():
    with pytest.raises(ValueError, match="unknown recorder mode"):
        make_recorder("print")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="needs a path"):
        make_recorder("save", path=None)


def test_recording_has_expected_entities_and_timelines(tmp_path):
    path = tmp_path / "out" / "recording.rrd"
    recorder = make_recorder("save", path)
    assert isinstance(recorder, Recorder)
    _log_small_run(recorder)
    assert path.stat().st_size > 1000

    store, entities, timelines = _read_back(path)
    expected = {
        "world", "world/stations/0", "world/stations/1", "world/camera", "world/camera/image",
        "world/camera/image/depth", "world/camera/image/qr", "world/hand", "world/camera_path",
        "world/landmarks/estimate", "world/landmarks/sigma3", "world/landmarks/truth", "world/landmarks/error",
        "world/map/before", "world/map/after", "world/edges/icp/inliers", "world/edges/icp/outliers",
        "optimizer/log10_cost", "optimizer/residuals/qr", "optimizer/residuals/icp", "optimizer/cost_bars",
        "stats/codes_per_capture", "summary",
    }
    assert expected <= entities, expected - entities
    assert {"capture", "iteration"} <= timelines

    summary = store.summary()
    camera_rows = [line for line in summary.splitlines() if line.startswith("/world/camera rows=")]
    assert camera_rows and "rows=3" in camera_rows[0] and "capture" in camera_rows[0]
    depth_rows = sum(int(line.split("rows=")[1].split()[0]) for line in summary.splitlines()
                     if line.startswith("/world/camera/image/depth "))
    assert depth_rows == 2  # capture 1 had no depth


def test_pinhole_is_scaled_with_the_displayed_image(tmp_path):
    path = tmp_path / "recording.rrd"
    _log_small_run(make_recorder("save", path, image_scale=0.5))
    store, _, _ = _read_back(path)
    pinhole = None
    for chunk in store.stream():
        if chunk.entity_path == "/world/camera/image" and chunk.is_static:
            batch = chunk.to_record_batch()
            if "Pinhole:image_from_camera" in batch.schema.names:
                K_col_major = batch.column(batch.schema.names.index("Pinhole:image_from_camera")).to_pylist()[0]
                resolution = batch.column(batch.schema.names.index("Pinhole:resolution")).to_pylist()[0]
                pinhole = np.array(K_col_major).reshape(3, 3).T, np.ravel(resolution).tolist()
    assert pinhole is not None
    K, resolution = pinhole
    assert resolution == [80.0, 60.0]
    np.testing.assert_allclose(K[0, 0], 115.0 * 0.5, rtol=1e-6)
    np.testing.assert_allclose(K[1, 1], 114.0 * 0.5, rtol=1e-6)
    # rerun puts pixel centres at +0.5: OpenCV cx 79.2 -> (79.2 + 0.5) * 0.5
    np.testing.assert_allclose(K[0, 2], (79.2 + 0.5) * 0.5, rtol=1e-6)
    np.testing.assert_allclose(K[1, 2], (59.6 + 0.5) * 0.5, rtol=1e-6)


def test_two_recorders_in_one_process_write_two_files(tmp_path):
    a, b = make_recorder("save", tmp_path / "a.rrd"), make_recorder("save", tmp_path / "b.rrd")
    _log_small_run(a, n_captures=2, seed=1)
    _log_small_run(b, n_captures=4, seed=2)
    for name, rows in (("a.rrd", 2), ("b.rrd", 4)):
        store, entities, _ = _read_back(tmp_path / name)
        line = next(l for l in store.summary().splitlines() if l.startswith("/world/camera rows="))
        assert f"rows={rows}" in line


def test_log_capture_before_setup_and_mismatched_edges_raise(tmp_path):
    recorder = make_recorder("save", tmp_path / "r.rrd")
    with pytest.raises(RuntimeError, match="log_setup"):
        recorder.log_capture(0, np.eye(4), np.eye(4), np.zeros((4, 4, 3), np.uint8), None, 0.001, [])
    with pytest.raises(ValueError, match="2 segments, 3 residuals"):
        recorder.log_edges("qr", np.zeros((2, 2, 3)), np.zeros(3), np.zeros(3, bool))
    recorder.close()


def test_covariance_ellipsoids_are_three_sigma_along_the_eigenvectors():
    from posegraph_map.viz.rerun_recorder import covariance_ellipsoids

    R = matrix_from_rotvec([0.3, -0.2, 0.5])
    sigmas = np.array([0.001, 0.002, 0.004])
    cov = R @ np.diag(sigmas**2) @ R.T
    half, quats = covariance_ellipsoids(cov[None])
    order = np.argsort(half[0])
    np.testing.assert_allclose(half[0][order], 3.0 * sigmas, rtol=1e-9)
    R_axes = matrix_from_quat_xyzw(quats[0])
    assert np.linalg.det(R_axes) == pytest.approx(1.0, abs=1e-9)
    for axis, sigma in zip(R_axes.T, half[0] / 3.0):
        assert axis @ cov @ axis == pytest.approx(sigma**2, rel=1e-6)  # each axis is an eigenvector


def test_residual_colors_go_green_to_red():
    from posegraph_map.viz.rerun_recorder import residual_colors

    colors = residual_colors(np.array([0.0, 1.5, 3.0, 10.0]))
    np.testing.assert_array_equal(colors[0], [0, 255, 0])
    np.testing.assert_array_equal(colors[1], [255, 255, 0])
    np.testing.assert_array_equal(colors[2], [255, 0, 0])
    np.testing.assert_array_equal(colors[3], [255, 0, 0])


def test_large_map_is_downsampled(tmp_path):
    path = tmp_path / "r.rrd"
    recorder = make_recorder("save", path, max_map_points=1000)
    recorder.log_map("after", np.random.default_rng(0).normal(size=(5000, 3)), np.zeros((5000, 3), np.uint8))
    recorder.close()
    store, _, _ = _read_back(path)
    n = None
    for chunk in store.stream():
        if chunk.entity_path == "/world/map/after":
            batch = chunk.to_record_batch()
            n = len(np.array(batch.column(batch.schema.names.index("Points3D:positions")).to_pylist()[0]).reshape(-1, 3))
    assert n == 1000


def test_landmarks_without_truth_match_are_left_out_of_the_truth(tmp_path):
    path = tmp_path / "r.rrd"
    recorder = make_recorder("save", path)
    p = np.array([[0.0, 1.0, 1.0], [0.5, 1.0, 1.2], [1.0, 1.0, 0.8]])
    truth = p + 0.002
    truth[1] = np.nan  # a code the simulator does not know
    recorder.log_landmarks(["A", "B", "C"], p, np.tile(np.eye(3) * 1e-6, (3, 1, 1)), truth)
    recorder.close()
    store, _, _ = _read_back(path)
    counts = {}
    for chunk in store.stream():
        batch = chunk.to_record_batch()
        for entity, column in (("/world/landmarks/truth", "Points3D:positions"),
                               ("/world/landmarks/estimate", "Points3D:positions")):
            if chunk.entity_path == entity and column in batch.schema.names:
                counts[entity] = len(np.array(batch.column(batch.schema.names.index(column)).to_pylist()[0]).reshape(-1, 3))
    assert counts == {"/world/landmarks/truth": 2, "/world/landmarks/estimate": 3}
