"""The simulator's own classic-DH forward kinematics and its own nominal JACO2 table.

This is deliberately NOT ``posegraph_map.kinematics``: the simulated world must not share
code or constants with the estimator's models. Each joint contributes
``T_i = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i)`` with ``theta_i = sign_i * q_i + offset_i``;
the hand is DH frame 6. Lengths in metres, angles in radians.

The nominal table is what a JACO2 controller states about itself: the values Kinova ships
in the arm's DSP (Kinovarobotics/kinova-ros, kinova_driver/src/kinova_arm_kinematics.cpp;
the same in RIVeR-Lab/wpi_jaco). Link lengths D1 0.2755, D2 0.41, D3 0.2073, D4 = D5 =
0.0741, D6 0.160, e2 0.0098 m; wrist bend 60 deg, k = sin(30 deg) / sin(60 deg).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

_K = math.sin(math.radians(30)) / math.sin(math.radians(60))
_D1, _D2, _D3, _D4, _D5, _D6, _E2 = 0.2755, 0.41, 0.2073, 0.0741, 0.0741, 0.160, 0.0098
_PI = math.pi


@dataclass(frozen=True)
class DHChain:
    """A serial chain of revolute joints in classic DH form; arrays of length ``dof``."""

    name: str
    a_m: tuple[float, ...]
    d_m: tuple[float, ...]
    alpha_rad: tuple[float, ...]
    theta_offset_rad: tuple[float, ...]
    theta_sign: tuple[float, ...]

    @property
    def dof(self) -> int:
        return len(self.a_m)

    def link_transforms(self, q_rad: np.ndarray) -> np.ndarray:
        """dof x 4 x 4: the transform of each joint's DH link at joint angles ``q_rad``."""
        q = np.asarray(q_rad, dtype=float).reshape(-1)
        if q.shape[0] != self.dof:
            raise ValueError(f"{self.name}: expected {self.dof} joint angles, got {q.shape[0]}")
        th = np.asarray(self.theta_sign) * q + np.asarray(self.theta_offset_rad)
        ct, st = np.cos(th), np.sin(th)
        ca, sa = np.cos(self.alpha_rad), np.sin(self.alpha_rad)
        a, d = np.asarray(self.a_m), np.asarray(self.d_m)
        T = np.zeros((self.dof, 4, 4))
        T[:, 0, 0], T[:, 0, 1], T[:, 0, 2], T[:, 0, 3] = ct, -st * ca, st * sa, a * ct
        T[:, 1, 0], T[:, 1, 1], T[:, 1, 2], T[:, 1, 3] = st, ct * ca, -ct * sa, a * st
        T[:, 2, 1], T[:, 2, 2], T[:, 2, 3] = sa, ca, d
        T[:, 3, 3] = 1.0
        return T

    def frames(self, q_rad: np.ndarray) -> list[np.ndarray]:
        """Cumulative T_base_frame_i for i = 0..dof (frame 0 = base, frame dof = hand)."""
        out = [np.eye(4)]
        for Ti in self.link_transforms(q_rad):
            out.append(out[-1] @ Ti)
        return out

    def forward(self, q_rad: np.ndarray) -> np.ndarray:
        """T_base_hand at joint angles ``q_rad``."""
        return self.frames(q_rad)[-1]

    def perturbed(self, name: str, d_a_m=0.0, d_d_m=0.0, d_alpha_rad=0.0, d_offset_rad=0.0) -> "DHChain":
        """A copy with additive per-joint errors (scalars or arrays of length dof)."""

        def add(values, delta):
            return tuple(float(v) for v in np.asarray(values, float) + np.broadcast_to(np.asarray(delta, float), (self.dof,)))

        return DHChain(name, add(self.a_m, d_a_m), add(self.d_m, d_d_m), add(self.alpha_rad, d_alpha_rad),
                       add(self.theta_offset_rad, d_offset_rad), self.theta_sign)

    def minus(self, other: "DHChain") -> dict[str, list[float]]:
        """Per-parameter differences self - other (metres / radians), for the truth files."""
        return {
            "a_m": [x - y for x, y in zip(self.a_m, other.a_m)],
            "d_m": [x - y for x, y in zip(self.d_m, other.d_m)],
            "alpha_rad": [x - y for x, y in zip(self.alpha_rad, other.alpha_rad)],
            "theta_offset_rad": [x - y for x, y in zip(self.theta_offset_rad, other.theta_offset_rad)],
        }

    def as_rows(self) -> list[dict[str, float]]:
        """One dict per joint in the ``posegraph-map/arm-dh@1`` file's joint schema."""
        return [
            {"a_m": a, "d_m": d, "alpha_rad": al, "theta_sign": s, "theta_offset_rad": o}
            for a, d, al, o, s in zip(self.a_m, self.d_m, self.alpha_rad, self.theta_offset_rad, self.theta_sign)
        ]


JACO2_NOMINAL = DHChain(
    name="kinova-j2n6s300",
    a_m=(0.0, _D2, 0.0, 0.0, 0.0, 0.0),
    d_m=(_D1, 0.0, -_E2, -(_D3 + _K * _D4), -(_K * _D4 + _K * _D5), -(_K * _D5 + _D6)),
    alpha_rad=(_PI / 2, _PI, _PI / 2, _PI / 3, _PI / 3, _PI),
    theta_offset_rad=(0.0, -_PI / 2, _PI / 2, 0.0, -_PI, _PI / 2),
    theta_sign=(-1.0, 1.0, 1.0, 1.0, 1.0, 1.0),
)
SHOULDER_HEIGHT_M = _D1  # joint 2 above the base
