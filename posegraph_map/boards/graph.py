"""Hand-eye calibration on a board of known geometry, as one GTSAM factor graph.

Variables (GTSAM Pose3, right perturbation ``T * Exp(xi)``, rotation first):

* ``c_i = T_world_camera[i]`` one per view,
* ``b   = T_world_board``     the board, fixed in the world (the arm's base at one station),
* ``x   = T_hand_camera``     the hand-eye transform.

Factors:

1. the arm prior of each view (``backend.factors.arm_prior_factor``: ``c_i`` against
   ``T_world_base @ T_base_hand[i] @ x``);
2. the reprojection of every board corner seen in view i (one CustomFactor per view, 2N rows:
   ``project(K, c_i^-1 b p_board) - uv``, analytic Jacobians), or, when only the target's pose
   was measured (pose pairs without images), ``BetweenFactorPose3(c_i, b, T_camera_board)``;
3. a weak prior on ``x`` about its closed-form start (``cv2.calibrateHandEye``, Park), so a
   direction the motion leaves free keeps a finite, nameable sigma.

The group sigmas (corners; arm rotation and translation; pose rotation and translation) are
then re-estimated from the residuals and each group's redundancy (Förstner's variance
component estimation), so the covariance written beside the estimate follows the data.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from functools import partial

import gtsam
import numpy as np

from posegraph_map.backend.factors import arm_prior_factor
from posegraph_map.boards.config import BoardConfig
from posegraph_map.geometry import angle_between_rad, invert, make_T, rotvec_from_matrix

log = logging.getLogger(__name__)

X_KEY = gtsam.symbol("x", 0)
B_KEY = gtsam.symbol("b", 0)
HAND_EYE_AXES = ("rotation about x", "rotation about y", "rotation about z", "translation x", "translation y", "translation z")


def C(view_index: int) -> int:
    return gtsam.symbol("c", view_index)


class BoardCalibrationError(RuntimeError):
    """The views cannot calibrate (too few, or the closed-form start failed)."""


@dataclass
class BoardView:
    """One view of the board: the arm's hand pose and what the camera measured.

    Either ``points_board`` + ``corners_px`` (undistorted pixels, pixel-centre convention) or
    ``T_camera_board`` alone (a measured target pose, e.g. from a marker tracker).
    """

    capture_id: int
    T_world_hand: np.ndarray  # T_world_base @ T_base_hand, as the arm reports it
    points_board: np.ndarray | None = None  # (N, 3) metres
    corners_px: np.ndarray | None = None  # (N, 2)
    T_camera_board: np.ndarray | None = None  # measured, or PnP of the corners
    time_s: float = 0.0


@dataclass
class BoardGraphResult:
    T_hand_camera: np.ndarray
    cov_hand_eye: np.ndarray  # 6x6, rotation first, tangent of the estimate (rad^2, m^2)
    T_world_board: np.ndarray
    cov_board: np.ndarray
    T_world_camera: dict[int, np.ndarray]
    T_hand_camera_start: np.ndarray  # the closed-form start (OpenCV Park)
    sigmas: dict[str, float]  # the group sigmas after variance estimation (px, rad, m)
    variance_factors: dict[str, float]  # a-posteriori / a-priori variance of each group
    redundancy: dict[str, float]
    reprojection_rms_px: dict[int, float]
    arm_residual: dict[int, tuple[float, float]]  # per view: (mm, deg) between the arm and the refined camera
    observability: dict
    outliers: list[tuple[int, int]]  # (capture id, corner index) beyond config.outlier_sigma
    iterations: int
    warnings: list[str] = field(default_factory=list)


# --------------------------------------------------------------------------- the corner factor


def _fill(H, index: int, J: np.ndarray) -> None:
    H[index] = np.asfortranarray(J)


def _skew_rows(v: np.ndarray) -> np.ndarray:
    """(N, 3, 3) cross-product matrices of the rows of v: _skew_rows(v)[k] @ w = v[k] x w."""
    S = np.zeros((len(v), 3, 3))
    S[:, 0, 1], S[:, 0, 2] = -v[:, 2], v[:, 1]
    S[:, 1, 0], S[:, 1, 2] = v[:, 2], -v[:, 0]
    S[:, 2, 0], S[:, 2, 1] = -v[:, 1], v[:, 0]
    return S


def reprojection_error(
    points_board: np.ndarray, corners_px: np.ndarray, K: np.ndarray, this: gtsam.CustomFactor, values: gtsam.Values, H
) -> np.ndarray:
    """2N residuals ``project(K, c^-1 b p) - uv`` of one view; keys (c, b)."""
    Tc = values.atPose3(this.keys()[0])
    Tb = values.atPose3(this.keys()[1])
    T_cb = Tc.between(Tb).matrix()
    R, t = T_cb[:3, :3], T_cb[:3, 3]
    q = points_board @ R.T + t
    x, y, z = q[:, 0], q[:, 1], q[:, 2]
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    e = np.column_stack([fx * x / z + cx, fy * y / z + cy]) - corners_px
    if H is not None:
        n = len(q)
        Jp = np.zeros((n, 2, 3))
        Jp[:, 0, 0] = fx / z
        Jp[:, 0, 2] = -fx * x / z**2
        Jp[:, 1, 1] = fy / z
        Jp[:, 1, 2] = -fy * y / z**2
        # dq/dxi_c = [ [q]x, -I ];  dq/dxi_b = R [ -[p]x, I ]
        Jc = np.zeros((n, 3, 6))
        Jb = np.zeros((n, 3, 6))
        Jc[:, :, :3] = _skew_rows(q)
        Jc[:, :, 3:] = -np.eye(3)
        Jb[:, :, :3] = -np.einsum("ij,njk->nik", R, _skew_rows(points_board))
        Jb[:, :, 3:] = R
        _fill(H, 0, np.einsum("nij,njk->nik", Jp, Jc).reshape(2 * n, 6))
        _fill(H, 1, np.einsum("nij,njk->nik", Jp, Jb).reshape(2 * n, 6))
    return e.reshape(-1)


def corner_factor(noise: gtsam.noiseModel.Base, camera_key: int, board_key: int, points_board, corners_px, K) -> gtsam.CustomFactor:
    return gtsam.CustomFactor(
        noise, [camera_key, board_key],
        partial(reprojection_error, np.asarray(points_board, float), np.asarray(corners_px, float), np.asarray(K, float)),
    )


# --------------------------------------------------------------------------- start values


def rotation_mean(Rs: list[np.ndarray]) -> np.ndarray:
    U, _, Vt = np.linalg.svd(np.sum(Rs, axis=0))
    return U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt


def park_hand_eye(T_world_hand: list[np.ndarray], T_camera_board: list[np.ndarray]) -> np.ndarray | None:
    """``cv2.calibrateHandEye`` (Park) as the start value: T_hand_camera, or None when OpenCV fails."""
    import cv2

    def split(Ts):
        return [np.ascontiguousarray(T[:3, :3]) for T in Ts], [np.ascontiguousarray(T[:3, 3].reshape(3, 1)) for T in Ts]

    try:
        R, t = cv2.calibrateHandEye(*split(T_world_hand), *split(T_camera_board), method=cv2.CALIB_HAND_EYE_PARK)
    except cv2.error as err:
        log.warning("closed-form hand-eye failed: %s", err)
        return None
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        return None
    U, _, Vt = np.linalg.svd(R)
    return make_T(U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt, np.asarray(t).reshape(3))


def closed_form_start(views: list[BoardView], T_hand_camera_fallback: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(T_hand_camera, T_world_board) from OpenCV's Park on the per-view target poses (the nominal if it fails)."""
    hands = [v.T_world_hand for v in views]
    targets = [v.T_camera_board for v in views]
    X = park_hand_eye(hands, targets)
    if X is None:
        X = T_hand_camera_fallback
    boards = [h @ X @ t for h, t in zip(hands, targets)]
    return X, make_T(rotation_mean([b[:3, :3] for b in boards]), np.mean([b[:3, 3] for b in boards], axis=0))


