"""backend.texture: photometric alignment of a flat station overlap, its conversions and its information."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from posegraph_map.backend.texture import (
    TextureConfig,
    WallPlane,
    _planar_warp,
    _warp_planar,
    ImageGrid,
    align_planar,
    capture_grey,
    combine_with_edge,
    planar_from_tangent,
    planar_from_transform,
    planar_jacobian,
    planar_to_transform,
    tangent_from_planar,
    texture_information,
    texture_pair,
)
from posegraph_map.geometry import invert, make_T, matrix_from_rotvec, se3_exp, se3_log, transform_points

# a wall in base a: y = 0.6 (into the wall), u along x, v along z
PLANE = WallPlane(np.array([0.1, 0.6, 0.4]), np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0]), np.array([0.0, -1.0, 0.0]))
T_A_B = make_T(matrix_from_rotvec(np.array([0.01, 0.02, -0.3])), np.array([1.3, 0.2, 0.01]))


def _field(seed: int, kind: str) -> np.ndarray:
    """Albedo on a 5 mm grid over u in [-0.3, 0.6], v in [-0.3, 1.5] (index [v, u])."""
    rng = np.random.default_rng(seed)
    if kind == "paint":
        f = cv2.GaussianBlur(rng.normal(0, 1, (360, 180)), (0, 0), 3.0)
        return 0.6 * (1 + 0.05 * f / f.std())
    if kind == "stripes":  # vertical streaks of random darkness: nothing changes along v
        f = cv2.GaussianBlur(rng.normal(0, 1, (1, 180)), (0, 0), 3.0)
        return np.tile(0.6 * (1 + 0.05 * f / f.std()), (360, 1))
    return np.full((360, 180), 0.6)


def _samples(albedo: np.ndarray, seed: int, gain: float, n: int = 5000, noise: float = 0.003):
    """(u, v) samples of the overlap (0.3 m x 1.2 m) with grey = gain * albedo + noise."""
    rng = np.random.default_rng(seed)
    uv = np.column_stack([rng.uniform(0.0, 0.3, n), rng.uniform(0.0, 1.2, n)])
    iu = np.clip(((uv[:, 0] + 0.3) / 0.005).astype(int), 0, 179)
    iv = np.clip(((uv[:, 1] + 0.3) / 0.005).astype(int), 0, 359)
    return uv, gain * albedo[iv, iu] + rng.normal(0, noise, n)


def _moved(uv: np.ndarray, correction) -> np.ndarray:
    """Where points appear when the estimate is off by the inverse of ``correction``."""
    T = invert(planar_to_transform(WallPlane(np.zeros(3), *np.eye(3)), np.asarray(correction)))
    return transform_points(T, np.column_stack([uv, np.zeros(len(uv))]))[:, :2]


PLANTED = np.array([-0.012, 0.007, -0.004])  # du, dv metres, roll radians: b must move by this


def test_alignment_recovers_a_planted_slide_and_roll():
    albedo = _field(0, "paint")
    a = _samples(albedo, 1, 1.0)
    uv_b, g_b = _samples(albedo, 2, 0.8)
    res = align_planar(a, (_moved(uv_b, PLANTED), g_b))
    assert res.accepted, res.reason
    assert res.rank == 3
    np.testing.assert_allclose(res.correction[:2], PLANTED[:2], atol=1e-3)
    assert abs(res.correction[2] - PLANTED[2]) < 1e-3
    assert np.all(res.sigmas < 0.01)
    assert res.correlation > 0.8


def test_textureless_overlap_is_refused():
    albedo = _field(0, "flat")
    res = align_planar(_samples(albedo, 1, 1.0), (_moved(_samples(albedo, 2, 0.8)[0], PLANTED), _samples(albedo, 2, 0.8)[1]))
    assert not res.accepted
    assert res.rank == 0 and not np.any(res.information)


def test_unrelated_paint_is_refused():
    """Two different walls (texture that does not match): the checks refuse instead of claiming a fit."""
    res = align_planar(_samples(_field(0, "paint"), 1, 1.0), _samples(_field(5, "paint"), 2, 1.0))
    assert not res.accepted


def test_vertical_seams_constrain_the_slide_but_not_the_height():
    albedo = _field(0, "stripes")
    a = _samples(albedo, 1, 1.0)
    uv_b, g_b = _samples(albedo, 2, 0.9)
    res = align_planar(a, (_moved(uv_b, [0.01, 0.0, 0.0]), g_b))
    assert res.accepted, res.reason
    assert np.isfinite(res.sigmas[0]) and not np.isfinite(res.sigmas[1])
    assert abs(res.correction[0] - 0.01) < 1.5e-3
    vals, vecs = np.linalg.eigh(res.information)
    assert vals[0] < 1e-6 * vals[-1]  # the vertical direction carries nothing
    assert abs(vecs[1, 0]) > 0.99


def test_planar_transform_round_trip():
    c = np.array([0.013, -0.021, 0.007])
    T = planar_to_transform(PLANE, c)
    np.testing.assert_allclose(planar_from_transform(PLANE, T), c, atol=1e-12)
    # an in-plane motion keeps the plane: the origin stays on it and the normal is unchanged
    assert abs((transform_points(T, PLANE.origin) - PLANE.origin) @ PLANE.n) < 1e-12
    np.testing.assert_allclose(T[:3, :3] @ PLANE.n, PLANE.n, atol=1e-12)
    # b's point moves by (du, dv) in the plane when dtheta = 0
    T0 = planar_to_transform(PLANE, np.array([0.01, 0.02, 0.0]))
    np.testing.assert_allclose(transform_points(T0, PLANE.origin) - PLANE.origin, 0.01 * PLANE.e_u + 0.02 * PLANE.e_v)


def test_tangent_planar_round_trip():
    c = np.array([0.004, -0.009, 0.003])
    xi = tangent_from_planar(PLANE, T_A_B, c)
    np.testing.assert_allclose(planar_from_tangent(PLANE, T_A_B, xi), c, atol=1e-12)
    np.testing.assert_allclose(T_A_B @ se3_exp(xi), planar_to_transform(PLANE, c) @ T_A_B, atol=1e-12)
    # the Jacobian agrees with the finite move
    np.testing.assert_allclose(planar_jacobian(PLANE, T_A_B) @ xi, c, atol=5e-5)  # second order: theta * du


def test_pixel_warp_round_trip():
    grid = ImageGrid(-0.2, 0.1, 0.01, (100, 50))
    c = np.array([0.012, -0.005, 0.02])
    np.testing.assert_allclose(_warp_planar(grid, _planar_warp(grid, c)), c, atol=1e-12)


def _flat_null_basis(T_a_b: np.ndarray) -> np.ndarray:
    """The three directions a flat overlap leaves free, in the tangent of T_a_b."""
    return np.column_stack([tangent_from_planar(PLANE, T_a_b, e) for e in np.eye(3)])


def test_information_only_in_the_free_directions():
    free = _flat_null_basis(T_A_B)
    H = texture_information(PLANE, T_A_B, np.diag([1e6, 2e6, 3e5]), free)
    vals, vecs = np.linalg.eigh(H)
    assert np.sum(vals > 1e-6 * vals.max()) == 3
    Q, _ = np.linalg.qr(free)
    constrained = vecs[:, vals > 1e-6 * vals.max()]
    np.testing.assert_allclose(Q @ (Q.T @ constrained), constrained, atol=1e-9)  # inside the free span
    # a direction the geometry constrains (distance to the wall) gets nothing
    toward = se3_log(invert(T_A_B) @ make_T(np.eye(3), 0.001 * PLANE.n) @ T_A_B)
    assert toward @ H @ toward < 1e-9 * vals.max() * 1e-6
    # with only the slide free, the texture's height and roll information is dropped
    H1 = texture_information(PLANE, T_A_B, np.diag([1e6, 2e6, 3e5]), free[:, :1])
    assert np.linalg.matrix_rank(H1, tol=1e-6 * np.abs(H1).max()) == 1


def _station_points(albedo, seed, gain, T_a_station):
    uv, g = _samples(albedo, seed, gain, n=6000)
    p_a = PLANE.origin + uv[:, :1] * PLANE.e_u + uv[:, 1:] * PLANE.e_v
    return transform_points(invert(T_a_station), p_a), g


@dataclasses.dataclass
class _Edge:  # the fields of backend.stations.StationEdge the texture step uses
    a: int
    b: int
    T_a_b: np.ndarray
    information: np.ndarray
    rank: int
    null_basis: np.ndarray


def test_texture_pair_fixes_the_free_directions_of_a_pair_factor():
    albedo = _field(3, "paint")
    sh_a = _station_points(albedo, 1, 1.0, np.eye(4))
    sh_b = _station_points(albedo, 2, 0.85, T_A_B)
    T_est = planar_to_transform(PLANE, np.array([0.015, -0.01, 0.006])) @ T_A_B  # off in the plane only
    free = _flat_null_basis(T_est)
    Q, _ = np.linalg.qr(free)
    H_geo = (np.eye(6) - Q @ Q.T) * 1e6
    edge = _Edge(0, 1, T_est, H_geo, 3, free)
    pair = texture_pair(sh_a, sh_b, T_est, free, TextureConfig(enabled=True))
    assert pair.alignment.accepted, pair.alignment.reason
    out = combine_with_edge(edge, pair)
    assert out.rank == 6 and out.null_basis.shape == (6, 0)
    err = planar_from_transform(PLANE, out.T_a_b @ invert(T_A_B))
    assert np.hypot(err[0], err[1]) < 1.5e-3 and abs(err[2]) < 2e-3
    before = planar_from_transform(PLANE, T_est @ invert(T_A_B))
    assert np.hypot(before[0], before[1]) > 0.015
    # out of plane nothing moved
    assert abs((transform_points(out.T_a_b @ invert(T_est), PLANE.origin) - PLANE.origin) @ PLANE.n) < 1e-6


def test_textureless_pair_leaves_the_factor_alone():
    albedo = _field(3, "flat")
    sh_a = _station_points(albedo, 1, 1.0, np.eye(4))
    sh_b = _station_points(albedo, 2, 0.85, T_A_B)
    free = _flat_null_basis(T_A_B)
    edge = _Edge(0, 1, T_A_B, np.zeros((6, 6)), 3, free)
    pair = texture_pair(sh_a, sh_b, T_A_B, free, TextureConfig(enabled=True))
    assert not pair.alignment.accepted
    assert combine_with_edge(edge, pair) is edge


def test_curved_overlap_without_a_flat_part_is_refused():
    rng = np.random.default_rng(0)
    phi, z = rng.uniform(0, np.pi, 400), rng.uniform(0, 0.3, 400)  # a half cylinder of 5 cm radius
    p = np.column_stack([0.05 * np.cos(phi), 0.6 + 0.05 * np.sin(phi), z])
    g = 0.5 + rng.normal(0, 0.01, len(p))
    pair = texture_pair((p, g), (p, g), np.eye(4), None, TextureConfig(enabled=True))
    assert not pair.alignment.accepted and not np.any(pair.information)


def test_capture_grey_removes_the_gain():
    rng = np.random.default_rng(1)
    rgb = rng.integers(80, 200, (500, 3)).astype(np.uint8)
    bright = np.clip(rgb.astype(float) * 1.2, 0, 255).astype(np.uint8)
    np.testing.assert_allclose(np.median(capture_grey(rgb)), 1.0, atol=1e-9)
    assert np.max(np.abs(capture_grey(rgb) - capture_grey(bright))) < 0.02


@pytest.mark.parametrize("bad", [0.0, -1.0])
def test_config_rejects_a_non_positive_pixel(bad):
    with pytest.raises(ValueError):
        TextureConfig(pixel_m=bad)


def test_station_hook_adds_texture_to_a_flat_pair_factor():
    """backend.stations.add_texture: capture clouds with their own gains, two stations, one flat pair factor."""
    from posegraph_map.backend.stations import StationEdge, add_texture
    from posegraph_map.clouds.prepare import PreparedCloud

    albedo = _field(4, "paint")
    T_world_base = {0: np.eye(4), 1: T_A_B}
    clouds, T_world_camera, station_of = {}, {}, {}
    for cid, (sid, gain) in enumerate([(0, 1.0), (0, 0.8), (1, 1.1), (1, 0.9)]):
        uv, g = _samples(albedo, 10 + cid, gain, n=3000)
        p_a = PLANE.origin + uv[:, :1] * PLANE.e_u + uv[:, 1:] * PLANE.e_v  # wall points in base 0 = world
        T_wc = make_T(matrix_from_rotvec(np.array([1.5, 0.1 * cid, 0.0])), np.array([0.1 * cid, -0.2, 0.4]))
        p_cam = transform_points(invert(T_wc), p_a)
        rgb = np.clip(np.column_stack([g, g, g]) * 200, 0, 255).astype(np.uint8)
        clouds[cid] = PreparedCloud(p_cam.astype(np.float32), np.tile([0, 0, -1.0], (len(p_cam), 1)).astype(np.float32), rgb)
        T_world_camera[cid] = T_wc
        station_of[cid] = sid
    T_est = planar_to_transform(PLANE, np.array([-0.02, 0.012, 0.004])) @ T_A_B
    free = _flat_null_basis(T_est)
    Q, _ = np.linalg.qr(free)
    edge = StationEdge(0, 1, T_est, (np.eye(6) - Q @ Q.T) * 1e6, 3, 0.3, 0.9, 0.002, False, free, PLANE.origin, 0.3)
    edges, reports = add_texture([edge], clouds, T_world_camera, T_world_base, station_of, TextureConfig(enabled=True))
    assert reports and reports[0]["accepted"], reports
    assert edges[0].rank == 6
    err = planar_from_transform(PLANE, edges[0].T_a_b @ invert(T_A_B))
    assert np.hypot(err[0], err[1]) < 2e-3 and abs(err[2]) < 3e-3
    # a pair the geometry already fixes in full is left alone
    full = dataclasses.replace(edge, rank=6, null_basis=np.zeros((6, 0)))
    same, rep = add_texture([full], clouds, T_world_camera, T_world_base, station_of, TextureConfig(enabled=True))
    assert same[0] is full and rep == []
