"""The benchmark's bookkeeping: memory sampler, stage timer, slope, targets, report and plots."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest
from PIL import Image

from benchmarks import report as rp
from benchmarks.monitor import MemorySampler, StageProgress, maxrss_mb
from benchmarks.plots import bar_chart, loglog_chart


def test_memory_sampler_sees_a_large_allocation():
    pytest.importorskip("psutil")
    with MemorySampler(interval_s=0.01) as mem:
        before = mem.rss_mb()
        block = np.ones(300 * 2**20 // 8)  # 300 MB, touched
        time.sleep(0.1)
        del block
    assert mem.peak_mb() - before > 250
    assert maxrss_mb()["self_mb"] > 250


def test_pss_counts_pages_a_forked_child_shares_once_where_the_rss_sum_counts_them_twice():
    pytest.importorskip("psutil")
    import multiprocessing
    import os

    if not os.path.exists("/proc/self/smaps_rollup"):
        pytest.skip("PSS needs Linux's /proc/PID/smaps_rollup")
    block = np.ones(200 * 2**20 // 8)  # 200 MB, touched before the fork: shared by the child
    ctx = multiprocessing.get_context("fork")
    stop = ctx.Event()
    child = ctx.Process(target=stop.wait, args=(10,))
    child.start()
    try:
        time.sleep(0.2)
        mem = MemorySampler()
        rss, pss = mem.rss_mb(), mem.pss_mb()
    finally:
        stop.set()
        child.join()
    del block
    assert rss - pss > 150  # the shared 200 MB: twice in the RSS sum, once in the PSS sum
    assert pss > 190


def test_stage_progress_times_each_stage():
    p = StageProgress()
    with p.stage("a", total=3) as advance:
        advance(1)
        time.sleep(0.05)
    with p.stage("b"):
        pass
    rows = p.table()
    assert [r["stage"] for r in rows] == ["a", "b"]
    assert rows[0]["seconds"] == pytest.approx(0.05, abs=0.04)
    assert rows[1]["seconds"] < 0.01


def test_loglog_slope_of_power_laws():
    n = [25, 100, 400, 1000]
    assert rp.loglog_slope(n, [0.3 * x for x in n]) == pytest.approx(1.0, abs=1e-9)
    assert rp.loglog_slope(n, [1e-3 * x**2 for x in n]) == pytest.approx(2.0, abs=1e-9)
    assert np.isnan(rp.loglog_slope([10], [1.0]))


def _row(method, family, qr, p95, he_mm, he_deg):
    return {"method": method, "family": family, "qr_rmse_mm": qr, "qr_median_mm": qr * 0.8, "qr_max_mm": qr * 2,
            "codes_found": 9, "codes_true": 10, "hand_eye_mm": he_mm, "hand_eye_deg": he_deg,
            "camera_position_median_mm": 3.0, "camera_rotation_median_deg": 0.2, "map_median_mm": p95 / 3,
            "map_p95_mm": p95, "merged_p95_mm": p95 * 1.1, "seconds": 5.0, "error": None, "detail": {}}


def _point(n, total):
    t = {"front_end_s": 0.6 * total, "icp_s": 0.1 * total, "graph_s": 0.1 * total, "fusion_s": 0.1 * total, "load_s": 0.1 * total}
    return {"captures": n, "target_captures": n, "scenario": "large", "total_s": total, "timings_s": t,
            "floor": {"floor_s": total / 4, "workers": 2}, "peak_rss_mb": 500 + n, "self_mb": 400, "children_mb": 300,
            "stages": [{"stage": "front-end", "seconds": 0.6 * total, "peak_rss_mb": 450.0}],
            "icp_edges": 2 * n, "process_wall_s": total + 2, "accuracy": {"posegraph_map": {"qr": {"rmse_mm": 1.0}}}}


def test_report_tables_targets_and_plots(tmp_path):
    rows = [
        _row("posegraph-map", "posegraph-map", 1.0, 4.0, 1.0, 0.1),
        _row("paper method", "paper", 6.0, 9.0, 7.0, 1.0),
        _row("opencv-park", "opencv", 4.0, 8.0, 3.0, 0.05),
    ]
    results = {
        "meta": {"date_utc": "now", "commit": "abc", "machine": "x86_64, 2 cores", "python": "3.11", "opencv": "5",
                 "open3d": "0.20", "gtsam": "4.3", "options": {"quick": False, "seed": 0}, "benchmark_wall_s": 60.0},
        "accuracy": {"paper": {"captures": 25, "stations": 1, "codes_true": 10, "qr_observations": 80, "icp_edges": 40, "rows": rows}},
        "end_to_end": {**_point(25, 12.0), "scenario": "paper"},
        "scaling": [_point(100, 40.0), _point(1000, 520.0), _point(25, 10.0)],
    }
    out = tmp_path / "BENCH.md"
    rp.write_report(results, out, tmp_path / "docs" / "benchmarks")
    text = out.read_text()
    assert "| **posegraph-map** | 1.00 | 2.0 | 9/10 |" in text
    targets = {r[0]: r[2] for r in rp._targets(results)}
    assert targets["paper: posegraph-map ≥ 3× more accurate than the paper's method in QR RMSE"] == "met"  # 6.0 / 1.0
    assert targets["paper: posegraph-map ≥ 3× more accurate than the paper's method in map p95"] == "**not met**"  # 9 / 4
    assert targets["paper: hand-eye error below every OpenCV method's"] == "**not met**"  # 0.1 deg > park's 0.05
    assert targets["paper: end to end under 20 s on 2 cores"] == "met"
    assert targets["1000 captures: end to end under 5 min"] == "**not met**"
    assert targets["time(1000) / time(100) ≤ 12"] == "**not met**"  # 13x
    assert "front-end takes 312.0 s (60%)" in text
    assert "total 1.08" in text  # least-squares log-log slope of 10, 40, 520 s at 25, 100, 1000 captures
    for name in ("accuracy-paper.png", "scaling-time.png", "scaling-memory.png"):
        img = Image.open(tmp_path / "docs" / "benchmarks" / name)
        assert img.size[0] == 900 and np.asarray(img).std() > 5  # drawn, not blank
        assert f"(docs/benchmarks/{name})" in text


def test_charts_skip_when_nothing_is_plottable(tmp_path):
    loglog_chart(tmp_path / "a.png", "t", "x", "y", {"s": ([1, 2], [float("nan"), 0.0])})
    bar_chart(tmp_path / "b.png", "t", "x", [("m", float("nan"))])
    assert not (tmp_path / "a.png").exists() and not (tmp_path / "b.png").exists()


def _seed_point(qr, z2_qr):
    ours = {**_row("posegraph-map", "posegraph-map", qr, 4.0, 1.0, 0.1), "gauge_free_qr_rmse_mm": qr,
            "gauge_free_camera_median_mm": 1.5, "identifiable_hand_eye_mm": 0.5, "identifiable_hand_eye_deg": 0.05,
            "gauge_free_map_p95_mm": 3.5, "scale_free_qr_rmse_mm": qr / 2, "scale_free_camera_median_mm": 1.0,
            "scale_free_map_p95_mm": 3.0, "scale_free_wall_within_10mm": 0.95, "removed_scale_percent": 0.2}
    paper = {**_row("paper method", "paper", 10.0, 9.0, 7.0, 1.0), "gauge_free_qr_rmse_mm": 10.0, "scale_free_qr_rmse_mm": 8.0}
    ident = {"qr_xyz": z2_qr, "cameras": {"position_xyz": [1.0, 1.0, 1.0], "rotation_xyz": [1.0, 1.0, 1.0]},
             "hand_eye": {"translation_xyz": [1.0, 2.0, 3.0], "rotation_xyz": [0.5, 0.5, 0.5]}}
    return {"captures": 25, "stations": 1, "codes_true": 10, "qr_observations": 80, "icp_edges": 40, "rows": [ours, paper],
            "sigma_consistency": {"identifiable": ident, "truth": ident,
                                  "scale_free": {**ident, "qr_xyz": [2 * v for v in z2_qr]}},
            "sensor_consider": {"parameters": {"depth_scale_error": 0.004}, "landmark_added_sigma_median_m": 0.002}}


def test_accuracy_only_rewrites_its_sections_and_keeps_every_other(tmp_path):
    out = tmp_path / "BENCH.md"
    out.write_text("# Benchmarks\n\nintro\n\n## Targets\n\nold targets\n\n## Accuracy: `paper`\n\nold paper\n\n"
                   "## End to end: x\n\nspeed owner's text\n\n## Multi-station mapping: `large`\n\nstations text\n")
    results = {"meta": {"date_utc": "now", "commit": "abc", "options": {"seed": 0, "extra_seeds": [1]}},
               "accuracy": {"paper": _seed_point(2.0, [1.0, 2.0, 3.0])},
               "accuracy_seeds": {"paper": {"1": _seed_point(4.0, [3.0, 2.0, 1.0])}}}
    rp.write_accuracy_sections(results, out, tmp_path / "docs")
    text = out.read_text()
    assert "old paper" not in text and "| **posegraph-map** | 2.00 |" in text
    for kept in ("intro", "old targets", "speed owner's text", "stations text"):
        assert text.count(kept) == 1
    assert text.index("## Accuracy: `paper`") < text.index("## Accuracy per seed") < text.index("## End to end")
    # per seed: both seeds and their mean (QR 3.00, 10 / 2 and 10 / 4 -> 3.8x, z2 2 / 2 / 2; scale-free QR 1.00 and
    # 2.00 -> 1.50, the paper's 8.00, 8 / 1 and 8 / 2 -> 6.0x; its z2 twice the identifiable one: 4 / 4 / 4)
    assert "| `paper` | **mean** | 3.00 | 3.00 | 1.50 | 10.00 / 8.00 | 3.8 / 6.0 | 1.50 / 1.00 |" in text
    assert "| `paper` | **mean** | identifiable | 2.00 / 2.00 / 2.00 |" in text
    assert "| `paper` | **mean** | scale-free | 4.00 / 4.00 / 4.00 |" in text
    assert "| 95.0 % | 0.200 |" in text
    assert "--accuracy-only --seeds 1" in text
    rp.write_accuracy_sections(results, out, tmp_path / "docs")  # idempotent
    assert out.read_text() == text


def test_a_per_seed_run_of_the_base_seed_replaces_its_row_and_the_sections_honesty_and_held_axes_print_as_held(tmp_path):
    out = tmp_path / "BENCH.md"
    results = {"meta": {"date_utc": "now", "commit": "abc", "options": {"seed": 0, "extra_seeds": [1]}},
               "accuracy": {"paper": _seed_point(2.0, [1.0, 2.0, 3.0])},
               "accuracy_seeds": {"paper": {"1": _seed_point(4.0, [3.0, 2.0, 1.0])}}}
    out.write_text("# Benchmarks\n")
    rp.write_accuracy_sections(results, out, tmp_path / "docs")  # the base run: every method, seed 0
    again = _seed_point(6.0, [0.5, 0.5, 0.5])
    again["sigma_consistency"]["identifiable"]["hand_eye"]["translation_xyz"] = [None, None, None]
    per_seed = {"meta": {"date_utc": "later", "commit": "def", "options": {"seed": 0, "extra_seeds": [0, 1], "seeds_only": True}},
                "accuracy": {}, "accuracy_seeds": {"paper": {"0": again, "1": _seed_point(4.0, [3.0, 2.0, 1.0])}}}
    rp.write_accuracy_sections(per_seed, out, tmp_path / "docs")
    text = out.read_text()
    section = text[text.index("## Accuracy: `paper`"):text.index("## Accuracy per seed")]
    assert "| **posegraph-map** | 2.00 |" in section  # the method table is kept ...
    assert "0.50 / 0.50 / 0.50" in section and "1.00 / 2.00 / 3.00" not in section  # ... its honesty is the new one
    assert section.count("Sigma consistency of posegraph-map") == 1 and "commit `def`" in section
    seeds = text[text.index("## Accuracy per seed"):]
    assert seeds.count("| `paper` | 0 |") == 3 and "| `paper` | 0 | 6.00 |" in seeds  # seed 0 once, the new point
    assert seeds.count("| `paper` | 0 | identifiable |") == 1 and seeds.count("| `paper` | 0 | scale-free |") == 1
    assert "held / held / held; 0.50 / 0.50 / 0.50" in seeds
    # the mean leaves a held axis out of the seeds that held it: translation (held, 1.0 -> 1.0, 2.0, 3.0)
    assert "| `paper` | **mean** | 5.00 |" in seeds and "1.00 / 2.00 / 3.00; 0.50 / 0.50 / 0.50" in seeds
    assert "--seeds 0,1 --seeds-only" in seeds
    rp.write_accuracy_sections(per_seed, out, tmp_path / "docs")  # idempotent
    assert out.read_text() == text


def test_seeds_only_runs_the_base_seed_too_when_it_is_listed(tmp_path, monkeypatch):
    from benchmarks import harness

    ran = []
    monkeypatch.setattr(harness, "ensure_session", lambda scenario, cache, seed, *a: tmp_path / f"{scenario}-{seed}")
    monkeypatch.setattr(harness, "capture_count", lambda folder: 1)
    monkeypatch.setattr(harness, "accuracy_point", lambda folder, json_path, opts, scenario="": ran.append(folder.name) or {})
    monkeypatch.setattr(rp, "write_accuracy_sections", lambda results, out, plots: None)
    monkeypatch.setattr(harness, "_meta", lambda opts: {"options": {}})
    opts = harness.BenchOptions(cache=tmp_path, accuracy_only=True, accuracy_scenarios=("paper",), extra_seeds=(0, 1),
                                seeds_only=True)
    results = harness.run_benchmark(opts)
    assert ran == ["paper-0", "paper-1"] and sorted(results["accuracy_seeds"]["paper"]) == ["0", "1"]
    ran.clear()
    results = harness.run_benchmark(dataclasses.replace(opts, seeds_only=False))  # the base seed once, with every method
    assert ran == ["paper-0", "paper-1"] and sorted(results["accuracy_seeds"]["paper"]) == ["1"]


def _profile_json(captures: int, wall: float, cpu: float, floor_wall: float, floor_cpu: float, fe: tuple) -> dict:
    return {
        "session": f"/s{captures}", "captures": captures, "executor": "local", "workers": 2,
        "floor": {"floor_s": floor_wall, "floor_cpu_s": floor_cpu}, "total_s": wall, "total_cpu_s": cpu,
        "peak_rss_mb": 900.0, "peak_pss_mb": 600.0, "load_avg_1min": [1.0, 2.0],
        "stages": [{"stage": "front-end", "seconds": fe[0], "cpu_s": fe[1]}, {"stage": "only big", "seconds": 1.0, "cpu_s": 1.0}],
    }


def test_scaling_ratio_divides_the_big_point_by_the_small_one_and_each_by_its_floor():
    from benchmarks.scaling_ratio import format_report, point_summary, ratios

    big = point_summary(_profile_json(1000, 300.0, 540.0, 60.0, 90.0, (120.0, 230.0)))
    small = point_summary(_profile_json(100, 25.0, 45.0, 6.0, 9.0, (10.0, 20.0)))
    assert big["x_floor_wall"] == pytest.approx(5.0) and big["x_floor_cpu"] == pytest.approx(6.0)
    r = ratios(big, small)
    assert r["run"] == pytest.approx((12.0, 12.0))
    assert r["front-end"] == pytest.approx((12.0, 11.5))
    small["stages"].pop("only big", None)
    assert "only big" not in ratios(big, small)  # a stage only one point has gives no ratio
    assert "time(1000) / time(100)" in format_report(big, small)


def test_a_held_hand_eye_translation_prints_as_held_not_as_a_met_zero_and_the_removed_translation_is_tabled(tmp_path):
    """Review items 3 and 4: where the held directions cover the translation it is not scored (NaN in the row,
    ``held`` in the cells, in the mean too); the norm of the held translation each frame removed is in its column."""
    out = tmp_path / "BENCH.md"
    points = {}
    for seed, removed in (("0", (4.9, 2.1)), ("1", (6.1, 3.0))):
        p = _seed_point(2.0, [1.0, 1.0, 1.0])
        p["rows"][0].update(identifiable_hand_eye_mm=float("nan"), held_hand_eye="translation",
                            gauge_free_removed_held_translation_mm=removed[0],
                            scale_free_removed_held_translation_mm=removed[1])
        points[seed] = p
    results = {"meta": {"date_utc": "now", "commit": "abc", "options": {"seed": 0, "extra_seeds": [0, 1], "seeds_only": True}},
               "accuracy": {}, "accuracy_seeds": {"degenerate": points}}
    rp.write_accuracy_sections(results, out, tmp_path / "docs")
    seeds = out.read_text()
    assert "| held / 0.050 (translation held) | 4.90 / 2.10 |" in seeds
    assert "| held / 0.050 (translation held) | 6.10 / 3.00 |" in seeds
    assert "| held / 0.050 (translation held) | 5.50 / 2.55 |" in seeds  # the mean row: held, and the removed mean
    assert "0.00 / 0.050" not in seeds and "nan" not in seeds
    # seeds that hold different sets: the mean of the translation says over how many seeds it is
    points["1"]["rows"][0].update(identifiable_hand_eye_mm=6.0, held_hand_eye="1 direction")
    rp.write_accuracy_sections(results, out, tmp_path / "docs")
    assert "| 6.00 / 0.050 (translation: mean of 1 of 2 seeds, the rest held) | 5.50 / 2.55 |" in out.read_text()
    # a scenario that holds nothing has no removed translation: a dash, and its hand-eye figure as before
    table = rp.accuracy_table([{**_seed_point(2.0, [1.0])["rows"][0]}])
    assert "| 0.50 |" in table
