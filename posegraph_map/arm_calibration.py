"""Kinematic self-calibration: estimate the arm's systematic DH errors from the scan itself.

A real JACO2's pose error is mostly systematic (link lengths, joint offsets, gravity sag):
it does not average away over many poses, and a per-capture prior treats it as if it did.
When the session has joint angles, the pipeline alternates

1. the factor graph with hand priors ``T_base_hand = FK_delta(q)``, and
2. a small least-squares fit of the DH corrections ``delta`` to what the graph concluded,
   ``min_delta  sum_i |Log(FK_delta(q_i)^-1 S^-1 W_i Y^-1)|^2_{cov_hand}  +  |delta|^2_prior``,

which is block-coordinate descent on the joint objective (the graph's arm-prior term plus a
Gaussian prior on ``delta``), so the cost never rises. Only the corrections the scan can
observe are estimated: joint 1's offset and d1 move every hand pose alike (the map frame
absorbs them); joint 6's offset and d6 are the hand-eye's rotation and translation about the
flange axis.

When the arm model lists lumped link masses, two joint compliances (rad per N m) model the
gravity sag of joints 2 and 3: the link angle is the encoder angle plus compliance times the
gravity torque about that joint, ``q_link_i = q_i + c_i tau_i(q) / sign_i`` (the torque from
the nominal arm at the encoder angles; the error of that is second order). On the simulated
JACO2, fitting the DH table to the TRUE camera poses leaves 1.6 mm median without these terms
and 0.08 mm with them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from posegraph_map.geometry import invert, se3_log
from posegraph_map.kinematics import DHArm, gravity_torques

# (kind, joint index 0-based): the observable DH corrections, and each one's prior sigma key
DH_PARAMETERS: tuple[tuple[str, int], ...] = (
    ("offset", 1), ("offset", 2), ("offset", 3), ("offset", 4),
    ("a", 1), ("d", 2), ("d", 3), ("d", 4),
)
SAG_JOINTS = (1, 2)  # joints 2 and 3 carry the arm's weight
UNITS = {"offset": "rad", "a": "m", "d": "m", "compliance": "rad_per_nm"}


def parameters(arm: DHArm) -> tuple[tuple[str, int], ...]:
    """The corrections estimated for this arm: the DH ones, plus the sag compliances if it has masses."""
    return DH_PARAMETERS + (tuple(("compliance", j) for j in SAG_JOINTS) if arm.masses else ())


@dataclass
class ArmCorrection:
    """DH corrections (radians for offsets, metres for lengths) with their 1-sigma."""

    names: list[str]
    values: np.ndarray
    sigmas: np.ndarray
    cost_before: float
    cost_after: float

    def as_dict(self) -> dict:
        return {n: {"value": float(v), "sigma": float(s)} for n, v, s in zip(self.names, self.values, self.sigmas)}


def parameter_names(arm: DHArm) -> list[str]:
    return [f"joint{j + 1}.{kind}_{UNITS[kind]}" for kind, j in parameters(arm)]


def corrected_arm(arm: DHArm, delta: np.ndarray) -> DHArm:
    """The arm with the DH part of ``delta`` applied (the compliances act on the joints)."""
    d_a, d_d, d_o = np.zeros(arm.dof), np.zeros(arm.dof), np.zeros(arm.dof)
    for (kind, j), v in zip(parameters(arm), delta):
        if kind != "compliance":
            {"offset": d_o, "a": d_a, "d": d_d}[kind][j] += v
    return arm.with_errors(d_a_m=d_a, d_d_m=d_d, d_offset_rad=d_o)


def sag_torques(arm: DHArm, q_rad: np.ndarray) -> np.ndarray:
    """Gravity torques (N m) about the sag joints at these encoder angles (zeros without masses)."""
    return gravity_torques(arm, q_rad, joints=SAG_JOINTS) if arm.masses else np.zeros(len(SAG_JOINTS))


def _compliances(arm: DHArm, delta: np.ndarray) -> list[float]:
    return [v for (kind, _), v in zip(parameters(arm), delta) if kind == "compliance"]


def _sagged(arm: DHArm, compliance: list[float], q_rad: np.ndarray, tau_nm: np.ndarray) -> np.ndarray:
    q = np.array(q_rad, dtype=float)
    for c, t, j in zip(compliance, tau_nm, SAG_JOINTS):
        q[j] += c * t / arm.joints[j].theta_sign
    return q


def corrected_joints(arm: DHArm, delta: np.ndarray, q_rad: np.ndarray, tau_nm: np.ndarray | None = None) -> np.ndarray:
    """Link angles: the encoder angles plus the modelled gravity sag."""
    compliance = _compliances(arm, delta)
    if not compliance:
        return np.array(q_rad, dtype=float)
    return _sagged(arm, compliance, q_rad, sag_torques(arm, q_rad) if tau_nm is None else tau_nm)


def corrected_forward(arm: DHArm, delta: np.ndarray, q_rad: np.ndarray) -> np.ndarray:
    """T_base_hand of the corrected arm (DH corrections and sag) at encoder angles ``q_rad``."""
    return corrected_arm(arm, delta).forward(corrected_joints(arm, delta, q_rad))


def prior_sigmas(
    arm: DHArm, sigma_offset_rad: float, sigma_length_m: float, sigma_compliance_rad_per_nm: float = 2e-3
) -> np.ndarray:
    by_kind = {"offset": sigma_offset_rad, "a": sigma_length_m, "d": sigma_length_m, "compliance": sigma_compliance_rad_per_nm}
    return np.array([by_kind[kind] for kind, _ in parameters(arm)])


def fit_corrections(
    arm: DHArm,
    joints_rad: dict[int, np.ndarray],
    T_base_hand_target: dict[int, np.ndarray],
    cov_hand: dict[int, np.ndarray],
    sigma_prior: np.ndarray,
    delta0: np.ndarray | None = None,
) -> ArmCorrection:
    """Fit ``delta`` so that FK_delta(q_i) matches the graph's hand poses S^-1 W_i Y^-1."""
    ids = sorted(set(joints_rad) & set(T_base_hand_target))
    n = len(parameters(arm))
    tau = {i: sag_torques(arm, joints_rad[i]) for i in ids}
    whiten = {i: np.linalg.cholesky(np.linalg.inv(cov_hand[i])).T for i in ids}
    targets_inv = {i: invert(T_base_hand_target[i]) for i in ids}

    def residuals(delta: np.ndarray) -> np.ndarray:
        a, c = corrected_arm(arm, delta), _compliances(arm, delta)
        r = [whiten[i] @ se3_log(targets_inv[i] @ a.forward(_sagged(arm, c, joints_rad[i], tau[i]))) for i in ids]
        return np.concatenate(r + [delta / sigma_prior])

    x0 = np.zeros(n) if delta0 is None else np.asarray(delta0, float)
    before = float(np.sum(residuals(x0) ** 2))
    sol = least_squares(residuals, x0, method="lm", x_scale=sigma_prior)
    J = sol.jac
    try:
        cov = np.linalg.inv(J.T @ J)
        sig = np.sqrt(np.clip(np.diag(cov), 0, None))
    except np.linalg.LinAlgError:
        sig = np.full(n, np.nan)
    return ArmCorrection(parameter_names(arm), sol.x, sig, before, float(np.sum(sol.fun**2)))