def motion_axis_spread_rad(T_world_hand: list[np.ndarray], min_angle_rad: float = np.radians(5.0)) -> float:
    """Largest angle between the axes of relative hand rotations bigger than ``min_angle_rad``.

    Hand-eye translation needs two non-parallel rotation axes; 0 means it has at most one.
    """
    axes = []
    for i in range(len(T_world_hand)):
        for j in range(i + 1, len(T_world_hand)):
            rv = rotvec_from_matrix(T_world_hand[i][:3, :3].T @ T_world_hand[j][:3, :3])
            if np.linalg.norm(rv) > min_angle_rad:
                axes.append(rv / np.linalg.norm(rv))
    if len(axes) < 2:
        return 0.0
    A = np.array(axes)
    cosines = np.clip(np.abs(A @ A.T), 0.0, 1.0)
    return float(np.arccos(cosines.min()))


# --------------------------------------------------------------------------- graph


@dataclass
class _Group:
    name: str
    sigma: float
    rows: list[tuple[int, slice]] = field(default_factory=list)  # (factor index, rows inside it)


def _build(views, K, sigmas, X0, config):
    graph = gtsam.NonlinearFactorGraph()
    kinds: list[tuple[str, int]] = []  # (kind, view index) per factor
    for i, v in enumerate(views):
        arm_noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([sigmas["arm_rotation_rad"]] * 3 + [sigmas["arm_translation_m"]] * 3))
        graph.add(arm_prior_factor(arm_noise, C(i), X_KEY, v.T_world_hand, T_world_base_fixed=np.eye(4)))
        kinds.append(("arm", i))
        if v.corners_px is not None:
            noise = gtsam.noiseModel.Isotropic.Sigma(2 * len(v.corners_px), sigmas["corner_px"])
            graph.add(corner_factor(noise, C(i), B_KEY, v.points_board, v.corners_px, K))
            kinds.append(("corners", i))
        else:
            noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([sigmas["pose_rotation_rad"]] * 3 + [sigmas["pose_translation_m"]] * 3))
            graph.add(gtsam.BetweenFactorPose3(C(i), B_KEY, gtsam.Pose3(v.T_camera_board), noise))
            kinds.append(("pose", i))
    prior = gtsam.noiseModel.Diagonal.Sigmas(
        np.array([config.hand_eye_prior_sigma_rotation_rad] * 3 + [config.hand_eye_prior_sigma_translation_m] * 3)
    )
    graph.add(gtsam.PriorFactorPose3(X_KEY, gtsam.Pose3(X0), prior))
    kinds.append(("prior", -1))
    return graph, kinds


