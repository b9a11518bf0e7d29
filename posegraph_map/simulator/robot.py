"""The simulated robot's motion: fast DH chains, inverse kinematics, station and hand-eye errors.

IK runs on the TRUE chain (``arm_truth``) so the true link angles reach the planned camera
pose; what the encoders then read and the controller reports is ``arm_truth``'s business.
"""

from __future__ import annotations

import math

import numpy as np

from posegraph_map.geometry import adjoint, invert, make_T, matrix_from_rotvec, se3_exp
from posegraph_map.simulator.config import RobotConfig
from posegraph_map.simulator.dh_chain import DHChain

# Loose JACO2 limits on joints 2 and 3 (radians, this DH model's q): 47..313 deg, 19..341 deg.
JOINT_LIMITS_RAD = {1: (math.radians(47), math.radians(313)), 2: (math.radians(19), math.radians(341))}
SEED_CONFIGS_RAD = (
    (4.80, 2.92, 1.00, 4.20, 1.45, 1.32),  # Kinova home
    (1.57, 3.14, 1.57, 0.0, 3.14, 0.0),
    (4.71, 2.50, 0.70, 3.14, 2.00, 0.0),
    (4.71, 3.50, 2.00, 0.0, 1.50, 3.14),
    (1.57, 2.20, 0.60, 0.0, 2.50, 1.57),
)


def frame_origins(arm: DHChain, q_rad: np.ndarray) -> tuple[list[np.ndarray], np.ndarray]:
    """Cumulative transforms T_base_frame_i for i = 0..6 and the hand pose."""
    Ts = arm.frames(q_rad)
    return Ts, Ts[-1]


def body_jacobian(arm: DHChain, q_rad: np.ndarray) -> np.ndarray:
    """Analytic 6 x dof body Jacobian, rotation first: T(q + dq) ~= T(q) Exp(J dq)."""
    Ts, T = frame_origins(arm, q_rad)
    Ad_inv = adjoint(invert(T))
    J = np.zeros((6, arm.dof))
    for i in range(arm.dof):
        w = Ts[i][:3, 2]
        o = Ts[i][:3, 3]
        J[:, i] = arm.theta_sign[i] * (Ad_inv @ np.concatenate([w, np.cross(o, w)]))
    return J


