"""Codes decoded only where the arm alone holds the camera: found again, undecoded, in other views."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from posegraph_map.backend.bearing import find_code_patch, relocate_in_other_views
from posegraph_map.backend.graph import Landmark
from posegraph_map.datatypes import CameraIntrinsics, QRObservation
from posegraph_map.geometry import Rx, invert, make_T, transform_points

CAMERA = CameraIntrinsics(width=640, height=480, fx=600.0, fy=600.0, cx=319.5, cy=239.5)


def _wall_image(rng, codes_px: list[tuple[np.ndarray, float]]) -> np.ndarray:
    """Low-texture grey wall with square black/white module patterns (21 modules) centred at the given pixels."""
    img = 150 + rng.normal(0, 2.0, (CAMERA.height, CAMERA.width))
    for centre, size in codes_px:
        modules = rng.integers(0, 2, (21, 21)) * 230 + 10
        n = int(round(size))
        patch = np.kron(modules, np.ones((n // 21 + 1, n // 21 + 1)))[:n, :n]
        x0, y0 = int(round(centre[0] - n / 2)), int(round(centre[1] - n / 2))
        img[y0 - n // 6 : y0 + n + n // 6, x0 - n // 6 : x0 + n + n // 6] = 245  # quiet zone
        img[y0 : y0 + n, x0 : x0 + n] = patch
    return np.clip(img, 0, 255).astype(np.uint8)


def test_finds_the_code_patch_and_ignores_plain_wall_decoded_codes_and_wrong_sizes():
    rng = np.random.default_rng(1)
    target, other = np.array([300.0, 200.0]), np.array([345.0, 205.0])
    img = _wall_image(rng, [(target, 21.0), (other, 21.0)])
    found = find_code_patch(img, target + [6.0, -4.0], 40.0, 21.0)
    assert found is not None and np.linalg.norm(found - target) < 1.5
    # the neighbour is decoded in this image: masked, so the search next to it still finds the target
    quad = other + 10.5 * np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]])
    found = find_code_patch(img, (target + other) / 2, 40.0, 21.0, [quad])
    assert found is not None and np.linalg.norm(found - target) < 1.5
    assert find_code_patch(_wall_image(rng, []), target, 40.0, 21.0) is None  # plain wall: nothing
    assert find_code_patch(img, target, 40.0, 60.0) is None  # a 21 px patch is not a 60 px code


def test_a_code_seen_only_from_an_arm_held_near_shot_moves_to_where_a_far_view_sees_it():
    rng = np.random.default_rng(2)
    # wall y = 0.8 m as fused map points, every 3 mm
    u, v = np.meshgrid(np.arange(-0.4, 0.4, 0.003), np.arange(0.0, 0.6, 0.003))
    wall = np.c_[u.ravel(), np.full(u.size, 0.8), v.ravel()]
    p_true = np.array([0.05, 0.8, 0.3])
    looking = Rx(-np.pi / 2)  # camera z along world +y, towards the wall
    far = make_T(looking, np.array([0.0, 0.1, 0.3]))  # 0.7 m away: the 15 mm code is a 13 px square
    near = make_T(looking, np.array([0.05, 0.68, 0.3]))
    p_cam = transform_points(invert(far), p_true)
    uv = CAMERA.project(p_cam[None])[0]
    size_px = 0.015 * CAMERA.fx / p_cam[2]
    images = {2: _wall_image(rng, [(uv, size_px)])}
    quad_near = CAMERA.project(transform_points(invert(near), p_true + 0.0075 * np.array([[-1, 0, -1], [1, 0, -1], [1, 0, 1], [-1, 0, 1]])))
    obs = QRObservation(1, "CODE", quad_near, quad_near.mean(axis=0), np.array([0.0, 0.0, 1.0]), False,
                        p_camera=transform_points(invert(near), p_true), size_m=0.015)
    start = p_true + np.array([0.0, 0.0, 0.005])  # the near shot's camera is 5 mm off: so is the code
    lm = Landmark("CODE", "CODE", start.copy(), (0.004**2) * np.eye(3), 1, 0.015, [1])
    depth_lm = Landmark("D", "D", np.array([0.2, 0.8, 0.3]), (0.0015**2) * np.eye(3), 3, 0.05, [2, 3, 4])
    graph = SimpleNamespace(landmarks=[lm, depth_lm], T_world_camera={1: near, 2: far})
    read = lambda cid: images[cid]  # noqa: E731
    # the decoding capture has an ICP edge: it is held, nothing to do
    assert relocate_in_other_views(graph, [obs], wall, CAMERA, read, {1, 2}, {1, 2}, 0.004) == {}
    moved = relocate_in_other_views(graph, [obs], wall, CAMERA, read, {1, 2}, {2}, 0.004)
    assert {key: m.views for key, m in moved.items()} == {"CODE": 1}
    new = moved["CODE"].landmark
    assert np.array_equal(lm.p_world, start)  # the graph's landmark is left as it was
    assert np.linalg.norm(new.p_world - p_true) < 0.0015  # 1 px at 0.7 m is 1.2 mm
    assert np.sqrt(np.linalg.eigvalsh(new.cov_world)).min() >= 0.0015 - 1e-9  # no tighter than a depth landmark
    # an estimate far beyond its own sigma is not dragged onto whatever is seen near it
    lm.p_world, lm.cov_world = p_true + np.array([0.02, 0.0, 0.0]), (0.002**2) * np.eye(3)
    assert relocate_in_other_views(graph, [obs], wall, CAMERA, read, {1, 2}, {2}, 0.004) == {}
    assert np.allclose(lm.p_world, p_true + np.array([0.02, 0.0, 0.0]))
    # a view from another crawler station carries that station's error: not used when stations are given
    lm.p_world, lm.cov_world = start.copy(), (0.004**2) * np.eye(3)
    assert relocate_in_other_views(graph, [obs], wall, CAMERA, read, {1, 2}, {2}, 0.004, station_of={1: 0, 2: 1}) == {}
    assert relocate_in_other_views(graph, [obs], wall, CAMERA, read, {1, 2}, {2}, 0.004, station_of={1: 0, 2: 0})["CODE"].views == 1
