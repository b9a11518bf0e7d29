"""Configuration of the back-end: the factor graph (BackendConfig) and TSDF fusion (FusionConfig).

Every length is in metres, every angle in radians; the unit is in the field name.
Defaults live here and only here.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

RobustKernel = Literal["huber", "cauchy", "none"]


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class BackendConfig(_Section):
    """The factor graph: priors, robust kernels, association, solver, reporting."""

    # --- hand-eye prior
    hand_eye_sigma_translation_m: float = Field(
        0.02, gt=0, description="1-sigma (metres, per axis) of the nominal T_hand_camera's translation (CAD drawing)."
    )
    hand_eye_sigma_rotation_rad: float = Field(
        0.052, gt=0, description="1-sigma (radians, per axis) of the nominal T_hand_camera's rotation (about 3 deg)."
    )
    # --- robust kernels (thresholds in whitened units: multiples of the factor's own sigma)
    robust_kernel: RobustKernel = Field(
        "huber", description="M-estimator on arm-prior, QR and ICP factors: 'huber', 'cauchy' or 'none'."
    )
    arm_robust_k: float = Field(
        4.0, gt=0, description="Kernel threshold (whitened norm of the 6-vector) of the arm-prior factors; about sqrt of "
        "the 99% chi-square quantile of 6 dof so that ordinary residuals keep full weight."
    )
    qr_robust_k: float = Field(3.5, gt=0, description="Kernel threshold (whitened norm) of the QR factors.")
    icp_robust_k: float = Field(3.5, gt=0, description="Kernel threshold (whitened norm) of the ICP factors.")
    # --- measurement models
    qr_default_sigma_m: float = Field(
        0.003, gt=0, description="1-sigma (metres, per axis) of a QR centre whose observation carries no covariance."
    )
    qr_min_sigma_m: float = Field(
        0.0002, gt=0, description="Floor (metres) added in quadrature to every QR centre covariance (guards against "
        "over-confident front-end covariances)."
    )
    bearing_min_sigma_rad: float = Field(
        0.0005, gt=0, description="Floor (radians) added in quadrature to every bearing-only observation's sigma "
        "(about 0.5 px at 900 px focal length: calibration and rolling shutter, not just centre detection)."
    )
    qr_tie_sigma_m: float = Field(
        1e-5, gt=0, description="Sigma (metres) of the tie between a QR observation's auxiliary camera-frame point "
        "and the landmark seen from the camera; adds this in quadrature to the measurement sigma."
    )
    icp_information_epsilon: float = Field(
        1e-6, gt=0, description="Added to the diagonal of every ICP information matrix (1/rad^2, 1/m^2) so the noise "
        "model is invertible; it makes unconstrained directions cost about nothing (sigma about 1000 m)."
    )
    odometry_frame_free: bool = Field(
        True, description="With several stations, give the station priors relative to a frame that may turn about the "
        "fixed base's z axis (the arm's joint-1 zero, which the arm model leaves to the map's gauge, turns every "
        "station's cameras about its own base; backend.graph._odometry_frame)."
    )
    odometry_frame_sigma_rotation_rad: float = Field(
        0.01, gt=0, description="Prior 1-sigma (radians) of the odometry frame's turn about the fixed base's z: a priori, "
        "wide against the arm's joint-1 zero (a few mrad as built); the station priors and the data place it."
    )
    station_min_sigma: float = Field(
        1e-6, gt=0, description="Sigma (metres or radians) used when a station gives 0 for only one of its two sigmas."
    )
    # --- camera model of the QR points (factors.camera_model_columns)
    camera_model: bool = Field(
        True, description="Estimate the colour camera's errors against the depth it is registered to (by default the "
        "focal-length error, radial k1, the principal point and the colour camera's roll against the depth camera; "
        "camera_model_parameters), shared by every QR point measurement (a D435 as built is 0.3-0.5 % off in focal "
        "length, 1-3 px in principal point and about 0.1 deg in its colour-depth registration)."
    )
    camera_model_sigma_depth_scale: float = Field(0.005, gt=0, description="Prior 1-sigma of the depth-scale error (fraction).")
    camera_model_sigma_focal_scale: float = Field(0.005, gt=0, description="Prior 1-sigma of the focal-length error (fraction): "
                                                  "the common scale (f_x + f_y) / 2 of two errors of consider_sigma_focal_scale (0.004) has "
                                                  "0.28 %; 0.005 is looser (conservative).")
    camera_model_sigma_focal_aspect: float | None = Field(
        None, gt=0, description="Prior 1-sigma of the focal lengths' half-difference (f_x - f_y) / 2 (fraction; "
        "camera_model_parameters 'focal_aspect_error'). None: consider_sigma_focal_scale / sqrt 2 (0.28 %), the a-priori "
        "figure the consider model gives it when it is not estimated (never fitted on seeds).")
    camera_model_sigma_k1: float = Field(0.02, gt=0, description="Prior 1-sigma of the radial distortion k1 (unitless, r in normalised coordinates).")
    camera_model_parameters: tuple[
        Literal["depth_scale_error", "focal_scale_error", "radial_k1", "principal_point_x_rad", "principal_point_y_rad",
                "registration_roll_rad", "focal_aspect_error"], ...
    ] = Field(
        ("focal_scale_error", "radial_k1", "principal_point_x_rad", "principal_point_y_rad", "registration_roll_rad"),
        min_length=1,
        description="What the camera model estimates (factors.camera_model_columns). 'depth_scale_error' on the QR "
        "points alone disagrees with the ICP edges, which carry the same scale (measured wrong on the as-built "
        "simulator); backend.depth_scale estimates it for every depth measurement instead, and then it is left out here. "
        "'focal_aspect_error' (the focal lengths' half-difference, selectable, not in the default: tried on paper/faults/"
        "degenerate seeds 0-3 it cost the hand-eye on a same-sign seed beyond noise; README 'Estimating the focal "
        "half-difference') is then no longer considered."
    )
    camera_model_surface_cut: bool = Field(
        True, description="A QR point is its colour ray cut with the depth surface: the camera model's pixel-side "
        "errors move it along the code's surface (factors.surface_cut), not sideways at the same depth; false = the "
        "same-depth columns (what a code facing the camera sees; seen obliquely from afar they miss half the error)."
    )
    camera_model_drop_undetermined: tuple[str, ...] = Field(
        ("registration_roll_rad",), description="Camera-model parameters dropped (and the graph solved again without "
        "them) when their posterior sigma stays above observability_ratio of the prior: the colour-depth roll is told "
        "from the hand-eye's roll only by the hand's turns (ICP edges), which a hand that never turns lacks."
    )
    camera_model_sigma_principal_point_rad: float = Field(
        0.005, gt=0, description="Prior 1-sigma of each principal-point error as an angle (pixels / focal length)."
    )
    camera_model_sigma_registration_roll_rad: float = Field(
        0.005, gt=0, description="Prior 1-sigma (radians) of the colour camera's turn about its optical axis against the "
        "depth camera (the colour-depth registration's roll)."
    )
    colour_hand_eye: bool = Field(
        True, description="Report the colour camera's hand-eye: the graph's (the depth camera's, which the ICP edges fix) "
        "composed with the colour-depth registration the camera model implies (backend/colour_frame.py: its roll "
        "from registration_roll_rad, its turns about x and y the prior share, consider_sigma_registration_rad against "
        "consider_sigma_principal_point_rad, of the principal-point columns, which no scan separates from them)."
    )
    # --- the depth camera's length scale as a graph variable (backend/depth_scale.py)
    depth_scale: bool = Field(
        False, description="Estimate one depth-scale factor shared by every depth measurement (QR points, capture ICP "
        "edges, station pairs): the graph is solved in the world the sensor sees (scaled about the fixed station) and "
        "the result scaled back to metres; the fused map uses the corrected depth scale."
    )
    depth_scale_sigma: float = Field(
        0.004, gt=0, description="Prior 1-sigma of the depth-scale error (fraction; a D435 is 0.2-0.5 % off, issue 15)."
    )
    depth_scale_arm_scale_sigma: float = Field(
        0.0, ge=0, description="With the depth scale and the arm model: prior 1-sigma (fraction) of the arm's overall "
        "length scale as the scan's length reference (a scaled arm mimics a scaled depth camera exactly, so nothing "
        "else in a scan tells them apart). 0 = none: the arm model may scale the arm within its link-length priors and "
        "the depth scale is left to its own prior. Measured: 0.0005 made paper seeds 1-3 worse (the as-built "
        "simulator's link errors scale the arm by as much as the depth camera)."
    )
    # --- sensor errors not estimated, carried into the covariances (backend/consider.py)
    consider_sensor_errors: bool = Field(
        True, description="Add to the reported covariances of QR centres, cameras and the hand-eye what the camera's "
        "unestimated common-mode errors (depth scale, focal lengths, principal point, k1, colour-depth registration) "
        "would move them by, at the prior sigmas below (they leave no residual, so nothing else can show them)."
    )
    consider_sigma_depth_scale: float = Field(
        0.004, gt=0, description="1-sigma of the depth-scale error (fraction). The consider sigmas are a priori: the RMS "
        "of what issue 15 states a real D435 does (0.2-0.5 % depth scale, 0.3-0.5 % focal, 1-3 px principal point, "
        "k1 0.005-0.015, 0.5-1 mm / 0.1 deg colour-depth registration), rounded up; not fitted on any session."
    )
    consider_sigma_focal_scale: float = Field(
        0.004, gt=0, description="1-sigma of each colour focal-length error (fraction); where the camera model estimates "
        "one focal scale for both axes, the half-difference (f_x - f_y) / 2 it leaves is considered at this / sqrt(2).")
    consider_sigma_principal_point_rad: float = Field(
        0.0025, gt=0, description="1-sigma of each principal-point error as an angle (pixels / focal length): 2.3 px at "
        "1280x720's 918 px."
    )
    consider_sigma_k1: float = Field(0.01, gt=0, description="1-sigma of the unstated radial distortion k1 (unitless).")
    consider_sigma_registration_rad: float = Field(
        0.001, gt=0, description="1-sigma per axis of the colour-depth registration rotation (radians)."
    )
    consider_sigma_registration_m: float = Field(
        0.0005, gt=0, description="1-sigma per axis of the colour-depth registration offset (metres)."
    )
    shared_code_station_sigma_m: float = Field(
        0.0015, ge=0, description="A code decoded from several stations is placed by each station's data separately and "
        "each placement tied to the one landmark with this 1-sigma (metres, per axis): the station's within-station "
        "error there (arm model, hand-eye and camera model remainders), which every view of the code from that station "
        "shares and no number of views averages away. The same budget as a station-pair factor's floor "
        "(stations.min_sigma_translation_m): both are two stations' views of one patch of wall. Not estimated from the "
        "ties' residuals: the relative station pose absorbs what the codes of a pair share, so the residuals show almost "
        "nothing (a variance component drove it to 0 on large seed 1). 0 = every observation on the one landmark."
    )
    # --- data association
    association_split_distance_m: float = Field(
        0.10, gt=0, description="Observations of one QR text whose world positions (nominal poses) are farther apart "
        "than this (metres) plus their uncertainty are split into separate landmarks."
    )
    association_arm_error_m: float = Field(
        0.02, ge=0, description="Expected error (metres, 1-sigma) of a nominal world position from arm and station "
        "error, added to each observation's own sigma during association."
    )
    association_n_sigma: float = Field(
        3.0, gt=0, description="Multiple of the combined sigma added to association_split_distance_m."
    )
    bearing_association_distance_m: float = Field(
        0.10, gt=0, description="A bearing-only observation joins the landmark of its text whose centre lies within "
        "this distance (metres) of its ray; otherwise it is left out with a warning."
    )
    bearing_default_depth_m: float = Field(
        0.5, gt=0, description="Initial depth (metres) along the ray of a landmark seen only bearing-only without "
        "enough parallax to triangulate."
    )
    bearing_min_parallax_rad: float = Field(
        0.03, gt=0, description="Below this largest angle (radians) between its rays a bearing-only landmark is "
        "weakly determined along the rays."
    )
    bearing_landmark_prior_sigma_m: float = Field(
        1.0, gt=0, description="Weak prior (metres, per axis) on a landmark seen only bearing-only, at its initial "
        "guess, so that the system stays solvable; reported as weakly determined when the data do not beat it."
    )
    neighbour_plane_radius_m: float = Field(
        0.6, gt=0, description="A ray-only landmark without parallax is placed on the plane of the landmarks with "
        "depth that lie within this distance (metres) of its ray (at least 3, not collinear)."
    )
    neighbour_plane_sigma_m: float = Field(
        0.03, gt=0, description="Prior sigma (metres, per axis) of a ray-only landmark placed on its neighbours' plane "
        "(the wall is only locally flat)."
    )
    weak_landmark_sigma_m: float = Field(
        0.02, gt=0, description="A landmark whose largest posterior 1-sigma exceeds this (metres) is reported as "
        "weakly determined."
    )
    # --- solver
    max_iterations: int = Field(100, ge=1, description="Levenberg-Marquardt iterations (count) at most.")
    relative_error_tol: float = Field(
        1e-7, gt=0, description="Stop when an iteration lowers the cost by less than this fraction."
    )
    lm_initial_lambda: float = Field(1e-5, gt=0, description="Initial Levenberg-Marquardt damping (lambda, unitless).")
    lm_max_lambda: float = Field(1e8, gt=0, description="Give up raising the damping beyond this (no step lowers the cost).")
    absolute_error_tol: float = Field(1e-9, ge=0, description="Stop when an iteration lowers the cost by less than this.")
    # --- reporting
    outlier_probability: float = Field(
        0.999, gt=0, lt=1, description="A factor whose squared whitened error exceeds the chi-square quantile of this "
        "probability (its own degrees of freedom) is reported as an outlier."
    )
    outlier_refit_rounds: int = Field(
        2, ge=0, description="Rounds (count) of: find robust factors beyond the outlier gate, widen their noise by "
        "outlier_inflation, re-solve. 0 = rely on the robust kernel alone."
    )
    refit_min_whitened_error: float = Field(
        6.0, gt=0, description="Only outliers whose whitened error norm also exceeds this (sigmas) are down-weighted: "
        "chance exceedances of the gate (a few per thousand factors) do not trigger a re-solve."
    )
    outlier_inflation: float = Field(
        10.0, gt=1, description="Sigma multiplier (unitless) of a factor found to be an outlier, for the re-fit."
    )
    compute_marginals: bool = Field(True, description="Compute marginal covariances of hand-eye and landmarks.")
    # --- noise from the data (variance component estimation, backend/variance.py)
    variance_components: bool = Field(
        True, description="Re-estimate the noise of each factor group (arm rotation / translation, QR points, QR "
        "bearings, ICP, station rotation / translation) from its residuals and redundancy, and re-solve."
    )
    vce_rounds: int = Field(6, ge=1, description="Variance-component re-estimations (count) at most.")
    vce_tolerance: float = Field(0.1, gt=0, description="Stop when every group's variance factor is within this of 1.")
    vce_max_step: float = Field(100.0, gt=1, description="Largest change (factor, either way) of a group's variance in one round.")
    vce_min_scale: float = Field(
        1e-6, gt=0, description="Smallest variance factor (unitless) a group may be given: 1 lets the residuals only "
        "widen the configured noise, never narrow it (errors common to all factors of a group, such as a sensor's "
        "scale, leave no trace in the residuals)."
    )
    vce_min_redundancy: float = Field(
        4.0, gt=0, description="A group with less redundancy than this (degrees of freedom) keeps its configured noise."
    )
    # --- hand-eye observability
    observability_ratio: float = Field(
        0.5, gt=0, lt=1, description="A hand-eye direction whose posterior sigma exceeds this fraction of its prior "
        "sigma is unobservable from the data: warned about, named, and kept at the nominal."
    )
    lock_unobservable: bool = Field(
        True, description="Re-solve with a tight prior on the unobservable hand-eye directions (keep the nominal)."
    )
    lock_sigma_fraction: float = Field(
        1e-3, gt=0, lt=1, description="Sigma of the lock prior as a fraction of the hand-eye prior sigma."
    )


class FusionConfig(_Section):
    """TSDF fusion of depth images with refined poses (open3d VoxelBlockGrid, CPU)."""

    voxel_size_m: float = Field(0.005, gt=0, description="TSDF voxel edge (metres).")
    block_resolution: int = Field(8, ge=4, le=32, description="Voxels per block edge (count).")
    trunc_voxels: float = Field(4.0, gt=0, description="Truncation distance in voxels (count).")
    depth_min_m: float = Field(0.15, ge=0, description="Depth below this (metres) is dropped before integration.")
    depth_max_m: float = Field(1.5, gt=0, description="Depth beyond this (metres) is dropped: D435 noise grows as Z^2.")
    weighting: Literal["none", "near-repeat"] = Field(
        "near-repeat", description="'near-repeat': a frame of median depth Z is integrated round((Z_ref/Z)^2) times "
        "(1 to max_repeats), approximating weights proportional to 1/Z^2; 'none': every frame once."
    )
    weight_reference_depth_m: float = Field(
        1.0, gt=0, description="Z_ref (metres): a frame at this median depth or farther is integrated once."
    )
    max_repeats: int = Field(4, ge=1, description="Most integrations (count) of one frame under 'near-repeat'.")
    weight_threshold: float = Field(
        0.5, ge=0, description="Only voxels with accumulated weight strictly above this (integrations) are extracted; "
        "0.5 keeps every observed surface (coverage), 1.5 or more drops surfaces seen once (accuracy). Measured on the "
        "simulated 'paper' session with true poses: 0.5 -> 213k points, median 0.72 mm, p95 2.8 mm from the wall; 3.0 -> "
        "153k points, 0.61 / 2.1 mm; the seed paper's merge: 239k points, 1.05 / 4.05 mm."
    )
    block_count: int | None = Field(
        None, ge=16, description="Initial hash-map capacity (blocks); None = estimated from the first frame."
    )
    max_block_count: int = Field(
        60000, ge=16, description="Memory bound (blocks; a block of 8^3 voxels with colour takes about 10 KB, "
        "16^3 about 80 KB): beyond it no new blocks are "
        "allocated and a warning is given."
    )
    extract_mesh: bool = Field(False, description="Also extract a triangle mesh (marching cubes).")
    max_pixel_footprint_voxels: float = Field(
        1.0, ge=0, description="Fusion integrates each image reduced to the means of s x s pixel blocks, the largest s "
        "whose block footprint s * z / f at the frame's 90th-percentile depth z is at most this many voxels (count); "
        "0 = every pixel (backend/fusion_frame.py). Open3D's integrate reads one depth pixel per voxel, so finer pixels "
        "add little: on the simulated 'paper' session the map's median / p95 distance to the wall is 2.02 / 4.47 mm at "
        "0 (every pixel), 1.96 / 4.31 mm at 0.5, 2.01 / 4.45 mm at 1."
    )
