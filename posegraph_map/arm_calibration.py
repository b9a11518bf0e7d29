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
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from posegraph_map.geometry import invert, se3_log
from posegraph_map.kinematics import DHArm

# (kind, joint index 0-based): the observable DH corrections, and each one's prior sigma key
PARAMETERS: tuple[tuple[str, int], ...] = (
    ("offset", 1), ("offset", 2), ("offset", 3), ("offset", 4),
    ("a", 1), ("d", 2), ("d", 3), ("d", 4),
)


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


def parameter_names() -> list[str]:
    unit = {"offset": "rad", "a": "m", "d": "m"}
    return [f"joint{j + 1}.{kind}_{unit[kind]}" for kind, j in PARAMETERS]


def corrected_arm(arm: DHArm, delta: np.ndarray) -> DHArm:
    d_a, d_d, d_o = np.zeros(arm.dof), np.zeros(arm.dof), np.zeros(arm.dof)
    for (kind, j), v in zip(PARAMETERS, delta):
        {"offset": d_o, "a": d_a, "d": d_d}[kind][j] += v
    return arm.with_errors(d_a_m=d_a, d_d_m=d_d, d_offset_rad=d_o)


def prior_sigmas(sigma_offset_rad: float, sigma_length_m: float) -> np.ndarray:
    return np.array([sigma_offset_rad if kind == "offset" else sigma_length_m for kind, _ in PARAMETERS])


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
    whiten = {i: np.linalg.cholesky(np.linalg.inv(cov_hand[i])).T for i in ids}
    targets_inv = {i: invert(T_base_hand_target[i]) for i in ids}

    def residuals(delta: np.ndarray) -> np.ndarray:
        a = corrected_arm(arm, delta)
        r = [whiten[i] @ se3_log(targets_inv[i] @ a.forward(joints_rad[i])) for i in ids]
        return np.concatenate(r + [delta / sigma_prior])

    x0 = np.zeros(len(PARAMETERS)) if delta0 is None else np.asarray(delta0, float)
    before = float(np.sum(residuals(x0) ** 2))
    sol = least_squares(residuals, x0, method="lm", x_scale=sigma_prior)
    J = sol.jac
    try:
        cov = np.linalg.inv(J.T @ J)
        sig = np.sqrt(np.clip(np.diag(cov), 0, None))
    except np.linalg.LinAlgError:
        sig = np.full(len(PARAMETERS), np.nan)
    return ArmCorrection(parameter_names(), sol.x, sig, before, float(np.sum(sol.fun**2)))
