"""Candidate pairs: predicted frustum overlap, the k-nearest bound, speed at 1000 captures."""

from __future__ import annotations

import time

import numpy as np
import pytest

from posegraph_map.clouds import CloudConfig, PairsConfig, candidate_pairs, predicted_overlap
from posegraph_map.testing import D435_640, look_at
from posegraph_map.geometry import Ry, make_T


def _facing_wall(x: float, y: float, d: float = 0.8) -> np.ndarray:
    return look_at(np.array([x, y, d]), np.array([x, y, 0.0]))


def test_predicted_overlap_values():
    A = _facing_wall(0.0, 0.0)
    assert predicted_overlap(A, A, D435_640, 0.8, 0.8) == pytest.approx(1.0)
    # footprint at 0.8 m is ~0.83 m wide: a 0.415 m shift halves it
    half = predicted_overlap(A, _facing_wall(0.415, 0.0), D435_640, 0.8, 0.8)
    assert half == pytest.approx(0.5, abs=0.1)
    assert predicted_overlap(A, _facing_wall(2.0, 0.0), D435_640, 0.8, 0.8) == 0.0
    # a camera turned away (looking the other way) sees nothing of it
    away = A @ make_T(Ry(np.pi))
    assert predicted_overlap(A, away, D435_640, 0.8, 0.8) == 0.0
    # near inside far: the near footprint is wholly seen by the far camera
    near_in_far = predicted_overlap(_facing_wall(0, 0, 2.0), _facing_wall(0, 0, 0.5), D435_640, 2.0, 0.5)
    assert near_in_far == pytest.approx(1.0)
    # ...but not when the viewing depths disagree (depth consistency)
    assert predicted_overlap(A, A, D435_640, 0.8, 0.4, PairsConfig(depth_tolerance=0.1)) == 0.0
    assert predicted_overlap(A, A, D435_640, 0.8, 0.4, PairsConfig(depth_tolerance=1.2)) == pytest.approx(1.0)


def _grid_session(nx: int, ny: int, step_m: float, rng: np.random.Generator) -> dict[int, np.ndarray]:
    poses = {}
    k = 0
    for iy in range(ny):
        xs = range(nx) if iy % 2 == 0 else reversed(range(nx))  # serpentine capture order
        for ix in xs:
            x, y = ix * step_m + rng.normal(0, 0.01), iy * step_m + rng.normal(0, 0.01)
            poses[100 + k] = _facing_wall(x, y, 0.8 + rng.normal(0, 0.05))
            k += 1
    return poses


def test_candidate_pairs_small_grid():
    rng = np.random.default_rng(0)
    poses = _grid_session(5, 4, 0.25, rng)
    cfg = CloudConfig(pairs=PairsConfig(max_neighbours=3))
    pairs = candidate_pairs(poses, D435_640, cfg)
    ids = list(poses)
    order = {cid: k for k, cid in enumerate(ids)}
    assert all(order[i] < order[j] for i, j, _ in pairs)
    assert all(0.0 <= o <= 1.0 for _, _, o in pairs)
    kept = {(i, j) for i, j, _ in pairs}
    # every capture-order neighbour (0.25 m apart, large overlap) is in
    for a, b in zip(ids[:-1], ids[1:]):
        assert (a, b) in kept
    # nothing below the overlap threshold except sequential neighbours
    seq = set(zip(ids[:-1], ids[1:]))
    assert all(o >= cfg.pairs.min_overlap for i, j, o in pairs if (i, j) not in seq)
    # each capture proposes at most k: edges <= N * k + (N - 1)
    assert len(pairs) <= len(ids) * 3 + len(ids) - 1
    # the overlap agrees with the single-pair function
    i, j, o = pairs[0]
    assert o == pytest.approx(predicted_overlap(poses[i], poses[j], D435_640, 0.8, 0.8, cfg), abs=1e-9)
    # list input: ids are indices
    pairs_list = candidate_pairs(list(poses.values()), D435_640, cfg)
    assert [(ids[i], ids[j]) for i, j, _ in pairs_list] == [(i, j) for i, j, _ in pairs]


def test_candidate_pairs_uses_median_depth():
    A, B = _facing_wall(0.0, 0.0, 1.6), _facing_wall(0.7, 0.0, 1.6)
    # at the typical 0.8 m the footprints (0.83 m wide) barely touch; at 1.6 m they overlap
    assert candidate_pairs([A, B], D435_640, PairsConfig(min_sequential_overlap=0.2)) == []
    pairs = candidate_pairs([A, B], D435_640, PairsConfig(min_sequential_overlap=0.2), median_depth_m=[1.6, 1.6])
    assert len(pairs) == 1 and pairs[0][2] > 0.4


@pytest.mark.slow
def test_candidate_pairs_1000_captures_fast_and_linear():
    rng = np.random.default_rng(1)
    poses = _grid_session(40, 25, 0.15, rng)
    assert len(poses) == 1000
    t = time.perf_counter()
    pairs = candidate_pairs(poses, D435_640, CloudConfig())
    seconds = time.perf_counter() - t
    assert seconds < 5.0
    k = CloudConfig().pairs.max_neighbours
    assert 1000 * 2 < len(pairs) <= 1000 * k + 999
    partners = {cid: 0 for cid in poses}
    for i, j, _ in pairs:
        partners[i] += 1
        partners[j] += 1
    assert min(partners.values()) >= 2
