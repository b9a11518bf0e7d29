"""The depth camera's length scale as one graph variable: the graph is solved in the "sensor world".

A D435's depth scale is 0.2-0.5 % off (issue 15). Every depth pixel then reads ``lam`` times
its true depth, with the same ``lam`` in every capture, so each capture's cloud (and every QR
centre cut from it) is the true one scaled by ``lam`` about the camera centre. Rather than
correcting every measurement (QR points, capture ICP edges, station-pair registrations, which
all come from those clouds), the graph is solved in a world scaled by ``lam`` about the fixed
station's origin ``o``. There every sensor measurement is exact as measured (scaling is an
automorphism of SE(3): ``(R, t) -> (R, lam t)``; relative poses scale their translation, a
point seen from a camera scales with it) and only the metric measurements change:

* the arm prior: the hand pose ``M = T_base_hand`` becomes ``M_lam = (R_M, lam t_M)``
  ``= M Exp((0, x R_M^T t_M))`` exactly, with ``x = lam - 1``: one more column of the arm
  priors' identification Jacobian (``augmented_arm_model``); the hand-eye variable is the
  sensor world's, ``(R_Y, lam t_Y)``;
* the station prior (crawler odometry): ``P_lam = P Exp((0, x R_P^T (t_P - o)))``
  (``factors.scaled_station_prior_factor``).

After the solve every pose, landmark and covariance goes back to metres (``to_metric_*``):
``t_m = o + (t_s - o) / lam``, with the scale's own uncertainty carried by the cross
covariance (``metric_pose_covariance``). The fused map reads the depth images with the
corrected depth scale ``depth_scale / lam`` (``corrected_camera``).

What determines ``lam``: only metric references do: the arm's link lengths (their prior in
the arm model, which can scale them too), the crawler's odometry and this variable's own
prior. A scan alone cannot tell a 0.3 % depth-scale error from a 0.3 % longer arm (scaling
world and arm together changes no measurement), so the estimate is a compromise between the
priors and its posterior sigma says so (``report.json`` ``depth_scale``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from posegraph_map.datatypes import CameraIntrinsics

NAME = "sensor.depth_length_scale"


def scale_pose(T: np.ndarray, lam: float, origin: np.ndarray) -> np.ndarray:
    """A 4x4 pose with its translation scaled by ``lam`` about ``origin`` (rotation kept)."""
    out = np.array(T, dtype=float, copy=True)
    out[:3, 3] = origin + lam * (out[:3, 3] - origin)
    return out


def scale_point(p: np.ndarray, lam: float, origin: np.ndarray) -> np.ndarray:
    return origin + lam * (np.asarray(p, float) - origin)


def scale_relative(T: np.ndarray, lam: float) -> np.ndarray:
    """A relative pose T_a_b in a world scaled by ``lam`` (about any point): translation times ``lam``."""
    out = np.array(T, dtype=float, copy=True)
    out[:3, 3] *= lam
    return out


def translation_column(T: np.ndarray, origin: np.ndarray | None = None) -> np.ndarray:
    """6-vector: right-tangent change of ``T`` (rotation first) per unit of ``lam - 1``, scaling about ``origin``."""
    t = np.asarray(T, float)[:3, 3] - (0.0 if origin is None else np.asarray(origin, float))
    return np.concatenate([np.zeros(3), np.asarray(T, float)[:3, :3].T @ t])


def augmented_arm_model(arm_model, T_base_hand: dict[int, np.ndarray], prior_sigma: float):
    """``arm_model.ArmModelInput`` with the scale ``x = lam - 1`` as its last entry (or one with only it when None)."""
    from posegraph_map.arm_model import ArmModelInput

    if arm_model is None:
        poses = {i: np.asarray(T, float) for i, T in T_base_hand.items()}
        return ArmModelInput([NAME], np.array([prior_sigma]), np.zeros(1), poses,
                             {i: translation_column(T)[:, None] for i, T in poses.items()})
    jac = {i: np.hstack([np.asarray(J, float), translation_column(arm_model.T_base_hand[i])[:, None]])
           for i, J in arm_model.jacobian.items()}
    return ArmModelInput(list(arm_model.names) + [NAME], np.append(np.asarray(arm_model.prior_sigma, float), prior_sigma),
                         np.append(np.asarray(arm_model.delta0, float), 0.0), arm_model.T_base_hand, jac)


def metric_pose_covariance(cov: np.ndarray, cross: np.ndarray, var: float, T_sensor: np.ndarray, lam: float,
                           origin: np.ndarray) -> np.ndarray:
    """6x6 covariance (right tangent, rotation first) of ``o + (t - o) / lam`` from the sensor-world pose's.

    ``cross`` (6) is the covariance of the pose's tangent with ``x = lam - 1``, ``var`` that of ``x``.
    """
    R, t = np.asarray(T_sensor, float)[:3, :3], np.asarray(T_sensor, float)[:3, 3]
    J = np.zeros((6, 7))
    J[:3, :3] = np.eye(3)
    J[3:, 3:6] = np.eye(3) / lam
    J[3:, 6] = -R.T @ (t - origin) / lam**2
    C = np.zeros((7, 7))
    C[:6, :6], C[:6, 6], C[6, :6], C[6, 6] = cov, cross, cross, var
    out = J @ C @ J.T
    return 0.5 * (out + out.T)


def metric_point_covariance(cov: np.ndarray, cross: np.ndarray, var: float, p_sensor: np.ndarray, lam: float,
                            origin: np.ndarray) -> np.ndarray:
    """3x3 covariance of ``o + (p - o) / lam`` from the sensor-world point's (``cross``: 3, with ``x``)."""
    J = np.hstack([np.eye(3) / lam, (-(np.asarray(p_sensor, float) - origin) / lam**2)[:, None]])
    C = np.zeros((4, 4))
    C[:3, :3], C[:3, 3], C[3, :3], C[3, 3] = cov, cross, cross, var
    out = J @ C @ J.T
    return 0.5 * (out + out.T)


