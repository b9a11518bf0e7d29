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
