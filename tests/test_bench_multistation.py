"""The multi-station section of BENCHMARKS.md: table from results, replaced between its markers only."""

from __future__ import annotations

from benchmarks.multistation import BEGIN, END, table, write_section


def _row(method: str, qr: float) -> dict:
    return {"method": method, "qr_rmse_mm": qr, "gauge_free_qr_rmse_mm": qr * 0.9, "camera_position_median_mm": 3.0,
            "gauge_free_camera_median_mm": 2.5, "map_p95_mm": 7.0, "gauge_free_map_p95_mm": 6.0,
            "gauge_free_wall_within_10mm": 0.93, "codes_found": 40, "codes_true": 44}


def _result(scenario: str) -> dict:
    return {"scenario": scenario, "seed": 0, "captures": 205, "stations": 8, "resolution": "1280x720", "seconds": 80.0,
            "load_average": [1.0, 2.0], "rows": [_row("posegraph-map", 4.0), _row("paper method", 30.0)],
            "station_links": {"factors": [{"stations": [0, 1]}], "pairs": [{"stations": [0, 1], "undetermined": ["vertical shift (base z)"]}]},
            "advice": ["stations 0-1: vertical shift (base z) undetermined"], "station_nees": {"nees_mean": 5.5},
            "undetermined_warnings": []}


def test_table_gives_every_method_and_the_verdicts():
    text = table([_result("large"), _result("large_flat")])
    assert text.startswith(BEGIN) and text.endswith(END)
    assert "| **posegraph-map** | 4.00 | 3.60 |" in text
    assert "0-1: vertical shift (base z)" in text
    # targets only for `large`: 3.60 mm met, 27.00 / 3.60 = 7.5x met, 80 s met
    verdicts = [line for line in text.splitlines() if line.startswith("| `large` seed 0 | 3.60 mm met")]
    assert len(verdicts) == 1 and "7.5x met" in verdicts[0] and "93 % met" in verdicts[0]
    # the variants: determination, advice and the comparison with the paper's method
    (flat,) = [line for line in text.splitlines() if line.startswith("| `large_flat` seed 0 | yes |")]
    assert "1 pair(s) named, 1 advice" in flat and "3.60 vs 27.00 mm: not worse" in flat


def test_table_names_the_command_that_reproduces_it():
    runs = [dict(_result("large"), folder="/tmp/a"), dict(_result("large_flat"), folder="/tmp/b")]
    text = table(runs)
    assert "`python -m benchmarks.multistation --keep --runs large@0=/tmp/a,large_flat@0=/tmp/b`" in text
    assert "--runs" not in table([_result("large")])  # older results without their folder: no command claimed
    assert "| `large` seed 0 | abc1234 |" in table([dict(_result("large"), commit="abc1234")])


def test_code_commit_names_this_checkout():
    from benchmarks.multistation import code_commit

    c = code_commit()
    assert c == "?" or len(c.split("+")[0]) >= 7


def test_code_commit_is_dirty_for_code_but_not_for_the_benchmark_markdown(tmp_path):
    import shutil
    import subprocess

    import pytest

    from benchmarks.multistation import code_commit

    if shutil.which("git") is None:
        pytest.skip("git is not installed")
    git = ["git", "-C", str(tmp_path), "-c", "user.name=t", "-c", "user.email=t@t.invalid"]
    subprocess.run(git[:3] + ["init", "-q"], check=True)
    (tmp_path / "BENCHMARKS.md").write_text("a\n")
    (tmp_path / "code.py").write_text("x = 1\n")
    (tmp_path / "docs" / "benchmarks").mkdir(parents=True)
    (tmp_path / "docs" / "benchmarks" / "accuracy-paper.png").write_bytes(b"png1")
    subprocess.run(git + ["add", "."], check=True)
    subprocess.run(git + ["commit", "-qm", "c"], check=True)
    clean = code_commit(tmp_path)
    assert len(clean) >= 7 and "+" not in clean
    (tmp_path / "BENCHMARKS.md").write_text("b\n")  # a table the benchmark rewrote
    (tmp_path / "docs" / "benchmarks" / "accuracy-paper.png").write_bytes(b"png2")  # and its plot
    assert code_commit(tmp_path) == clean
    (tmp_path / "code.py").write_text("x = 2\n")
    assert code_commit(tmp_path) == clean + "+dirty"


