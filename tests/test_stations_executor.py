"""The station submaps and pair registrations on an executor's forked workers: the same links as in this process."""

from __future__ import annotations

import numpy as np
import pytest

from posegraph_map.backend.stations import StationPairsConfig, link_stations
from posegraph_map.clouds.prepare import PreparedCloud
from posegraph_map.executors import LocalExecutor, RayExecutor, default_local_executor, ray_available
from posegraph_map.geometry import invert, make_T, matrix_from_rotvec, transform_points


def _arc_wall_scene(stations: int = 4, seed: int = 3):
    """Stations 1.1 m apart in front of a wall that curves (radius 2 m) beyond x = 0; each sees 2 m of it,
    its base estimate a few mm / mrad off the truth (the registration has something to correct)."""
    rng = np.random.default_rng(seed)
    clouds, T_wc, T_wb, station_of = {}, {}, {}, {}
    for k in range(stations):
        T_true = make_T(matrix_from_rotvec([0, 0, np.radians(1.5 * k)]), [1.1 * k - 1.5, 0.01 * k, 0.0])
        s = np.arange(1.1 * k - 2.5, 1.1 * k - 0.5, 0.012)
        z = np.arange(-0.4, 1.4, 0.012)
        S, Z = (a.ravel() for a in np.meshgrid(s, z))
        x, y, nx, ny = S.copy(), np.full_like(S, 0.6), np.zeros_like(S), np.full_like(S, -1.0)
        arc = S > 0
        t = S[arc] / 2.0
        x[arc], y[arc] = 2.0 * np.sin(t), 0.6 - 2.0 + 2.0 * np.cos(t)
        nx[arc], ny[arc] = -np.sin(t), -np.cos(t)
        P = np.stack([x, y, Z], axis=1) + rng.normal(0, 0.0007, (len(S), 3))
        N = np.stack([nx, ny, np.zeros_like(S)], axis=1)
        T_bw = invert(T_true)
        clouds[k] = PreparedCloud(transform_points(T_bw, P).astype(np.float32), (N @ T_bw[:3, :3].T).astype(np.float32))
        T_wb[k] = T_true @ make_T(matrix_from_rotvec(rng.normal(0, 0.002, 3)), rng.normal(0, 0.004, 3)) if k else T_true
        T_wc[k], station_of[k] = T_wb[k], k  # the "camera" is the base: the cloud is given in the base frame
    return clouds, T_wc, T_wb, station_of


class _Counting(LocalExecutor):
    """A local executor that forks even for a few items, and counts the items it was given."""

    def __init__(self) -> None:
        super().__init__(workers=2, min_parallel=1)
        self.items = 0

    def map(self, fn, items, chunksize=None, on_done=None, alongside=None):
        items = list(items)
        self.items += len(items)
        return super().map(fn, items, chunksize, on_done, alongside)


def test_forked_station_links_equal_the_serial_ones_bit_for_bit() -> None:
    clouds, T_wc, T_wb, station_of = _arc_wall_scene()
    cfg = StationPairsConfig()
    serial = link_stations(clouds, T_wc, T_wb, station_of, cfg)
    executor = _Counting()
    forked = link_stations(clouds, T_wc, T_wb, station_of, cfg, executor)
    assert len(serial.edges) >= 3  # the neighbours along the wall register
    assert executor.items == 4 + len(serial.overlaps)  # one task per station's submap, one per overlapping pair
    _assert_same_links(forked, serial)


def _assert_same_links(got, serial) -> None:
    assert got.overlaps == serial.overlaps
    assert [(e.a, e.b) for e in got.edges] == [(e.a, e.b) for e in serial.edges]
    for f, s in zip(got.edges, serial.edges):
        assert np.array_equal(f.T_a_b, s.T_a_b)
        assert np.array_equal(f.information, s.information)
        assert np.array_equal(f.null_basis, s.null_basis)
        assert (f.rank, f.fitness, f.inlier_rmse_m, f.global_registration) == (s.rank, s.fitness, s.inlier_rmse_m,
                                                                               s.global_registration)


class _CountingRay(RayExecutor):
    """A local Ray (started here, stopped by ``close``) that counts the items of each map."""

    def __init__(self, num_cpus: int) -> None:
        super().__init__(num_cpus=num_cpus)
        self.maps: list[int] = []

    def map(self, fn, items, chunksize=None, on_done=None, alongside=None):
        items = list(items)
        self.maps.append(len(items))
        return super().map(fn, items, chunksize, on_done, alongside)


@pytest.mark.skipif(not ray_available(), reason="ray is not installed (pip install 'posegraph-map[ray]')")
def test_station_links_on_a_local_ray_equal_the_serial_ones_bit_for_bit() -> None:
    clouds, T_wc, T_wb, station_of = _arc_wall_scene()
    cfg = StationPairsConfig()
    serial = link_stations(clouds, T_wc, T_wb, station_of, cfg)
    import ray

    assert not ray.is_initialized()  # a Ray this test starts and stops (the executors' tests stop theirs)
    assert default_local_executor(2).workers == 2
    executor = _CountingRay(num_cpus=2)
    try:
        on_ray = link_stations(clouds, T_wc, T_wb, station_of, cfg, executor)
        beside_ray = default_local_executor(2)  # what the graph stage and the report use without an executor
    finally:
        executor.close()
    assert not ray.is_initialized()
    assert beside_ray.workers == 1  # no fork beside a running Ray driver
    assert len(serial.edges) >= 3
    assert executor.maps == [4, len(serial.overlaps)]  # the submaps, then the pairs, each on Ray tasks
    _assert_same_links(on_ray, serial)


def test_graph_stage_without_an_executor_does_not_fork_beside_a_ray_driver(monkeypatch) -> None:
    """stages.graph (and the report) take their default executor from ``default_local_executor``: with a Ray driver
    running (here a stand-in module reporting itself initialised) it runs in this process and never forks."""
    import sys
    import types

    from posegraph_map import workers

    class _NoFork(workers.WorkerPool):
        def __init__(self, *a, **k):
            raise AssertionError("forked beside a Ray driver")

    monkeypatch.setitem(sys.modules, "ray", types.SimpleNamespace(is_initialized=lambda: True))
    monkeypatch.setattr("posegraph_map.executors.WorkerPool", _NoFork)
    clouds, T_wc, T_wb, station_of = _arc_wall_scene()
    cfg = StationPairsConfig()
    ex = default_local_executor(2)
    assert ex.workers == 1
    assert link_stations(clouds, T_wc, T_wb, station_of, cfg, ex).overlaps  # ran here
    monkeypatch.delitem(sys.modules, "ray")
    assert default_local_executor(2).workers == 2
