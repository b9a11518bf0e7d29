"""Station submaps, overlap pairs, one factor per station pair, and what each pair determines."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from posegraph_map.backend.config import BackendConfig
from posegraph_map.backend.graph import station_pair_records
from posegraph_map.datatypes import Station as StationInput
from posegraph_map.backend.stations import (
    StationPairsConfig,
    determine_pairs,
    overlapping_pairs,
    pair_determination,
    register_station_pair,
    station_submaps,
    StationLinks,
)
from posegraph_map.clouds.prepare import PreparedCloud
from posegraph_map.geometry import invert, make_T, matrix_from_rotvec, se3_exp, se3_log, transform_points

WALL_Y_M = 0.6  # the wall is 0.6 m in front of the stations (world +y), z up


def wall_points(s_lo: float, s_hi: float, arc_radius_m: float | None, rng, step_m: float = 0.012):
    """World points and normals of a vertical wall: flat along x for s < 0, then (optionally) a concave arc."""
    s = np.arange(s_lo, s_hi, step_m)
    z = np.arange(-0.4, 1.6, step_m)
    S, Z = np.meshgrid(s, z)
    S, Z = S.ravel(), Z.ravel()
    x, y = S.copy(), np.full_like(S, WALL_Y_M)
    nx, ny = np.zeros_like(S), np.full_like(S, -1.0)
    if arc_radius_m is not None:
        on_arc = S > 0
        t = S[on_arc] / arc_radius_m
        x[on_arc] = arc_radius_m * np.sin(t)
        y[on_arc] = WALL_Y_M - arc_radius_m + arc_radius_m * np.cos(t)
        nx[on_arc], ny[on_arc] = -np.sin(t), -np.cos(t)
    P = np.stack([x, y, Z], axis=1) + rng.normal(0, 0.0007, (len(S), 3))
    N = np.stack([nx, ny, np.zeros_like(S)], axis=1)
    return P, N


def two_station_scene(arc: bool, seed: int = 0):
    """Stations 0 (fixed, at the origin) and 1 (1.2 m along x, yawed 2 deg); each sees its own 2 m of wall."""
    rng = np.random.default_rng(seed)
    T_w0 = np.eye(4)
    T_w1 = make_T(matrix_from_rotvec([0, 0, np.radians(2.0)]), [1.2, 0.02, 0.0])
    radius = 1.5 if arc else None
    clouds, T_wc, station_of = {}, {}, {}
    for cid, (T_wb, lo, hi) in enumerate(((T_w0, -1.0, 0.35), (T_w1, -0.35, 1.4))):
        P, N = wall_points(lo, hi, radius, rng)
        T_bw = invert(T_wb)
        clouds[cid] = PreparedCloud(transform_points(T_bw, P).astype(np.float32), (N @ T_bw[:3, :3].T).astype(np.float32))
        T_wc[cid] = T_wb  # the "camera" is the base here: the cloud is given in the base frame
        station_of[cid] = cid
    return clouds, T_wc, {0: T_w0, 1: T_w1}, station_of


def perturbed(T: np.ndarray, seed: int, t_m: float = 0.05, r_deg: float = 3.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    a, b = rng.normal(size=3), rng.normal(size=3)
    xi = np.concatenate([a / np.linalg.norm(a) * np.radians(r_deg), b / np.linalg.norm(b) * t_m])
    return T @ se3_exp(xi)


@pytest.mark.parametrize("arc, expected_rank", [(False, 3), (True, 5)])
def test_pair_factor_has_the_rank_the_shared_wall_constrains(arc, expected_rank):
    clouds, T_wc, T_wb, station_of = two_station_scene(arc)
    subs = station_submaps(clouds, T_wc, T_wb, station_of)
    T_true = invert(T_wb[0]) @ T_wb[1]
    edge = register_station_pair(subs[0], subs[1], perturbed(T_true, 1, 0.03, 1.5), 0.5)
    assert edge is not None
    assert edge.rank == expected_rank
    # in the constrained directions the registration recovers the truth from a 3 cm / 1.5 deg start
    err = se3_log(invert(T_true) @ edge.T_a_b)
    assert float(err @ edge.information @ err) < 50.0
    # the free directions: vertical shift always, and on a flat overlap also the slide along the wall
    Q, _ = np.linalg.qr(edge.null_basis)

    def in_null_space(k: int) -> bool:
        e = np.eye(6)[k]
        return bool(np.linalg.norm(Q @ (Q.T @ e)) > 0.95)

    assert in_null_space(5)  # z translation
    assert in_null_space(3) == (not arc)  # slide along the wall: free on a flat overlap, fixed by the junction
    assert not in_null_space(4)  # distance to the wall: always fixed


@pytest.mark.parametrize("seed", [4, 9])
def test_junction_fixes_the_slide_along_the_wall_from_a_far_start(seed):
    """A crawler's prior error: 5 cm in the floor plane, 3 deg of yaw, 1 deg tilts."""
    clouds, T_wc, T_wb, station_of = two_station_scene(True, seed=3)
    subs = station_submaps(clouds, T_wc, T_wb, station_of)
    T_true = invert(T_wb[0]) @ T_wb[1]
    rng = np.random.default_rng(seed)
    heading = rng.uniform(0, 2 * np.pi)
    xi = np.array([np.radians(1.0) * rng.choice([-1, 1]), np.radians(1.0) * rng.choice([-1, 1]),
                   np.radians(3.0) * rng.choice([-1, 1]), 0.05 * np.cos(heading), 0.05 * np.sin(heading), 0.01])
    edge = register_station_pair(subs[0], subs[1], T_true @ se3_exp(xi), 0.5)
    assert edge is not None and edge.rank == 5
    err = se3_log(invert(T_true) @ edge.T_a_b)
    assert abs(err[3]) < 0.003  # slide along the wall (base x)
    assert abs(err[4]) < 0.002  # distance to the wall
    assert np.all(np.abs(err[:3]) < 0.002)  # rotations