def _groups(graph, kinds, sigmas) -> dict[str, _Group]:
    groups = {name: _Group(name, s) for name, s in sigmas.items()}
    for f, (kind, _) in enumerate(kinds):
        dim = graph.at(f).dim()
        if kind == "corners":
            groups["corner_px"].rows.append((f, slice(0, dim)))
        elif kind in ("arm", "pose"):
            groups[f"{kind}_rotation_rad"].rows.append((f, slice(0, 3)))
            groups[f"{kind}_translation_m"].rows.append((f, slice(3, 6)))
    return {k: g for k, g in groups.items() if g.rows}


def _redundancy(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, groups: dict[str, _Group]) -> dict[str, tuple[float, float]]:
    """(chi^2, redundancy) of each group at ``values``: r = sum of 1 - diag(A (A^T A)^-1 A^T) over its rows."""
    lin = graph.linearize(values)
    A, b = lin.jacobian()
    starts = np.cumsum([0] + [graph.at(f).dim() for f in range(graph.size())])
    N = A.T @ A
    h = np.einsum("ij,ji->i", A, np.linalg.solve(N, A.T))  # leverage of every whitened row
    out = {}
    for name, g in groups.items():
        rows = np.concatenate([np.arange(starts[f] + s.start, starts[f] + s.stop) for f, s in g.rows])
        out[name] = (float(np.sum(b[rows] ** 2)), float(np.sum(1.0 - h[rows])))
    return out


def _optimise(graph: gtsam.NonlinearFactorGraph, initial: gtsam.Values) -> gtsam.Values:
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(100)
    params.setRelativeErrorTol(1e-9)
    params.setAbsoluteErrorTol(1e-12)
    return gtsam.LevenbergMarquardtOptimizer(graph, initial, params).optimize()


