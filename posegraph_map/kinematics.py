"""Arm forward kinematics from a classic DH table (Kinova JACO2 j2n6s300 by default).

Each joint ``i`` contributes ``T_i = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i)`` with
``theta_i = sign_i * q_i + offset_i``; ``T_base_hand = T_1 ... T_6`` (hand = DH frame 6).
Joint angles are radians. The parameters live in YAML under ``calib/`` so a user can swap
in their arm's calibrated values.

The Jacobian is the derivative of the hand pose in its own tangent space (GTSAM's
right-perturbation convention, rotation first): ``T(q + dq) ~= T(q) @ Exp(J @ dq)``, so a
joint-noise covariance ``S_q`` becomes the hand-pose covariance ``J S_q J^T``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import yaml

from posegraph_map.errors import InputError
from posegraph_map.geometry import invert, se3_log

CALIB_DIR = Path(__file__).resolve().parents[1] / "calib"
ARM_MODELS = {"kinova-j2n6s300": "jaco2_j2n6s300.yaml"}
# libyaml's parser when PyYAML has it (the same safe constructor, so the same objects): a run reads the arm
# file about ten times, 0.06 s each with the pure-Python parser
_SAFE_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


@dataclass(frozen=True)
class DHJoint:
    """One revolute joint. ``continuous`` joints turn without end (any accumulated angle is valid);
    a limited joint's reported angle lies in ``[lower_rad, upper_rad]`` (None = no limits known)."""

    a_m: float
    d_m: float
    alpha_rad: float
    theta_sign: float = 1.0
    theta_offset_rad: float = 0.0
    continuous: bool = False
    lower_rad: float | None = None
    upper_rad: float | None = None


@dataclass(frozen=True)
class LumpedMass:
    """A point mass rigidly attached to DH frame ``frame``, ``fraction`` of the way to the next frame's origin."""

    frame: int
    fraction: float
    mass_kg: float


GRAVITY_BASE_M_S2 = np.array([0.0, 0.0, -9.81])  # gravity in an upright arm base's frame


@dataclass(frozen=True)
class DHArm:
    """A serial arm of revolute joints in classic DH form (optionally with lumped link masses)."""

    name: str
    joints: tuple[DHJoint, ...]
    masses: tuple[LumpedMass, ...] = ()

    @property
    def dof(self) -> int:
        return len(self.joints)

    def joint_transforms(self, q_rad: np.ndarray) -> list[np.ndarray]:
        q = np.asarray(q_rad, dtype=float).reshape(-1)
        if q.shape[0] != self.dof:
            raise ValueError(f"{self.name}: expected {self.dof} joint angles, got {q.shape[0]}")
        out = []
        for joint, qi in zip(self.joints, q):
            theta = joint.theta_sign * qi + joint.theta_offset_rad
            ct, st = np.cos(theta), np.sin(theta)
            ca, sa = np.cos(joint.alpha_rad), np.sin(joint.alpha_rad)
            out.append(
                np.array(
                    [
                        [ct, -st * ca, st * sa, joint.a_m * ct],
                        [st, ct * ca, -ct * sa, joint.a_m * st],
                        [0.0, sa, ca, joint.d_m],
                        [0.0, 0.0, 0.0, 1.0],
                    ]
                )
            )
        return out

    def forward(self, q_rad: np.ndarray) -> np.ndarray:
        """T_base_hand for joint angles in radians."""
        T = np.eye(4)
        for Ti in self.joint_transforms(q_rad):
            T = T @ Ti
        return T

    def forward_many(self, q_rad: np.ndarray) -> np.ndarray:
        """N x 4 x 4 T_base_hand for N x dof joint angles in radians (``forward`` of every row, vectorised)."""
        q = np.asarray(q_rad, dtype=float).reshape(-1, self.dof)
        T = np.broadcast_to(np.eye(4), (len(q), 4, 4)).copy()
        for k, joint in enumerate(self.joints):
            theta = joint.theta_sign * q[:, k] + joint.theta_offset_rad
            ct, st = np.cos(theta), np.sin(theta)
            ca, sa = np.cos(joint.alpha_rad), np.sin(joint.alpha_rad)
            Ti = np.zeros((len(q), 4, 4))
            Ti[:, 0, 0], Ti[:, 0, 1], Ti[:, 0, 2], Ti[:, 0, 3] = ct, -st * ca, st * sa, joint.a_m * ct
            Ti[:, 1, 0], Ti[:, 1, 1], Ti[:, 1, 2], Ti[:, 1, 3] = st, ct * ca, -ct * sa, joint.a_m * st
            Ti[:, 2, 1], Ti[:, 2, 2], Ti[:, 2, 3] = sa, ca, joint.d_m
            Ti[:, 3, 3] = 1.0
            T = T @ Ti
        return T

    def jacobian(self, q_rad: np.ndarray, step_rad: float = 1e-6) -> np.ndarray:
        """6 x dof body Jacobian (rotation rows first) by central differences."""
        q = np.asarray(q_rad, dtype=float).reshape(-1)
        J = np.zeros((6, self.dof))
        for k in range(self.dof):
            dq = np.zeros(self.dof)
            dq[k] = step_rad
            T_plus, T_minus = self.forward(q + dq), self.forward(q - dq)
            J[:, k] = se3_log(invert(T_minus) @ T_plus) / (2 * step_rad)
        return J

    def hand_covariance(self, q_rad: np.ndarray, sigma_joint_rad: float | np.ndarray) -> np.ndarray:
        """6x6 hand-pose covariance (rotation first, hand tangent space) from joint noise."""
        J = self.jacobian(q_rad)
        s = np.broadcast_to(np.asarray(sigma_joint_rad, dtype=float), (self.dof,))
        return J @ np.diag(s**2) @ J.T

    def with_errors(self, d_a_m=None, d_d_m=None, d_offset_rad=None) -> "DHArm":
        """A copy with per-joint additive errors in a, d and the joint offset."""
        zeros = np.zeros(self.dof)
        da = zeros if d_a_m is None else np.asarray(d_a_m, float)
        dd = zeros if d_d_m is None else np.asarray(d_d_m, float)
        do = zeros if d_offset_rad is None else np.asarray(d_offset_rad, float)
        joints = tuple(
            replace(j, a_m=j.a_m + da[k], d_m=j.d_m + dd[k], theta_offset_rad=j.theta_offset_rad + do[k])
            for k, j in enumerate(self.joints)
        )
        return DHArm(self.name + "+errors", joints, self.masses)

    def frames(self, q_rad: np.ndarray) -> list[np.ndarray]:
        """Cumulative transforms T_base_frame_i for i = 0..dof (frame 0 = base, frame dof = hand)."""
        Ts = [np.eye(4)]
        for Ti in self.joint_transforms(q_rad):
            Ts.append(Ts[-1] @ Ti)
        return Ts


