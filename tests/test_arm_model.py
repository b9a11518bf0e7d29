"""The in-graph arm model: identification Jacobian, parameter selection, calibration through the graph."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from posegraph_map import arm_model as am
from posegraph_map.backend.config import BackendConfig
from posegraph_map.backend.factors import arm_model_prior_factor, arm_prior_factor
from posegraph_map.backend.graph import CaptureInput, refine_graph
from posegraph_map.datatypes import Station
from posegraph_map.testing.graph_scene import PAPER_T_HAND_CAMERA
from posegraph_map.datatypes import IcpEdge
from posegraph_map.geometry import invert, se3_exp, se3_log
from posegraph_map.kinematics import load_arm

HOME = np.array([4.8046852, 2.92482, 1.002, 4.2031852, 1.4458, 1.3233])


def _poses(rng, n, spread=0.6):
    return {i: HOME + rng.uniform(-spread, spread, 6) for i in range(n)}


def _numerical_jacobian(factor, values, key, dim, is_vector):
    cols = []
    for t in range(dim):
        d = np.zeros(dim)
        d[t] = 1e-6
        plus, minus = gtsam.Values(values), gtsam.Values(values)
        if is_vector:
            plus.update(key, values.atVector(key) + d)
            minus.update(key, values.atVector(key) - d)
        else:
            plus.update(key, values.atPose3(key).retract(d))
            minus.update(key, values.atPose3(key).retract(-d))
        cols.append((factor.unwhitenedError(plus) - factor.unwhitenedError(minus)) / 2e-6)
    return np.array(cols).T


@pytest.mark.parametrize("moving", [True, False])
def test_arm_model_prior_jacobians_match_numerical_and_equal_the_plain_prior(moving):
    rng = np.random.default_rng(4)
    S, W, Y, M = (se3_exp(np.concatenate([rng.normal(0, 1, 3), rng.normal(0, 0.5, 3)])) for _ in range(4))
    J_model = rng.normal(size=(6, 5))
    x = rng.normal(0, 0.1, 5)
    unit = gtsam.noiseModel.Unit.Create(6)
    where = {"station_key": 0} if moving else {"T_world_base_fixed": S}
    factor = arm_model_prior_factor(unit, 1, 2, 3, M, J_model, **where)
    values = gtsam.Values()
    values.insert(1, gtsam.Pose3(W))
    values.insert(2, gtsam.Pose3(Y))
    values.insert(3, x)
    if moving:
        values.insert(0, gtsam.Pose3(S))
    A, _ = factor.linearize(values).jacobian()
    numerical = np.hstack([_numerical_jacobian(factor, values, k, 5 if k == 3 else 6, k == 3) for k in factor.keys()])
    np.testing.assert_allclose(A, numerical, atol=1e-6)
    # the hand pose it stands for is M Exp(J x): the plain arm prior at that pose gives the same error
    plain = arm_prior_factor(unit, 1, 2, M @ se3_exp(J_model @ x), **where)
    np.testing.assert_allclose(factor.unwhitenedError(values), plain.unwhitenedError(values), atol=1e-12)


def test_identification_jacobian_predicts_the_corrected_forward_kinematics():
    rng = np.random.default_rng(7)
    arm = load_arm("kinova-j2n6s300")
    params = am.candidate_parameters(arm)
    names = [p.name for p in params]
    assert "joint1.offset_rad" not in names and "joint1.d_m" not in names  # the base-z gauge
    assert "joint6.offset_rad" not in names and "joint6.d_m" not in names  # the hand-eye
    assert {"joint1.alpha_rad", "joint6.alpha_rad", "joint5.compliance_rad_per_nm"} <= set(names)
    delta = rng.normal(0, 1, len(params)) * am.prior_sigmas(params, 0.002, 0.001, 3e-4)
    for q in _poses(rng, 3).values():
        F, J = am.identification_jacobian(arm, params, np.zeros(len(params)), q)
        np.testing.assert_allclose(F, arm.forward(q), atol=1e-12)
        exact = am.forward(arm, params, delta, q)
        predicted = F @ se3_exp(J @ delta)
        # first order: the residual is second order in a ~1 mm / 2 mrad correction (micrometres)
        assert np.linalg.norm(se3_log(invert(predicted) @ exact)) < 2e-5
        assert np.linalg.norm(se3_log(invert(F) @ exact)) > 1e-3


def test_analytic_identification_jacobian_equals_central_differences():
    """Every column (offsets, a, d, twists, compliances) at a non-zero linearisation point and random poses."""
    rng = np.random.default_rng(12)
    arm = load_arm("kinova-j2n6s300")
    params = am.candidate_parameters(arm)
    assert any(p.kind == "compliance" for p in params) and any(p.kind == "alpha" for p in params)
    delta0 = rng.normal(0, 1, len(params)) * am.prior_sigmas(params, 0.003, 0.002, 5e-4)
    for q in _poses(rng, 4, spread=2.0).values():
        F, J = am.identification_jacobian(arm, params, delta0, q)
        F_num, J_num = am.identification_jacobian_numeric(arm, params, delta0, q)
        np.testing.assert_allclose(F, F_num, atol=1e-12)
        np.testing.assert_allclose(J, J_num, atol=1e-7 * max(1.0, np.abs(J_num).max()))
        assert np.abs(J).max() > 0.1  # not a vacuous comparison


def _selection(arm, q, station_of=None):
    params = am.candidate_parameters(arm)
    prior = am.prior_sigmas(params, 0.01, 0.005, 0.002)
    FJ = {i: am.identification_jacobian(arm, params, np.zeros(len(params)), qi) for i, qi in q.items()}
    F, J = {i: v[0] for i, v in FJ.items()}, {i: v[1] for i, v in FJ.items()}
    cov = {i: np.diag([1e-8] * 3 + [1e-8] * 3) for i in q}
    return params, am.select_parameters(params, F, J, station_of or {i: 0 for i in q}, cov, prior, 2.0, 1e-4)


def test_selection_drops_what_the_workspace_cannot_tell_and_names_why():
    rng = np.random.default_rng(3)
    arm = load_arm("kinova-j2n6s300")
    params, sel = _selection(arm, _poses(rng, 30))
    kept = {p.name for p in sel.kept}
    # joint 6's a and alpha act after its rotation: the same transform at every angle, i.e. the hand-eye
    for name in ("joint6.a_m", "joint6.alpha_rad"):
        assert "hand-eye" in sel.dropped[name]
    # joint 1 turns about the vertical: no gravity torque, nothing to excite
    assert "not excited" in sel.dropped["joint1.compliance_rad_per_nm"]
    # joints 2 and 3 have parallel axes (alpha2 = pi): d2 and d3 move the hand alike, one of them goes
    assert ("joint2.d_m" in kept) != ("joint3.d_m" in kept)
    dependent = "joint2.d_m" if "joint2.d_m" in sel.dropped else "joint3.d_m"
    assert "numerically dependent" in sel.dropped[dependent] and "joint2.d_m" in sel.dropped[dependent]
    assert {"joint2.offset_rad", "joint2.a_m", "joint3.offset_rad", "joint2.compliance_rad_per_nm"} <= kept
    assert sel.observability["O2_condition_ratio"] > 1e-4 and len(sel.singular_values) == len(kept)
    assert len(kept) + len(sel.dropped) == len(params)


def test_selection_drops_what_a_narrow_workspace_does_not_excite():
    rng = np.random.default_rng(5)
    arm = load_arm("kinova-j2n6s300")
    _, wide = _selection(arm, _poses(rng, 30, spread=0.6))
    _, narrow = _selection(arm, _poses(rng, 30, spread=0.003))
    assert len(narrow.kept) < len(wide.kept) - 3
    assert any("does not excite" in why for why in narrow.dropped.values())


def test_calibration_in_the_graph_recovers_planted_errors_and_their_sigmas():
    """Cameras tied by exact relative poses (strong ICP edges), arm with planted DH and sag errors."""
    rng = np.random.default_rng(11)
    arm = load_arm("kinova-j2n6s300")
    params = am.candidate_parameters(arm)
    planted = {"joint2.offset_rad": 0.003, "joint3.offset_rad": -0.002, "joint4.offset_rad": 0.004, "joint2.a_m": 0.002,
               "joint3.d_m": -0.0015, "joint5.d_m": 0.002, "joint3.alpha_rad": 0.002, "joint4.a_m": -0.001,
               "joint2.compliance_rad_per_nm": 6e-4, "joint3.compliance_rad_per_nm": 9e-4}
    delta_true = np.array([planted.get(p.name, 0.0) for p in params])
    q = _poses(rng, 40)
    Y = PAPER_T_HAND_CAMERA
    sigma_arm = 2e-4  # per-pose random arm error (metres / radians) on top of the systematic one
    T_bh = {i: am.forward(arm, params, delta_true, qi) @ se3_exp(rng.normal(0, sigma_arm, 6)) for i, qi in q.items()}
    W = {i: T_bh[i] @ Y for i in q}
    cov_hand = {i: np.eye(6) * 0.003**2 for i in q}  # claimed 15x too loose: the variance components must notice
    sigma_edge = 5e-5
    info = np.eye(6) / sigma_edge**2
    edges = [IcpEdge(i, j, invert(W[i]) @ W[j] @ se3_exp(rng.normal(0, sigma_edge, 6)), info, rank=6, fitness=1.0,
                     inlier_rmse_m=0.0, overlap=1.0) for i in q for j in q if i < j and (j - i) in (1, 7)]
    stations = [Station(0, np.eye(4), 0.0, 0.0)]

    def solve(model, scales):
        captures = [CaptureInput(i, 0, model.T_base_hand[i], cov_hand[i]) for i in q]
        return refine_graph(captures, stations, Y @ se3_exp(np.array([0.01, -0.01, 0.02, 0.004, -0.003, 0.002])), [], edges,
                            BackendConfig(), arm_model=model, variance_scales=scales)

    graph, report = am.calibrate_in_graph(arm, q, {i: 0 for i in q}, cov_hand, solve)
    ident = report["identified"]
    assert "joint6.a_m" in report["dropped"] and "joint1.offset_rad" in report["dropped"]
    z = []
    for name, v in ident.items():
        truth = planted.get(name, 0.0)
        if name in ("joint2.d_m", "joint3.d_m"):  # one of the pair carries both (axes 2 and 3 are antiparallel)
            truth = planted["joint3.d_m"] * (-1.0 if name == "joint2.d_m" else 1.0)
        z.append((v["value"] - truth) / v["sigma"])
        assert v["sigma"] < 0.5 * v["prior_sigma"]
    z = np.array(z)
    assert np.max(np.abs(z)) < 4.5 and 0.2 < np.mean(z**2) < 3.0, dict(zip(ident, z))
    scale_t = report["variance_scales"]["arm_translation"]
    assert 0.5 < scale_t * 0.003**2 / sigma_arm**2 < 2.0  # the arm noise found from the residuals
    err = [np.linalg.norm(graph.T_world_camera[i][:3, 3] - W[i][:3, 3]) for i in q]
    assert np.median(err) < 1e-3
