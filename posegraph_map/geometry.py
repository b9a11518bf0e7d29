"""Frames and conventions: SE(3) on 4x4 float64 numpy arrays.

Naming: ``T_a_b`` is the pose of frame ``b`` in frame ``a``; it maps a point from ``b``
coordinates into ``a`` coordinates, ``p_a = T_a_b @ p_b``. Compose so that neighbouring
frames cancel: ``T_world_camera = T_world_base @ T_base_hand @ T_hand_camera``.

Rotation conventions handled here (angles in radians):

* quaternion in **(x, y, z, w)** order (the spec's order, also scipy's), unit norm, w >= 0
  on output;
* rotation vector (axis * angle, radians), the SO(3) log map;
* ``kinova-euler-xyz``: ``R = Rx(rx) @ Ry(ry) @ Rz(rz)`` (Kinova SDK ThetaX/Y/Z; scipy
  intrinsic ``'XYZ'``);
* ``rpy-zyx``: ``R = Rz(rz) @ Ry(ry) @ Rx(rx)`` (roll rx, pitch ry, yaw rz; the seed
  paper's eq. 5; scipy extrinsic ``'xyz'``).

Tangent-space order everywhere is GTSAM's Pose3 order: rotation first, then translation.
"""

from __future__ import annotations

import math

from typing import Literal

import numpy as np
from scipy.spatial.transform import Rotation

from posegraph_map.errors import RotationError

EulerConvention = Literal["kinova-euler-xyz", "rpy-zyx"]
EULER_CONVENTIONS: tuple[str, ...] = ("kinova-euler-xyz", "rpy-zyx")
ROTATION_TOLERANCE = 1e-6
_GIMBAL_COS = 1e-12  # |cos(middle angle)| below this is treated as exact gimbal lock
_SMALL_ANGLE_RAD = 1e-2  # below this the SE(3) series are evaluated by Taylor expansion
_EYE3 = np.eye(3)


# --------------------------------------------------------------------------- rotations