def gravity_torques(
    arm: DHArm, q_rad: np.ndarray, masses: tuple[LumpedMass, ...] | None = None, joints: tuple[int, ...] = (1, 2)
) -> np.ndarray:
    """Gravity torques (N m) about the axes of the given joints (0-based) for an upright base.

    Joint ``i`` turns about the z axis of DH frame ``i`` and carries every mass attached to a
    frame ``>= i``. ``masses`` defaults to the arm's own (``arm.masses``).
    """
    masses = arm.masses if masses is None else masses
    Ts = arm.frames(q_rad)
    points = []
    for m in masses:
        a = Ts[m.frame][:3, 3]
        b = Ts[min(m.frame + 1, len(Ts) - 1)][:3, 3]
        points.append(a + m.fraction * (b - a))
    out = np.zeros(len(joints))
    for k, i in enumerate(joints):
        w, o = Ts[i][:3, 2], Ts[i][:3, 3]
        tau = 0.0
        for p, m in zip(points, masses):
            if m.frame >= i:
                tau += float(np.dot(w, np.cross(p - o, m.mass_kg * GRAVITY_BASE_M_S2)))
        out[k] = tau
    return out


def load_arm(model: str | Path) -> DHArm:
    """Load a DH arm by model name (``kinova-j2n6s300``) or from a YAML file path."""
    path = CALIB_DIR / ARM_MODELS[str(model)] if str(model) in ARM_MODELS else Path(model)
    if not path.is_file():
        known = ", ".join(ARM_MODELS)
        raise InputError(path, f"unknown arm model {str(model)!r} (known: {known}, or a path to a DH YAML file)")
    try:
        data = yaml.load(path.read_text(), Loader=_SAFE_LOADER)
        joints = tuple(_parse_joint(j) for j in data["joints"])
        masses = tuple(
            LumpedMass(int(m["frame"]), float(m["fraction"]), float(m["mass_kg"])) for m in data.get("lumped_masses") or ()
        )
    except (KeyError, TypeError, ValueError, yaml.YAMLError) as err:
        raise InputError(path, f"not a DH arm file ({err})") from err
    if not joints:
        raise InputError(path, "no joints")
    for k, m in enumerate(masses):
        if not (0 <= m.frame <= len(joints) and 0.0 <= m.fraction <= 1.0 and m.mass_kg >= 0.0):
            raise InputError(path, f"frame must be 0..{len(joints)}, fraction 0..1 and mass_kg >= 0", f"lumped_masses[{k}]")
    for k, j in enumerate(joints):
        if not all(np.isfinite([j.a_m, j.d_m, j.alpha_rad, j.theta_sign, j.theta_offset_rad])):
            raise InputError(path, "has a NaN or infinite parameter", f"joints[{k}]")
        if j.lower_rad is not None and not (np.isfinite([j.lower_rad, j.upper_rad]).all() and j.lower_rad < j.upper_rad):
            raise InputError(path, "limits_rad must be two finite numbers, lower first", f"joints[{k}]")
        if j.continuous and j.lower_rad is not None:
            raise InputError(path, "a continuous joint has no limits_rad", f"joints[{k}]")
    return DHArm(str(data.get("model", path.stem)), joints, masses)


def _parse_joint(j: dict) -> DHJoint:
    """One ``joints:`` entry: DH numbers, then ``continuous: true`` or ``limits_rad: [lower, upper]`` (both optional)."""
    if not isinstance(j, dict):
        raise TypeError(f"each joint must be a mapping, got {j!r}")
    limits = j.get("limits_rad")
    if limits is not None and (not isinstance(limits, (list, tuple)) or len(limits) != 2):
        raise ValueError(f"limits_rad must be [lower, upper], got {limits!r}")
    continuous = j.get("continuous", False)
    if not isinstance(continuous, bool):
        raise ValueError(f"continuous must be true or false, got {continuous!r}")
    return DHJoint(
        a_m=float(j["a_m"]),
        d_m=float(j["d_m"]),
        alpha_rad=float(j["alpha_rad"]),
        theta_sign=float(j.get("theta_sign", 1.0)),
        theta_offset_rad=float(j.get("theta_offset_rad", 0.0)),
        continuous=continuous,
        lower_rad=None if limits is None else float(limits[0]),
        upper_rad=None if limits is None else float(limits[1]),
    )
