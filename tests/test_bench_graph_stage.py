"""benchmarks.graph_stage: the graph stage alone from a cached front-end, its outputs dumped and compared."""

from __future__ import annotations

import pickle

import numpy as np

from benchmarks.graph_stage import compare, main, measure


def test_the_stage_runs_from_its_cache_and_reproduces_its_own_outputs(tiny_session, tmp_path):
    root = tiny_session("s2", n_captures=5, n_stations=2, with_joints=True)
    cache, first, second = tmp_path / "cache", tmp_path / "a.pkl", tmp_path / "b.pkl"
    out = measure(root, cache, workers=1, dump=first)
    assert (cache / f"{root.name}.pkl").is_file()  # the front-end and ICP edges, for the next run
    assert out["captures"] == 5 and out["graph_stage_cpu_s"] > 0
    again = measure(root, cache, workers=1, cprofile_top=5, dump=second)
    assert any("solve_graph" in line for line in again["cprofile_top"])
    a, b = (pickle.loads(p.read_bytes()) for p in (first, second))
    assert set(a["graph"]["T_world_camera"]) == {str(c) for c in range(5)}
    # two stations without a registered pair: the calibrated graph is solved once more, with the map's covariances
    assert a["station_links"]["factors"] == [] and a["graph"]["covariances"] is True
    assert set(a["graph"]["cov_world_camera"]) == {str(c) for c in range(5)}
    assert compare(a, b) == []  # the same inputs, the same numbers
    assert main(["--compare", str(first), str(second)]) == 0


def test_compare_names_each_field_that_differs_with_its_largest_difference():
    before = {"x": np.array([1.0, 2.0]), "n": [1.0, 2.0], "s": "a", "nested": {"k": 1.0, "gone": 2}, "nan": np.array([np.nan])}
    after = {"x": np.array([1.0, 2.002]), "n": [1.0, 2.0], "s": "b", "nested": {"k": 1.5}, "nan": np.array([np.nan])}
    rows = {path: (d, r, note) for path, d, r, note in compare(before, after)}
    assert set(rows) == {"/x", "/s", "/nested/k", "/nested/gone"}
    assert np.isclose(rows["/x"][0], 0.002) and np.isclose(rows["/x"][1], 0.002 / 2.002)
    assert np.isclose(rows["/nested/k"][0], 0.5)
    assert rows["/nested/gone"][2] == "only in before"
