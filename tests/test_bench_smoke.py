"""The benchmark harness on a tiny simulated scan, every method and ablation: it cannot rot."""

from __future__ import annotations

import math
import time

import pytest

pytestmark = pytest.mark.slow

def _tiny_scenario(folder):
    """The paper wall with its 4 largest codes and 4 far shots at 640x480: 8 captures."""
    import yaml

    from posegraph_map.simulator.config import load_scenario

    cfg = load_scenario("paper")
    data = cfg.model_dump(mode="json")
    data["name"] = "bench-tiny"
    data["codes"] = [c for c in data["codes"] if c["size_mm"] >= 80]
    data["captures"]["far_per_station"] = 4
    data["imaging"]["resolution"] = "640x480"
    path = folder / "bench-tiny.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


@pytest.fixture(scope="module")
def tiny_session(tmp_path_factory):
    from benchmarks.sessions import ensure_session

    cache = tmp_path_factory.mktemp("bench-cache")
    return ensure_session(str(_tiny_scenario(cache)), cache, seed=0)


def test_sessions_are_cached(tiny_session):
    from benchmarks.sessions import MARKER, capture_count, ensure_session

    assert (tiny_session / MARKER).is_file()
    assert capture_count(tiny_session) >= 3
    t = time.perf_counter()
    again = ensure_session(str(tiny_session.parent / "bench-tiny.yaml"), tiny_session.parent, seed=0)
    assert again == tiny_session and time.perf_counter() - t < 1.0


def test_every_method_runs_and_is_scored(tiny_session, tmp_path):
    from benchmarks.baselines import ABLATIONS
    from benchmarks.harness import run_accuracy
    from benchmarks.point import measure_floor
    from benchmarks.report import write_report
    from benchmarks.opencv_handeye import ALL_METHODS

    acc = run_accuracy(tiny_session, workers=1)
    names = [r["method"] for r in acc["rows"]]
    expected = ["posegraph-map", "paper method", *(f"opencv-{m}" for m in ALL_METHODS), "open3d-multiway",
                *(f"posegraph-map {v}" for v in ABLATIONS.values())]
    assert names == expected
    rows = {r["method"]: r for r in acc["rows"]}
    for name in ("posegraph-map", "paper method", "open3d-multiway"):
        r = rows[name]
        assert r["codes_found"] >= 1, name
        assert 0 < r["qr_rmse_mm"] < 200, name
        assert 0 < r["map_p95_mm"] < 200, name
        assert r["seconds"] > 0
    for name in ("posegraph-map", "paper method"):  # (multiway's sliding cameras bend a least-squares gauge fit)
        r = rows[name]
        # the gauge is fitted to the cameras (least squares): their median error hardly grows
        assert 0 <= r["gauge_free_camera_median_mm"] <= 1.2 * r["camera_position_median_mm"] + 0.1, name
        assert 0 < r["gauge_free_map_p95_mm"] < 200, name
    # the paper's method keeps the nominal hand-eye; posegraph-map with it fixed must report the same error
    paper, fixed = rows["paper method"], rows["posegraph-map hand-eye fixed at nominal"]
    assert fixed["hand_eye_mm"] == pytest.approx(paper["hand_eye_mm"], abs=0.05)
    assert fixed["identifiable_hand_eye_mm"] == pytest.approx(paper["identifiable_hand_eye_mm"], abs=0.05)
    assert math.isfinite(paper["identifiable_hand_eye_mm"])
    # every OpenCV method either answered or says why not
    for m in ALL_METHODS:
        r = rows[f"opencv-{m}"]
        assert math.isfinite(r["hand_eye_mm"]) or r["error"]

    floor = measure_floor(tiny_session, workers=1)
    assert floor["captures"] == acc["captures"] and floor["floor_s"] > 0
    point = {"captures": acc["captures"], "target_captures": acc["captures"], "scenario": "paper", "total_s": 2 * floor["floor_s"],
             "timings_s": acc["refine_timings_s"], "floor": floor, "peak_rss_mb": 100.0, "self_mb": 1.0, "children_mb": 1.0,
             "stages": [], "process_wall_s": 1.0}
    results = {"meta": {"date_utc": "now", "commit": "x", "machine": "m", "python": "3", "opencv": "5", "open3d": "0",
                        "gtsam": "4", "options": {"quick": True, "seed": 0}},
               "accuracy": {"paper": acc}, "end_to_end": {**point, "scenario": "paper"}, "scaling": [point]}
    write_report(results, tmp_path / "BENCH.md", tmp_path / "docs" / "benchmarks")
    text = (tmp_path / "BENCH.md").read_text()
    assert "## Accuracy: `paper`" in text and "opencv-park" in text and "open3d-multiway" in text
    assert (tmp_path / "docs" / "benchmarks" / "accuracy-paper.png").is_file()
