"""Stage 2, the arm priors: T_base_hand and its covariance per capture, and the checks behind them.

With joint angles, each reported hand pose is checked against forward kinematics (FK) of the
capture's own encoders: one that disagrees is replaced by FK and flagged; most of them
disagreeing means the arm model is wrong, and the run then trusts the reported poses and
uses neither FK checks nor arm self-calibration. The decision is returned (``ArmPriors``),
the configuration is left as given.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from posegraph_map.config import PipelineConfig
from posegraph_map.errors import InputError
from posegraph_map.geometry import pose_error
from posegraph_map.session import Session

HandPoseSource = Literal["fk", "reported"]


@dataclass(frozen=True)
class ArmPriors:
    """The hand-pose priors the graph was given, and why."""

    T_base_hand: dict[int, np.ndarray]  # capture id -> 4x4
    cov_hand: dict[int, np.ndarray]  # capture id -> 6x6, hand tangent, rotation first (rad^2, m^2)
    source: HandPoseSource  # what the priors are: FK of the joints, or the reported poses
    fk_trusted: bool  # the session has joints and the arm model describes the arm
    mismatched: dict[int, tuple[float, float]] = field(default_factory=dict)  # id -> (m, rad): reported pose replaced by FK
    model_warning: str | None = None  # set when the arm model was found not to describe the arm


def check_arm_options(session: Session, config: PipelineConfig) -> None:
    """Refuse options the session cannot satisfy (before the long front-end)."""
    if config.arm.self_calibrate == "on" and not session.has_joints:
        raise InputError(session.root / "captures.csv", "arm.self_calibrate is 'on' but the session has no joint columns q1..q6")


def hand_pose_mismatches(session: Session, arm, config: PipelineConfig) -> dict[int, tuple[float, float]]:
    """Captures whose reported hand pose disagrees with forward kinematics of their joints.

    Returns {capture id: (translation m, rotation rad)} beyond the configured tolerance: the
    controller's pose and its encoders cannot both be right, and the encoders are the raw data.
    """
    out = {}
    for c in session.captures:
        t_err, r_err = pose_error(c.T_base_hand, arm.forward(c.joints_rad))
        if t_err > config.arm.fk_mismatch_translation_m or r_err > config.arm.fk_mismatch_rotation_rad:
            out[c.id] = (t_err, r_err)
    return out


def arm_model_mismatch(session: Session, mismatched: dict[int, tuple[float, float]], config: PipelineConfig) -> str | None:
    """A warning when most reported poses contradict FK: then the arm model, not the captures, is wrong.

    One capture whose controller pose disagrees with its encoders is a glitch; most of them
    disagreeing means the DH table does not describe this arm (another model, another hand
    frame, joints in another convention). The run then trusts the reported poses and uses
    neither FK checks nor self-calibration.
    """
    n = len(session.captures)
    if not mismatched or len(mismatched) <= config.arm.fk_mismatch_majority * n:
        return None
    t_mm = np.median([t for t, _ in mismatched.values()]) * 1e3
    r_deg = np.degrees(np.median([r for _, r in mismatched.values()]))
    using = "FK as arm.source asks" if config.arm.source == "fk" else "the reported poses"
    return (
        f"reported hand poses of {len(mismatched)} of {n} captures disagree with forward kinematics of their joints "
        f"(median {t_mm:.1f} mm / {r_deg:.2f} deg): the arm model {session.arm_model!r} does not describe this arm "
        f"(or the joints use another convention); using {using}, without FK checks or arm self-calibration"
    )


def hand_poses(
    session: Session, config: PipelineConfig, mismatched: dict[int, tuple[float, float]] | None = None,
    source: str | None = None,
) -> tuple[dict[int, np.ndarray], dict[int, np.ndarray], HandPoseSource]:
    """T_base_hand prior and its 6x6 covariance (hand tangent, rotation first) per capture.

    ``mismatched`` (from ``hand_pose_mismatches``; computed when None) lists the captures
    whose reported pose is replaced by FK of their joints. ``source`` overrides
    ``config.arm.source``.
    """
    source = source or config.arm.source
    if source == "auto":
        source = "fk" if session.has_joints else "reported"
    if source == "fk" and not session.has_joints:
        raise InputError(session.root / "captures.csv", "arm.source is 'fk' but the session has no joint columns q1..q6")
    poses, covs = {}, {}
    arm = session.load_arm() if session.has_joints else None
    if mismatched is None:
        mismatched = hand_pose_mismatches(session, arm, config) if arm is not None else {}
    base_cov = np.diag([config.arm.sigma_rotation_rad**2] * 3 + [config.arm.sigma_translation_m**2] * 3)
    for c in session.captures:
        if source == "fk":
            poses[c.id] = arm.forward(c.joints_rad)
            covs[c.id] = arm.hand_covariance(c.joints_rad, config.arm.sigma_joint_rad) + 1e-8 * np.eye(6)
        else:
            # a reported pose that contradicts the capture's own encoders is replaced by FK
            poses[c.id] = arm.forward(c.joints_rad) if c.id in mismatched else c.T_base_hand
            covs[c.id] = base_cov
    return poses, covs, source


def arm_priors(session: Session, config: PipelineConfig) -> ArmPriors:
    """The priors of every capture, after the FK checks (see the module docstring)."""
    mismatched = hand_pose_mismatches(session, session.load_arm(), config) if session.has_joints else {}
    model_warning = arm_model_mismatch(session, mismatched, config)
    source = None
    if model_warning is not None:
        mismatched = {}
        if config.arm.source == "auto":  # 'auto' would pick FK of the model just found wrong
            source = "reported"
    T_base_hand, cov_hand, source = hand_poses(session, config, mismatched, source)
    fk_trusted = session.has_joints and model_warning is None
    return ArmPriors(T_base_hand, cov_hand, source, fk_trusted, mismatched, model_warning)


def self_calibrate_arm(session: Session, graph, cov_hand: dict[int, np.ndarray], config: PipelineConfig, solve,
                       covariances: bool = True):
    """The graph with one arm-model variable shared by all arm priors (``arm_model.calibrate_in_graph``).

    ``solve(T_base_hand, arm_model, variance_scales, covariances)`` runs the factor graph: the first pass
    without the map's covariances (only its variance scales and arm model are read), the others with
    them unless ``covariances`` is False (the caller solves again anyway). Returns the graph
    and report.json's ``arm_calibration`` (identified parameters with sigmas, dropped ones and why).
    ``graph`` (the solve with the nominal arm) is returned unchanged when no capture has joints.
    """
    from posegraph_map import arm_model as am

    a = config.arm
    joints = {c.id: c.joints_rad for c in session.captures}
    if not joints:
        return graph, None
    settings = am.CalibrationSettings(
        sigma_angle_rad=a.calibration_sigma_offset_rad, sigma_length_m=a.calibration_sigma_length_m,
        sigma_compliance_rad_per_nm=a.calibration_sigma_compliance_rad_per_nm, sag=a.calibration_sag,
        min_singular_value=a.calibration_min_singular_value, max_posterior_ratio=a.calibration_max_posterior_ratio,
    )
    station_of = {c.id: c.station for c in session.captures}

    def solve_model(model, scales, with_covariances=covariances):
        return solve({c.id: model.T_base_hand[c.id] for c in session.captures}, model, scales, with_covariances)

    def first_pass(model, scales):
        return solve_model(model, scales, False)

    return am.calibrate_in_graph(session.load_arm(), joints, station_of, cov_hand, solve_model, settings, first_pass)
