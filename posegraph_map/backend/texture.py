"""Texture on a flat station overlap: the wall's appearance where the geometry leaves directions free.

On a flat overlap the submap registration (``backend.stations``) fixes the distance to the
wall and its two tilts; the slide along the wall, the vertical shift and the roll about the
wall normal are free. This module tries the paint for exactly those three:

1. ``WallPlane``: the overlap's plane in base a (origin at the overlap's centre, ``e_u``
   horizontal along the wall, ``e_v`` up, ``n`` the normal; right-handed).
2. ``station_shading``: each station's capture clouds moved into base a, each capture's grey
   divided by its own median (captures differ in exposure / gain), rasterised onto the plane
   (``wall_image``: normalised convolution, then a high-pass that removes the slow light and
   vignetting fall-off), one image per station.
3. ``align_planar``: ECC (OpenCV ``findTransformECC``, Euclidean warp: it is invariant to a
   gain and offset between the two images) of b's image onto a's, then three checks before
   anything is claimed: the correlation of the aligned images, forward-backward agreement,
   and the agreement of independent patches along the overlap (each patch aligned on its own,
   translation only). The claimed sigmas are the larger of the photometric Hessian's (whitened
   by the measured residual, inflated for the pixels' correlation) and the patches' scatter;
   directions whose sigma is above ``max_sigma_m`` are dropped (e.g. a vertical seam fixes the
   slide but not the height).
4. ``planar_to_transform`` / ``planar_from_transform`` and ``planar_jacobian``: the
   correction (slide u, shift v in metres, roll theta in radians about ``n``) as a rigid
   transform in base a and as information on the tangent of T_a_b (right perturbation,
   rotation first), projected onto the directions the geometry left free
   (``texture_information``), so the texture adds nothing where the geometry already speaks.

No print, specific exceptions only (``TextureError`` is never raised for a refusal: a
refusal is a ``PlanarAlignment`` with ``accepted=False`` and its reason).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from posegraph_map.geometry import invert, se3_exp, se3_log, transform_points

PLANAR_NAMES = ("slide along the wall (u)", "vertical shift (v)", "roll about the wall normal")


class TextureConfig(BaseModel):
    """Photometric alignment of a flat station overlap (``backend.texture``); off by default, see README."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    enabled: bool = Field(
        False, description="Align the two stations' paint on a flat overlap and add information in the directions the "
        "geometry leaves free (slide, height, roll about the normal). Off: measured on the simulator's low-texture paint, "
        "it refuses or does not help (BENCHMARKS.md 'Texture on flat overlaps')."
    )
    pixel_m: float = Field(0.01, gt=0, description="Pixel (metres) of the wall-plane image of each station.")
    fill_sigma_px: float = Field(1.5, gt=0, description="Gaussian (pixels) of the normalised convolution that fills the image.")
    highpass_sigma_m: float = Field(0.06, gt=0, description="Gaussian (metres) whose blur is subtracted: removes light fall-off and vignetting.")
    min_overlap_px: int = Field(600, ge=10, description="Fewer shared pixels than this: refused.")
    min_correlation: float = Field(0.5, gt=0, le=1, description="ECC correlation of the aligned images below this: refused.")
    patches: int = Field(4, ge=2, description="Independent patches along the overlap, each aligned alone (consistency "
                         "check): at least two must be textured (own correlation >= min_correlation) and agree.")
    max_patch_disagreement_m: float = Field(0.004, gt=0, description="A patch farther than this (metres) from the whole: refused.")
    max_forward_backward_m: float = Field(0.002, gt=0, description="Forward and backward alignments disagree more (metres): refused.")
    max_correction_m: float = Field(0.1, gt=0, description="A correction larger than this (metres) is refused.")
    max_correction_rad: float = Field(0.06, gt=0, description="A roll correction larger than this (radians) is refused.")
    min_sigma_m: float = Field(0.0015, gt=0, description="Floor (metres; roll times the overlap's half length) on a claimed sigma.")
    max_sigma_m: float = Field(0.005, gt=0, description="Directions with a sigma above this (metres, roll times the half "
                               "length) carry no information: at 10 mm a direction the paint does not constrain at all (the "
                               "height under vertical streaks) was claimed from the patches' scatter.")
    ecc_iterations: int = Field(100, ge=5, description="ECC iterations.")


