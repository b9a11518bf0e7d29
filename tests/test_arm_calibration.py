"""Kinematic self-calibration: the DH-correction fit recovers planted errors."""

from __future__ import annotations

import numpy as np

from posegraph_map import arm_calibration as ac
from posegraph_map.geometry import pose_error
from posegraph_map.kinematics import load_arm

HOME = np.array([4.8046852, 2.92482, 1.002, 4.2031852, 1.4458, 1.3233])


def _poses(rng, n):
    return [HOME + rng.uniform(-0.5, 0.5, 6) for _ in range(n)]


def test_fit_recovers_planted_dh_errors_from_exact_hand_poses():
    rng = np.random.default_rng(11)
    arm = load_arm("kinova-j2n6s300")
    planted = np.array([0.003, -0.002, 0.004, -0.003, 0.002, 0.0025, -0.0015, 0.002, 4e-4, 9e-4])  # rad x4, m x4, rad/(N m) x2
    q = {i: qi for i, qi in enumerate(_poses(rng, 40))}
    targets = {i: ac.corrected_forward(arm, planted, qi) for i, qi in q.items()}
    cov = {i: np.diag([1e-6] * 3 + [1e-8] * 3) for i in q}
    fit = ac.fit_corrections(arm, q, targets, cov, ac.prior_sigmas(arm, 0.01, 0.005))
    assert np.allclose(fit.values, planted, atol=2e-5)
    # what is left is the prior's own term (delta / sigma)^2: the data are fitted exactly
    prior_term = float(np.sum((planted / ac.prior_sigmas(arm, 0.01, 0.005)) ** 2))
    assert abs(fit.cost_after - prior_term) < 0.01 * prior_term
    assert len(fit.names) == len(planted) and fit.names[0] == "joint2.offset_rad"
    assert fit.names[-2:] == ["joint2.compliance_rad_per_nm", "joint3.compliance_rad_per_nm"]


def test_fit_with_noise_reduces_the_hand_error_and_reports_sigmas():
    rng = np.random.default_rng(5)
    arm = load_arm("kinova-j2n6s300")
    planted = np.array([0.004, 0.003, -0.003, 0.002, -0.002, 0.003, 0.002, -0.002, -5e-4, 1e-3])
    q = {i: qi for i, qi in enumerate(_poses(rng, 60))}
    sigma_t, sigma_r = 0.001, 0.001
    targets = {}
    for i, qi in q.items():
        from posegraph_map.geometry import perturb

        targets[i] = perturb(ac.corrected_forward(arm, planted, qi), sigma_t, sigma_r, rng)
    cov = {i: np.diag([sigma_r**2] * 3 + [sigma_t**2] * 3) for i in q}
    fit = ac.fit_corrections(arm, q, targets, cov, ac.prior_sigmas(arm, 0.01, 0.005))
    true_T = {i: ac.corrected_forward(arm, planted, qi) for i, qi in q.items()}
    before = np.median([pose_error(arm.forward(qi), true_T[i])[0] for i, qi in q.items()])
    after = np.median([pose_error(ac.corrected_forward(arm, fit.values, qi), true_T[i])[0] for i, qi in q.items()])
    assert after < 0.3 * before
    assert np.all(np.isfinite(fit.sigmas)) and np.all(fit.sigmas > 0)
    z = (fit.values - planted) / fit.sigmas
    assert np.max(np.abs(z)) < 4.0


def test_sag_model_matches_the_simulated_deflection_and_is_absent_without_masses():
    from dataclasses import replace

    from posegraph_map.simulator.arm_truth import IdealSag
    from posegraph_map.simulator.config import RobotConfig
    from posegraph_map.simulator.dh_chain import JACO2_NOMINAL

    arm = load_arm("kinova-j2n6s300")
    assert len(arm.masses) == 5
    sag = IdealSag.from_config(JACO2_NOMINAL, RobotConfig())  # the ideal world plants the estimator's own sag model
    delta = np.zeros(len(ac.parameters(arm)))
    delta[-2:] = sag.compliance_rad_per_nm
    rng = np.random.default_rng(2)
    for q in _poses(rng, 5):
        # the ideal simulator deflects the link angles by the same torque model (same masses)
        assert np.allclose(ac.corrected_joints(arm, delta, q) - q, sag.deflection_rad(JACO2_NOMINAL, q), atol=1e-7)  # the tables differ by < 1 um (rounding)
    bare = replace(arm, masses=())
    assert ac.parameters(bare) == ac.DH_PARAMETERS
    assert np.array_equal(ac.corrected_joints(bare, np.zeros(8), HOME), HOME)
