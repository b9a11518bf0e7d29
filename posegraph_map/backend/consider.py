"""Sensor errors the graph does not estimate, carried into the reported covariances ("consider" parameters).

A D435 as built differs from what its driver states in ways that are the same in every
capture: the depth scale, the colour focal lengths and principal point, the radial
distortion, and the pose of the frame the registered depth is really seen from. Such a
common-mode error moves every QR point (and, for the depth scale and the registration,
every ICP edge) coherently, so it leaves almost no residual: neither the solver's marginals
nor the variance components can see it, and the sigmas come out too small by the size of the
shared error (the QR centres of ``paper`` were off by about 2 mm along the wall normal with
0.6 mm sigmas).

Each such parameter ``c_k`` (prior 1-sigma ``sigma_k``, mean 0: the stated camera) is a
*consider* parameter (Schmidt; Bierman, "Factorization Methods for Discrete Sequential
Estimation", 1977, ch. VIII): the estimate is left as it is, and its covariance gets

    Sigma_x += sum_k sigma_k^2 s_k s_k^T,   s_k = N^-1 A^T W (dz / dc_k)

with ``A`` the whitened Jacobian of the linearised graph at the solution, ``N = A^T A`` and
``W dz/dc_k`` the whitened change of every measurement per unit of ``c_k`` (the GN step that
error would cause). The measurement models, to first order, for a camera-frame point
``p = (x, y, z)``:

* depth scale ``s`` (the depth image reads ``(1 - s)`` times the truth): QR point ``-p``; an
  ICP edge's translation shrinks by the same factor (``T = (R, t)``: right tangent ``(0, -R^T t)``);
* focal lengths ``f_x``, ``f_y`` (true = (1 + f) stated): QR point ``(x, 0, 0)``, ``(0, y, 0)``; where the
  camera model estimates one focal scale ``c`` for both (``f_x = c + d``, ``f_y = c - d``), what it
  leaves is their half-difference ``d`` (``focal_aspect_error``): QR point ``(x, -y, 0)``, sigma
  ``sigma_f / sqrt(2)`` (``f_x``, ``f_y`` drawn apart, each ``sigma_f``);
* principal point ``c_x``, ``c_y`` (as an angle, pixels / focal length): QR point ``(z, 0, 0)``, ``(0, z, 0)``;
* radial ``k1``: QR point ``r^2 (x, y, 0)``;
* colour-depth registration ``xi = (omega, t)`` (depth seen from ``T_camera_depth = Exp(xi)``):
  the clouds are in the depth frame, so an ICP edge measures ``Exp(-xi) T Exp(xi)`` (right
  tangent ``(I - Ad(T^-1)) xi``); a QR point is the colour ray cut with the depth surface,
  which moves along the ray by ``-(t_z + omega_x y - omega_y x) p / z`` (surface facing the camera;
  with the code's normal ``n``: ``-p n . (omega x p + t) / (n . p)``, and the pixel-side columns
  above cut with the surface too, ``factors.surface_cut``).

The parameters the camera model estimates (``config.camera_model``) are not considered again.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np
import scipy.sparse as sp

from posegraph_map.backend.normal import NormalSystem
from posegraph_map.geometry import adjoint

PARAMETERS = (
    "depth_scale_error", "focal_x_scale_error", "focal_y_scale_error", "principal_point_x_rad", "principal_point_y_rad",
    "radial_k1", "registration_rotation_x_rad", "registration_rotation_y_rad", "registration_rotation_z_rad",
    "registration_translation_x_m", "registration_translation_y_m", "registration_translation_z_m",
    "focal_aspect_error",
)
PIXEL_SIDE = [PARAMETERS.index(n) for n in (
    "focal_x_scale_error", "focal_y_scale_error", "principal_point_x_rad", "principal_point_y_rad", "radial_k1",
    "focal_aspect_error",  # last: qr_point_columns multiplies it apart
)]  # the colour ray's errors: cut with the code's surface (factors.surface_cut)
ESTIMATED_BY_CAMERA_MODEL = {"depth_scale_error", "focal_x_scale_error", "focal_y_scale_error", "radial_k1"}


def estimated_by_camera_model(names) -> set[str]:
    """The considered parameters a camera model over ``names`` (factors.CAMERA_MODEL_CHOICES) estimates instead.

    ``registration_roll_rad`` is ``registration_rotation_z_rad`` seen from the other side: the camera model turns the
    colour rays against the graph's (depth) camera by ``rho`` (``T_depth_colour = Rz(rho)``), the consider model turns
    the depth clouds against the colour camera by ``omega_z`` (``T_camera_depth = Exp(omega)``); one colour-depth angle,
    ``rho = -omega_z``, so once the camera model estimates it, it is not considered again. ``focal_aspect_error`` (the
    camera model's column of the same name, selectable: ``d (x, -y, 0)``, this module's column) maps to itself."""
    out = set()
    for n in names:
        if n == "focal_scale_error":
            out |= {"focal_x_scale_error", "focal_y_scale_error"}
        elif n == "registration_roll_rad":
            out.add("registration_rotation_z_rad")
        else:
            out.add(n)
    return out


def considered_names(camera_model_names=(), depth_scale_estimated: bool = False) -> tuple[str, ...]:
    """The sensor errors to consider: ``PARAMETERS`` less what the camera model (over ``camera_model_names``) or the
    depth-scale variable estimates. ``focal_aspect_error`` only where the camera model estimates one focal scale for
    both axes: it is the part of ``f_x``, ``f_y`` that scale leaves (without a camera model they are considered
    themselves, and the aspect would count twice)."""
    estimated = estimated_by_camera_model(camera_model_names)
    common_focal = "focal_scale_error" in camera_model_names
    return tuple(n for n in PARAMETERS
                 if n not in estimated
                 and not (depth_scale_estimated and n == "depth_scale_error")
                 and (n != "focal_aspect_error" or common_focal))


@dataclass(frozen=True)
class ConsiderSigmas:
    """Prior 1-sigma of each sensor error (fraction, radians, metres, unitless)."""

    depth_scale: float
    focal_scale: float
    principal_point_rad: float
    k1: float
    registration_rotation_rad: float
    registration_translation_m: float

    def of(self, name: str) -> float:
        if name == "depth_scale_error":
            return self.depth_scale
        if name == "focal_aspect_error":  # (f_x - f_y) / 2 of two independent errors of sigma focal_scale
            return self.focal_scale / np.sqrt(2.0)
        if name.startswith("focal"):
            return self.focal_scale
        if name.startswith("principal_point"):
            return self.principal_point_rad
        if name == "radial_k1":
            return self.k1
        if name.startswith("registration_rotation"):
            return self.registration_rotation_rad
        return self.registration_translation_m


def qr_point_columns(p_camera: np.ndarray, normal_camera: np.ndarray | None = None) -> np.ndarray:
    """3 x len(PARAMETERS): how a measured camera-frame QR point moves per unit of each sensor error.

    Without ``normal_camera`` the code's surface faces the camera (the module docstring's models);
    with it the point is cut with the surface through it: the pixel-side columns (focal lengths,
    principal point, k1) through ``factors.surface_cut``, and the registration moves the depth
    surface by ``omega x p + t``, which moves the cut along the ray by ``-p n . (omega x p + t) / (n . p)``.
    """
    from posegraph_map.backend.factors import cut_plane, surface_cut

    x, y, z = (float(v) for v in p_camera)
    p = np.array([x, y, z])
    r2 = (x * x + y * y) / (z * z)
    cols = np.zeros((3, len(PARAMETERS)))
    cols[:, 0] = -p
    cols[0, 1] = x
    cols[1, 2] = y
    cols[0, 3] = z
    cols[1, 4] = z
    cols[:, 5] = (r2 * x, r2 * y, 0.0)
    cols[:, PARAMETERS.index("focal_aspect_error")] = (x, -y, 0.0)
    if normal_camera is None:
        cols[:, 6] = -(y / z) * p
        cols[:, 7] = (x / z) * p
        cols[:, 11] = -p / z
        return cols
    # one cut for the pixel side; the aspect column is multiplied as a vector, as it was before PIXEL_SIDE (one 3 x 6
    # product rounds it differently in the last bit, and the covariances were to stay bit-for-bit)
    cut = surface_cut(p, normal_camera)
    cols[:, PIXEL_SIDE[:-1]] = cut @ cols[:, PIXEL_SIDE[:-1]]
    cols[:, PIXEL_SIDE[-1]] = cut @ cols[:, PIXEL_SIDE[-1]]
    n, n_p = cut_plane(p, normal_camera)
    for k, e in enumerate(np.eye(3)):
        cols[:, 6 + k] = -p * float(n @ np.cross(e, p)) / n_p
        cols[:, 9 + k] = -p * float(n @ e) / n_p
    return cols


def icp_columns(T_i_j: np.ndarray) -> np.ndarray:
    """6 x len(PARAMETERS): right-tangent change of an ICP edge's measured T_i_j per unit of each sensor error."""
    R, t = T_i_j[:3, :3], T_i_j[:3, 3]
    cols = np.zeros((6, len(PARAMETERS)))
    cols[3:, 0] = -R.T @ t
    Ad_inv = adjoint(np.linalg.inv(T_i_j))
    cols[:, 6:12] = np.eye(6) - Ad_inv
    return cols


