"""The one CustomFactor of the graph: the arm prior, and the noise-model helpers.

Variables (all GTSAM Pose3, right perturbation ``T * Exp(xi)``, rotation first):

* ``W_i = T_world_camera[i]`` one per capture,
* ``S_s = T_world_base[s]``   one per moving station (fixed stations are constants),
* ``Y   = T_hand_camera``     the hand-eye transform.

The arm reports ``M_i = T_base_hand[i]``; the graph predicts ``S^-1 W Y^-1``. The error is

    e = Log(M^-1 S^-1 W Y^-1)            (6, in the tangent of the hand pose)

so ``cov_hand`` (hand tangent space) is exactly its covariance. With ``Ad(.)`` the adjoint and
``Jr^-1`` the inverse right Jacobian of SE(3) (``Pose3.LogmapDerivative``):

    de/dW =  Jr^-1(e) Ad(Y)
    de/dY = -Jr^-1(e) Ad(Y)
    de/dS = -Jr^-1(e) Ad(Y W^-1 S)

(from ``A Exp(v) = Exp(Ad_A v) A``). GTSAM has no built-in factor for ``S^-1 W Y^-1`` with
``W`` and ``Y`` in this parameterisation, hence the CustomFactor; the QR and ICP factors are
built-in (C++) because ``W`` is the camera pose itself (FACTS.md: few CustomFactors = fast).
"""

from __future__ import annotations

from functools import partial

import gtsam
import numpy as np


def _fill(H, index: int, J: np.ndarray) -> None:
    H[index] = np.asfortranarray(J)


# The arm priors and the camera-model points are the graph's Python factors, called back from every linearize and
# error (on 211 captures ~50 000 times a stage). Their callbacks take the keys bound when the factor is made (not
# ``this.keys()``, a new KeyVector each call) and hand over constant Jacobians made once; the arithmetic is unchanged,
# so the errors and Jacobians are the same bits (tests/test_factors_fast.py).
_EYE3_F = np.asfortranarray(np.eye(3))
_EYE3_F.flags.writeable = False


def _arm_error_fixed(T_hand_world: gtsam.Pose3, this: gtsam.CustomFactor, values: gtsam.Values, H) -> np.ndarray:
    """Arm prior at a fixed station: keys (W, Y); ``T_hand_world = (S M)^-1`` bound first."""
    W = values.atPose3(this.keys()[0])
    Y = values.atPose3(this.keys()[1])
    Y_inv = Y.inverse()
    e = gtsam.Pose3.Logmap(T_hand_world.compose(W).compose(Y_inv))
    if H is not None:
        J = gtsam.Pose3.LogmapDerivative(e) @ Y.AdjointMap()
        _fill(H, 0, J)
        _fill(H, 1, -J)
    return e


def _arm_error_moving(T_hand_base: gtsam.Pose3, this: gtsam.CustomFactor, values: gtsam.Values, H) -> np.ndarray:
    """Arm prior at a moving station: keys (S, W, Y); ``T_hand_base = M^-1`` bound first."""
    S = values.atPose3(this.keys()[0])
    W = values.atPose3(this.keys()[1])
    Y = values.atPose3(this.keys()[2])
    e = gtsam.Pose3.Logmap(T_hand_base.compose(S.inverse()).compose(W).compose(Y.inverse()))
    if H is not None:
        Jr_inv = gtsam.Pose3.LogmapDerivative(e)
        J = Jr_inv @ Y.AdjointMap()
        _fill(H, 0, -Jr_inv @ Y.compose(W.inverse()).compose(S).AdjointMap())
        _fill(H, 1, J)
        _fill(H, 2, -J)
    return e