def test_overlap_pairs_found_from_wall_footprints_despite_prior_error():
    clouds, T_wc, T_wb, station_of = two_station_scene(True)
    subs = station_submaps(clouds, T_wc, T_wb, station_of)
    off = {0: T_wb[0], 1: perturbed(T_wb[1], 5, 0.05, 3.0)}
    pairs = overlapping_pairs(subs, off)
    assert [(a, b) for a, b, _ in pairs] == [(0, 1)]
    assert 1.0 < pairs[0][2] < 2.5  # 0.7 m of shared wall, 2 m high, plus the search radius
    # the same stations facing walls that do not meet: no pair, however close the cameras are
    far = {0: T_wb[0], 1: T_wb[0] @ make_T(np.eye(3), [0.0, 0.0, 0.0]) @ make_T(np.eye(3), [3.5, 0.0, 0.0])}
    clouds2 = dict(clouds)
    assert overlapping_pairs(station_submaps(clouds2, {0: far[0], 1: far[1]}, far, station_of), far) == []


def test_pair_factor_between_stations_is_zero_at_the_truth_in_either_order():
    T_w0 = make_T(matrix_from_rotvec([0.01, -0.02, 0.3]), [0.1, 0.2, 0.0])
    T_w1 = make_T(matrix_from_rotvec([0.0, 0.02, -0.2]), [1.5, 0.3, 0.05])
    T_01 = invert(T_w0) @ T_w1
    info = np.diag([1e4, 1e4, 1e4, 1e6, 0.0, 1e6])
    cfg = BackendConfig()

    class E:
        def __init__(self, a, b, T, H):
            self.a, self.b, self.T_a_b, self.information, self.rank = a, b, T, H, 5

    for fixed in (0, 1):
        stations = {0: StationInput(0, T_w0, 0.0 if fixed == 0 else 0.05, 0.0 if fixed == 0 else 0.03),
                    1: StationInput(1, T_w1, 0.0 if fixed == 1 else 0.05, 0.0 if fixed == 1 else 0.03)}
        (rec,) = station_pair_records([E(0, 1, T_01, info)], stations, cfg)
        moving = 1 - fixed
        v = gtsam.Values()
        v.insert(gtsam.symbol("s", moving), gtsam.Pose3(T_w1 if moving == 1 else T_w0))
        assert rec.factor.error(v) < 1e-12
        # moved along the unconstrained direction (y of base 1 = the zero-information axis): no cost
        step = np.zeros(6)
        step[4] = 0.01
        T_moved = T_w1 @ se3_exp(step)
        v2 = gtsam.Values()
        if moving == 1:
            v2.insert(gtsam.symbol("s", 1), gtsam.Pose3(T_moved))
        else:  # move station 0 so that the relative pose changes the same way
            v2.insert(gtsam.symbol("s", 0), gtsam.Pose3(T_w0 @ T_01 @ se3_exp(step) @ invert(T_01) @ invert(T_01) @ T_01))
        if moving == 1:
            assert rec.factor.error(v2) < 1e-6
        # moved along the wall (x): costs
        step = np.zeros(6)
        step[3] = 0.01
        v3 = gtsam.Values()
        v3.insert(gtsam.symbol("s", moving), gtsam.Pose3((T_w1 @ se3_exp(step)) if moving == 1 else (T_w0 @ se3_exp(step))))
        assert rec.factor.error(v3) > 1.0