def _dim(values: gtsam.Values, key: int) -> int:
    c = gtsam.Symbol(key).chr()
    if c in (ord("a"), ord("k")):
        return len(values.atVector(key))
    return 3 if c in (ord("l"), ord("q")) else 6


def key_columns(values: gtsam.Values) -> dict[int, slice]:
    """Columns of each variable in ``variance.whitened_system`` (GTSAM's sparse Jacobian: keys in sorted order)."""
    out, start = {}, 0
    for key in sorted(values.keys()):
        d = _dim(values, key)
        out[key] = slice(start, start + d)
        start += d
    return out


def sensitivities(
    A: sp.csr_matrix, columns: dict[int, slice], rows_qr: list[tuple[int, int, np.ndarray]],
    rows_icp: list[tuple[int, int, np.ndarray]], names: tuple[str, ...], extra_rhs: np.ndarray | None = None,
    normal: NormalSystem | None = None,
):
    """n x k: change of the estimate (tangent of every variable) per unit of each considered parameter.

    ``rows_qr``: (first whitened row, auxiliary point key, measured p_camera[, the code's surface
    normal in the camera or None]) of each QR point factor; ``rows_icp``: (first row, key of camera j, T_i_j) of each ICP edge. The whitened
    change of a measurement is read off the factor's own Jacobian block (robust weights
    included): ``e = q - z`` and ``e = Log(T_meas^-1 C_i^-1 C_j)`` both move by minus the
    measurement change through the block of ``q`` / ``C_j``.

    ``extra_rhs`` (n x m): further right-hand sides solved with the same factorisation; then
    ``(S, N^-1 extra_rhs)`` is returned (e.g. the columns of the covariance of one variable).
    ``normal``: ``A``'s factorised normal system (``normal.NormalSystem``), when the caller has it.
    """
    idx = [PARAMETERS.index(n) for n in names]
    D = np.zeros((A.shape[0], len(idx)))
    A = A.tocsr()
    for row in rows_qr:
        r0, key, p = row[:3]
        B = dense_block(A, r0, 3, columns[key])
        D[r0:r0 + 3] = -B @ qr_point_columns(p, row[3] if len(row) > 3 else None)[:, idx]
    for r0, key, T in rows_icp:
        B = dense_block(A, r0, 6, columns[key])
        D[r0:r0 + 6] = -B @ icp_columns(T)[:, idx]
    rhs = np.asarray(A.T @ D)
    if extra_rhs is None:
        return solve_normal(A, rhs, normal)
    X = solve_normal(A, np.hstack([rhs, np.asarray(extra_rhs, float)]), normal)
    return X[:, :rhs.shape[1]], X[:, rhs.shape[1]:]