def arm_prior_factor(
    noise: gtsam.noiseModel.Base,
    camera_key: int,
    hand_eye_key: int,
    T_base_hand: np.ndarray,
    station_key: int | None = None,
    T_world_base_fixed: np.ndarray | None = None,
) -> gtsam.CustomFactor:
    """Arm prior of one capture: a 2-key factor at a fixed station, a 3-key one at a moving station."""
    M = gtsam.Pose3(np.asarray(T_base_hand, dtype=float))
    if station_key is None:
        if T_world_base_fixed is None:
            raise ValueError("a fixed-station arm prior needs T_world_base_fixed")
        T_world_hand = gtsam.Pose3(np.asarray(T_world_base_fixed, dtype=float)).compose(M)
        return gtsam.CustomFactor(noise, [camera_key, hand_eye_key], partial(_arm_error_fixed, T_world_hand.inverse()))
    return gtsam.CustomFactor(noise, [station_key, camera_key, hand_eye_key], partial(_arm_error_moving, M.inverse()))


# --------------------------------------------------------------------------- noise models


def robust(noise: gtsam.noiseModel.Base, kernel: str, k: float) -> gtsam.noiseModel.Base:
    """Wrap ``noise`` in an M-estimator ('huber', 'cauchy') or return it ('none')."""
    if kernel == "none":
        return noise
    if kernel == "huber":
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(k), noise)
    if kernel == "cauchy":
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Cauchy.Create(k), noise)
    raise ValueError(f"unknown robust kernel {kernel!r}")


def pose_sigmas(sigma_rotation_rad: float, sigma_translation_m: float) -> gtsam.noiseModel.Diagonal:
    return gtsam.noiseModel.Diagonal.Sigmas(np.array([sigma_rotation_rad] * 3 + [sigma_translation_m] * 3))


def qr_point_factors(
    aux_key: int, camera_key: int, landmark_key: int, p_camera: np.ndarray, cov_p_camera: np.ndarray,
    tie_sigma_m: float, kernel: str, k: float,
) -> tuple[gtsam.NonlinearFactor, gtsam.NonlinearFactor, gtsam.noiseModel.Gaussian]:
    """A QR centre measured in the camera frame, with exact Jacobians and only built-in factors.

    The auxiliary camera-frame point ``q`` (key ``aux_key``) is tied to ``W^-1 L`` by a
    ReferenceFrameFactorPoint3Pose3(q, W, L), which is zero when q = W^-1 L (FACTS.md: the
    factor's zero is global = trans^-1 local), with a tight isotropic sigma; a (robust)
    PriorFactorPoint3 measures ``q`` with the 3x3 covariance. Eliminating ``q`` leaves the
    point factor ``W^-1 L - p`` with covariance ``cov + tie_sigma^2 I``. Returns (tie, prior,
    the prior's un-robust noise model).
    """
    tie = gtsam.ReferenceFrameFactorPoint3Pose3(aux_key, camera_key, landmark_key, gtsam.noiseModel.Isotropic.Sigma(3, tie_sigma_m))
    base = gtsam.noiseModel.Gaussian.Covariance(np.asarray(cov_p_camera, dtype=float))
    prior = gtsam.PriorFactorPoint3(aux_key, np.asarray(p_camera, dtype=float), robust(base, kernel, k))
    return tie, prior, base


def icp_noise(information: np.ndarray, epsilon: float) -> gtsam.noiseModel.Gaussian:
    """Noise model that carries the edge's (rank-deficient) information and ~nothing elsewhere."""
    info = 0.5 * (information + information.T) + epsilon * np.eye(6)
    return gtsam.noiseModel.Gaussian.Information(info)


# --------------------------------------------------------------------------- arm prior with the arm-model variable