def test_write_section_replaces_only_its_part(tmp_path):
    md = tmp_path / "B.md"
    md.write_text(f"# Benchmarks\n\nbefore\n\n{BEGIN}\nold\n{END}\n\nafter\n")
    write_section(md, f"{BEGIN}\nnew\n{END}")
    text = md.read_text()
    assert "old" not in text and "new" in text and text.index("before") < text.index("new") < text.index("after")
    fresh = tmp_path / "C.md"
    write_section(fresh, f"{BEGIN}\nx\n{END}")
    assert BEGIN in fresh.read_text()


def test_pair_factor_errors_whiten_the_error_in_the_factor_directions():
    import numpy as np

    from benchmarks.multistation import pair_factor_errors
    from posegraph_map.geometry import invert, make_T, matrix_from_rotvec, se3_exp

    class Edge:
        def __init__(self, T_a_b, H):
            self.a, self.b, self.T_a_b, self.information, self.rank, self.global_registration = 0, 1, T_a_b, H, 3, False

    T_true = {0: np.eye(4), 1: make_T(matrix_from_rotvec([0.0, 0.0, 0.4]), [1.6, -0.2, 0.01])}
    H = np.diag([1e5, 0.0, 1e5, 0.0, 1e6, 0.0])  # a flat overlap: two tilts and the distance to the wall
    T_01 = invert(T_true[0]) @ T_true[1]
    # a 1-sigma error in the distance, and 5 cm of free slide that must not count
    (at_truth,) = pair_factor_errors([Edge(T_01 @ se3_exp(np.r_[0, 0, 0, 0.05, 1e-3, 0]), H)], T_true, np.eye(4), 0.0, 0.0)
    assert abs(at_truth["chi2"] - 1.0) < 1e-6 and abs(at_truth["chi2_per_rank"] - 1 / 3) < 1e-6
    # the identifiable frame: an estimate carrying the base-z gauge E on both stations is not an error
    from posegraph_map.evaluation import Rz

    E = make_T(Rz(np.radians(0.3)), [0.0, 0.0, 0.004])
    gauged = invert(E) @ T_01 @ E
    (g,) = pair_factor_errors([Edge(gauged, H)], T_true, np.eye(4), 0.3, 4.0)
    assert g["chi2"] < 1e-9
    (wrong,) = pair_factor_errors([Edge(gauged, H)], T_true, np.eye(4), 0.0, 0.0)
    assert wrong["chi2"] > 1.0


def test_station_diagnosis_can_take_the_true_depth_scale(tiny_session):
    import yaml

    from benchmarks.station_diagnosis import with_true_depth_scale
    from posegraph_map.session import load_session

    folder = tiny_session()
    (folder / "truth").mkdir(exist_ok=True)
    (folder / "truth" / "sensor_errors.yaml").write_text(yaml.safe_dump({"as_built": {"depth_scale": 0.0010031}}))
    session = load_session(folder)
    true = with_true_depth_scale(session, folder)
    assert true.camera.depth_scale == 0.0010031 and session.camera.depth_scale != 0.0010031
    assert true.camera.fx == session.camera.fx and true.captures == session.captures


def test_targets_are_scored_in_the_identifiable_and_the_scale_free_frame():
    run = _result("large")
    ours, paper = run["rows"]
    ours.update(scale_free_qr_rmse_mm=2.0, scale_free_camera_median_mm=1.5, scale_free_map_p95_mm=9.0,
                scale_free_wall_within_10mm=0.95)
    paper.update(scale_free_qr_rmse_mm=8.0)
    text = table([run, _result("large_flat")])
    gauge_free, scale_free = text.split("Targets of issue 14 on `large` (scale-free frame: the common length scale removed too")
    assert "Targets of issue 14 on `large` (identifiable frame, as report.json names it" in gauge_free
    assert "| `large` seed 0 | 3.60 mm met | 7.5x met |" in gauge_free
    # scale-free: 2.00 mm met, 8 / 2 = 4.0x not met, p95 9 mm not met
    (row,) = [line for line in scale_free.splitlines() if line.startswith("| `large` seed 0 |")]
    assert row.startswith("| `large` seed 0 | 2.00 mm met | 4.0x **not met** | 1.50 mm met | 9.00 mm **not met** | 95 % met")
    # rows without scale-free figures (older results) give no verdict of their own
    (flat,) = [line for line in text.splitlines() if line.startswith("| `large_flat` seed 0 | yes |")]
    assert flat.endswith("| – vs – mm: – |")