def depth_scale_error(lam: float) -> float:
    """The depth camera's scale error as the simulator and ``consider.py`` state it: true depth = stated (1 + e)."""
    return 1.0 / lam - 1.0


def corrected_camera(camera: CameraIntrinsics, depth_scale: dict | None) -> CameraIntrinsics:
    """The camera with the estimated depth scale (``GraphResult.depth_scale``; unchanged when not estimated)."""
    if not depth_scale:
        return camera
    return dataclasses.replace(camera, depth_scale=camera.depth_scale / float(depth_scale["lambda"]))


def sensor_world_poses(poses: dict[int, np.ndarray], depth_scale: dict | None) -> dict[int, np.ndarray]:
    """Metric poses back in the sensor world (where the raw clouds fit them); unchanged when not estimated."""
    if not depth_scale:
        return poses
    lam, o = float(depth_scale["lambda"]), np.asarray(depth_scale["origin_m"], float)
    return {k: scale_pose(T, lam, o) for k, T in poses.items()}


def arm_scale_functional(arm_model, station_of: dict[int, int]) -> tuple[np.ndarray, float]:
    """(c, fit): ``c . x`` is how much the arm-model correction ``x`` scales the arm as a whole (fraction).

    A scaled arm mimics a scaled depth camera exactly (the world scales with it), so the depth
    scale is determined only where the arm's overall length is: the direction ``u`` of the arm
    parameters that reproduces the scale column of every capture (least squares, modulo a rigid
    motion of each station's base and of the hand-eye, which the graph absorbs), and ``c`` the
    functional that reads its share off ``x`` in the metric of the prior (``c . u = 1``).
    ``fit`` is the relative residual of that reproduction (0: the arm mimics the scale exactly).
    """
    from posegraph_map.geometry import adjoint, invert

    ids = sorted(arm_model.jacobian)
    k = len(arm_model.names) - (1 if arm_model.names and arm_model.names[-1] == NAME else 0)
    stations = sorted({station_of[i] for i in ids})
    n_nuisance = 6 + 6 * len(stations)
    rows, rhs = [], []
    for i in ids:
        Ji = np.asarray(arm_model.jacobian[i], float)[:, :k]
        B = np.zeros((6, n_nuisance))
        B[:, :6] = np.eye(6)
        s = 6 + 6 * stations.index(station_of[i])
        B[:, s:s + 6] = adjoint(invert(np.asarray(arm_model.T_base_hand[i], float)))
        rows.append(np.hstack([Ji, B]))
        rhs.append(translation_column(arm_model.T_base_hand[i]))
    M, b = np.vstack(rows), np.concatenate(rhs)
    sigma = np.asarray(arm_model.prior_sigma, float)[:k]
    D = np.concatenate([sigma, np.ones(n_nuisance)])
    # least norm in the prior's metric: c = P^-1 u is then blind to every arm combination that changes no pose
    sol, *_ = np.linalg.lstsq(M * D, b, rcond=None)
    sol = sol * D
    u = sol[:k]
    fit = float(np.linalg.norm(M @ sol - b) / max(np.linalg.norm(b), 1e-300))
    P_inv_u = u / sigma**2
    denom = float(u @ P_inv_u)
    if denom <= 0:
        return np.zeros(k), fit
    return P_inv_u / denom, fit


