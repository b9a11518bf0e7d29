"""The terminal run summary and its markdown twin."""

from __future__ import annotations

from rich.console import Console

from posegraph_map.viz.summary import print_run_summary, summary_markdown

REPORT = {
    "session": "demo-wall",
    "captures": {"total": 25, "used": 24},
    "codes": {"found": 12, "observations": 87, "bearing_only": 3},
    "hand_eye": {"change_translation_mm": 4.1, "change_rotation_deg": 0.31,
                 "sigma_translation_mm": 1.2, "sigma_rotation_deg": 0.08},
    "residuals": {"qr": {"count": 87, "rms_whitened": 0.93, "max_whitened": 3.1, "outliers": 1},
                  "icp": {"count": 40, "rms_whitened": 1.4}},
    "timings_s": {"load": 0.5, "qr": 1.5, "solve": 3.0},
    "warnings": ["capture 7: no depth [check cable]"],
    "truth": {"qr_error_mm": {"median": 1.2, "p95": 3.0, "max": 4.2},
              "paper_method_qr_error_mm": {"median": 12.0, "p95": 30.5, "max": 41.0},
              "hand_eye_translation_error_mm": 0.9, "paper_method_hand_eye_translation_error_mm": 5.4},
}


def _printed(report: dict) -> str:
    console = Console(record=True, width=140, color_system=None)
    print_run_summary(report, console)
    return console.export_text()


def test_summary_shows_counts_hand_eye_residuals_timings_and_accuracy():
    text = _printed(REPORT)
    assert "demo-wall" in text
    assert "24 of 25" in text
    assert "87 (3 bearing-only)" in text
    assert "4.10 mm ± 1.20 mm" in text and "0.310° ± 0.080°" in text
    assert "0.930" in text and "3.100" in text  # qr residual rms and max
    assert "capture 7: no depth [check cable]" in text  # rich markup in a warning is shown, not parsed
    assert "5.00" in text  # total of the stage times
    assert "30%" in text and "60%" in text  # qr and solve shares
    assert "median 1.20, p95 3.00, max 4.20" in text
    assert "10.0x" in text and "6.0x" in text  # paper / this on the median and on a plain value


def test_summary_of_an_empty_report_does_not_fail():
    text = _printed({})
    assert "- of -" in text
    assert "Accuracy" not in text and "Residuals" not in text


def test_markdown_has_the_same_content():
    md = summary_markdown(REPORT)
    assert md.startswith("# posegraph-map run: demo-wall")
    assert "| qr | 87 | 0.930 | 3.100 | 1 |" in md
    assert "| **total** | 5.00 |" in md
    assert "| qr error (mm) | median 1.20, p95 3.00, max 4.20 | median 12.00, p95 30.50, max 41.00 | 10.0x |" in md
    assert "- capture 7: no depth [check cable]" in md


def test_truth_summary_shows_the_gauge_free_and_identifiable_figures_with_ratios():
    from posegraph_map.stages.report import truth_summary
    from posegraph_map.viz.summary import _truth_rows

    def method(k):
        return {
            "qr": {"median_mm": 3.0 * k, "rmse_mm": 3.5 * k, "max_mm": 5.0 * k, "codes_found": 12},
            "hand_eye": {"translation_mm": 3.4 * k, "rotation_deg": 0.28 * k},
            "cameras": {"position_median_mm": 3.0 * k, "position_max_mm": 4.6 * k,
                        "rotation_median_deg": 0.27 * k, "rotation_max_deg": 0.46 * k},
            "map": {"points": 10, "median_mm": 1.4 * k, "p95_mm": 4.1 * k},
            "without_unobservable_base_z": {"qr_rmse_mm": 1.5 * k, "camera_position_median_mm": 1.5 * k, "map_p95_mm": 3.1 * k},
            "hand_eye_identifiable": {"translation_mm": 1.0 * k, "rotation_deg": 0.05 * k},
        }

    rows = {label: (ours, paper, ratio) for label, ours, paper, ratio in _truth_rows(truth_summary(
        {"posegraph_map": method(1.0), "paper_method": method(4.0)}))}
    assert rows["qr gauge free error (mm)"] == ("rms 1.50", "rms 6.00", "4.0x")
    assert rows["map gauge free error (mm)"][2] == "4.0x"
    assert rows["hand eye identifiable rotation error (deg)"][2] == "4.0x"
