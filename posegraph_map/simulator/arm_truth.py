"""The simulated JACO2 as built: its true geometry and what happens between link and encoder.

The arm's TRUE link angles ``q_link`` with the TRUE DH chain give the true hand pose. The
encoders sit on the motor side of each joint's harmonic drive, so what they read differs
from the link angle by the joint's compliance under gravity, its backlash, the drive's
periodic transmission error and the encoder's own eccentricity, plus white noise:

    q_encoder = q_link - C tau(q_link) / sign + (b / 2) s - P(q_link) + E(q_link) + noise

``tau`` is the gravity torque about each joint axis from the simulator's own link masses
(gravity in the TRUE, slightly tilted base frame), ``s`` the sign of each joint's last
move, ``P`` the once- and twice-per-turn drive error and ``E`` the once-per-turn
eccentricity. The controller reports ``FK_nominal(q_encoder)``.

``ideal_arm`` is the old world kept for tests of the machinery: only the non-zero DH
lengths and the joint offsets err, and joints 2 and 3 sag by the estimator's lumped-mass
torque model, on purpose (its masses are copied here, not imported).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from posegraph_map.simulator.config import ArmTruthConfig, RobotConfig
from posegraph_map.simulator.dh_chain import DHChain

GRAVITY_M_S2 = 9.81
UPRIGHT_GRAVITY_BASE = np.array([0.0, 0.0, -GRAVITY_M_S2])


@dataclass(frozen=True)
class PointMass:
    """A point mass rigidly attached to DH frame ``frame`` at ``offset_m`` in that frame's coordinates."""

    frame: int
    offset_m: tuple[float, float, float]
    mass_kg: float


# The simulator's own link masses (kg) and centres of mass (in the DH frame each link is
# rigid in), after the inertials of Kinova's j2n6s300 URDF (kinova-ros, kinova_description):
# upper arm 0.99, forearm 0.68, the two wrist links 0.43 each, the three-finger hand 0.73,
# plus a D435 (0.072) on a 0.08 kg mount. Per seed each mass is scaled (ArmTruthConfig.mass_scale).
OWN_MASSES = (
    PointMass(2, (-0.205, 0.0, 0.012), 0.99),  # upper arm, shoulder at (-a2, 0, 0) of frame 2
    PointMass(3, (0.002, 0.004, -0.118), 0.68),  # forearm, along -z of frame 3
    PointMass(4, (0.0, 0.012, -0.038), 0.43),  # wrist link 1
    PointMass(5, (0.0, -0.010, -0.040), 0.43),  # wrist link 2
    PointMass(6, (0.0, 0.0, -0.070), 0.73),  # the hand, behind the end-effector point
    PointMass(6, (0.0, 0.055, -0.060), 0.15),  # the camera and its mount
)


@dataclass(frozen=True)
class JointErrors:
    """Per joint (arrays of length dof), radians: what lies between link angle and encoder reading."""

    compliance_rad_per_nm: np.ndarray
    backlash_rad: np.ndarray  # full width
    periodic_amplitude_rad: np.ndarray  # dof x 2: once, twice per turn
    periodic_phase_rad: np.ndarray  # dof x 2
    eccentricity_rad: np.ndarray
    eccentricity_phase_rad: np.ndarray
    encoder_noise_rad: float