def refine_board_graph(
    views: list[BoardView], K: np.ndarray, T_hand_camera_nominal: np.ndarray, config: BoardConfig | None = None
) -> BoardGraphResult:
    """Refine the hand-eye, the board and every camera; see the module docstring."""
    config = config or BoardConfig()
    if len(views) < 3:
        raise BoardCalibrationError(f"hand-eye calibration needs at least 3 views of the target, got {len(views)}")
    warnings: list[str] = []
    X0, B0 = closed_form_start(views, T_hand_camera_nominal)
    sigmas = {
        "corner_px": config.sigma_corner_px,
        "arm_rotation_rad": config.sigma_arm_rotation_rad,
        "arm_translation_m": config.sigma_arm_translation_m,
        "pose_rotation_rad": config.sigma_pose_rotation_rad,
        "pose_translation_m": config.sigma_pose_translation_m,
    }
    values = gtsam.Values()
    values.insert(X_KEY, gtsam.Pose3(X0))
    values.insert(B_KEY, gtsam.Pose3(B0))
    for i, v in enumerate(views):
        values.insert(C(i), gtsam.Pose3(B0 @ invert(v.T_camera_board)))

    iterations = 0
    stats: dict[str, tuple[float, float]] = {}
    factors: dict[str, float] = {}
    for iterations in range(1, config.variance_iterations + 1):
        graph, kinds = _build(views, K, sigmas, X0, config)
        values = _optimise(graph, values)
        groups = _groups(graph, kinds, sigmas)
        if "corner_px" not in groups:
            # pose-only views: the arm prior and the measured pose sit in series on each camera, so only
            # their sum is observable; the arm keeps its a-priori sigma and the pose sigmas absorb the rest
            groups = {k: g for k, g in groups.items() if not k.startswith("arm_")}
        stats = _redundancy(graph, values, groups)
        factors = {name: (chi2 / r if r > 0.5 else 1.0) for name, (chi2, r) in stats.items()}
        if not config.estimate_variances:
            break
        for name, f in factors.items():
            sigmas[name] *= float(np.sqrt(f))
        if all(abs(f - 1.0) < 1e-3 for f in factors.values()):
            break
    if config.estimate_variances:  # the graph of the final sigmas, solved once more
        graph, kinds = _build(views, K, sigmas, X0, config)
        values = _optimise(graph, values)
    for name, (chi2, r) in stats.items():
        if r <= 0.5:
            warnings.append(f"no redundancy to estimate the {name.replace('_', ' ')} sigma from; the a-priori value is kept")
    marginals = gtsam.Marginals(graph, values)
    cov_x = marginals.marginalCovariance(X_KEY)
    cov_b = marginals.marginalCovariance(B_KEY)
    X = values.atPose3(X_KEY).matrix()
    B = values.atPose3(B_KEY).matrix()
    cams = {v.capture_id: values.atPose3(C(i)).matrix() for i, v in enumerate(views)}

    reproj, outliers = {}, []
    for f, (kind, i) in enumerate(kinds):
        if kind != "corners":
            continue
        e = graph.at(f).unwhitenedError(values).reshape(-1, 2)
        reproj[views[i].capture_id] = float(np.sqrt(np.mean(np.sum(e**2, axis=1))))
        big = np.flatnonzero(np.linalg.norm(e, axis=1) > config.outlier_sigma * sigmas["corner_px"])
        outliers += [(views[i].capture_id, int(k)) for k in big]
    arm_res = {}
    for i, v in enumerate(views):
        d = invert(v.T_world_hand @ X) @ cams[v.capture_id]
        arm_res[v.capture_id] = (float(np.linalg.norm(d[:3, 3]) * 1e3), float(np.degrees(angle_between_rad(np.eye(3), d[:3, :3]))))
    observability = _observability(cov_x, views, config, warnings)
    if outliers:
        warnings.append(f"{len(outliers)} corners beyond {config.outlier_sigma:g} sigma (capture, corner): {outliers[:10]}")
    return BoardGraphResult(
        T_hand_camera=X, cov_hand_eye=cov_x, T_world_board=B, cov_board=cov_b, T_world_camera=cams, T_hand_camera_start=X0,
        sigmas={k: float(s) for k, s in sigmas.items() if k in stats},
        variance_factors={k: float(v) for k, v in factors.items()},
        redundancy={k: float(r) for k, (_, r) in stats.items()},
        reprojection_rms_px=reproj, arm_residual=arm_res, observability=observability, outliers=outliers,
        iterations=iterations, warnings=warnings,
    )


def _observability(cov_x: np.ndarray, views: list[BoardView], config: BoardConfig, warnings: list[str]) -> dict:
    """Name the hand-eye directions the views leave free or weak; warn about the motion."""
    prior = np.array([config.hand_eye_prior_sigma_rotation_rad] * 3 + [config.hand_eye_prior_sigma_translation_m] * 3)
    Pm = np.diag(1.0 / prior)
    lam, V = np.linalg.eigh(Pm @ cov_x @ Pm)
    ratios = np.sqrt(np.clip(lam, 0, None))
    unobservable = []
    for ratio, v in zip(ratios, V.T):
        if ratio > config.observability_ratio:
            k = int(np.argmax(np.abs(v)))
            unobservable.append(HAND_EYE_AXES[k] if abs(v[k]) > 0.9 else "combination of " + ", ".join(
                HAND_EYE_AXES[j] for j in np.argsort(-np.abs(v)) if abs(v[j]) > 0.2))
    sigma = np.sqrt(np.clip(np.diag(cov_x), 0, None))
    weak = [
        f"{HAND_EYE_AXES[k]} ({sigma[k] * 1e3:.1f} mm)" if k >= 3 else f"{HAND_EYE_AXES[k]} ({np.degrees(sigma[k]):.2f} deg)"
        for k in range(6)
        if sigma[k] > (config.warn_sigma_translation_m if k >= 3 else config.warn_sigma_rotation_rad)
    ]
    spread = motion_axis_spread_rad([v.T_world_hand for v in views])
    if unobservable:
        warnings.append("hand-eye not observable from these views along: " + "; ".join(unobservable))
    if weak:
        warnings.append("hand-eye weakly determined (1-sigma): " + ", ".join(weak))
    if spread < config.min_axis_spread_rad:
        warnings.append(
            f"the hand rotated about axes at most {np.degrees(spread):.1f} deg apart: turn the hand about two clearly "
            "different axes, or the hand-eye translation along the rotation axis stays unknown"
        )
    return {
        "unobservable": unobservable, "weak": weak, "eigen_ratios": [float(r) for r in ratios],
        "rotation_axis_spread_deg": float(np.degrees(spread)),
        "sigma": {name: float(s) for name, s in zip(HAND_EYE_AXES, sigma)},
    }
