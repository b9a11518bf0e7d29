"""benchmarks.aspect_check: the planted half-difference from truth/, and before -> after per seed from the points."""

from __future__ import annotations

import json
import math

import pytest

from benchmarks import aspect_check


def _point(he_deg: float, d_hat: float | None) -> dict:
    row = {"method": "posegraph-map", "identifiable_hand_eye_deg": he_deg, "identifiable_hand_eye_mm": 0.5,
           "gauge_free_qr_rmse_mm": 2.0, "scale_free_qr_rmse_mm": 1.0, "gauge_free_camera_median_mm": 1.0,
           "scale_free_camera_median_mm": 0.5}
    point = {"rows": [row], "sigma_consistency": {"identifiable": {"hand_eye": {"rotation_xyz": [0.1, 0.2, 0.3]}}}}
    if d_hat is not None:
        point["camera_model"] = {"focal_aspect_error": {"value": d_hat, "sigma": 0.0005, "prior_sigma": 0.0028}}
    return point


def test_planted_half_difference_sign_and_the_per_seed_table(tmp_path, capsys):
    for cache, he, d_hat in (("before", 0.13, None), ("after", 0.12, 0.0033)):
        (tmp_path / cache / "results-accuracy").mkdir(parents=True)
        (tmp_path / cache / "results-accuracy" / "accuracy-paper-s2.json").write_text(json.dumps(_point(he, d_hat)))
    truth = tmp_path / "after" / "paper-s2-x1-base" / "truth"
    truth.mkdir(parents=True)
    (truth / "sensor_errors.yaml").write_text("focal_error_percent:\n- 0.348\n- -0.364\n")
    p = aspect_check.planted(truth.parent)
    assert p["d"] == pytest.approx(0.00356) and p["opposite"]
    assert aspect_check.main([str(tmp_path / "before"), str(tmp_path / "after"), "--seeds", "2", "--scenarios", "paper"]) == 0
    out = capsys.readouterr().out
    assert "| paper s2 | +0.348 | -0.364 | yes | +0.356 | +0.330 (0.050) | 0.1300 -> 0.1200 |" in out
    assert "opposite-sign (1): HE rot deg 0.1300 -> 0.1200 (0/1 worse)" in out
    assert "mean |d_hat - d| 0.026 % vs mean |d| 0.356 %" in out
    assert not math.isnan(p["fx_percent"])
