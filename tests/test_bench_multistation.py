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


def test_write_section_replaces_only_its_part(tmp_path):
    md = tmp_path / "B.md"
    md.write_text(f"# Benchmarks\n\nbefore\n\n{BEGIN}\nold\n{END}\n\nafter\n")
    write_section(md, f"{BEGIN}\nnew\n{END}")
    text = md.read_text()
    assert "old" not in text and "new" in text and text.index("before") < text.index("new") < text.index("after")
    fresh = tmp_path / "C.md"
    write_section(fresh, f"{BEGIN}\nx\n{END}")
    assert BEGIN in fresh.read_text()
