"""The simulated robot: true vs nominal JACO2 parameters, gravity sag, encoders, IK.

The arm's TRUE joints ``q_link`` (the link angles after gravity deflection) with the TRUE
DH parameters give the true hand pose. The encoders read the motor side,
``q_encoder = q_link - sag(q_link)``, plus a little noise; the controller REPORTS
``FK_nominal(q_encoder)``. So the reported-vs-true error is systematic (link lengths,
joint offsets, sag) and correlated between nearby poses, like a real arm's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from posegraph_map.geometry import adjoint, invert, make_T, matrix_from_rotvec, se3_exp
from posegraph_map import kinematics
from posegraph_map.kinematics import DHArm, LumpedMass
from posegraph_map.simulator.config import RobotConfig

# Lumped JACO2 link masses (kg) at points of the DH chain: (frame index, fraction of the
# way to the next frame origin). Rough values from Kinova's j2n6s300 URDF inertials.
_LUMPED_MASSES = tuple(
    LumpedMass(f, frac, m) for f, frac, m in ((1, 0.5, 0.85), (3, 0.5, 0.61), (4, 0.5, 0.41), (5, 0.5, 0.41), (6, 0.0, 1.10))
)
# Loose JACO2 limits on joints 2 and 3 (radians, this DH model's q): 47..313 deg, 19..341 deg.
JOINT_LIMITS_RAD = {1: (math.radians(47), math.radians(313)), 2: (math.radians(19), math.radians(341))}
SEED_CONFIGS_RAD = (
    (4.80, 2.92, 1.00, 4.20, 1.45, 1.32),  # Kinova home
    (1.57, 3.14, 1.57, 0.0, 3.14, 0.0),
    (4.71, 2.50, 0.70, 3.14, 2.00, 0.0),
    (4.71, 3.50, 2.00, 0.0, 1.50, 3.14),
    (1.57, 2.20, 0.60, 0.0, 2.50, 1.57),
)


def frame_origins(arm: DHArm, q_rad: np.ndarray) -> tuple[list[np.ndarray], np.ndarray]:
    """Cumulative transforms T_base_frame_i for i = 0..6 and the hand pose."""
    Ts = arm.frames(q_rad)
    return Ts, Ts[-1]


def body_jacobian(arm: DHArm, q_rad: np.ndarray) -> np.ndarray:
    """Analytic 6 x dof body Jacobian, rotation first: T(q + dq) ~= T(q) Exp(J dq) (matches DHArm.jacobian)."""
    Ts, T = frame_origins(arm, q_rad)
    Ad_inv = adjoint(invert(T))
    J = np.zeros((6, arm.dof))
    for i, joint in enumerate(arm.joints):
        w = Ts[i][:3, 2]
        o = Ts[i][:3, 3]
        J[:, i] = joint.theta_sign * (Ad_inv @ np.concatenate([w, np.cross(o, w)]))
    return J


class FastChain:
    """The DH chain of a DHArm, vectorised over joints: fast FK and Jacobian for IK loops."""

    def __init__(self, arm: DHArm):
        self.a = np.array([j.a_m for j in arm.joints])
        self.d = np.array([j.d_m for j in arm.joints])
        self.ca = np.cos([j.alpha_rad for j in arm.joints])
        self.sa = np.sin([j.alpha_rad for j in arm.joints])
        self.sign = np.array([j.theta_sign for j in arm.joints])
        self.offset = np.array([j.theta_offset_rad for j in arm.joints])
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


def _signed(rng: np.random.Generator, lo: float, hi: float, n: int) -> np.ndarray:
    return rng.uniform(lo, hi, n) * rng.choice([-1.0, 1.0], n)


def true_arm(nominal: DHArm, config: RobotConfig, rng: np.random.Generator) -> DHArm:
    """Nominal DH parameters with link-length and joint-offset errors (the arm as built)."""
    n = nominal.dof
    lo, hi = (x * 1e-3 for x in config.link_length_error_mm)
    d_a = np.array([_signed(rng, lo, hi, 1)[0] if abs(j.a_m) > 0 else 0.0 for j in nominal.joints])
    d_d = np.array([_signed(rng, lo, hi, 1)[0] if abs(j.d_m) > 0 else 0.0 for j in nominal.joints])
    lo_o, hi_o = (math.radians(x) for x in config.joint_offset_error_deg)
    d_off = _signed(rng, lo_o, hi_o, n)
    arm = nominal.with_errors(d_a, d_d, d_off)
    return DHArm(nominal.name + "-true", arm.joints)


@dataclass(frozen=True)
class GravitySag:
    """Joint deflection proportional to the gravity torque on joints 2 and 3."""

    compliance_rad_per_nm: tuple[float, float]  # joints 2 and 3

    @staticmethod
    def from_config(arm: DHArm, config: RobotConfig) -> "GravitySag":
        # Reference: arm stretched horizontally (q2 = q3 = pi/2 puts upper arm and forearm level).
        q_ref = np.array([0.0, math.pi / 2, math.pi, 0.0, math.pi, 0.0])
        tau = gravity_torques(arm, _stretched_horizontal(arm, q_ref))
        c = tuple(math.radians(s) / max(abs(t), 1e-6) for s, t in zip(config.sag_at_full_torque_deg, tau))
        return GravitySag(c)

    def deflection_rad(self, arm: DHArm, q_link_rad: np.ndarray) -> np.ndarray:
        tau = gravity_torques(arm, q_link_rad)
        d = np.zeros(arm.dof)
        for k, i in enumerate((1, 2)):
            d[i] = self.compliance_rad_per_nm[k] * tau[k] / arm.joints[i].theta_sign
        return d


def _stretched_horizontal(arm: DHArm, q_guess: np.ndarray) -> np.ndarray:
    """Find q2, q3 that put the wrist at the shoulder's height, farthest out (numerically)."""
    best, best_r = q_guess, -1.0
    chain = FastChain(arm)
    for q2 in np.linspace(0.9, 5.4, 46):
        for q3 in np.linspace(0.4, 5.9, 56):
            q = np.array([0.0, q2, q3, 0.0, math.pi, 0.0])
            Ts = chain.frames(q)
            p = Ts[4][:3, 3]
            if abs(p[2] - Ts[1][2, 3]) < 0.03:
                r = float(np.hypot(p[0], p[1]))
                if r > best_r:
                    best, best_r = q, r
    return best


def gravity_torques(arm: DHArm, q_link_rad: np.ndarray) -> tuple[float, float]:
    """Gravity torques (N m) about the axes of joints 2 and 3 from lumped link masses."""
    tau = kinematics.gravity_torques(arm, q_link_rad, _LUMPED_MASSES)
    return float(tau[0]), float(tau[1])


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
