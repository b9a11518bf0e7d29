"""benchmarks.consider_check: the planted sensor errors in the consider model's parameters, and the prediction."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.consider_check import main, marginal_sigma, mean_left_over_marginal, planted_consider_values, predicted_error
from posegraph_map.backend import consider
from posegraph_map.geometry import matrix_from_rotvec


def test_planted_values_are_named_as_the_considered_parameters():
    omega, t = np.array([1e-3, -2e-3, 5e-4]), np.array([3e-4, -1e-4, 4e-4])
    sensor = {"depth_scale_error_percent": 0.3, "T_camera_depth": {"rotation": matrix_from_rotvec(omega).tolist(),
                                                                   "translation": t.tolist()}}
    got = planted_consider_values(sensor)
    assert set(got) <= set(consider.PARAMETERS)
    assert got["depth_scale_error"] == pytest.approx(0.003)
    np.testing.assert_allclose([got[f"registration_rotation_{a}_rad"] for a in "xyz"], omega, atol=1e-12)
    np.testing.assert_allclose([got[f"registration_translation_{a}_m"] for a in "xyz"], t, atol=1e-15)


def test_prediction_sums_response_times_planted_value_and_ignores_unplanted():
    per_unit = {"depth_scale_error": [0, 0, 0, 0, 0, 0.135], "registration_translation_z_m": [0, 0, 0, 0, 0, -0.92],
                "radial_k1": [1.0] * 6}
    planted = {"depth_scale_error": 0.003, "registration_translation_z_m": 4e-4}
    np.testing.assert_allclose(predicted_error(per_unit, planted), [0, 0, 0, 0, 0, 0.135 * 0.003 - 0.92 * 4e-4])


def test_planted_focal_aspect_is_the_half_difference_of_the_focal_errors():
    sensor = {"depth_scale_error_percent": -0.2, "focal_error_percent": [0.46, -0.45],
              "T_camera_depth": {"rotation": np.eye(3).tolist(), "translation": [0.0, 0.0, 0.0]}}
    got = planted_consider_values(sensor)
    assert got["focal_aspect_error"] == pytest.approx((0.0046 + 0.0045) / 2)
    assert got["focal_x_scale_error"] == pytest.approx(0.0046) and got["focal_y_scale_error"] == pytest.approx(-0.0045)
    assert set(got) <= set(consider.PARAMETERS)
    # a run that considers f_x, f_y (no camera model) gets them predicted; one with the aspect only, the aspect
    resp = [0, 0, 1.0, 0, 0, 0]
    assert predicted_error({"focal_x_scale_error": resp, "focal_y_scale_error": resp}, got)[2] == pytest.approx(1e-4)
    assert predicted_error({"focal_aspect_error": resp}, got)[2] == pytest.approx(0.00455)
    assert "focal_aspect_error" in consider.PARAMETERS


def test_the_marginal_is_the_sigma_less_the_considered_shares():
    per_unit = {"depth_scale_error": [0, 0, 0, 0, 0, 0.135], "focal_aspect_error": [0, 0, 0.5, 0, 0, 0]}
    sigma = np.array([1e-3, 1e-3, 2e-3, 5e-4, 5e-4, 8e-4])
    got = marginal_sigma(sigma, per_unit, {"depth_scale_error": 0.004, "focal_aspect_error": 0.0028})
    np.testing.assert_allclose(got[[0, 1, 3, 4]], sigma[[0, 1, 3, 4]])  # nothing considered there
    np.testing.assert_allclose(got[2], np.sqrt(2e-3**2 - (0.5 * 0.0028) ** 2))
    np.testing.assert_allclose(got[5], np.sqrt(8e-4**2 - (0.135 * 0.004) ** 2))
    assert marginal_sigma(np.full(6, 1e-4), per_unit, {"focal_aspect_error": 1.0})[2] == 0.0  # never imaginary


def test_a_clipped_marginal_leaves_that_run_out_of_its_axis_and_is_counted(monkeypatch, capsys):
    ones = np.ones(6)
    rows = [{"error": 2 * ones, "predicted": ones, "marginal": ones},  # (left / marginal)^2 = 1 everywhere
            {"error": 4 * ones, "predicted": ones, "marginal": np.r_[0.0, 0.0, 1.0, 1.0, 1.0, 1.0]}]  # 9; two axes clipped
    rows[1]["marginal"][5] = 0.0
    left, dropped = mean_left_over_marginal(rows)
    np.testing.assert_allclose(left, [1.0, 1.0, 5.0, 5.0, 5.0, 1.0])  # not NaN: the clipped run left out
    np.testing.assert_array_equal(dropped, [1, 1, 0, 0, 0, 1])
    all_clipped = mean_left_over_marginal([{"error": ones, "predicted": 0 * ones, "marginal": 0 * ones}])
    assert np.all(np.isnan(all_clipped[0])) and np.all(all_clipped[1] == 1)
    import benchmarks.consider_check as cc
    it = iter(rows)
    monkeypatch.setattr(cc, "check", lambda s, o: dict(next(it), sigma=ones))
    assert main(["s0", "o0", "s1", "o1"]) == 0
    out = capsys.readouterr().out
    assert "mean (left / marginal)^2    5.00 / 5.00 / 1.00;  1.00 / 1.00 / 5.00" in out  # translation first
    assert "runs left out (marginal clipped to zero): 0 / 0 / 1;  1 / 1 / 0" in out