# --------------------------------------------------------------------------- the common scale no scan separates

PRIOR_FACTOR_TYPES = frozenset({"hand_eye", "station", "arm_model", "camera_model", "landmark_prior", "odometry_frame",
                                "arm_scale"})
"""The graph's prior factors (``graph._Record.type``): what the session or the configuration states a priori. Every other
factor (QR points and bearings, their ties, ICP edges, station pairs, shared-code ties, and the arm factors, which
carry the encoder readings through the arm model) is a measurement."""


@dataclass
class ArmScale:
    """How the arm model reproduces a uniform scale of every hand pose (``arm_scale_reproduction``)."""

    u: np.ndarray  # change of the arm-model correction per unit of log scale (the arm's own entries, not the depth scale)
    n_hand_eye: np.ndarray  # 6: the share left to the hand-eye (left perturbation of T_hand_camera: d6, the tool length)
    n_base: np.ndarray  # 6: the share left to every station's base (left perturbation in the base frame: d1, its height)
    fit: float  # relative residual of the reproduction (0: exact)


def arm_scale_reproduction(arm_model) -> ArmScale:
    """The arm-model change ``u`` that scales every capture's hand pose by ``1 + eps`` per ``eps``, modulo one hand-eye
    change and one base change shared by every station (the lengths the model leaves out a priori: joint 1's ``d``,
    the base height, and joint 6's ``d``, the tool length, ``arm_model.a_priori_dropped``).

    Per capture ``J_i u + n_h + Ad(M_i^-1) n_b = (0, R_i^T t_i)`` (the scale column, ``translation_column``), solved
    in least squares with the least prior-weighted norm (``arm_scale_functional``'s metric). The stations share
    ``n_b``: they are one arm, and their relative poses (the station-pair factors) then stay as they were.
    """
    from posegraph_map.geometry import adjoint, invert

    ids = sorted(arm_model.jacobian)
    k = len(arm_model.names) - (1 if arm_model.names and arm_model.names[-1] == NAME else 0)
    rows, rhs = [], []
    for i in ids:
        M = np.asarray(arm_model.T_base_hand[i], float)
        rows.append(np.hstack([np.asarray(arm_model.jacobian[i], float)[:, :k], np.eye(6), adjoint(invert(M))]))
        rhs.append(translation_column(M))
    Mx, b = np.vstack(rows), np.concatenate(rhs)
    D = np.concatenate([np.asarray(arm_model.prior_sigma, float)[:k], np.ones(12)])
    sol, *_ = np.linalg.lstsq(Mx * D, b, rcond=None)
    sol = sol * D
    fit = float(np.linalg.norm(Mx @ sol - b) / max(np.linalg.norm(b), 1e-300))
    return ArmScale(sol[:k], sol[k:k + 6], sol[k + 6:], fit)