def test_determination_names_the_free_slide_and_shared_codes_fix_it():
    clouds, T_wc, T_wb, station_of = two_station_scene(False)
    subs = station_submaps(clouds, T_wc, T_wb, station_of)
    T_true = invert(T_wb[0]) @ T_wb[1]
    edge = register_station_pair(subs[0], subs[1], T_true, 0.5)
    d = pair_determination(0, 1, T_wb, edge, 0.5, {})
    assert "slide along the wall (base x)" in d.undetermined
    assert "vertical shift (base z)" in d.undetermined
    codes = {"A": np.array([0.2, WALL_Y_M, -0.2]), "B": np.array([0.3, WALL_Y_M, 1.4])}
    d2 = pair_determination(0, 1, T_wb, edge, 0.5, codes)
    assert d2.undetermined == []
    # the advice is given where something is free, and names the pair and the place
    links = StationLinks([edge], [(0, 1, 0.5)])

    class LM:
        def __init__(self, key, p, cids):
            self.key, self.p_world, self.capture_ids, self.weakly_determined = key, p, cids, False

    determine_pairs(links, T_wb, [LM("A", codes["A"], [0])], station_of)
    assert links.advice and "stations 0-1" in links.advice[0] and "slide along the wall" in links.advice[0]
    determine_pairs(links, T_wb, [LM(k, p, [0, 1]) for k, p in codes.items()], station_of)
    assert links.advice == []


def test_register_refuses_a_pair_without_shared_wall():
    clouds, T_wc, T_wb, station_of = two_station_scene(False)
    subs = station_submaps(clouds, T_wc, T_wb, station_of)
    T_apart = invert(T_wb[0]) @ T_wb[1] @ make_T(np.eye(3), [3.0, 0, 0])
    assert register_station_pair(subs[0], subs[1], T_apart, 0.0, StationPairsConfig()) is None


def test_consecutive_stations_without_shared_wall_get_advice():
    T_wb = {0: np.eye(4), 1: make_T(np.eye(3), [2.0, 0.0, 0.0])}
    links = StationLinks([], [])
    determine_pairs(links, T_wb, [], {0: 0, 1: 1})
    (pair,) = links.pairs
    assert len(pair.undetermined) == 6 and pair.geometry_rank == 0
    assert links.advice and "share no wall" in links.advice[0]


def test_the_station_beyond_a_neighbour_is_no_pair():
    """Three stations along a flat wall: 0 and 2 share a 5 cm sliver, far less than either shares with 1."""
    rng = np.random.default_rng(2)
    T_wb = {k: make_T(np.eye(3), [1.2 * k, 0.0, 0.0]) for k in range(3)}
    clouds, T_wc, station_of = {}, {}, {}
    for k, (lo, hi) in enumerate(((-0.8, 1.25), (0.5, 2.1), (1.2, 3.2))):
        P, N = wall_points(lo, hi, None, rng, step_m=0.02)
        T_bw = invert(T_wb[k])
        clouds[k] = PreparedCloud(transform_points(T_bw, P).astype(np.float32), (N @ T_bw[:3, :3].T).astype(np.float32))
        T_wc[k], station_of[k] = T_wb[k], k
    subs = station_submaps(clouds, T_wc, T_wb, station_of)
    loose = StationPairsConfig(min_overlap_fraction=0.0)
    assert (0, 2) in [(a, b) for a, b, _ in overlapping_pairs(subs, T_wb, loose)]  # the sliver is found ...
    assert [(a, b) for a, b, _ in overlapping_pairs(subs, T_wb)] == [(0, 1), (1, 2)]  # ... and is no pair


