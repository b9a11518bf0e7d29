"""benchmarks.scale_diagnosis: the common-scale fit finds a planted scale, with its sign."""

import numpy as np
import pytest

from benchmarks.scale_diagnosis import gauge_fit
from posegraph_map.evaluation import Rz


@pytest.fixture
def scene():
    rng = np.random.default_rng(7)
    C_true = rng.uniform([-5.0, 0.3, 0.2], [5.0, 0.8, 1.5], size=(60, 3))  # cameras along a 10 m wall, base frame
    P_true = rng.uniform([-5.5, 1.0, 0.1], [5.5, 1.1, 2.0], size=(20, 3))  # codes on it
    return C_true, P_true


def _as_estimated(A, scale, angle_rad, shift_m):
    return scale * (A @ Rz(angle_rad).T) + np.array([0.0, 0.0, shift_m])


def test_a_planted_common_scale_is_found_with_its_sign(scene):
    C_true, P_true = scene
    C, P = (_as_estimated(A, 0.997, 0.002, 0.004) for A in (C_true, P_true))  # map 0.3 % too small
    gauge = gauge_fit(C, C_true, P, P_true, with_scale=False)
    scaled = gauge_fit(C, C_true, P, P_true, with_scale=True)
    assert scaled["scale_error_percent"] == pytest.approx(-0.3, abs=1e-6)
    assert scaled["qr_rmse_mm"] < 1e-3 and scaled["camera_position_median_mm"] < 1e-3
    assert gauge["scale_error_percent"] == 0.0
    assert gauge["qr_rmse_mm"] > 5.0  # 0.3 % of metres along the wall is left without the scale


def test_without_a_scale_error_both_fits_agree(scene):
    C_true, P_true = scene
    rng = np.random.default_rng(8)
    C = _as_estimated(C_true, 1.0, -0.001, 0.0) + rng.normal(0, 0.002, C_true.shape)
    P = _as_estimated(P_true, 1.0, -0.001, 0.0) + rng.normal(0, 0.002, P_true.shape)
    gauge = gauge_fit(C, C_true, P, P_true, with_scale=False)
    scaled = gauge_fit(C, C_true, P, P_true, with_scale=True)
    assert abs(scaled["scale_error_percent"]) < 0.05
    assert scaled["qr_rmse_mm"] == pytest.approx(gauge["qr_rmse_mm"], rel=0.1)
