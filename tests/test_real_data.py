"""Real robots (``../shared/data``; skipped where it is absent): the board graph against ViSP and OpenCV.

The figures are the ones ``python -m benchmarks.real_data`` writes into BENCHMARKS.md.
"""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks import real_data as rd

needs_visp = pytest.mark.skipif(not (rd.VISP / "data-eye-in-hand").is_dir(), reason="ViSP hand-eye data not present")
needs_jhu = pytest.mark.skipif(not rd.JHU.is_dir(), reason="JHU camodocal pairs not present")


@needs_visp
def test_visp_eye_in_hand_within_the_issue_bound_and_covered_by_3_sigma(tmp_path):
    r = rd.visp_eye_in_hand(tmp_path)
    assert r["views"] == 8
    assert r["mm"] < 1.5 and r["deg"] < 0.15  # issue 17's bound against ViSP's published eMc
    assert r["cover"]["max_abs_z"] < 3.0
    assert r["reproj_px"] < 0.6


@needs_visp
def test_visp_eye_to_hand_near_visps_rmc(tmp_path):
    r = rd.visp_eye_to_hand(tmp_path)
    assert r["views"] == 8
    assert r["mm"] < 5.0 and r["deg"] < 1.5  # measured 1.3 mm, 0.81 deg (ViSP uses its own tag poses)


@needs_jhu
def test_jhu_pairs_explained_at_least_as_well_as_opencv_and_camodocal():
    r = rd.jhu_pairs()
    ours = r["rows"]["posegraph-map"]["consistency"]
    best_tr = min(v["consistency"][1] for k, v in r["rows"].items() if k != "posegraph-map")
    assert ours[1] <= best_tr + 0.1  # median translation residual, mm
    assert ours[0] < r["rows"]["camodocal (stored)"]["consistency"][0]
    assert ours[0] < 1.1 * min(v["consistency"][0] for v in r["rows"].values())
    assert np.all(np.isfinite(r["Y_sigma_mm"]))


def test_the_real_data_section_is_replaced_in_place_and_kept_by_the_benchmark_report(tmp_path):
    from benchmarks.report import _kept_sections

    md = tmp_path / "B.md"
    md.write_text("# Benchmarks\n\n## Scaling\n\nold table\n")
    rd.update_file(md, "## Real data\n\nfirst\n")
    rd.update_file(md, "## Real data\n\nsecond\n")
    text = md.read_text()
    assert text.count("## Real data") == 1 and "second" in text and "first" not in text and "old table" in text
    md.write_text("# Benchmarks\n\n## Real data\n\nsecond\n\n## Scaling\n\nt\n")
    assert _kept_sections(md) == "\n## Real data\n\nsecond\n"