def _with_noisy_normals(clouds: dict, degrees: float, seed: int) -> dict:
    """The captures' normals tilted by Gaussian noise (per axis, radians from ``degrees``), as real normals are."""
    rng = np.random.default_rng(seed)
    out = {}
    for cid, c in clouds.items():
        n = c.normals.astype(np.float64)
        e = rng.normal(0, np.radians(degrees), n.shape)
        e -= np.einsum("ij,ij->i", e, n)[:, None] * n
        n = n + e
        out[cid] = PreparedCloud(c.points, (n / np.linalg.norm(n, axis=1, keepdims=True)).astype(np.float32))
    return out


@pytest.mark.parametrize("arc, expected_rank", [(False, 3), (True, 5)])
def test_noisy_normals_neither_hide_the_junctions_slide_nor_fake_one(arc, expected_rank):
    """5 deg of normal noise on every capture: the submap's smoothed normals and the subtracted noise information
    keep the junction's slide honestly, and on a flat wall add nothing (nor the vertical shift anywhere)."""
    clouds, T_wc, T_wb, station_of = two_station_scene(arc)
    subs = station_submaps(_with_noisy_normals(clouds, 5.0, 7), T_wc, T_wb, station_of)
    T_true = invert(T_wb[0]) @ T_wb[1]
    edge = register_station_pair(subs[0], subs[1], perturbed(T_true, 2, 0.02, 1.0), 0.5)
    assert edge is not None and edge.rank == expected_rank
    err = se3_log(invert(T_true) @ edge.T_a_b)
    assert float(err @ edge.information @ err) < 3.0 * expected_rank
    Q, _ = np.linalg.qr(edge.null_basis)
    assert np.linalg.norm(Q.T @ np.eye(6)[5]) > 0.95  # the vertical shift is never claimed
    # the submap's normals are smoothed: far closer to the wall's than the captures' 5 deg
    true_n = station_submaps(clouds, T_wc, T_wb, station_of)[0].cloud.normals.astype(np.float64)
    cos = np.abs(np.einsum("ij,ij->i", true_n, subs[0].cloud.normals.astype(np.float64)))
    assert np.degrees(np.median(np.arccos(np.clip(cos, 0, 1)))) < 1.5


def test_a_global_registration_beyond_the_priors_reach_is_not_taken():
    """FPFH + RANSAC on repeated panels can fit another panel metres away (five_station's pair 3-4, whose sparse far
    view kept every fitness below 0.6): a better fit is taken only where the prior allows it."""
    from posegraph_map.backend.stations import take_global_registration

    cfg = StationPairsConfig()
    T0 = make_T(matrix_from_rotvec([0, 0, 0.3]), [1.2, 0.1, 0.0])
    near = T0 @ make_T(matrix_from_rotvec([0, 0, np.radians(2.0)]), [0.08, 0.0, 0.0])
    panel_away = T0 @ make_T(matrix_from_rotvec([0, 0, np.radians(150.0)]), [3.0, 0.0, 0.0])
    assert take_global_registration(0.4, 0.7, T0, near, cfg)
    assert not take_global_registration(0.4, 0.7, T0, panel_away, cfg)
    assert not take_global_registration(0.4, 0.42, T0, near, cfg)  # not better enough
    turned = T0 @ make_T(matrix_from_rotvec([0, 0, 0.2]), [0.0, 0.0, 0.0])  # 11 deg > the 0.1 rad gate
    assert not take_global_registration(0.4, 0.9, T0, turned, cfg)


