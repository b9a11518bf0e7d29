"""Candidate pairs: predicted frustum overlap, the k-nearest bound, speed at 1000 captures."""

from __future__ import annotations

import time

import numpy as np
import pytest

from posegraph_map.clouds import CloudConfig, PairsConfig, candidate_pairs, predicted_overlap
from posegraph_map.clouds.pairs import sparse_pairs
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
    k = CloudConfig().pairs.max_partners  # a spanning forest (<= 999 pairs) plus pairs within the cap
    assert 1000 * 1.5 < len(pairs) <= 1000 * k // 2 + 999
    partners = {cid: 0 for cid in poses}
    for i, j, _ in pairs:
        partners[i] += 1
        partners[j] += 1
    assert min(partners.values()) >= 2


def _components(pairs, nodes) -> set[frozenset]:
    parent = {k: k for k in nodes}

    def root(k):
        while parent[k] != k:
            k = parent[k]
        return k

    for i, j, *_ in pairs:
        parent[root(i)] = root(j)
    groups: dict = {}
    for k in nodes:
        groups.setdefault(root(k), set()).add(k)
    return {frozenset(g) for g in groups.values()}


def test_sparse_pairs_caps_partners_keeps_connectivity_and_prefers_overlap():
    rng = np.random.default_rng(3)
    nodes = list(range(40))
    # two dense clusters and a weak bridge: every capture has many partners
    pairs = [(i, j, float(rng.uniform(0.3, 0.9))) for i in range(20) for j in range(i + 1, 20)]
    pairs += [(i, j, float(rng.uniform(0.3, 0.9))) for i in range(20, 40) for j in range(i + 1, 40)]
    pairs.append((5, 33, 0.21))
    kept = sparse_pairs(pairs, 3)
    assert set(kept) <= set(pairs)
    assert _components(kept, nodes) == _components(pairs, nodes)  # the bridge stays
    assert (5, 33, 0.21) in kept
    degree = {k: 0 for k in nodes}
    for i, j, _ in kept:
        degree[i] += 1
        degree[j] += 1
    # only spanning-forest pairs may exceed the cap, and a forest adds at most N - 1 pairs
    assert len(kept) <= 40 * 3 // 2 + 39
    assert sum(d > 3 for d in degree.values()) <= 2
    # each capture's best partner is kept (it is a maximum spanning forest's pair or fits the cap first)
    for k in nodes:
        best = max((p for p in pairs if k in p[:2]), key=lambda p: p[2])
        assert best in kept
    # the result does not depend on the input's order; None keeps everything
    shuffled = [pairs[m] for m in rng.permutation(len(pairs))]
    assert sorted(sparse_pairs(shuffled, 3)) == sorted(kept)
    assert sorted(sparse_pairs(pairs, None)) == sorted(pairs)
    # a larger cap keeps a superset here
    assert set(kept) <= set(sparse_pairs(pairs, 5))


def test_candidate_pairs_max_partners_and_groups():
    rng = np.random.default_rng(4)
    poses = _grid_session(8, 6, 0.12, rng)  # dense: every capture sees many others
    ids = list(poses)
    full = candidate_pairs(poses, D435_640, PairsConfig(max_partners=None))
    capped = candidate_pairs(poses, D435_640, PairsConfig(max_partners=2))
    assert set(capped) < set(full) and len(capped) < 0.6 * len(full)
    assert _components(capped, ids) == _components(full, ids)
    # groups (stations): no pair across them, and the within-group pairs are those of each group alone
    groups = {cid: ("a" if k < 24 else "b") for k, cid in enumerate(ids)}
    grouped = candidate_pairs(poses, D435_640, PairsConfig(max_partners=None), groups=groups)
    assert grouped and all(groups[i] == groups[j] for i, j, _ in grouped)
    assert set(grouped) == {p for p in full if groups[p[0]] == groups[p[1]]}
