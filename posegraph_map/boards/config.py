"""Settings of the board calibration graph (``PipelineConfig.boards``)."""

from __future__ import annotations

import math

from pydantic import BaseModel, ConfigDict, Field


class BoardConfig(BaseModel):
    """Noise and stopping rules of ``posegraph-map calibrate`` on a session with a calibration target."""

    model_config = ConfigDict(extra="forbid")

    sigma_corner_px: float = Field(0.5, gt=0, description="A-priori 1-sigma of a detected corner per image axis, pixels.")
    sigma_arm_translation_m: float = Field(
        0.001, gt=0, description="A-priori 1-sigma per axis of the arm's reported hand position, metres."
    )
    sigma_arm_rotation_rad: float = Field(
        math.radians(0.1), gt=0, description="A-priori 1-sigma per axis of the arm's reported hand orientation, radians."
    )
    sigma_pose_translation_m: float = Field(
        0.005, gt=0, description="A-priori 1-sigma per axis of a measured target pose (pose pairs, no corners), metres."
    )
    sigma_pose_rotation_rad: float = Field(
        math.radians(1.0), gt=0, description="A-priori 1-sigma per axis of a measured target pose's rotation, radians."
    )
    estimate_variances: bool = Field(
        True,
        description="Re-estimate each group's sigma (corners; arm rotation; arm translation; pose rotation; pose "
        "translation) from its residuals and redundancy (variance component estimation), so the covariance "
        "follows the data rather than the a-priori sigmas.",
    )
    variance_iterations: int = Field(10, ge=1, description="Variance-component re-estimations at most (count).")
    hand_eye_prior_sigma_translation_m: float = Field(
        1.0, gt=0, description="Weak prior on the hand-eye translation about its closed-form start, metres (keeps "
        "an unobservable direction finite so it can be named)."
    )
    hand_eye_prior_sigma_rotation_rad: float = Field(
        1.0, gt=0, description="Weak prior on the hand-eye rotation about its closed-form start, radians."
    )
    observability_ratio: float = Field(
        0.1, gt=0, lt=1, description="A hand-eye direction whose posterior sigma exceeds this fraction of the weak "
        "prior's is reported unobservable."
    )
    warn_sigma_translation_m: float = Field(
        0.005, gt=0, description="Warn when a hand-eye translation axis' 1-sigma exceeds this, metres."
    )
    warn_sigma_rotation_rad: float = Field(
        math.radians(0.5), gt=0, description="Warn when a hand-eye rotation axis' 1-sigma exceeds this, radians."
    )
    min_axis_spread_rad: float = Field(
        math.radians(10.0), gt=0, description="Relative hand rotations whose axes span less than this angle leave "
        "the hand-eye translation along them unobservable (warned), radians."
    )
    outlier_sigma: float = Field(4.0, gt=0, description="Corners with a whitened residual above this are reported (count in sigma).")