def dense_block(A: sp.csr_matrix, r0: int, height: int, cols: slice) -> np.ndarray:
    """``A[r0:r0 + height, cols].toarray()`` read straight from the CSR arrays: the same numbers (entries of a row
    that repeat a column are summed, as ``toarray`` does), without scipy's sparse slicing (0.3 ms a block: a
    second per 3000 QR points and ICP edges)."""
    out = np.zeros((height, cols.stop - cols.start))
    lo, hi = A.indptr[r0], A.indptr[r0 + height]
    c = A.indices[lo:hi]
    inside = (c >= cols.start) & (c < cols.stop)
    rows = np.repeat(np.arange(height), np.diff(A.indptr[r0:r0 + height + 1]))
    np.add.at(out, (rows[inside], c[inside] - cols.start), A.data[lo:hi][inside])
    return out


def solve_normal(A: sp.csr_matrix, rhs: np.ndarray, normal: NormalSystem | None = None) -> np.ndarray:
    """``N^-1 rhs`` with ``N = A^T A`` (``normal.NormalSystem``: factorised once, sparse; ``normal`` when given)."""
    return (NormalSystem(A) if normal is None else normal).solve(rhs)


def added_covariance(S: np.ndarray, columns: dict[int, slice], key: int, sigmas: np.ndarray) -> np.ndarray:
    """sum_k sigma_k^2 s_k s_k^T restricted to one variable."""
    block = S[columns[key]] * sigmas
    return block @ block.T
