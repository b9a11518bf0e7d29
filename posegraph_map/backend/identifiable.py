"""Covariances in the identifiable frame: the hand-eye directions no motion of this scan reveals held fixed.

When the arm never turns the hand (``degenerate``: every capture with one hand orientation)
the data cannot tell the hand-eye translation: moving it by ``delta`` moves every camera by
``R_world_hand delta`` and the codes with them, and no measurement changes. The graph keeps the
nominal there (``graph._lock_prior``) and its honest covariance carries the hand-eye prior's
sigma (20 mm per axis, the CAD drawing) into every camera and code: true of the map's place in
the world, but it hides what the scan did determine (the codes relative to one another, to the
cameras, to the fixed station up to that shift).

This module gives the second view: every covariance *conditioned* on the unobservable
hand-eye coordinates ``c = F^T xi`` (``F``: 6 x k, the functionals the lock prior fixes; ``xi``
the tangent of T_hand_camera, rotation first), i.e. what is left of each variable's
uncertainty once that shift is known, and the *response* of every variable to it,

    B = Sigma_{x,h} F (F^T Sigma_{h,h} F)^-1            (n x k)

(the posterior regression of the state on ``c``; for the pure-translation case it is the
rigid shift of the whole map). ``x + B c`` is where the variables would be had ``c`` been
known: the evaluation moves the estimate by ``B c`` with ``c`` from the truth before it
compares errors with the conditioned covariances (``evaluation.sigma_consistency``). The
conditioned covariance is the Schur complement ``Sigma_xx - B M B^T`` (``M = F^T Sigma_hh F``),
zero along the fixed coordinates themselves; the consider share (``consider.py``) is added with
the same coordinates held (``conditioned_sensitivities``). Both come from the graph as solved,
with its honest hand-eye prior: no second solve or marginalisation.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from posegraph_map.backend.consider import solve_normal


@dataclass
class IdentifiableFrame:
    """Covariances and responses of the solved graph with the unobservable hand-eye coordinates held fixed."""

    directions: list[str]  # readable names of the hand-eye directions held fixed
    functionals: np.ndarray  # 6 x k: c = F^T xi, xi the tangent of T_hand_camera (rotation first)
    cov_hand_eye: np.ndarray  # 6x6, singular along the fixed directions
    response_hand_eye: np.ndarray  # 6 x k, F^T response = I
    cov_landmarks: dict[str, np.ndarray] = field(default_factory=dict)  # landmark key -> 3x3 (world, m^2)
    response_landmarks: dict[str, np.ndarray] = field(default_factory=dict)  # key -> 3 x k (metres per unit of c)
    p_landmarks: dict[str, np.ndarray] = field(default_factory=dict)  # key -> the estimate these belong to
    cov_world_camera: dict[int, np.ndarray] = field(default_factory=dict)  # capture -> 6x6 (right tangent of T_world_camera)
    response_cameras: dict[int, np.ndarray] = field(default_factory=dict)  # capture -> 6 x k
    cov_world_base: dict[int, np.ndarray] = field(default_factory=dict)  # moving station -> 6x6
    response_stations: dict[int, np.ndarray] = field(default_factory=dict)  # moving station -> 6 x k
    colour_camera_terms: object | None = None  # colour_frame.ColourCameraTerms in this frame (None: no colour camera)


def functionals(cov_prior: np.ndarray, directions: list[np.ndarray]) -> np.ndarray:
    """6 x k: the hand-eye coordinates the lock prior fixes, ``a = P^-1/2 v`` for each prior-whitened unit ``v``."""
    Pm = np.diag(1.0 / np.sqrt(np.diag(cov_prior)))
    return np.column_stack([Pm @ np.asarray(v, float) for v in directions])


def response(A: sp.csr_matrix, columns: dict[int, slice], hand_eye_key: int, F: np.ndarray,
             normal=None) -> tuple[np.ndarray, np.ndarray]:
    """``(B, M)``: n x k ``B = Sigma_{x,h} F M^-1`` and ``M = F^T Sigma_{h,h} F`` (k x k, the fixed coordinates' variance)
    from the whitened system ``A`` (columns per key as ``consider.key_columns``; ``normal``: its factorised
    ``normal.NormalSystem``, when the caller has it)."""
    h = columns[hand_eye_key]
    E = np.zeros((A.shape[1], h.stop - h.start))
    E[h, :] = np.eye(h.stop - h.start)
    sigma_xh = solve_normal(A, E, normal)  # n x 6: the hand-eye's columns of N^-1
    M = F.T @ sigma_xh[h] @ F
    B = sigma_xh @ F @ np.linalg.inv(M)
    # F^T B_h = I in exact arithmetic; make it so to rounding (the held coordinates are then exactly removed)
    return B @ np.linalg.inv(F.T @ B[h]), M


def conditioned(cov: np.ndarray, B_x: np.ndarray, M: np.ndarray) -> np.ndarray:
    """A variable's covariance given the fixed coordinates: ``Sigma_xx - B_x M B_x^T`` (Schur complement)."""
    out = cov - B_x @ M @ B_x.T
    return 0.5 * (out + out.T)


def conditioned_sensitivities(S: np.ndarray, B: np.ndarray, F: np.ndarray, hand_eye: slice) -> np.ndarray:
    """Consider sensitivities (n x m) with the fixed coordinates held: ``S - B F^T S_h``.

    A data change that moves the estimate by ``s`` moves the fixed coordinates by ``F^T s_h``;
    holding them, the rest moves by ``s - B F^T s_h`` (exact for the linearised system).
    """
    return S - B @ (F.T @ S[hand_eye])


# --------------------------------------------------------------------------- the common length scale


@dataclass
class ScaleFreeFrame:
    """Covariances of what is left of each variable once one common length scale is removed from the map.

    Scaling the world, the arm and the hand-eye translation by ``s`` and the depth camera by
    ``1 / s`` changes no measurement, so only the priors hold the map's scale, and the
    identifiable figures (``evaluation.without_unobservable_scale``) remove it: they fit a scale
    about the fixed base's origin to the camera positions. To first order that fit is
    ``k = f^T x`` (``f``: ``scale_functional``) and it moves every variable by ``-g_x k``
    (``g``: ``scale_generator``, the variable's change per unit of log scale), so the error
    left is ``(I - g f^T) e`` and its covariance

        Sigma_xx - g_x u_x^T - u_x g_x^T + (f^T u) g_x g_x^T,   u = Sigma f

    (a projection; where the graph's response to the scale is itself a pure scale, ``u = (f^T u) g``,
    it is the conditioning ``Sigma_xx - u_x u_x^T / (f^T u)``). The consider share is carried
    with the same fit removed, ``S - g (f^T S)``: a depth-scale error's response that is a
    scale of the map no longer counts, its distortion of the map does.
    """

    origin_m: np.ndarray  # the fixed base's origin (world, m): the scale's centre
    scale_sigma: float  # sigma of the fitted scale (fraction) as the graph sees it
    cov_hand_eye: np.ndarray  # 6x6 (rotation first)
    cov_landmarks: dict[str, np.ndarray] = field(default_factory=dict)  # landmark key -> 3x3 (world, m^2)
    p_landmarks: dict[str, np.ndarray] = field(default_factory=dict)  # key -> the estimate these belong to
    cov_world_camera: dict[int, np.ndarray] = field(default_factory=dict)  # capture -> 6x6 (right tangent)
    cov_world_base: dict[int, np.ndarray] = field(default_factory=dict)  # moving station -> 6x6
    colour_camera_terms: object | None = None  # colour_frame.ColourCameraTerms in this frame (None: no colour camera)


def scale_generator_pose(T_world_x: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """6-vector (rotation first, right tangent): a world pose's change per unit of log scale about ``origin``."""
    return np.concatenate([np.zeros(3), T_world_x[:3, :3].T @ (T_world_x[:3, 3] - origin)])


def scale_generator_hand_eye(T_hand_camera: np.ndarray) -> np.ndarray:
    """6-vector: the hand-eye's change per unit of log scale (its translation scales with the arm)."""
    return np.concatenate([np.zeros(3), T_hand_camera[:3, :3].T @ T_hand_camera[:3, 3]])


def scale_functional(n: int, camera_columns: dict[int, slice], T_world_camera: dict[int, np.ndarray],
                     origin: np.ndarray) -> np.ndarray:
    """n-vector ``f``: the least-squares log scale of the camera positions about ``origin``, to first order ``f^T x``."""
    f = np.zeros(n)
    total = 0.0
    for cid, cols in camera_columns.items():
        g = scale_generator_pose(T_world_camera[cid], origin)
        f[cols] = g
        total += float(g @ g)
    return f / total if total > 0 else f


def without_scale(cov: np.ndarray, g_x: np.ndarray, u_x: np.ndarray, v: float) -> np.ndarray:
    """A variable's covariance with the fitted common scale removed: ``Sigma - g u^T - u g^T + v g g^T``."""
    g_x, u_x = np.asarray(g_x, float)[:, None], np.asarray(u_x, float)[:, None]
    out = cov - g_x @ u_x.T - u_x @ g_x.T + v * (g_x @ g_x.T)
    return 0.5 * (out + out.T)


def sensitivities_without_scale(S: np.ndarray, f: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Consider sensitivities (n x m) with the fitted scale removed: ``S - g (f^T S)``."""
    return S - np.outer(g, f @ S)
