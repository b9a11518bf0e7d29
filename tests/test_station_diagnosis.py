"""benchmarks.station_diagnosis: per-station camera errors once the common length scale is fitted out."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.station_diagnosis import scale_free_station_errors
from posegraph_map.geometry import make_T, matrix_from_rotvec


def test_a_scaled_map_leaves_only_the_height_step_between_stations():
    rng = np.random.default_rng(3)
    T_wb = make_T(matrix_from_rotvec([0.0, 0.0, 0.4]), [1.0, -2.0, 0.1])  # the fixed base, anywhere in the world
    true, est, station_of = {}, {}, {}
    for cid in range(60):
        station = cid // 20
        p_base = np.array([1.6 * station + rng.uniform(-0.8, 0.8), rng.uniform(0.1, 0.4), rng.uniform(0.2, 1.4)])
        step = np.array([0.0, 0.0, 0.006 if station == 2 else 0.0])  # station 2 sits 6 mm high
        true[cid] = T_wb @ make_T(np.eye(3), p_base)
        est[cid] = T_wb @ make_T(np.eye(3), 1.003 * p_base + step)  # the map 0.3 % too large about the base
        station_of[cid] = station
    fit, per_station = scale_free_station_errors(est, true, T_wb, station_of)
    assert fit.removed_scale_percent == pytest.approx(0.3, abs=0.02)
    assert sorted(per_station) == [0, 1, 2] and all(n == 20 for _, n in per_station.values())
    z = {k: m[2] for k, (m, _) in per_station.items()}
    assert z[2] - z[0] == pytest.approx(6.0, abs=0.3) and z[1] - z[0] == pytest.approx(0.0, abs=0.3)
    for m, _ in per_station.values():
        assert np.all(np.abs(m[:2]) < 0.5)  # nothing left along the wall or into it
