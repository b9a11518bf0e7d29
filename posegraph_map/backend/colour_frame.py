"""The colour camera's hand-eye from the depth camera's one the graph solves for.

The graph's camera variables sit where the depth clouds are: the capture ICP edges fix the
hand-eye rotation by the hand's relative turns (``AX = XB`` on the depth camera), while the QR
points, read along colour rays, are free to turn against them through the camera model. So the
graph's ``T_hand_camera`` is the depth camera's, ``T_hand_depth``; the colour camera is
``T_hand_colour = T_hand_depth T_depth_colour``, the colour-depth registration, which a D435
as built gets wrong by about 0.1 degrees (issue 15). Its rotation ``(a, b, rho)`` (rotation
vector of ``T_depth_colour``, colour camera axes) shows in the camera model (``factors.
camera_model_columns``):

* ``rho`` (about the optical axis) is the camera model's ``registration_roll_rad``: no
  principal-point shift mimics it, so the QR points determine it;
* ``a`` and ``b`` turn the colour rays exactly as a principal-point error does: the camera
  model's ``principal_point_y_rad`` is ``c_y = p_y + a`` and ``principal_point_x_rad`` is
  ``c_x = p_x - b`` (``p`` the principal point's own error as an angle). No scan separates the
  two; with prior sigmas ``s_p`` and ``s_r`` (a priori, ``backend.consider_sigma_*``) the
  expected registration given ``c`` is the share ``w = s_r^2 / (s_r^2 + s_p^2)`` of it. Its error
  ``-(1 - w) r + w p`` has variance ``s_r^2 s_p^2 / (s_r^2 + s_p^2)`` per axis: the registration's
  part comes with the considered registration (``consider.py``: the depth hand-eye responds to it
  by ``-r``, the camera model by ``+r``), the principal point's part ``w^2 s_p^2`` is added here
  (the camera model estimates the principal point, so it is not considered).

The covariance of ``T_hand_colour`` (right tangent, rotation first) is that of the linear map
``xi_colour = Ad(R^-1) xi_depth + [G; 0] k`` of the joint (hand-eye, camera model) marginal,
the considered sensor errors' share through the same map, and the split's own variance.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from posegraph_map.geometry import adjoint, invert, matrix_from_rotvec

ROLL = "registration_roll_rad"


def split_weight(sigma_principal_point_rad: float, sigma_registration_rad: float) -> float:
    """Share of a colour-ray turn about x or y expected to be the registration's rather than the principal point's."""
    r2, p2 = sigma_registration_rad**2, sigma_principal_point_rad**2
    return r2 / (r2 + p2)


def registration_map(names: tuple[str, ...] | list[str], weight: float) -> np.ndarray:
    """3 x k: the registration rotation vector ``(a, b, rho)`` of ``T_depth_colour`` per unit of each camera-model entry."""
    G = np.zeros((3, len(names)))
    for j, name in enumerate(names):
        if name == "principal_point_y_rad":
            G[0, j] = weight
        elif name == "principal_point_x_rad":
            G[1, j] = -weight
        elif name == ROLL:
            G[2, j] = 1.0
    return G


@dataclass(frozen=True)
class ColourHandEye:
    """``T_depth_colour`` (rotation only) as the camera model estimates it, and what it adds to the hand-eye's covariance."""

    rotation_vector_rad: np.ndarray  # (a, b, rho), colour-camera axes
    G: np.ndarray  # 3 x k, camera model -> rotation vector
    split_variance_rad2: np.ndarray  # 3, the principal point's share of the split (w^2 s_p^2 about x and y)

    @property
    def T_depth_colour(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = matrix_from_rotvec(self.rotation_vector_rad)
        return T

    def hand_eye(self, T_hand_depth: np.ndarray) -> np.ndarray:
        return np.asarray(T_hand_depth, float) @ self.T_depth_colour

    def tangent_maps(self) -> tuple[np.ndarray, np.ndarray]:
        """``(J_h, J_k)``: the colour pose's right tangent is ``J_h xi_depth + J_k dk`` (``composed_covariance``)."""
        return tangent_maps(self.T_depth_colour, self.G)

    def registration_covariance(self, cov_model: np.ndarray) -> np.ndarray:
        """3x3 covariance of the registration's rotation vector for a camera-model covariance ``cov_model``."""
        return registration_covariance(self.G, cov_model, self.split_variance_rad2)

    def covariance(self, cov_depth: np.ndarray, cov_depth_model: np.ndarray, cov_model: np.ndarray,
                   considered_depth: np.ndarray | None = None, considered_model: np.ndarray | None = None) -> np.ndarray:
        """6x6 covariance of ``T_hand_colour`` in its right tangent (rotation first).

        ``cov_depth``: the depth hand-eye's 6x6 (consider share included); ``cov_depth_model``: 6 x k
        cross covariance with the camera model, ``cov_model`` its k x k (graph marginals);
        ``considered_*``: the considered errors' responses of both, each column scaled by its sigma
        (6 x m, k x m), whose cross terms the map adds.
        """
        J_h, J_k = self.tangent_maps()
        considered = None
        if considered_depth is not None and considered_model is not None:
            considered = (J_h @ considered_depth, J_k @ considered_model)
        return composed_covariance(J_h, J_k, cov_depth, cov_depth_model, cov_model, self.split_variance_rad2, considered)


def tangent_maps(T_depth_colour: np.ndarray, G: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(J_h, J_k)`` of ``T_x_colour = T_x_depth T_depth_colour(k)``: to first order its right tangent is
    ``Ad(T_depth_colour^-1) xi_depth + [G; 0] dk`` (``k`` the camera model, ``G`` its map to the registration's
    rotation vector)."""
    J_k = np.zeros((6, G.shape[1]))
    J_k[:3] = G
    return adjoint(invert(np.asarray(T_depth_colour, float))), J_k


def composed_covariance(J_h: np.ndarray, J_k: np.ndarray, cov_depth: np.ndarray, cov_depth_model: np.ndarray,
                        cov_model: np.ndarray, split_variance_rad2: np.ndarray,
                        considered: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """6x6 covariance of a colour pose (right tangent, rotation first) from its depth pose's ``cov_depth``, their
    cross covariance with the camera model ``cov_depth_model`` (6 x k) and the model's ``cov_model``; ``considered``
    ``(a, b)``: the considered errors' responses of both already through ``J_h`` and ``J_k``, whose cross terms the
    map adds; the split's variance on the rotation block."""
    cross = J_h @ np.asarray(cov_depth_model, float) @ J_k.T
    cov = J_h @ np.asarray(cov_depth, float) @ J_h.T + cross + cross.T + J_k @ cov_model @ J_k.T
    if considered is not None:
        a, b = considered
        cov = cov + a @ b.T + b @ a.T + b @ b.T
    cov[:3, :3] += np.diag(split_variance_rad2)
    return 0.5 * (cov + cov.T)


def registration_covariance(G: np.ndarray, cov_model: np.ndarray, split_variance_rad2: np.ndarray) -> np.ndarray:
    """3x3 covariance of the registration's rotation vector: the camera model's through ``G`` plus the split's."""
    return G @ cov_model @ G.T + np.diag(split_variance_rad2)


def colour_hand_eye(names, values: np.ndarray, sigma_principal_point_rad: float, sigma_registration_rad: float) -> ColourHandEye:
    """The registration the camera model (``names``, estimate ``values``) implies; zero turn where it has no column."""
    w = split_weight(sigma_principal_point_rad, sigma_registration_rad)
    G = registration_map(tuple(names), w)
    pp = (w * sigma_principal_point_rad) ** 2
    split = np.array([pp if "principal_point_y_rad" in names else 0.0, pp if "principal_point_x_rad" in names else 0.0, 0.0])
    return ColourHandEye(G @ np.asarray(values, float), G, split)


def colour_camera_poses(T_world_depth: dict[int, np.ndarray], T_depth_colour: np.ndarray) -> dict[int, np.ndarray]:
    """``T_world_colour = T_world_depth @ T_depth_colour`` per capture (the spec's ``camera`` frame; cameras.csv)."""
    D = np.asarray(T_depth_colour, float)
    return {cid: np.asarray(T, float) @ D for cid, T in T_world_depth.items()}


def depth_camera_poses(T_world_colour: dict[int, np.ndarray], T_depth_colour: np.ndarray) -> dict[int, np.ndarray]:
    """The inverse of ``colour_camera_poses``: ``T_world_depth = T_world_colour @ T_depth_colour^-1``."""
    D_inv = invert(np.asarray(T_depth_colour, float))
    return {cid: np.asarray(T, float) @ D_inv for cid, T in T_world_colour.items()}


def colour_camera_covariance(cov_world_depth: np.ndarray, T_depth_colour: np.ndarray,
                             cov_registration_rad2: np.ndarray | None = None) -> np.ndarray:
    """6x6 covariance of ``T_world_colour`` (right tangent, rotation first) from the depth camera's.

    ``T_world_depth Exp(xi) T_depth_colour = T_world_colour Exp(Ad(T_depth_colour^-1) xi)``, so the
    depth pose's covariance turns by the adjoint; ``cov_registration_rad2`` (3x3, the registration
    rotation vector's, as ``hand_eye.yaml``'s covariance adds it: camera model marginal through ``G``
    plus the split's variance) is added to the rotation block, its cross terms with the camera pose left out.
    """
    J = adjoint(invert(np.asarray(T_depth_colour, float)))
    cov = J @ np.asarray(cov_world_depth, float) @ J.T
    if cov_registration_rad2 is not None:
        cov[:3, :3] += np.asarray(cov_registration_rad2, float)
    return 0.5 * (cov + cov.T)


def colour_camera_covariances(cov_world_depth: dict[int, np.ndarray], T_depth_colour: np.ndarray,
                              cov_registration_rad2: np.ndarray | None = None) -> dict[int, np.ndarray]:
    return {cid: colour_camera_covariance(c, T_depth_colour, cov_registration_rad2) for cid, c in cov_world_depth.items()}


def colour_camera_responses(response_depth: dict[int, np.ndarray], T_depth_colour: np.ndarray) -> dict[int, np.ndarray]:
    """Responses (6 x k, right tangent of the depth pose) of each camera as responses of its colour pose."""
    J = adjoint(invert(np.asarray(T_depth_colour, float)))
    return {cid: J @ np.asarray(B, float) for cid, B in response_depth.items()}


@dataclass(frozen=True)
class ColourCameraTerms:
    """What composing each depth pose with the estimated registration adds to its covariance, correlations included.

    ``T_world_colour = T_world_depth T_depth_colour(k)``: to first order its right tangent is
    ``Ad(T_depth_colour^-1) xi_depth + [G; 0] dk`` (``k`` the camera model, ``G`` its map to the
    registration's rotation vector), so its covariance needs each camera's cross covariance with
    the camera model, not only the registration's own variance. The two are strongly
    anti-correlated about the optical axis: the colour rays fix the colour camera's roll, the depth
    pose and the estimated roll each carry the other's error with the opposite sign, and a common
    considered registration error moves the depth pose by ``-r`` and the roll by ``+r``
    (``consider.py``). Leaving the cross terms out counts that shared variance in every camera
    (camera rotation about z (err/sigma)^2 0.34 over ``paper`` seeds 0-3, README).
    """

    G: np.ndarray  # 3 x k, camera model -> registration rotation vector (ColourHandEye.G)
    split_variance_rad2: np.ndarray  # 3, the principal point's share of the split about x and y
    cov_model: np.ndarray  # k x k, the camera model's covariance, consider share included
    cross: dict  # capture -> 6 x k, cross covariance of its depth pose (right tangent) with the camera model, consider share included

    def covariance(self, capture: int, cov_world_depth: np.ndarray, T_depth_colour: np.ndarray) -> np.ndarray:
        """6x6 covariance of the colour pose of ``capture`` (right tangent, rotation first)."""
        J_h, J_k = tangent_maps(T_depth_colour, self.G)
        return composed_covariance(J_h, J_k, cov_world_depth, self.cross[capture], self.cov_model, self.split_variance_rad2)

    def covariances(self, cov_world_depth: dict[int, np.ndarray], T_depth_colour: np.ndarray) -> dict[int, np.ndarray]:
        own = registration_covariance(self.G, self.cov_model, self.split_variance_rad2)  # a camera without its cross terms
        return {cid: self.covariance(cid, c, T_depth_colour) if cid in self.cross else
                colour_camera_covariance(c, T_depth_colour, own) for cid, c in cov_world_depth.items()}