class FastChain:
    """A DHChain vectorised over joints: fast FK and Jacobian for IK loops."""

    def __init__(self, arm: DHChain):
        self.a = np.array(arm.a_m)
        self.d = np.array(arm.d_m)
        self.ca = np.cos(arm.alpha_rad)
        self.sa = np.sin(arm.alpha_rad)
        self.sign = np.array(arm.theta_sign)
        self.offset = np.array(arm.theta_offset_rad)
        self.n = arm.dof

    def frames(self, q_rad: np.ndarray) -> np.ndarray:
        """(dof + 1) x 4 x 4 cumulative transforms, frame 0 = base."""
        th = self.sign * q_rad + self.offset
        ct, st = np.cos(th), np.sin(th)
        T = np.zeros((self.n, 4, 4))
        T[:, 0, 0] = ct
        T[:, 0, 1] = -st * self.ca
        T[:, 0, 2] = st * self.sa
        T[:, 0, 3] = self.a * ct
        T[:, 1, 0] = st
        T[:, 1, 1] = ct * self.ca
        T[:, 1, 2] = -ct * self.sa
        T[:, 1, 3] = self.a * st
        T[:, 2, 1] = self.sa
        T[:, 2, 2] = self.ca
        T[:, 2, 3] = self.d
        T[:, 3, 3] = 1.0
        out = np.empty((self.n + 1, 4, 4))
        out[0] = np.eye(4)
        for i in range(self.n):
            out[i + 1] = out[i] @ T[i]
        return out

    def error_and_jacobian(self, q_rad: np.ndarray, T_target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Body-frame pose error [log(R^T R_t); R^T (p_t - p)] and its Jacobian (6 x dof)."""
        F = self.frames(q_rad)
        R, p = F[-1, :3, :3], F[-1, :3, 3]
        err = np.concatenate([_rotvec(R.T @ T_target[:3, :3]), R.T @ (T_target[:3, 3] - p)])
        w = F[:-1, :3, 2]  # joint axes in base
        r = p - F[:-1, :3, 3]
        lin = np.empty_like(w)  # w x r, written out: np.cross is slow on small arrays
        lin[:, 0] = w[:, 1] * r[:, 2] - w[:, 2] * r[:, 1]
        lin[:, 1] = w[:, 2] * r[:, 0] - w[:, 0] * r[:, 2]
        lin[:, 2] = w[:, 0] * r[:, 1] - w[:, 1] * r[:, 0]
        J = np.vstack([(w @ R).T, (lin @ R).T]) * self.sign
        return err, J


def _rotvec(R: np.ndarray) -> np.ndarray:
    c = (R[0, 0] + R[1, 1] + R[2, 2] - 1.0) * 0.5
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) * 0.5
    if c > 0.999999:
        return v
    if c < -0.99:  # near pi: slow but exact
        from posegraph_map.geometry import rotvec_from_matrix

        return rotvec_from_matrix(R)
    angle = math.acos(max(-1.0, min(1.0, c)))
    return v * (angle / math.sin(angle))


def within_limits(q_rad: np.ndarray) -> bool:
    return all(lo <= q_rad[i] <= hi for i, (lo, hi) in JOINT_LIMITS_RAD.items())


def wrap_joints(q_rad: np.ndarray) -> np.ndarray:
    """Every joint into [0, 2 pi), like the Kinova SDK's 0..360 degrees."""
    return np.asarray(q_rad, float) % (2 * math.pi)


def solve_ik(
    chain: FastChain,
    T_base_hand_target: np.ndarray,
    seeds: list[np.ndarray],
    accept=None,
    max_iterations: int = 120,
    damping: float = 0.02,
    tol: float = 1e-11,
) -> np.ndarray | None:
    """Damped least squares from several seeds; the first solution within limits (and ``accept``) wins."""
    eye = np.eye(6)
    for seed in seeds:
        q = np.array(seed, float)
        ok = False
        for it in range(max_iterations):
            err, J = chain.error_and_jacobian(q, T_base_hand_target)
            e = float(np.linalg.norm(err))
            if e < tol:
                ok = True
                break
            if (it == 25 and e > 3e-2) or (it == 60 and e > 1e-4):  # stuck: next seed
                break
            lam2 = (damping * min(1.0, 10 * e)) ** 2
            dq = J.T @ np.linalg.solve(J @ J.T + lam2 * eye, err)
            step = float(np.max(np.abs(dq)))
            if step > 0.4:
                dq *= 0.4 / step
            q = q + dq
        if not ok:
            continue
        q = wrap_joints(q)
        if not within_limits(q):
            continue
        if accept is not None and not accept(q):
            continue
        return q
    return None


# --------------------------------------------------------------------------- errors


def perturbed_hand_eye(T_hand_camera_nominal: np.ndarray, config: RobotConfig, rng: np.random.Generator) -> np.ndarray:
    """Nominal hand-eye composed with an error of the configured size (random direction)."""
    dt = rng.normal(size=3)
    dt *= config.hand_eye_error_translation_mm * 1e-3 / np.linalg.norm(dt)
    dr = rng.normal(size=3)
    dr *= math.radians(config.hand_eye_error_rotation_deg) / np.linalg.norm(dr)
    return T_hand_camera_nominal @ make_T(matrix_from_rotvec(dr), dt)


def perturbed_station(T_world_base_nominal: np.ndarray, config: RobotConfig, rng: np.random.Generator) -> np.ndarray:
    """True station pose: a few cm in the floor plane, yaw of about a degree, smaller tilts."""
    s_t = config.station_error_translation_m
    s_r = math.radians(config.station_error_rotation_deg)
    xi = np.array([rng.normal(0, s_r / 3), rng.normal(0, s_r / 3), rng.normal(0, s_r), rng.normal(0, s_t), rng.normal(0, s_t), rng.normal(0, s_t / 5)])
    return T_world_base_nominal @ se3_exp(xi)