def _arm_model_error(
    M_inv: gtsam.Pose3, J_model: np.ndarray, S_fixed_inv: gtsam.Pose3 | None, keys: tuple[int, ...],
    this: gtsam.CustomFactor, values: gtsam.Values, H,
) -> np.ndarray:
    """Arm prior through the shared arm-model correction ``x``: keys (W, Y, [S,] A).

    The hand pose is ``M Exp(J x)`` (``arm_model``: FK at the linearisation point and the
    identification Jacobian), so with ``v = -J x`` and ``E = M^-1 S^-1 W Y^-1``

        e = Log(Exp(v) E),   de/dx = -Jr^-1(e) Ad(E^-1) Jr(v) J

    (``Exp(v + dv) = Exp(v) Exp(Jr(v) dv)`` and ``Exp(u) E = E Exp(Ad(E^-1) u)``); the pose
    Jacobians are those of ``arm_prior_factor``.
    """
    W = values.atPose3(keys[0])
    Y = values.atPose3(keys[1])
    moving = S_fixed_inv is None
    S_inv = values.atPose3(keys[2]).inverse() if moving else S_fixed_inv
    x = values.atVector(keys[-1])
    v = -(J_model @ x)
    E = M_inv.compose(S_inv).compose(W).compose(Y.inverse())
    e = gtsam.Pose3.Logmap(gtsam.Pose3.Expmap(v).compose(E))
    if H is not None:
        Jr_inv = gtsam.Pose3.LogmapDerivative(e)
        J_pose = Jr_inv @ Y.AdjointMap()
        _fill(H, 0, J_pose)
        _fill(H, 1, -J_pose)
        if moving:
            _fill(H, 2, -Jr_inv @ Y.compose(W.inverse()).compose(S_inv.inverse()).AdjointMap())
        _fill(H, len(keys) - 1, -Jr_inv @ E.inverse().AdjointMap() @ gtsam.Pose3.ExpmapDerivative(v) @ J_model)
    return e


def arm_model_prior_factor(
    noise: gtsam.noiseModel.Base,
    camera_key: int,
    hand_eye_key: int,
    model_key: int,
    T_base_hand: np.ndarray,
    jacobian: np.ndarray,
    station_key: int | None = None,
    T_world_base_fixed: np.ndarray | None = None,
) -> gtsam.CustomFactor:
    """Arm prior of one capture whose hand pose is ``T_base_hand Exp(jacobian x)``, ``x`` the arm-model variable."""
    M_inv = gtsam.Pose3(np.asarray(T_base_hand, dtype=float)).inverse()
    J_model = np.ascontiguousarray(jacobian, dtype=float)
    if station_key is None:
        if T_world_base_fixed is None:
            raise ValueError("a fixed-station arm prior needs T_world_base_fixed")
        S_inv = gtsam.Pose3(np.asarray(T_world_base_fixed, dtype=float)).inverse()
        keys = [camera_key, hand_eye_key, model_key]
    else:
        S_inv = None
        keys = [camera_key, hand_eye_key, station_key, model_key]
    return gtsam.CustomFactor(noise, keys, partial(_arm_model_error, M_inv, J_model, S_inv, tuple(keys)))


# --------------------------------------------------------------------------- camera-model correction of QR points

CAMERA_MODEL_PARAMETERS = ("depth_scale_error", "focal_scale_error", "radial_k1")
CAMERA_MODEL_CHOICES = CAMERA_MODEL_PARAMETERS + ("principal_point_x_rad", "principal_point_y_rad", "registration_roll_rad",
                                                  "focal_aspect_error")


# a surface seen more obliquely than this (angle between the code's normal and the ray, cos) is cut as at this
# angle: the first-order cut grows as 1 / cos and no code is decoded beyond about 75 degrees
MIN_CUT_COSINE = 0.2


def surface_cut(p_camera: np.ndarray, normal_camera: np.ndarray | None) -> np.ndarray:
    """3x3 map of a colour ray's change onto the measured point's change: ``I - p n^T / (n . p)``.

    A QR point is the colour ray through the code's centre pixel cut with the depth surface
    (``qr.locate``). A pixel-side error (focal length, distortion, principal point, the colour
    camera's turn) moves the ray; read at the same depth it would move the point by ``d`` (the
    columns below), but the point stays on the surface: it moves by ``d`` plus the share of the
    ray that brings it back onto the plane through ``p`` with normal ``n``. For a surface facing
    the camera (``n`` along the optical axis) and a lateral ``d`` that is ``d`` itself; for a
    surface seen at incidence ``theta`` it grows as ``1 / cos(theta)`` (at 60 degrees a 5 mm
    lateral error is a 10 mm error along the wall). ``normal_camera`` None: the identity.
    """
    p = np.asarray(p_camera, dtype=float)
    if normal_camera is None:
        return np.eye(3)
    n, n_p = cut_plane(p, normal_camera)
    return np.eye(3) - np.outer(p, n) / n_p