@dataclass(frozen=True)
class WallPlane:
    """A plane in base a: origin (metres) and orthonormal axes e_u (along the wall), e_v (up), n (normal)."""

    origin: np.ndarray
    e_u: np.ndarray
    e_v: np.ndarray
    n: np.ndarray

    @property
    def F(self) -> np.ndarray:
        """3x3 with columns e_u, e_v, n: plane coordinates q = F^T (p - origin)."""
        return np.column_stack([self.e_u, self.e_v, self.n])

    def to_plane(self, p: np.ndarray) -> np.ndarray:
        return (np.asarray(p, float) - self.origin) @ self.F

    @staticmethod
    def fit(points: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, 1.0])) -> "WallPlane":
        """Least-squares plane through ``points`` (Nx3); e_v is ``up`` projected into it."""
        P = np.asarray(points, float)
        c = P.mean(axis=0)
        _, vecs = np.linalg.eigh(np.cov((P - c).T))
        n = vecs[:, 0]
        e_v = up - (up @ n) * n
        if np.linalg.norm(e_v) < 1e-6:  # a horizontal plane: any in-plane axis
            e_v = vecs[:, 2]
        e_v /= np.linalg.norm(e_v)
        e_u = np.cross(e_v, n)
        return WallPlane(c, e_u, e_v, n)


@dataclass(frozen=True)
class PlanarAlignment:
    """The photometric result: b's points must move by ``correction`` (in the plane of base a)."""

    accepted: bool
    reason: str
    correction: np.ndarray  # (du metres, dv metres, dtheta radians): x_true = R(dtheta) x + (du, dv) in plane coords
    information: np.ndarray  # 3x3 on (du, dv, dtheta); zero when refused
    sigmas: np.ndarray  # claimed 1-sigma per planar direction (inf = not constrained)
    correlation: float = 0.0
    patch_disagreement_m: float = float("nan")
    forward_backward_m: float = float("nan")
    shared_pixels: int = 0
    half_length_m: float = 0.0
    textured_patches: int = 0
    details: dict = field(default_factory=dict)

    @property
    def rank(self) -> int:
        return int(np.count_nonzero(np.isfinite(self.sigmas))) if self.accepted else 0


def refused(reason: str, **kw) -> PlanarAlignment:
    return PlanarAlignment(False, reason, np.zeros(3), np.zeros((3, 3)), np.full(3, np.inf), **kw)


# --------------------------------------------------------------------------- conversions


def planar_to_transform(plane: WallPlane, correction: np.ndarray) -> np.ndarray:
    """4x4 rigid transform in base a: p' = origin + F (A F^T (p - origin) + (du, dv, 0)), A = rotation by dtheta about n."""
    du, dv, th = (float(x) for x in correction)
    c, s = np.cos(th), np.sin(th)
    A = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    F = plane.F
    R = F @ A @ F.T
    t = plane.origin + F @ np.array([du, dv, 0.0]) - R @ plane.origin
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def planar_from_transform(plane: WallPlane, T: np.ndarray) -> np.ndarray:
    """(du, dv, dtheta) of a transform in base a: the in-plane part (exact inverse of ``planar_to_transform``)."""
    F = plane.F
    A = F.T @ T[:3, :3] @ F
    th = float(np.arctan2(A[1, 0] - A[0, 1], A[0, 0] + A[1, 1]))
    q = F.T @ (transform_points(T, plane.origin) - plane.origin)
    return np.array([q[0], q[1], th])


def planar_from_tangent(plane: WallPlane, T_a_b: np.ndarray, xi: np.ndarray) -> np.ndarray:
    """The planar motion (du, dv, dtheta) in base a of b's points when T_a_b becomes T_a_b Exp(xi)."""
    return planar_from_transform(plane, T_a_b @ se3_exp(xi) @ invert(T_a_b))


def tangent_from_planar(plane: WallPlane, T_a_b: np.ndarray, correction: np.ndarray) -> np.ndarray:
    """xi with T_a_b Exp(xi) = planar_to_transform(correction) T_a_b (right perturbation, rotation first)."""
    return se3_log(invert(T_a_b) @ planar_to_transform(plane, correction) @ T_a_b)