@dataclass(frozen=True)
class TrueArm:
    """The arm as built: true chain, masses, joint errors. ``ideal`` uses the old sag model instead."""

    nominal: DHChain
    geometry: DHChain
    masses: tuple[PointMass, ...]
    joints: JointErrors
    ideal_sag: "IdealSag | None" = None
    gravity_world: np.ndarray = field(default_factory=UPRIGHT_GRAVITY_BASE.copy)  # m/s^2 in the world frame (= station 0's base)

    # -- gravity ----------------------------------------------------------------------
    def gravity_torques(self, q_link_rad: np.ndarray, gravity_base: np.ndarray = UPRIGHT_GRAVITY_BASE) -> np.ndarray:
        """Gravity torque (N m) about each joint's axis; joint i turns every mass attached to frames > i."""
        Ts = self.geometry.frames(q_link_rad)
        points = [Ts[m.frame][:3, :3] @ np.asarray(m.offset_m) + Ts[m.frame][:3, 3] for m in self.masses]
        tau = np.zeros(self.geometry.dof)
        for i in range(self.geometry.dof):
            w, o = Ts[i][:3, 2], Ts[i][:3, 3]
            for p, m in zip(points, self.masses):
                if m.frame > i:
                    tau[i] += float(np.dot(w, np.cross(p - o, m.mass_kg * gravity_base)))
        return tau

    def deflection_rad(self, q_link_rad: np.ndarray, gravity_base: np.ndarray = UPRIGHT_GRAVITY_BASE) -> np.ndarray:
        """Link angle minus motor-side angle from the joints' compliance, in joint (q) units."""
        if self.ideal_sag is not None:
            return self.ideal_sag.deflection_rad(self.geometry, q_link_rad)
        sign = np.asarray(self.geometry.theta_sign)
        return self.joints.compliance_rad_per_nm * self.gravity_torques(q_link_rad, gravity_base) / sign

    # -- encoder ----------------------------------------------------------------------
    def error_terms(self, q_link_rad: np.ndarray, direction: np.ndarray, gravity_base: np.ndarray) -> dict[str, np.ndarray]:
        """Each term of ``q_encoder - q_link`` (radians per joint) before the noise, by name."""
        q = np.asarray(q_link_rad, float)
        j = self.joints
        k = np.array([1.0, 2.0])
        periodic = np.sum(j.periodic_amplitude_rad * np.sin(q[:, None] * k[None, :] + j.periodic_phase_rad), axis=1)
        return {
            "compliance": -self.deflection_rad(q, gravity_base),
            "backlash": 0.5 * j.backlash_rad * np.sign(direction),
            "periodic": -periodic,
            "eccentricity": j.eccentricity_rad * np.sin(q + j.eccentricity_phase_rad),
        }

    def encoder_reading(self, q_link_rad: np.ndarray, direction: np.ndarray, gravity_base: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """What the joint encoders report for true link angles ``q_link_rad`` reached moving in ``direction``."""
        terms = self.error_terms(q_link_rad, direction, gravity_base)
        noise = rng.normal(0, self.joints.encoder_noise_rad, self.geometry.dof)
        return np.asarray(q_link_rad, float) + sum(terms.values()) + noise

    def describe(self) -> dict:
        """The planted values, for truth/arm_errors.yaml (units in the keys)."""
        j = self.joints
        diff = self.geometry.minus(self.nominal)
        out = {
            "model": "ideal" if self.ideal_sag is not None else "as-built",
            "dh_error": {
                "a_mm": [round(v * 1e3, 6) for v in diff["a_m"]],
                "d_mm": [round(v * 1e3, 6) for v in diff["d_m"]],
                "alpha_deg": [round(math.degrees(v), 6) for v in diff["alpha_rad"]],
                "theta_offset_deg": [round(math.degrees(v), 6) for v in diff["theta_offset_rad"]],
            },
            "encoder_noise_deg": math.degrees(j.encoder_noise_rad),
        }
        if self.ideal_sag is not None:
            out["sag_compliance_deg_per_nm_joints_2_3"] = [math.degrees(c) for c in self.ideal_sag.compliance_rad_per_nm]
            return out
        out.update({
            "masses": [{"frame": m.frame, "offset_m": list(m.offset_m), "mass_kg": m.mass_kg} for m in self.masses],
            "compliance_deg_per_nm": [math.degrees(v) for v in j.compliance_rad_per_nm],
            "backlash_deg": [math.degrees(v) for v in j.backlash_rad],
            "periodic_error_deg": {"once_per_turn": [math.degrees(v) for v in j.periodic_amplitude_rad[:, 0]],
                                   "twice_per_turn": [math.degrees(v) for v in j.periodic_amplitude_rad[:, 1]],
                                   "phase_rad": j.periodic_phase_rad.tolist()},
            "encoder_eccentricity_deg": [math.degrees(v) for v in j.eccentricity_rad],
            "encoder_eccentricity_phase_rad": j.eccentricity_phase_rad.tolist(),
            "gravity_world_m_s2": self.gravity_world.tolist(),
            "floor_tilt_deg": math.degrees(math.acos(min(1.0, -self.gravity_world[2] / GRAVITY_M_S2))),
            "gravity": "gravity_world seen in the true base frame of each station (tilted with it)",
        })
        return out


def _signed(rng: np.random.Generator, lo: float, hi: float, n: int) -> np.ndarray:
    return rng.uniform(lo, hi, n) * rng.choice([-1.0, 1.0], n)


def as_built_arm(nominal: DHChain, config: ArmTruthConfig, encoder_noise_deg: float, rng: np.random.Generator) -> TrueArm:
    """Every DH parameter perturbed, own masses, compliance of joints 1-5, backlash, drive and encoder errors."""
    n = nominal.dof
    lo, hi = (x * 1e-3 for x in config.dh_length_error_mm)
    lo_a, hi_a = (math.radians(x) for x in config.dh_angle_error_deg)
    geometry = nominal.perturbed(
        nominal.name + "-as-built", _signed(rng, lo, hi, n), _signed(rng, lo, hi, n), _signed(rng, lo_a, hi_a, n), _signed(rng, lo_a, hi_a, n)
    )
    scale = rng.uniform(*config.mass_scale, len(OWN_MASSES))
    masses = tuple(PointMass(m.frame, m.offset_m, m.mass_kg * float(s)) for m, s in zip(OWN_MASSES, scale))
    compliance = np.zeros(n)
    compliance[:3] = np.radians(rng.uniform(*config.compliance_deg_per_nm, 3))
    compliance[3:5] = np.radians(rng.uniform(*config.wrist_compliance_deg_per_nm, 2))
    joints = JointErrors(
        compliance_rad_per_nm=compliance,
        backlash_rad=np.radians(rng.uniform(*config.backlash_deg, n)),
        periodic_amplitude_rad=np.radians(rng.uniform(*config.periodic_error_deg, (n, 2))),
        periodic_phase_rad=rng.uniform(0, 2 * math.pi, (n, 2)),
        eccentricity_rad=np.radians(rng.uniform(*config.encoder_eccentricity_deg, n)),
        eccentricity_phase_rad=rng.uniform(0, 2 * math.pi, n),
        encoder_noise_rad=math.radians(encoder_noise_deg),
    )
    tilt = math.radians(rng.uniform(*config.floor_tilt_deg))
    azimuth = rng.uniform(0, 2 * math.pi)
    gravity = GRAVITY_M_S2 * np.array([math.sin(tilt) * math.cos(azimuth), math.sin(tilt) * math.sin(azimuth), -math.cos(tilt)])
    return TrueArm(nominal, geometry, masses, joints, gravity_world=gravity)


# --------------------------------------------------------------------------- the ideal world

# The estimator's lumped masses (frame, fraction of the way to the next frame origin, kg),
# copied on purpose: the ideal world plants exactly what the estimator models.
IDEAL_LUMPED_MASSES = ((1, 0.5, 0.85), (3, 0.5, 0.61), (4, 0.5, 0.41), (5, 0.5, 0.41), (6, 0.0, 1.10))


def _ideal_torques(chain: DHChain, q_rad: np.ndarray) -> tuple[float, float]:
    """Upright-base gravity torques (N m) about joints 2 and 3 from the lumped masses."""
    Ts = chain.frames(q_rad)
    points = []
    for frame, frac, _m in IDEAL_LUMPED_MASSES:
        a, b = Ts[frame][:3, 3], Ts[min(frame + 1, len(Ts) - 1)][:3, 3]
        points.append(a + frac * (b - a))
    out = []
    for i in (1, 2):
        w, o = Ts[i][:3, 2], Ts[i][:3, 3]
        tau = 0.0
        for p, (frame, _f, m) in zip(points, IDEAL_LUMPED_MASSES):
            if frame >= i:
                tau += float(np.dot(w, np.cross(p - o, m * UPRIGHT_GRAVITY_BASE)))
        out.append(tau)
    return out[0], out[1]


@dataclass(frozen=True)
class IdealSag:
    """Joint deflection proportional to the gravity torque on joints 2 and 3 (the estimator's model)."""

    compliance_rad_per_nm: tuple[float, float]

    @staticmethod
    def from_config(chain: DHChain, config: RobotConfig) -> "IdealSag":
        q_ref = np.array([0.0, math.pi / 2, math.pi, 0.0, math.pi, 0.0])
        tau = _ideal_torques(chain, _stretched_horizontal(chain, q_ref))
        return IdealSag(tuple(math.radians(s) / max(abs(t), 1e-6) for s, t in zip(config.sag_at_full_torque_deg, tau)))

    def deflection_rad(self, chain: DHChain, q_link_rad: np.ndarray) -> np.ndarray:
        tau = _ideal_torques(chain, q_link_rad)
        d = np.zeros(chain.dof)
        for k, i in enumerate((1, 2)):
            d[i] = self.compliance_rad_per_nm[k] * tau[k] / chain.theta_sign[i]
        return d


def _stretched_horizontal(chain: DHChain, q_guess: np.ndarray) -> np.ndarray:
    """q2, q3 that put the wrist at the shoulder's height, farthest out (a grid search)."""
    best, best_r = q_guess, -1.0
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


def ideal_arm(nominal: DHChain, config: RobotConfig, rng: np.random.Generator) -> TrueArm:
    """The old world: non-zero a/d and the joint offsets err, joints 2-3 sag, encoders add white noise."""
    n = nominal.dof
    lo, hi = (x * 1e-3 for x in config.link_length_error_mm)
    d_a = np.array([_signed(rng, lo, hi, 1)[0] if abs(a) > 0 else 0.0 for a in nominal.a_m])
    d_d = np.array([_signed(rng, lo, hi, 1)[0] if abs(d) > 0 else 0.0 for d in nominal.d_m])
    lo_o, hi_o = (math.radians(x) for x in config.joint_offset_error_deg)
    d_off = _signed(rng, lo_o, hi_o, n)
    geometry = nominal.perturbed(nominal.name + "-true", d_a, d_d, 0.0, d_off)
    zeros = np.zeros(n)
    joints = JointErrors(zeros, zeros, np.zeros((n, 2)), np.zeros((n, 2)), zeros, zeros, math.radians(config.encoder_noise_deg))
    return TrueArm(nominal, geometry, (), joints, IdealSag.from_config(geometry, config))