def Rx(angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def Ry(angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def Rz(angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_problem(R: np.ndarray, tol: float = ROTATION_TOLERANCE) -> str | None:
    """Return why ``R`` is not a proper rotation matrix, or None when it is one."""
    R = np.asarray(R, dtype=float)
    if R.shape != (3, 3):
        return f"rotation must be 3x3, got shape {R.shape}"
    if not np.all(np.isfinite(R)):
        return "rotation has NaN or infinite entries"
    orth = float(np.max(np.abs(R @ R.T - np.eye(3))))
    det = float(np.linalg.det(R))
    if orth > tol:
        return f"rotation is not orthonormal (max |R R^T - I| = {orth:.3g} > {tol:g})"
    if abs(det - 1.0) > tol:
        return f"rotation has determinant {det:.6g}, not +1 (a reflection is not a rotation)"
    return None


def check_rotation(R: np.ndarray, tol: float = ROTATION_TOLERANCE) -> np.ndarray:
    """Return ``R`` as a float64 array; raise RotationError if it is not a proper rotation."""
    problem = rotation_problem(R, tol)
    if problem is not None:
        raise RotationError(f"{problem}: {np.asarray(R).tolist()}")
    return np.asarray(R, dtype=float)


def quat_xyzw_from_matrix(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w) with w >= 0 from a rotation matrix."""
    q = Rotation.from_matrix(np.asarray(R, dtype=float)).as_quat()  # scipy: (x, y, z, w)
    return q if q[3] >= 0 else -q


def matrix_from_quat_xyzw(q_xyzw: np.ndarray) -> np.ndarray:
    """Rotation matrix from a quaternion in (x, y, z, w) order (normalised first)."""
    q = np.asarray(q_xyzw, dtype=float)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < 1e-12:
        raise RotationError(f"quaternion {q.tolist()} has no direction")
    return Rotation.from_quat(q / n).as_matrix()


def rotvec_from_matrix(R: np.ndarray) -> np.ndarray:
    """SO(3) log: rotation vector (axis * angle in radians).

    scipy's ``Rotation.from_matrix(R).as_rotvec()`` (the same steps: a matrix that is not
    orthogonal to 1e-12 is first replaced by its nearest rotation, U V^T of its SVD; the
    quaternion from the largest of the diagonal and the trace; the canonical sign) written out
    for one 3x3 matrix: scipy's array-API path costs ~100 us a call, and the arm model's
    Jacobian calls this tens of thousands of times. Stacks of matrices go to scipy.
    """
    R = np.asarray(R, dtype=float)
    if R.shape != (3, 3):
        return Rotation.from_matrix(R).as_rotvec()
    (a, b, c), (d, e, f), (g, h, k) = R.tolist()  # Python floats: no numpy scalar overhead
    det = a * (e * k - f * h) - b * (d * k - f * g) + c * (d * h - e * g)
    if not det > 0:
        raise ValueError(f"Non-positive determinant (left-handed or null coordinate frame) in rotation matrix: {R}.")
    gram = R @ R.T
    if not np.all(np.abs(gram - _EYE3) <= 1e-12 + 1e-5 * _EYE3):
        U, _, Vt = np.linalg.svd(R)
        (a, b, c), (d, e, f), (g, h, k) = (U @ Vt).tolist()
    m = ((a, b, c), (d, e, f), (g, h, k))
    trace = a + e + k
    diag = (a, e, k, trace)
    choice = max(range(4), key=diag.__getitem__)  # the first maximum, as np.argmax
    if choice == 3:
        q = [h - f, c - g, d - b, 1.0 + trace]
    else:
        i = choice
        j, l = (i + 1) % 3, (i + 2) % 3
        q = [0.0, 0.0, 0.0, 0.0]
        q[i] = 1.0 - trace + 2.0 * m[i][i]
        q[j] = m[j][i] + m[i][j]
        q[l] = m[l][i] + m[i][l]
        q[3] = m[l][j] - m[j][l]
    norm = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    q = [x / norm for x in q]
    for i in (3, 0, 1, 2):  # canonical: the first non-zero of (w, x, y, z) positive
        if q[i] != 0.0:
            if q[i] < 0.0:
                q = [-x for x in q]
            break
    angle = 2.0 * math.atan2(math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2]), q[3])
    if angle <= 1e-3:
        a2 = angle * angle
        scale = 2.0 + a2 / 12.0 + 7.0 * a2 * a2 / 2880.0
    else:
        scale = angle / math.sin(angle / 2.0)
    return np.array([scale * q[0], scale * q[1], scale * q[2]])


def matrix_from_rotvec(rotvec_rad: np.ndarray) -> np.ndarray:
    """SO(3) exp of a rotation vector (axis * angle in radians).

    scipy's ``Rotation.from_rotvec(r).as_matrix()`` (the same quaternion and matrix formulas)
    written out for one vector, in Python floats; stacks of vectors go to scipy.
    """
    r = np.asarray(rotvec_rad, dtype=float)
    if r.shape != (3,):
        return Rotation.from_rotvec(r).as_matrix()
    rx, ry, rz = r.tolist()
    angle = math.sqrt(rx * rx + ry * ry + rz * rz)
    if angle <= 1e-3:
        a2 = angle * angle
        scale = 0.5 - a2 / 48 + a2 * a2 / 3840
    else:
        scale = math.sin(angle / 2) / angle
    x, y, z, w = rx * scale, ry * scale, rz * scale, math.cos(angle / 2)
    x2, y2, z2, w2 = x * x, y * y, z * z, w * w
    xy, zw, xz, yw, yz, xw = x * y, z * w, x * z, y * w, y * z, x * w
    return np.array([
        [x2 - y2 - z2 + w2, 2 * (xy - zw), 2 * (xz + yw)],
        [2 * (xy + zw), -x2 + y2 - z2 + w2, 2 * (yz - xw)],
        [2 * (xz - yw), 2 * (yz + xw), -x2 - y2 + z2 + w2],
    ])


def matrix_from_euler(angles_rad: np.ndarray, convention: EulerConvention) -> np.ndarray:
    """Rotation from three angles (rx, ry, rz) in radians read as ``convention``."""
    rx, ry, rz = (float(a) for a in angles_rad)
    if convention == "kinova-euler-xyz":
        return Rx(rx) @ Ry(ry) @ Rz(rz)
    if convention == "rpy-zyx":
        return Rz(rz) @ Ry(ry) @ Rx(rx)
    raise ValueError(f"unknown orientation convention {convention!r}; use one of {EULER_CONVENTIONS}")


def euler_from_matrix(R: np.ndarray, convention: EulerConvention) -> np.ndarray:
    """Angles (rx, ry, rz) in radians with ``matrix_from_euler(angles, convention) == R``.

    Near gimbal lock (middle angle at +-90 deg) the split between the first and third
    angle is arbitrary (at the lock itself the free angle is set to 0); the returned angles
    still reproduce ``R`` to rounding error. The middle angle comes from ``atan2`` (not
    ``asin``), and the last angle is solved from what the other two leave, so no
    ill-conditioned step is taken near the lock.
    """
    R = np.asarray(R, dtype=float)
    if convention == "kinova-euler-xyz":
        # R = Rx(a) Ry(b) Rz(c): r13 = sin b, r11 = cos b cos c, r12 = -cos b sin c
        # (FACTS.md: the Kinova inverse a = atan2(-r23, r33), b = asin(r13), c = atan2(-r12, r11)).
        cb = float(np.hypot(R[0, 0], R[0, 1]))
        b = float(np.arctan2(R[0, 2], cb))
        c = float(np.arctan2(-R[0, 1], R[0, 0])) if cb > _GIMBAL_COS else 0.0
        M = R @ Rz(c).T @ Ry(b).T  # = Rx(a)
        a = float(np.arctan2(M[2, 1], M[1, 1]))
        return np.array([a, b, c])
    if convention == "rpy-zyx":
        # R = Rz(c) Ry(b) Rx(a): r31 = -sin b, r32 = cos b sin a, r33 = cos b cos a.
        cb = float(np.hypot(R[2, 1], R[2, 2]))
        b = float(np.arctan2(-R[2, 0], cb))
        a = float(np.arctan2(R[2, 1], R[2, 2])) if cb > _GIMBAL_COS else 0.0
        M = R @ Rx(a).T @ Ry(b).T  # = Rz(c)
        c = float(np.arctan2(M[1, 0], M[0, 0]))
        return np.array([a, b, c])
    raise ValueError(f"unknown orientation convention {convention!r}; use one of {EULER_CONVENTIONS}")


def angle_between_rad(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Geodesic angle in radians between two rotations."""
    R = np.asarray(R_a).T @ np.asarray(R_b)
    return float(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))


def skew(v: np.ndarray) -> np.ndarray:
    x, y, z = (float(a) for a in v)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


# --------------------------------------------------------------------------- SE(3)


def make_T(R: np.ndarray | None = None, t: np.ndarray | None = None) -> np.ndarray:
    """4x4 homogeneous transform from a rotation matrix and a translation (metres)."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    if t is not None:
        T[:3, 3] = np.asarray(t, dtype=float).reshape(3)
    return T


def invert(T_a_b: np.ndarray) -> np.ndarray:
    """T_b_a from T_a_b, exactly (no general matrix inverse)."""
    T = np.eye(4)
    R = T_a_b[:3, :3]
    T[:3, :3] = R.T
    T[:3, 3] = -R.T @ T_a_b[:3, 3]
    return T


def compose_T_world_camera(T_world_base: np.ndarray, T_base_hand: np.ndarray, T_hand_camera: np.ndarray) -> np.ndarray:
    """The camera in the world from the station, the arm and the hand-eye: neighbouring frames cancel."""
    return T_world_base @ T_base_hand @ T_hand_camera


def transform_points(T_a_b: np.ndarray, p_b: np.ndarray) -> np.ndarray:
    """Map Nx3 points (or one 3-vector) from frame b into frame a."""
    p = np.asarray(p_b, dtype=float)
    return p @ T_a_b[:3, :3].T + T_a_b[:3, 3]


def T_from_xyz_quat(xyz_m: np.ndarray, q_xyzw: np.ndarray) -> np.ndarray:
    return make_T(matrix_from_quat_xyzw(q_xyzw), xyz_m)


def xyz_quat_from_T(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(translation in metres, quaternion x, y, z, w) of a 4x4 transform."""
    return T[:3, 3].copy(), quat_xyzw_from_matrix(T[:3, :3])


def T_from_xyz_euler(xyz_m: np.ndarray, angles_rad: np.ndarray, convention: EulerConvention) -> np.ndarray:
    return make_T(matrix_from_euler(angles_rad, convention), xyz_m)


def se3_log(T: np.ndarray) -> np.ndarray:
    """Pose3 tangent vector (omega, v) of T, GTSAM's Pose3.Logmap (rotation first)."""
    omega = rotvec_from_matrix(T[:3, :3])
    theta = np.linalg.norm(omega)
    W = skew(omega)
    if theta < _SMALL_ANGLE_RAD:  # (1 - (t/2) cot(t/2)) / t^2 cancels badly for small t
        coeff = 1.0 / 12.0 + theta**2 / 720.0 + theta**4 / 30240.0
    else:
        half = 0.5 * theta
        coeff = (1.0 - half / np.tan(half)) / theta**2
    V_inv = np.eye(3) - 0.5 * W + coeff * (W @ W)
    return np.concatenate([omega, V_inv @ T[:3, 3]])


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """Pose3 exponential of a tangent vector (omega, v), GTSAM's Pose3.Expmap."""
    xi = np.asarray(xi, dtype=float)
    omega, v = xi[:3], xi[3:]
    theta = np.linalg.norm(omega)
    W = skew(omega)
    if theta < _SMALL_ANGLE_RAD:  # (1 - cos t) / t^2 and (t - sin t) / t^3 cancel badly
        B = 0.5 - theta**2 / 24.0 + theta**4 / 720.0
        C = 1.0 / 6.0 - theta**2 / 120.0 + theta**4 / 5040.0
    else:
        B = (1.0 - np.cos(theta)) / theta**2
        C = (theta - np.sin(theta)) / theta**3
    V = np.eye(3) + B * W + C * (W @ W)
    return make_T(matrix_from_rotvec(omega), V @ v)


def adjoint(T: np.ndarray) -> np.ndarray:
    """6x6 adjoint of T in GTSAM's (rotation, translation) tangent order."""
    R, t = T[:3, :3], T[:3, 3]
    Ad = np.zeros((6, 6))
    Ad[:3, :3] = R
    Ad[3:, 3:] = R
    Ad[3:, :3] = skew(t) @ R
    return Ad


def pose_error(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """(translation error in metres, rotation error in radians) between two poses."""
    return float(np.linalg.norm(T_est[:3, 3] - T_true[:3, 3])), angle_between_rad(T_est[:3, :3], T_true[:3, :3])


def perturb(T: np.ndarray, sigma_translation_m: float, sigma_rotation_rad: float, rng: np.random.Generator) -> np.ndarray:
    """T composed on the right with a random tangent perturbation of the given sigmas."""
    xi = np.concatenate([rng.normal(0, sigma_rotation_rad, 3), rng.normal(0, sigma_translation_m, 3)])
    return T @ se3_exp(xi)