def planar_jacobian(plane: WallPlane, T_a_b: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """3x6 d(du, dv, dtheta) / d xi at xi = 0 (central differences)."""
    J = np.zeros((3, 6))
    for k in range(6):
        d = np.zeros(6)
        d[k] = eps
        J[:, k] = (planar_from_tangent(plane, T_a_b, d) - planar_from_tangent(plane, T_a_b, -d)) / (2 * eps)
    return J


def texture_information(plane: WallPlane, T_a_b: np.ndarray, planar_information: np.ndarray,
                        free_basis: np.ndarray | None = None) -> np.ndarray:
    """6x6 information on the tangent of T_a_b from the planar information, only in ``free_basis``'s span.

    ``free_basis``: 6 x k, the directions the geometry left free (None = all six).
    """
    B = planar_jacobian(plane, T_a_b)
    H = B.T @ planar_information @ B
    if free_basis is not None:
        if free_basis.size == 0:
            return np.zeros((6, 6))
        Q, _ = np.linalg.qr(np.asarray(free_basis, float))
        P = Q @ Q.T
        H = P @ H @ P
    return 0.5 * (H + H.T)


_PLANE_XY = WallPlane(np.zeros(3), np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, 1.0]))


# --------------------------------------------------------------------------- images


def capture_grey(colors: np.ndarray) -> np.ndarray:
    """Luma of uint8 RGB divided by its median: one capture's exposure / gain taken out."""
    g = np.asarray(colors, float) @ np.array([0.299, 0.587, 0.114])
    med = np.median(g) if len(g) else 1.0
    return g / max(med, 1.0)


@dataclass(frozen=True)
class ImageGrid:
    """Plane coordinates of pixel (row, col): u = u0 + col * pixel_m, v = v0 + row * pixel_m."""

    u0: float
    v0: float
    pixel_m: float
    shape: tuple[int, int]

    def pixel_of(self, uv: np.ndarray) -> np.ndarray:
        """(col, row) floats of plane points (Nx2)."""
        return np.column_stack([(uv[:, 0] - self.u0) / self.pixel_m, (uv[:, 1] - self.v0) / self.pixel_m])


def wall_image(uv: np.ndarray, grey: np.ndarray, grid: ImageGrid, fill_sigma_px: float, highpass_sigma_px: float):
    """(high-passed image, mask) of plane samples: normalised convolution, minus a wide normalised blur."""
    import cv2

    H, W = grid.shape
    px = grid.pixel_of(uv)
    col = np.round(px[:, 0]).astype(int)
    row = np.round(px[:, 1]).astype(int)
    ok = (col >= 0) & (col < W) & (row >= 0) & (row < H)
    S = np.zeros((H, W))
    N = np.zeros((H, W))
    np.add.at(S, (row[ok], col[ok]), grey[ok])
    np.add.at(N, (row[ok], col[ok]), 1.0)

    def blur(img, sigma):
        return cv2.GaussianBlur(img, (0, 0), sigma, borderType=cv2.BORDER_CONSTANT)

    Sb, Nb = blur(S, fill_sigma_px), blur(N, fill_sigma_px)
    occupied = blur((N > 0).astype(float), fill_sigma_px)
    mask = occupied > 0.2
    img = np.where(Nb > 1e-9, Sb / np.maximum(Nb, 1e-9), 0.0) * mask
    m = mask.astype(float)
    low = blur(img, highpass_sigma_px) / np.maximum(blur(m, highpass_sigma_px), 1e-9)
    # erode a little: the edge pixels are filled from one side only
    k = max(1, int(round(fill_sigma_px)))
    mask_e = cv2.erode(mask.astype(np.uint8), np.ones((2 * k + 1, 2 * k + 1), np.uint8)) > 0
    return ((img - low) * mask_e).astype(np.float32), mask_e