def cut_plane(p_camera: np.ndarray, normal_camera: np.ndarray) -> tuple[np.ndarray, float]:
    """``(n, n . p)``: the surface's unit normal and the cut's denominator, kept at least ``MIN_CUT_COSINE |p|`` in
    size (a surface seen edge-on would make the cut unbounded)."""
    p = np.asarray(p_camera, dtype=float)
    n = np.asarray(normal_camera, dtype=float)
    n = n / np.linalg.norm(n)
    n_p = float(n @ p)
    floor = MIN_CUT_COSINE * float(np.linalg.norm(p))
    if abs(n_p) < floor:
        n_p = floor if n_p >= 0 else -floor
    return n, n_p


def camera_model_columns(p_camera: np.ndarray, names: tuple[str, ...] = CAMERA_MODEL_PARAMETERS,
                         normal_camera: np.ndarray | None = None) -> np.ndarray:
    """3 x k: how a camera-frame point measured from colour pixel + depth moves per unit of each sensor error.

    With the pixel of the true point ``p`` read through the stated intrinsics, a depth scale
    error ``s`` (the depth image reads ``(1 - s)`` times the true depth), a focal-length error
    ``f`` (true focal = (1 + f) x stated, both axes) and radial distortion ``k1`` (r^2 in
    normalised coordinates), the measured point is, to first order,

        p_m = p + s (-x, -y, -z) + f (x, y, 0) + k1 r^2 (x, y, 0).

    The two focal lengths' half-difference ``d = (f_x - f_y) / 2`` (``focal_aspect_error``; true
    ``f_x = (1 + f + d)`` and ``f_y = (1 + f - d)`` x stated) moves it by ``d (x, -y, 0)``: the part of
    two independent focal errors that the common ``f`` leaves (``consider.py`` considers it where the
    camera model does not estimate it).

    A principal-point error (as an angle: pixels / focal length, true = stated + c) turns the
    colour rays against the depth the point is cut from: ``c_x (z, 0, 0) + c_y (0, z, 0)``. Were
    QR points the only data it would be a rotation of the camera (the hand-eye); the capture ICP
    edges, which see only the depth camera, hold that rotation, so the two can be told apart.

    The colour camera turned about its optical axis against the depth camera by ``rho``
    (``T_depth_colour = Rz(rho)``, the registration's roll) reads the point's colour ray at
    ``Rz(rho)^T p``: ``rho (y, -x, 0)``. Unlike the turns about x and y, no principal-point
    shift can mimic it, so the QR points tell it apart from the depth camera's roll that the
    ICP edges hold.

    These are the changes at the same depth. With the code's ``normal_camera`` every column but
    the depth scale's (which moves the surface, not the ray) is cut with the surface
    (``surface_cut``): on a code seen obliquely from afar the change along the ray is larger
    than the sideways one (on ``large`` seed 1, the far views at 50-67 degrees were 10-20 mm off
    along the wall, and the same-depth columns could correct only about half of it).
    """
    x, y, z = (float(v) for v in p_camera)
    r2 = (x * x + y * y) / (z * z)
    cols = {"depth_scale_error": (-x, -y, -z), "focal_scale_error": (x, y, 0.0), "radial_k1": (r2 * x, r2 * y, 0.0),
            "principal_point_x_rad": (z, 0.0, 0.0), "principal_point_y_rad": (0.0, z, 0.0),
            "registration_roll_rad": (y, -x, 0.0), "focal_aspect_error": (x, -y, 0.0)}
    K = np.array([cols[n] for n in names], dtype=float).T
    if normal_camera is not None:
        pixel_side = [k for k, n in enumerate(names) if n != "depth_scale_error"]
        K[:, pixel_side] = surface_cut(p_camera, normal_camera) @ K[:, pixel_side]
    return K


