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


def _wall_mesh_ply(path, arc_radius_m: float | None) -> None:
    """The synthetic two-station wall of tests/test_backend_stations.py as a triangle mesh (2 cm chords on the arc)."""
    import open3d as o3d

    from tests.test_backend_stations import WALL_Y_M

    s = np.r_[np.arange(-1.2, 0.0, 0.2), np.arange(0.0, 1.6, 0.02)]
    x, y = s.copy(), np.full_like(s, WALL_Y_M)
    if arc_radius_m is not None:
        t = s[s > 0] / arc_radius_m
        x[s > 0], y[s > 0] = arc_radius_m * np.sin(t), WALL_Y_M - arc_radius_m + arc_radius_m * np.cos(t)
    V = np.concatenate([np.stack([x, y, np.full_like(s, -0.5)], 1), np.stack([x, y, np.full_like(s, 1.7)], 1)])
    n = len(s)
    tris = [[k, k + n, k + 1] for k in range(n - 1)] + [[k + 1, k + n, k + n + 1] for k in range(n - 1)]
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(V), o3d.utility.Vector3iVector(np.array(tris, np.int32)))
    o3d.io.write_triangle_mesh(str(path), mesh)


@pytest.mark.parametrize("arc", [False, True])
def test_pair_information_sees_the_junctions_slide_only_where_the_true_wall_bends(tmp_path, arc):
    from benchmarks.station_diagnosis import pair_information_rows
    from posegraph_map.backend.stations import station_submaps
    from posegraph_map.config import PipelineConfig
    from posegraph_map.geometry import invert
    from tests.test_backend_stations import two_station_scene

    clouds, T_wc, T_wb, station_of = two_station_scene(arc)
    subs = station_submaps(clouds, T_wc, T_wb, station_of)
    _wall_mesh_ply(tmp_path / "wall.ply", 1.5 if arc else None)
    r = pair_information_rows(subs[0], subs[1], invert(T_wb[0]) @ T_wb[1], T_wb[0], tmp_path / "wall.ply", PipelineConfig())
    assert r["matches"] > 1000
    # the scene's normals are the true ones, smoothed over 7 cm: a fraction of a degree off (more at the junction)
    assert r["normal_error_a_deg"] < 0.5 and r["normal_error_b_deg"] < 0.5
    (v1, geo1, measured1, _), (v2, geo2, _, _) = r["weakest"]
    if arc:
        assert 0.2 < r["curved_fraction"] < 0.9
        assert geo1 > 1e3 and geo1 < geo2  # the junction's slide: weak but there
        assert measured1 == pytest.approx(geo1, rel=0.5)  # exact normals: what is measured is what the shape gives
    else:
        assert r["curved_fraction"] == 0.0
        assert geo1 < 1e-6 * geo2 + 1e-3 and geo2 < 1e-3  # the flat wall's slide and roll: nothing at all
        Q, _ = np.linalg.qr(np.column_stack([v1, v2]))
        for k in (1, 3):  # roll about the wall normal (base y), slide along the wall (base x)
            assert np.linalg.norm(Q.T @ np.eye(6)[k]) > 0.95
        assert measured1 > 100.0  # yet the normals' noise puts information there, which the noise model must take out