def _ecc(template: np.ndarray, image: np.ndarray, mask: np.ndarray, warp0: np.ndarray, motion: int, iterations: int):
    """(warp 2x3, correlation) or None: image(warp @ [x, y, 1]) ~ template(x)."""
    import cv2

    warp = warp0.astype(np.float32).copy()
    try:
        rho, warp = cv2.findTransformECC(template, image, warp, motion,
                                         (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, iterations, 1e-6),
                                         mask.astype(np.uint8), 1)
    except cv2.error:
        return None
    if not np.all(np.isfinite(warp)):
        return None
    return warp.astype(np.float64), float(rho)


def _search_translation(template: np.ndarray, image: np.ndarray, mask: np.ndarray, max_px: int) -> np.ndarray | None:
    """(dx, dy) pixels with image(x + d) ~ template(x): the peak of the normalised cross-correlation, or None."""
    import cv2

    rows, cols = np.nonzero(mask)
    if len(rows) == 0:
        return None
    r0, r1, c0, c1 = rows.min(), rows.max() + 1, cols.min(), cols.max() + 1
    if r1 - r0 <= 2 * max_px + 4 or c1 - c0 <= 2 * max_px + 4:
        max_px = max(1, min((r1 - r0 - 5) // 2, (c1 - c0 - 5) // 2, max_px))
        if r1 - r0 <= 2 * max_px + 4 or c1 - c0 <= 2 * max_px + 4:
            return None
    tpl = (template * mask)[r0 + max_px : r1 - max_px, c0 + max_px : c1 - max_px].astype(np.float32)
    img = image[r0:r1, c0:c1].astype(np.float32)
    if not np.any(tpl) or not np.any(img):
        return None
    score = cv2.matchTemplate(img, tpl, cv2.TM_CCORR_NORMED)
    _, _, _, (x, y) = cv2.minMaxLoc(score)
    return np.array([x - max_px, y - max_px], float)


def _warp_planar(grid: ImageGrid, warp: np.ndarray) -> np.ndarray:
    """Pixel warp (a pixel -> b pixel) as the planar correction of b: x_true = W^-1(x_b) in plane metres."""
    A = warp[:, :2]
    b = warp[:, 2]
    o = np.array([grid.u0, grid.v0])
    t = o - A @ o + grid.pixel_m * b  # plane: x_b = A x_a + t
    Ai = A.T  # Euclidean: the inverse rotation
    th = float(np.arctan2(Ai[1, 0], Ai[0, 0]))
    ti = -Ai @ t
    return np.array([ti[0], ti[1], th])


def _planar_warp(grid: ImageGrid, correction: np.ndarray) -> np.ndarray:
    """Inverse of ``_warp_planar``: the pixel warp of a planar correction."""
    du, dv, th = correction
    c, s = np.cos(th), np.sin(th)
    Ai = np.array([[c, -s], [s, c]])
    A = Ai.T
    t = -A @ np.array([du, dv])
    o = np.array([grid.u0, grid.v0])
    b = (t - o + A @ o) / grid.pixel_m
    return np.column_stack([A, b])


def _photometric_hessian(template: np.ndarray, image: np.ndarray, mask: np.ndarray, warp: np.ndarray, grid: ImageGrid,
                         corr_px2: float):
    """3x3 Hessian on (du, dv, dtheta) in metres / radians about the plane origin, whitened by the residual.

    Built from the cross products of the two images' gradients (J_a^T J_b, symmetrised, negative
    eigenvalues clipped): the images' noise is independent, so only the texture they share
    counts, not the gradients of noise (which a J^T J of one image would take for texture).
    """
    import cv2

    H_, W_ = template.shape
    warped = cv2.warpAffine(image, warp.astype(np.float32), (W_, H_), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    m = mask & (cv2.warpAffine(np.ones_like(image), warp.astype(np.float32), (W_, H_),
                               flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP) > 0.99)
    if m.sum() < 10:
        return np.zeros((3, 3)), 0
    a = template[m].astype(float)
    w = warped[m].astype(float)
    a, w = a - a.mean(), w - w.mean()
    gain = (a @ w) / max(w @ w, 1e-12)
    r = a - gain * w
    sigma2 = max(float(np.mean(r**2)), 1e-12)
    rows, cols = np.nonzero(m)
    u = grid.u0 + cols * grid.pixel_m
    v = grid.v0 + rows * grid.pixel_m

    def jac(img):
        gy, gx = np.gradient(img.astype(float))
        gu, gv = gx[m] / grid.pixel_m, gy[m] / grid.pixel_m  # intensity per metre
        return np.column_stack([gu, gv, -v * gu + u * gv])

    Ja, Jb = jac(template), jac(gain * warped)
    H = 0.5 * (Ja.T @ Jb + Jb.T @ Ja)
    vals, vecs = np.linalg.eigh(H)
    H = (vecs * np.maximum(vals, 0.0)) @ vecs.T
    return H / (sigma2 * corr_px2), int(m.sum())


def align_planar(
    grey_a: tuple[np.ndarray, np.ndarray], grey_b: tuple[np.ndarray, np.ndarray], config: TextureConfig | None = None
) -> PlanarAlignment:
    """Align b's paint onto a's in plane coordinates.

    ``grey_a`` / ``grey_b``: (uv Nx2 plane coordinates in metres, normalised grey N) of each
    station's samples, b's already moved into base a with the current estimate.
    """
    import cv2

    cfg = config or TextureConfig()
    uv_a, g_a = grey_a
    uv_b, g_b = grey_b
    if len(uv_a) < 50 or len(uv_b) < 50:
        return refused("too few textured points")
    lo = np.maximum(uv_a.min(0), uv_b.min(0)) - 0.05
    hi = np.minimum(uv_a.max(0), uv_b.max(0)) + 0.05
    if np.any(hi - lo <= 0.1):
        return refused("no shared extent on the plane")
    shape = (int(np.ceil((hi[1] - lo[1]) / cfg.pixel_m)) + 1, int(np.ceil((hi[0] - lo[0]) / cfg.pixel_m)) + 1)
    grid = ImageGrid(float(lo[0]), float(lo[1]), cfg.pixel_m, shape)
    hp = cfg.highpass_sigma_m / cfg.pixel_m
    I_a, M_a = wall_image(uv_a, g_a, grid, cfg.fill_sigma_px, hp)
    I_b, M_b = wall_image(uv_b, g_b, grid, cfg.fill_sigma_px, hp)
    shared = M_a & M_b
    n_shared = int(shared.sum())
    if n_shared < cfg.min_overlap_px:
        return refused(f"{n_shared} shared pixels", shared_pixels=n_shared)
    rows, cols = np.nonzero(shared)
    u_s, v_s = grid.u0 + cols * cfg.pixel_m, grid.v0 + rows * cfg.pixel_m
    half = 0.5 * float(max(np.ptp(u_s), np.ptp(v_s)))
    # start: the best normalised cross-correlation over translations up to max_correction_m (ECC's basin is only
    # about the texture's correlation length); ECC from identity too, the better correlation is kept
    fwd = _ecc(I_a, I_b, shared, np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]), cv2.MOTION_EUCLIDEAN, cfg.ecc_iterations)
    shift = _search_translation(I_a, I_b, shared, int(round(cfg.max_correction_m / cfg.pixel_m)))
    if shift is not None and np.any(shift):
        alt = _ecc(I_a, I_b, shared, np.array([[1.0, 0.0, shift[0]], [0.0, 1.0, shift[1]]]), cv2.MOTION_EUCLIDEAN,
                   cfg.ecc_iterations)
        if alt is not None and (fwd is None or alt[1] > fwd[1]):
            fwd = alt
    if fwd is None:
        return refused("ECC did not converge", shared_pixels=n_shared, half_length_m=half)
    warp, rho = fwd
    corr = _warp_planar(grid, warp)
    common = dict(correlation=rho, shared_pixels=n_shared, half_length_m=half)
    if rho < cfg.min_correlation:
        return refused(f"correlation {rho:.2f} below {cfg.min_correlation}", **common)
    # the directions the paint constrains: the photometric Hessian (whitened by the measured residual, inflated
    # for the pixels' correlation), roll judged times the half length; a free direction may have drifted in ECC
    corr_px2 = 4.0 * np.pi * (cfg.fill_sigma_px + 1.0) ** 2
    Hp, _ = _photometric_hessian(I_a, I_b, shared, warp, grid, corr_px2)
    D = np.diag([1.0, 1.0, max(half, 1e-3)])
    Di = np.linalg.inv(D)
    vals, vecs = np.linalg.eigh(0.5 * (Di @ Hp @ Di + (Di @ Hp @ Di).T))
    s_hess = 1.0 / np.sqrt(np.maximum(vals, 1e-300))
    keep = s_hess <= cfg.max_sigma_m
    if not keep.any():
        return refused("texture constrains no direction below max_sigma_m", **common)
    Vk = vecs[:, keep]

    def kept(c_planar: np.ndarray) -> np.ndarray:  # the part of a planar vector in the kept directions, scaled
        return Vk @ (Vk.T @ (D @ c_planar))

    corr_kept = Di @ kept(corr)
    if np.hypot(corr_kept[0], corr_kept[1]) > cfg.max_correction_m or abs(corr_kept[2]) > cfg.max_correction_rad:
        return refused("correction too large", **common)
    bwd = _ecc(I_b, I_a, shared, np.linalg.inv(np.vstack([warp, [0.0, 0.0, 1.0]]))[:2], cv2.MOTION_EUCLIDEAN,
               cfg.ecc_iterations)
    if bwd is None:
        return refused("backward ECC did not converge", **common)
    corr_b = _warp_planar(grid, bwd[0])  # a's correction onto b: should undo b's
    fb = planar_from_transform(_PLANE_XY, planar_to_transform(_PLANE_XY, corr) @ planar_to_transform(_PLANE_XY, corr_b))
    fb_m = float(np.linalg.norm(kept(fb)))
    common["forward_backward_m"] = fb_m
    if fb_m > cfg.max_forward_backward_m:
        return refused(f"forward-backward disagree by {fb_m * 1e3:.1f} mm", **common)
    # independent patches along the overlap's longer axis, translation only, from the whole's warp
    long_axis = v_s if np.ptp(v_s) >= np.ptp(u_s) else u_s
    edges = np.quantile(long_axis, np.linspace(0, 1, cfg.patches + 1))
    T_whole = planar_to_transform(_PLANE_XY, corr)
    devs, centres = [], []
    for k in range(cfg.patches):
        sel = (long_axis >= edges[k]) & (long_axis <= edges[k + 1])
        pm = np.zeros_like(shared)
        pm[rows[sel], cols[sel]] = True
        res = _ecc(I_a, I_b, pm, warp, cv2.MOTION_TRANSLATION, cfg.ecc_iterations)
        if res is None or res[1] < cfg.min_correlation:
            continue  # a patch of plain paint has nothing to say (its ECC drifts); it neither agrees nor disagrees
        T_patch = planar_to_transform(_PLANE_XY, _warp_planar(grid, res[0]))
        c = np.array([u_s[sel].mean(), v_s[sel].mean(), 0.0])
        d = transform_points(T_patch, c) - transform_points(T_whole, c)  # where each puts the patch centre
        devs.append(d[:2])
        centres.append(c[:2])
    common["textured_patches"] = len(devs)
    if len(devs) < 2:
        return refused(f"texture in {len(devs)} of {cfg.patches} patches: no independent check", **common)
    devs = np.array(devs)  # K x 2: (du, dv) of each textured patch against the whole, metres
    worst = float(np.max([np.linalg.norm(kept(np.array([d[0], d[1], 0.0]))) for d in devs]))
    common["patch_disagreement_m"] = worst
    if worst > cfg.max_patch_disagreement_m:
        return refused(f"patches disagree by {worst * 1e3:.1f} mm", **common)
    # claimed sigma per kept direction: the larger of the Hessian's and the patches' scatter (a patch's own
    # error, not divided by sqrt(K)), floored; the roll's scatter from the patches' sideways deviations
    K = len(devs)
    s_uv = np.sqrt(np.sum(devs**2, axis=0) / max(K - 1, 1))
    span = float(np.linalg.norm(centres[-1] - centres[0]))
    sideways = s_uv[0] if long_axis is v_s else s_uv[1]
    s_roll = np.sqrt(2.0) * sideways / max(span, 1e-3)
    C_patch = D @ np.diag([s_uv[0] ** 2, s_uv[1] ** 2, s_roll**2]) @ D
    s_patch = np.sqrt(np.einsum("ik,ij,jk->k", vecs, C_patch, vecs))
    sig_dir = np.maximum.reduce([s_hess, s_patch, np.full(3, cfg.min_sigma_m)])
    keep = keep & (sig_dir <= cfg.max_sigma_m)
    if not keep.any():
        return refused("texture constrains no direction below max_sigma_m", **common)
    lam = np.where(keep, 1.0 / sig_dir**2, 0.0)
    Ls = (vecs * lam) @ vecs.T
    info = D @ Ls @ D
    cov_s = np.linalg.pinv(Ls)
    sig = np.full(3, np.inf)
    for k in range(3):
        if np.all(np.abs(vecs[k, ~keep]) < 0.3):  # planar direction k lies (mostly) in the kept span
            sig[k] = np.sqrt(cov_s[k, k]) / D[k, k]
    Vk = vecs[:, keep]
    corr_kept = Di @ (Vk @ (Vk.T @ (D @ corr)))
    details = {"hessian_sigma": [float(x) for x in s_hess], "patch_sigma": [float(x) for x in s_patch],
               "kept": int(keep.sum())}
    return PlanarAlignment(True, "accepted", corr_kept, 0.5 * (info + info.T), sig, details=details, **common)



# --------------------------------------------------------------------------- station pairs


def station_shading(clouds: dict, T_base_camera: dict[int, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(points Nx3 in the base frame, grey N) of a station's coloured capture clouds, each capture's gain taken out."""
    pts, grey = [], []
    for cid, T in T_base_camera.items():
        c = clouds.get(cid)
        if c is None or c.colors is None or len(c) == 0:
            continue
        pts.append(transform_points(T, c.points.astype(np.float64)))
        grey.append(capture_grey(c.colors))
    if not pts:
        return np.zeros((0, 3)), np.zeros(0)
    return np.concatenate(pts), np.concatenate(grey)


@dataclass(frozen=True)
class PairTexture:
    """The texture step of one station pair: its planar result and what it adds to the pair factor."""

    alignment: PlanarAlignment
    plane: WallPlane | None
    xi: np.ndarray  # correction on the tangent of T_a_b (only the free directions), zeros when refused
    information: np.ndarray  # 6x6 added to the pair factor, zeros when refused


def _overlap(points_a: np.ndarray, points_b_in_a: np.ndarray, radius_m: float):
    from scipy.spatial import cKDTree

    da, _ = cKDTree(points_b_in_a).query(points_a, k=1, distance_upper_bound=radius_m)
    db, _ = cKDTree(points_a).query(points_b_in_a, k=1, distance_upper_bound=radius_m)
    return np.isfinite(da), np.isfinite(db)


def largest_plane(points: np.ndarray, tol_m: float, trials: int = 200, seed: int = 0) -> np.ndarray | None:
    """Mask of the inliers (within ``tol_m``) of the largest plane through ``points`` (seeded RANSAC)."""
    P = np.asarray(points, float)
    if len(P) < 3:
        return None
    rng = np.random.default_rng(seed)
    best = None
    for _ in range(trials):
        s = P[rng.choice(len(P), 3, replace=False)]
        n = np.cross(s[1] - s[0], s[2] - s[0])
        if np.linalg.norm(n) < 1e-9:
            continue
        inl = np.abs((P - s[0]) @ (n / np.linalg.norm(n))) < tol_m
        if best is None or inl.sum() > best.sum():
            best = inl
    return best


def texture_pair(
    shading_a: tuple[np.ndarray, np.ndarray], shading_b: tuple[np.ndarray, np.ndarray], T_a_b: np.ndarray,
    free_basis: np.ndarray | None, config: TextureConfig | None = None, overlap_radius_m: float = 0.03,
    max_plane_rms_m: float = 0.004,
) -> PairTexture:
    """Photometric alignment of the pair's shared wall; b's shading is in base b, moved with ``T_a_b``."""
    cfg = config or TextureConfig()
    zero = (np.zeros(6), np.zeros((6, 6)))
    pa, ga = shading_a
    pb = transform_points(T_a_b, shading_b[0]) if len(shading_b[0]) else shading_b[0]
    gb = shading_b[1]
    if len(pa) < 50 or len(pb) < 50:
        return PairTexture(refused("no coloured points"), None, *zero)
    ka, kb = _overlap(pa, pb, overlap_radius_m)
    if ka.sum() < 50 or kb.sum() < 50:
        return PairTexture(refused("no shared coloured points"), None, *zero)
    ka, kb = np.flatnonzero(ka), np.flatnonzero(kb)
    plane = WallPlane.fit(np.concatenate([pa[ka], pb[kb]]))
    qa, qb = plane.to_plane(pa[ka]), plane.to_plane(pb[kb])
    rms = float(np.sqrt(np.mean(np.concatenate([qa[:, 2], qb[:, 2]]) ** 2)))
    if rms > max_plane_rms_m:  # a junction in the overlap: its largest flat part (the geometry fixes the rest)
        keep = largest_plane(pa[ka], 2.0 * max_plane_rms_m)
        if keep is None or keep.sum() < max(200, 0.2 * len(ka)):
            return PairTexture(refused(f"overlap not flat (plane RMS {rms * 1e3:.1f} mm)"), plane, *zero)
        plane = WallPlane.fit(pa[ka[keep]])
        on_a = np.abs(plane.to_plane(pa[ka])[:, 2]) < 2.0 * max_plane_rms_m
        on_b = np.abs(plane.to_plane(pb[kb])[:, 2]) < 2.0 * max_plane_rms_m
        ka, kb = ka[on_a], kb[on_b]
        if len(ka) < 50 or len(kb) < 50:
            return PairTexture(refused("no shared flat part"), plane, *zero)
        qa, qb = plane.to_plane(pa[ka]), plane.to_plane(pb[kb])
    res = align_planar((qa[:, :2], ga[ka]), (qb[:, :2], gb[kb]), cfg)
    if not res.accepted:
        return PairTexture(res, plane, *zero)
    H = texture_information(plane, T_a_b, res.information, free_basis)
    xi = tangent_from_planar(plane, T_a_b, res.correction)
    if free_basis is not None and free_basis.size:
        Q, _ = np.linalg.qr(np.asarray(free_basis, float))
        xi = Q @ (Q.T @ xi)
    elif free_basis is not None:
        xi = np.zeros(6)
    return PairTexture(res, plane, xi, H)


def combine_with_edge(edge, pair: PairTexture):
    """A copy of a ``backend.stations.StationEdge`` with the texture's correction and information added.

    The correction moves T_a_b only in the directions the geometry left free
    (``pair.xi`` lies in ``edge.null_basis``'s span); the rank and the null basis shrink by the
    directions the texture constrains.
    """
    import dataclasses

    if not pair.alignment.accepted or not np.any(pair.information):
        return edge
    Q, _ = np.linalg.qr(np.asarray(edge.null_basis, float))
    Ht = Q.T @ pair.information @ Q
    vals, vecs = np.linalg.eigh(0.5 * (Ht + Ht.T))
    free = vals <= 1e-9 * max(float(vals.max()), 1e-300)
    return dataclasses.replace(
        edge, T_a_b=edge.T_a_b @ se3_exp(pair.xi), information=edge.information + pair.information,
        rank=int(edge.rank + np.count_nonzero(~free)), null_basis=Q @ vecs[:, free],
    )


def pair_report(a: int, b: int, pair: PairTexture) -> dict:
    """What report.json's ``station_links.texture`` holds for one pair."""
    r = pair.alignment
    return {
        "stations": [a, b], "accepted": r.accepted, "reason": r.reason, "rank": r.rank,
        "correction_mm_mm_mrad": [round(float(x) * 1e3, 3) for x in r.correction],
        "sigma_mm_mm_mrad": [None if not np.isfinite(s) else round(float(s) * 1e3, 3) for s in r.sigmas],
        "correlation": round(r.correlation, 3), "shared_pixels": r.shared_pixels, "textured_patches": r.textured_patches,
        "patch_disagreement_mm": None if not np.isfinite(r.patch_disagreement_m) else round(r.patch_disagreement_m * 1e3, 2),
    }
