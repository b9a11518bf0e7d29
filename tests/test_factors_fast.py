"""The Python factors' callbacks with bound keys and constant Jacobians give the same bits as the plain ones.

The references below are the callbacks as they were (``this.keys()`` each call, every Jacobian copied into a
new Fortran array): the errors and linearised Jacobians must be equal exactly, not within a tolerance, so that
a faster callback cannot move an estimate.
"""

from __future__ import annotations

from functools import partial

import gtsam
import numpy as np
import pytest

from posegraph_map.backend import factors as F
from posegraph_map.geometry import se3_exp


def _reference_arm_model_error(M_inv, J_model, S_fixed_inv, this, values, H):
    keys = this.keys()
    W = values.atPose3(keys[0])
    Y = values.atPose3(keys[1])
    moving = S_fixed_inv is None
    S_inv = values.atPose3(keys[2]).inverse() if moving else S_fixed_inv
    x = values.atVector(keys[-1])
    v = -(J_model @ x)
    E = M_inv.compose(S_inv).compose(W).compose(Y.inverse())
    e = gtsam.Pose3.Logmap(gtsam.Pose3.Expmap(v).compose(E))
    if H is not None:
        Jr_inv = gtsam.Pose3.LogmapDerivative(e)
        J_pose = Jr_inv @ Y.AdjointMap()
        F._fill(H, 0, J_pose)
        F._fill(H, 1, -J_pose)
        if moving:
            F._fill(H, 2, -Jr_inv @ Y.compose(W.inverse()).compose(S_inv.inverse()).AdjointMap())
        F._fill(H, len(keys) - 1, -Jr_inv @ E.inverse().AdjointMap() @ gtsam.Pose3.ExpmapDerivative(v) @ J_model)
    return e


def _reference_camera_model_point_error(p_measured, K, this, values, H):
    q = values.atPoint3(this.keys()[0])
    k = values.atVector(this.keys()[1])
    if H is not None:
        F._fill(H, 0, np.eye(3))
        F._fill(H, 1, K)
    return np.asarray(q, dtype=float) + K @ k - p_measured


C, Y, S, A, Q, K = (gtsam.symbol(c, 1) for c in "cysaqk")


def _values(rng) -> gtsam.Values:
    v = gtsam.Values()
    for key in (C, Y, S):
        v.insert(key, gtsam.Pose3(se3_exp(rng.normal(size=6) * 0.4)))
    v.insert(A, rng.normal(size=9) * 1e-2)
    v.insert(Q, rng.normal(size=3))
    v.insert(K, rng.normal(size=3) * 1e-2)
    return v


def _same(f_new, f_ref, values_list):
    for values in values_list:
        a, b = f_new.linearize(values), f_ref.linearize(values)
        A_new, b_new = a.jacobian()
        A_ref, b_ref = b.jacobian()
        assert np.array_equal(A_new, A_ref) and np.array_equal(b_new, b_ref)
        assert f_new.error(values) == f_ref.error(values)
        assert np.array_equal(f_new.unwhitenedError(values), f_ref.unwhitenedError(values))


@pytest.mark.parametrize("moving", [True, False])
def test_arm_model_prior_callback_gives_the_reference_bits(moving):
    rng = np.random.default_rng(3)
    noise = F.robust(gtsam.noiseModel.Gaussian.Covariance(np.diag([1e-5] * 3 + [4e-6] * 3)), "huber", 3.0)
    M = se3_exp(rng.normal(size=6) * 0.4)
    J = rng.normal(size=(6, 9))
    where = {"station_key": S} if moving else {"T_world_base_fixed": se3_exp(rng.normal(size=6))}
    f_new = F.arm_model_prior_factor(noise, C, Y, A, M, J, **where)
    S_inv = None if moving else gtsam.Pose3(where["T_world_base_fixed"]).inverse()
    keys = [C, Y, S, A] if moving else [C, Y, A]
    f_ref = gtsam.CustomFactor(noise, keys, partial(_reference_arm_model_error, gtsam.Pose3(M).inverse(), J, S_inv))
    _same(f_new, f_ref, [_values(rng) for _ in range(5)])


def test_camera_model_point_callback_gives_the_reference_bits_and_keeps_its_jacobians():
    rng = np.random.default_rng(4)
    p = np.array([0.12, -0.07, 0.9])
    normal = np.array([0.1, 0.3, -1.0])
    noise = F.robust(gtsam.noiseModel.Gaussian.Covariance(np.diag([1e-6, 2e-6, 9e-6])), "huber", 3.0)
    f_new = F.camera_model_point_factor(noise, Q, K, p, F.CAMERA_MODEL_PARAMETERS, normal)
    Kp = F.camera_model_columns(p, F.CAMERA_MODEL_PARAMETERS, normal)
    f_ref = gtsam.CustomFactor(noise, [Q, K], partial(_reference_camera_model_point_error, p, Kp))
    values_list = [_values(rng) for _ in range(5)]
    _same(f_new, f_ref, values_list)
    # the constant Jacobians it hands over are never written by GTSAM: a second round gives the same bits
    _same(f_new, f_ref, values_list)
    np.testing.assert_array_equal(F._EYE3_F, np.eye(3))