def test_in_plane_directions_slide_a_plane_within_itself():
    from posegraph_map.backend.stations import in_plane_directions, overlap_plane

    rng = np.random.default_rng(11)
    n = np.array([0.3, -0.9, 0.1])
    n /= np.linalg.norm(n)
    c = np.array([0.8, 0.6, 0.5])
    u = np.cross(n, [0, 0, 1.0])
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    P = c + rng.uniform(-0.5, 0.5, (400, 1)) * u + rng.uniform(-0.5, 0.5, (400, 1)) * v
    n_fit, c_fit, rms = overlap_plane(P + rng.normal(0, 0.001, P.shape))
    assert abs(abs(n_fit @ n) - 1) < 1e-4 and rms == pytest.approx(0.001, rel=0.2)
    F = in_plane_directions(n, c)
    assert np.linalg.matrix_rank(F) == 3
    for xi, leaves in [(f, False) for f in F.T] + [(np.r_[np.zeros(3), n], True)]:
        off = np.abs((transform_points(se3_exp(1e-3 * xi), P) - c) @ n).max()
        if leaves:  # the shift along the normal leaves the plane
            assert off > 0.9e-3
        else:
            assert off < 1e-6  # second order only


def _rippled(clouds: dict, amplitude_m: float, wavelength_m: float, T_wb: dict, station_of: dict) -> dict:
    """The wall (y = WALL_Y_M) given a vertical ripple along x of ``amplitude_m``: what a submap's shape error looks like."""
    out = {}
    for cid, c in clouds.items():
        T = T_wb[station_of[cid]]
        P = transform_points(T, c.points.astype(np.float64))
        k = 2 * np.pi / wavelength_m
        P[:, 1] += amplitude_m * np.sin(k * P[:, 0])
        N = np.stack([-amplitude_m * k * np.cos(k * P[:, 0]), -np.ones(len(P)), np.zeros(len(P))], axis=1)
        N /= np.linalg.norm(N, axis=1, keepdims=True)
        T_bw = invert(T)
        out[cid] = PreparedCloud(transform_points(T_bw, P).astype(np.float32), (N @ T_bw[:3, :3].T).astype(np.float32))
    return out


def test_a_flat_overlap_never_claims_the_slide_a_millimetre_ripple_suggests():
    """Corrugation of 1 mm on a flat wall (within a submap's shape error) is no junction: the slide, the vertical
    shift and the roll about the wall normal stay free (rank 3); without the flatness check they are claimed."""
    clouds, T_wc, T_wb, station_of = two_station_scene(False)
    subs = station_submaps(_rippled(clouds, 0.001, 0.25, T_wb, station_of), T_wc, T_wb, station_of)
    T_true = invert(T_wb[0]) @ T_wb[1]
    start = perturbed(T_true, 2, 0.01, 0.5)
    edge = register_station_pair(subs[0], subs[1], start, 0.5)
    assert edge is not None and edge.rank == 3
    Q, _ = np.linalg.qr(edge.null_basis)
    for k in (1, 3, 5):  # roll about the wall normal (base y), slide (x), vertical shift (z)
        assert np.linalg.norm(Q.T @ np.eye(6)[k]) > 0.95
    unchecked = register_station_pair(subs[0], subs[1], start, 0.5, StationPairsConfig(planar_overlap_rms_m=0.0))
    assert unchecked is not None and unchecked.rank > 3


def test_voxel_merge_is_bit_for_bit_the_row_unique_and_add_at_computation():
    """The integer-code grouping and bincount sums (backend.stations._voxel_merge) against the plain definition."""
    from posegraph_map.backend.stations import _voxel_merge

    rng = np.random.default_rng(11)
    for n in (0, 1, 7, 5000):
        pts = rng.uniform(-2.0, 2.0, (n, 3)) * [1.0, 0.05, 1.0]
        nrm, w = rng.normal(size=(n, 3)), rng.uniform(0.1, 3.0, n)
        col = rng.integers(0, 256, (n, 3), dtype=np.uint8)
        keys = np.floor(pts / 0.01).astype(np.int64)
        _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
        inverse = inverse.ravel()
        W, P, N, C = np.zeros(len(counts)), np.zeros((len(counts), 3)), np.zeros((len(counts), 3)), np.zeros((len(counts), 3))
        np.add.at(W, inverse, w)
        np.add.at(P, inverse, pts * w[:, None])
        np.add.at(N, inverse, nrm * w[:, None])
        np.add.at(C, inverse, col.astype(np.float64) * w[:, None])
        P /= W[:, None]
        N /= np.maximum(np.linalg.norm(N, axis=1, keepdims=True), 1e-12)
        got = _voxel_merge(pts, nrm, col, 0.01, w)
        for a, b in zip(got, (P, N, (C / W[:, None]).astype(np.uint8))):
            assert a.shape == b.shape and np.array_equal(a, b)