def common_scale_generator(values, columns: dict[int, slice], arm_model, T_world_base_fixed: np.ndarray) -> np.ndarray:
    """The graph's tangent (every variable, ``consider.key_columns``' order) per unit of log scale along the symmetry:
    the arm (its model's lengths, ``arm_scale_reproduction``) and with it the metric world scaled by ``1 + eps``, the
    depth camera's scale by ``1 - eps``, so the sensor world the graph is solved in stays as it is.

    In the sensor world that is: the arm-model correction by ``u`` and the depth-scale entry by ``-1`` (the hand
    poses ``M Exp(J x)`` keep their sensor-world translation), the hand-eye by the share ``n_h`` the model leaves to
    it, every moving station by the shared base share ``n_b``, and, as the fixed station cannot move, the whole map
    (cameras, codes, stations) by the fixed base's opposite ``-n_b`` (a small lift). QR points (in their camera),
    the camera model and the ICP edges' and pair factors' relative poses are untouched: to first order no
    measurement's error changes (``tests/test_scale_symmetry.py``), only the priors' do.
    """
    import gtsam

    from posegraph_map.geometry import adjoint, invert

    fitted = arm_scale_reproduction(arm_model)
    T0 = np.asarray(T_world_base_fixed, float)
    w = -adjoint(T0) @ fitted.n_base  # the map's world twist: T0 Exp(-n_b) T0^-1 = Exp(w)
    v = np.zeros(max((s.stop for s in columns.values()), default=0))
    for key, cols in columns.items():
        kind = chr(gtsam.Symbol(key).chr())
        if kind == "a":
            v[cols] = np.append(fitted.u, -1.0)
        elif kind == "h":
            v[cols] = adjoint(invert(values.atPose3(key).matrix())) @ fitted.n_hand_eye
        elif kind == "c":
            v[cols] = adjoint(invert(values.atPose3(key).matrix())) @ w
        elif kind in ("s", "o"):
            v[cols] = adjoint(invert(values.atPose3(key).matrix())) @ w + fitted.n_base
        elif kind == "l":
            p = np.asarray(values.atPoint3(key), float)
            v[cols] = np.cross(w[:3], p) + w[3:]
    return v


def common_scale_ratio(A, v: np.ndarray, prior_rows: np.ndarray, normal, row_groups: dict[str, np.ndarray]) -> dict:
    """The common scale's posterior / prior sigma in the solved graph, as the held hand-eye directions' is computed.

    ``A``: the whitened, linearised graph (rows per factor), ``v``: the scale direction (``common_scale_generator``),
    ``prior_rows``: which rows are prior factors, ``normal``: ``A``'s ``normal.NormalSystem``. The priors' information
    along ``v`` is ``P = |A_p v|^2`` (the depth-scale prior, the arm lengths', the stations' odometry, the hand-eye's
    together); the scale's functional in the priors' metric is ``c = A_p^T A_p v / P`` (``c . v = 1``: the hand-eye's
    ``P^-1/2 z`` for a direction ``z``), its prior sigma ``1 / sqrt(P)`` and its posterior sigma ``sqrt(c^T N^-1 c)``.
    Their ratio is 1 where the measurements carry no information along ``v`` (``A_d v = 0``) and falls as they do
    (at least to ``1 / sqrt(1 + D / P)``, ``D = |A_d v|^2``). ``row_groups``: rows by factor type, each one's share
    of ``|A v|^2`` relative to ``P`` (which priors hold the scale, and that the measurements do not).
    """
    e = np.asarray(A @ v, float)
    prior_rows = np.asarray(prior_rows, bool)
    P = float(e[prior_rows] @ e[prior_rows])
    D = float(e[~prior_rows] @ e[~prior_rows])
    if P <= 0:
        return {"ratio": float("nan"), "prior_sigma": float("inf"), "posterior_sigma": float("nan"),
                "data_over_prior_information": float("inf"), "by_factor": {}}
    c = np.asarray(A.T @ np.where(prior_rows, e, 0.0), float) / P
    post = float(c @ normal.solve(c))
    return {"ratio": float(np.sqrt(max(post, 0.0) * P)), "prior_sigma": float(1.0 / np.sqrt(P)),
            "posterior_sigma": float(np.sqrt(max(post, 0.0))), "data_over_prior_information": D / P,
            "by_factor": {name: float(e[rows] @ e[rows]) / P for name, rows in row_groups.items()}}