def _camera_model_point_error(p_measured: np.ndarray, K: np.ndarray, K_fortran: np.ndarray, q_key: int, k_key: int,
                              this: gtsam.CustomFactor, values: gtsam.Values, H) -> np.ndarray:
    """keys (q, k): e = q + K k - p_measured (q the true camera-frame point, k the sensor-error vector);
    ``K_fortran`` is ``K`` in Fortran order (the Jacobian handed over as it is, never written)."""
    q = values.atPoint3(q_key)
    k = values.atVector(k_key)
    if H is not None:
        H[0] = _EYE3_F
        H[1] = K_fortran
    return np.asarray(q, dtype=float) + K @ k - p_measured


def camera_model_point_factor(
    noise: gtsam.noiseModel.Base, aux_key: int, model_key: int, p_camera: np.ndarray, names: tuple[str, ...] = CAMERA_MODEL_PARAMETERS,
    normal_camera: np.ndarray | None = None,
) -> gtsam.CustomFactor:
    """The QR centre measurement of ``qr_point_factors`` with the shared camera-model correction: keys (q, k).

    ``normal_camera``: the code's surface normal, so that pixel-side errors move the point along the surface
    (``camera_model_columns``)."""
    p = np.asarray(p_camera, dtype=float)
    K = camera_model_columns(p, names, normal_camera)
    K_fortran = np.asfortranarray(K).copy(order="F")
    K_fortran.flags.writeable = False
    return gtsam.CustomFactor(noise, [aux_key, model_key],
                              partial(_camera_model_point_error, p, K, K_fortran, int(aux_key), int(model_key)))


# --------------------------------------------------------------------------- station prior in the sensor world (depth_scale.py)


def _scaled_station_prior_error(P_inv: gtsam.Pose3, column: np.ndarray, this: gtsam.CustomFactor, values: gtsam.Values, H) -> np.ndarray:
    """keys (S, A): ``e = Log(Exp(v) P^-1 S)``, ``v = -j x`` with ``x`` the last entry of A (the length scale - 1).

    The prior ``P`` scaled about the map origin is ``P Exp(j x)`` (``depth_scale``); the
    Jacobians are those of ``_arm_model_error``: de/dS = Jr^-1(e), de/dx = -Jr^-1(e) Ad(E^-1) Jr(v) j.
    """
    S = values.atPose3(this.keys()[0])
    a = values.atVector(this.keys()[1])
    v = -column * float(a[-1])
    E = P_inv.compose(S)
    e = gtsam.Pose3.Logmap(gtsam.Pose3.Expmap(v).compose(E))
    if H is not None:
        Jr_inv = gtsam.Pose3.LogmapDerivative(e)
        _fill(H, 0, Jr_inv)
        Ja = np.zeros((6, len(a)))
        Ja[:, -1] = -Jr_inv @ E.inverse().AdjointMap() @ gtsam.Pose3.ExpmapDerivative(v) @ column
        _fill(H, 1, Ja)
    return e


def scaled_station_prior_factor(
    noise: gtsam.noiseModel.Base, station_key: int, model_key: int, T_world_base_prior: np.ndarray, origin: np.ndarray,
) -> gtsam.CustomFactor:
    """The station's prior (metric, from session.yaml) in the world scaled about ``origin`` by the model's last entry."""
    from posegraph_map.backend.depth_scale import translation_column

    T = np.asarray(T_world_base_prior, dtype=float)
    return gtsam.CustomFactor(noise, [station_key, model_key],
                              partial(_scaled_station_prior_error, gtsam.Pose3(T).inverse(), translation_column(T, origin)))


def _linear_prior_error(c: np.ndarray, offset: float, this: gtsam.CustomFactor, values: gtsam.Values, H) -> np.ndarray:
    x = values.atVector(this.keys()[0])
    if H is not None:
        _fill(H, 0, c[None, :])
    return np.array([float(c @ x) + offset])


def linear_combination_prior_factor(noise: gtsam.noiseModel.Base, key: int, c: np.ndarray, offset: float = 0.0) -> gtsam.CustomFactor:
    """A 1-row prior ``c . x + offset ~ N(0, sigma^2)`` on a vector variable (``depth_scale.arm_scale_functional``)."""
    return gtsam.CustomFactor(noise, [key], partial(_linear_prior_error, np.asarray(c, dtype=float), float(offset)))
