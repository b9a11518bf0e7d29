"""Accuracy against a simulator's ``truth/`` folder (the pipeline never reads truth to solve).

All figures are returned in millimetres and degrees, the units people compare.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from posegraph_map.geometry import Rz, angle_between_rad, invert, transform_points
from posegraph_map.session import QRTruth


@dataclass
class MappedCode:
    """A QR code as a method puts it in the world: what evaluation needs."""

    text: str
    p_world: np.ndarray
    cov_world: np.ndarray | None = None
    key: str | None = None  # the landmark's key (a repeated text gets ``text#2``), to find it in an IdentifiableFrame


def match_codes(estimated: list[MappedCode], truth: list[QRTruth]) -> list[tuple[MappedCode, QRTruth]]:
    """Pair each estimated code with the true code of the same text nearest to it.

    Texts can repeat on a wall; each true code is used at most once (greedy by distance).
    """
    candidates = []
    for e in estimated:
        for k, t in enumerate(truth):
            if t.text == e.text:
                candidates.append((float(np.linalg.norm(e.p_world - t.center_world)), id(e), k, e, t))
    candidates.sort(key=lambda c: c[0])
    used_e, used_t, pairs = set(), set(), []
    for _, eid, k, e, t in candidates:
        if eid in used_e or k in used_t:
            continue
        used_e.add(eid)
        used_t.add(k)
        pairs.append((e, t))
    return pairs


def qr_accuracy(estimated: list[MappedCode], truth: list[QRTruth]) -> dict:
    """RMSE / median / max centre error (mm), codes found, and the covariance honesty."""
    pairs = match_codes(estimated, truth)
    out: dict = {"codes_true": len(truth), "codes_found": len(pairs), "codes_reported": len(estimated)}
    if not pairs:
        return out
    err = np.array([e.p_world - t.center_world for e, t in pairs])
    norm_mm = np.linalg.norm(err, axis=1) * 1e3
    out.update(
        rmse_mm=float(np.sqrt(np.mean(norm_mm**2))),
        median_mm=float(np.median(norm_mm)),
        max_mm=float(np.max(norm_mm)),
        worst_code=pairs[int(np.argmax(norm_mm))][1].text,
    )
    sig = [np.sqrt(np.diag(e.cov_world)) for e, _ in pairs if e.cov_world is not None]
    if len(sig) == len(pairs):
        z2 = (err / np.maximum(np.array(sig), 1e-9)) ** 2
        out["mean_normalised_sq_error_xyz"] = [float(v) for v in z2.mean(axis=0)]
    return out


def pose_accuracy(T_est: np.ndarray, T_true: np.ndarray) -> dict:
    return {
        "translation_mm": float(np.linalg.norm(T_est[:3, 3] - T_true[:3, 3]) * 1e3),
        "rotation_deg": float(np.degrees(angle_between_rad(T_est[:3, :3], T_true[:3, :3]))),
    }


def camera_accuracy(T_est: dict[int, np.ndarray], T_true: dict[int, np.ndarray]) -> dict:
    ids = sorted(set(T_est) & set(T_true))
    if not ids:
        return {"cameras": 0}
    pos = np.array([np.linalg.norm(T_est[i][:3, 3] - T_true[i][:3, 3]) for i in ids]) * 1e3
    rot = np.degrees([angle_between_rad(T_est[i][:3, :3], T_true[i][:3, :3]) for i in ids])
    return {
        "cameras": len(ids),
        "position_median_mm": float(np.median(pos)),
        "position_max_mm": float(np.max(pos)),
        "rotation_median_deg": float(np.median(rot)),
        "rotation_max_deg": float(np.max(rot)),
    }


@dataclass
class WallTruth:
    """The true wall mesh, loaded once for every map scored against it: its ray-casting scene and its area samples."""

    mesh: object  # open3d.geometry.TriangleMesh
    scene: object  # open3d.t.geometry.RaycastingScene of the mesh
    samples: np.ndarray  # Nx3 metres, uniform by area (seeded): what wall_coverage looks for
    within_m: float = 0.01

    @classmethod
    def load(cls, wall_ply: str | Path, samples: int = 100_000, seed: int = 0) -> "WallTruth":
        return WallMesh.read(wall_ply, samples, seed).truth()

    @classmethod
    def of(cls, mesh, samples: np.ndarray) -> "WallTruth":
        """A mesh already read and sampled, with its ray-casting scene built here."""
        import open3d as o3d

        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
        return cls(mesh, scene, samples)


@dataclass
class WallMesh:
    """The true wall mesh read and sampled by area, without its ray-casting scene: read once before forking (the
    children share it copy-on-write), each process then builds the scene once (``truth``; a scene is not forked)."""

    mesh: object  # open3d.geometry.TriangleMesh
    samples: np.ndarray  # Nx3 metres, uniform by area (seeded)
    _built: tuple | None = None  # (pid, WallTruth) of the process that built it

    @classmethod
    def read(cls, wall_ply: str | Path, samples: int = 100_000, seed: int = 0) -> "WallMesh":
        import open3d as o3d

        mesh = o3d.io.read_triangle_mesh(str(wall_ply))
        return cls(mesh, _wall_samples(mesh, samples, seed))

    def truth(self) -> WallTruth:
        """The ``WallTruth`` of this process (built on its first call here)."""
        import os

        if self._built is None or self._built[0] != os.getpid():
            self._built = (os.getpid(), WallTruth.of(self.mesh, self.samples))
        return self._built[1]


def map_accuracy(points_world: np.ndarray, wall_ply: "Path | WallTruth", max_points: int = 200_000, seed: int = 0) -> dict:
    """Distance (mm) from the fused points to the true wall mesh (a path, or a ``WallTruth`` loaded once): median and 95th percentile."""
    import open3d as o3d

    if len(points_world) == 0:
        return {"points": 0}
    wall = wall_ply if isinstance(wall_ply, WallTruth) else WallTruth.load(wall_ply)
    pts = np.asarray(points_world, dtype=np.float32)
    if len(pts) > max_points:
        pts = pts[np.random.default_rng(seed).choice(len(pts), max_points, replace=False)]
    d = wall.scene.compute_distance(o3d.core.Tensor(pts)).numpy() * 1e3
    return {
        "points": int(len(points_world)),
        "median_mm": float(np.median(d)),
        "p95_mm": float(np.percentile(d, 95)),
        "max_mm": float(np.max(d)),
        "wall_within_10mm_fraction": _coverage(points_world, wall.samples, wall.within_m),
    }


def wall_coverage(points_world: np.ndarray, mesh, within_m: float = 0.01, samples: int = 100_000, seed: int = 0) -> float:
    """Fraction of the true wall's area that has a map point within ``within_m`` (metres).

    The wall mesh (an open3d TriangleMesh or a path to it) is sampled uniformly by area; a
    sample counts when the nearest map point is closer than ``within_m``. A map whose
    stations fell apart covers little of the wall even where each piece is sharp.
    """
    import open3d as o3d

    if isinstance(mesh, (str, Path)):
        mesh = o3d.io.read_triangle_mesh(str(mesh))
    if len(points_world) == 0:
        return 0.0
    return _coverage(points_world, _wall_samples(mesh, samples, seed), within_m)


def _wall_samples(mesh, samples: int, seed: int) -> np.ndarray:
    import open3d as o3d

    o3d.utility.random.seed(seed)
    return np.asarray(mesh.sample_points_uniformly(samples).points)


def _coverage(points_world: np.ndarray, wall_samples: np.ndarray, within_m: float) -> float:
    from scipy.spatial import cKDTree

    if len(points_world) == 0:
        return 0.0
    # an unbalanced, non-compact tree builds 2-3x faster on a million map points; the query answers the same
    tree = cKDTree(np.asarray(points_world, float), balanced_tree=False, compact_nodes=False)
    d, _ = tree.query(wall_samples, k=1, distance_upper_bound=within_m, workers=-1)
    return float(np.mean(np.isfinite(d)))


@dataclass(frozen=True)
class BaseSimilarity:
    """What an identifiable fit removes, in the fixed station's base frame: ``p -> scale Rz(rotation) p + (0, 0, shift)``.

    ``scale`` 1 is the rigid base-z gauge; otherwise the map was ``1 / scale`` times too large
    about the base's origin.
    """

    rotation_rad: float
    shift_m: float
    scale: float = 1.0

    def in_world(self, T_world_base_fixed: np.ndarray) -> np.ndarray:
        """4x4 ``T_world_base S T_base_world`` (top-left block ``scale`` times a rotation): the same map in world coordinates."""
        S = np.eye(4)
        S[:3, :3] = self.scale * Rz(self.rotation_rad)
        S[2, 3] = self.shift_m
        return T_world_base_fixed @ S @ invert(T_world_base_fixed)

    @property
    def removed_scale_percent(self) -> float:
        """How much too large the map was (percent; negative: too small)."""
        return float((1.0 / self.scale - 1.0) * 100.0)


def moved_pose(S_world: np.ndarray, T: np.ndarray) -> np.ndarray:
    """A pose under a similarity ``S_world`` (``BaseSimilarity.in_world``): rotated, its position mapped as a point."""
    s = float(np.cbrt(np.linalg.det(S_world[:3, :3])))
    out = np.eye(4)
    out[:3, :3] = (S_world[:3, :3] / s) @ T[:3, :3]
    out[:3, 3] = S_world[:3, :3] @ T[:3, 3] + S_world[:3, 3]
    return out


@dataclass(frozen=True)
class HeldHandEye:
    """The hand-eye directions an estimator reported it could not determine from this motion and held at the nominal.

    ``c = functionals^T xi`` are the held coordinates of a hand-eye error ``xi`` (the right tangent of the
    hand-eye as it is compared, i.e. the colour camera's, rotation first); ``generator`` (6 x k,
    ``functionals^T generator = I``) is the hand-eye change per unit of them (the least-norm one in the
    graph's own tangent). The camera is
    ``T_world_hand T_hand_camera``, so moving the hand-eye by ``exp(generator c)`` moves every camera
    by the same ``exp(generator c)`` in its own tangent: by ``R_world_camera generator_t c`` in the world. With
    one hand orientation in every capture that is one world translation for all of them, and no
    measurement (QR, ICP) changes: the codes and the map move with the cameras. The identifiable frame
    (``without_base_z_gauge``, ``without_unobservable_scale``, ``identifiable_accuracy``) fits
    ``c`` to the camera positions with the base-z gauge, as it fits the gauge, and removes it from
    cameras, codes and map; the hand-eye is scored with its held coordinates removed. The directions
    are the estimator's (``from_frame``), the same for every method scored.
    """

    names: tuple[str, ...]
    functionals: np.ndarray  # 6 x k
    generator: np.ndarray | None = None  # 6 x k; None: the least-norm one, ``F (F^T F)^-1``
    ratios: tuple[float, ...] = ()  # each direction's posterior / prior sigma in the unlocked graph (() not known)
    kept: tuple[tuple[str, float], ...] = ()  # directions the graph held but too determined to remove (name, ratio)

    def __post_init__(self):
        if self.generator is None:
            F = np.asarray(self.functionals, float)
            object.__setattr__(self, "generator", F @ np.linalg.inv(F.T @ F))

    @classmethod
    def from_frame(cls, frame, T_depth_colour: np.ndarray | None = None) -> "HeldHandEye | None":
        """From a graph's ``backend.identifiable.IdentifiableFrame`` (None: nothing held): its functionals, given in the
        graph's depth-camera hand-eye tangent, and the least-norm change there, turned into the colour hand-eye's
        (``xi_depth = Ad(T_depth_colour) xi_colour``, as ``T_hand_depth exp(xi_depth) T_depth_colour = T_hand_colour
        exp(xi_colour)``): a held translation of the depth hand-eye stays a pure translation of the colour one."""
        from posegraph_map.geometry import adjoint

        if frame is None or frame.functionals is None or np.size(frame.functionals) == 0:
            return None
        D = np.eye(4) if T_depth_colour is None else np.asarray(T_depth_colour, float)
        F = np.asarray(frame.functionals, float)
        return cls(tuple(frame.directions), adjoint(D).T @ F, adjoint(invert(D)) @ F @ np.linalg.inv(F.T @ F))

    @classmethod
    def from_graph(cls, g) -> "HeldHandEye | None":
        """From a ``GraphResult``: the directions it held (``from_frame``) whose posterior / prior sigma ratio in the
        unlocked graph is at least ``HELD_RATIO_MIN``; the others are scored as estimated (``kept``). None: nothing to
        remove."""
        frame = g.identifiable
        if frame is None or frame.functionals is None or np.size(frame.functionals) == 0:
            return None
        F = np.asarray(frame.functionals, float)
        obs = g.hand_eye_observability or {}
        threshold = obs.get("threshold_ratio")
        # the graph held the eigen-directions above its threshold, in eigh's (ascending) order: F's columns
        ratios = [float(r) for r in obs.get("eigen_ratios", []) if threshold is None or r > threshold]
        if len(ratios) != F.shape[1]:
            return cls.from_frame(frame, g.T_depth_colour)  # ratios unknown: every held direction removed
        names = list(frame.directions) if len(frame.directions) == F.shape[1] else [_held_name(f) for f in F.T]
        keep = [j for j, r in enumerate(ratios) if r >= HELD_RATIO_MIN]
        if len(keep) < F.shape[1]:
            names = [_held_name(f) for f in F.T]  # the frame names the span; a part of it needs each column's name
        kept = tuple((names[j], ratios[j]) for j in range(F.shape[1]) if j not in keep)
        if not keep:
            return None
        from posegraph_map.backend.identifiable import IdentifiableFrame

        sub = IdentifiableFrame([names[j] for j in keep], F[:, keep], np.zeros((6, 6)), np.zeros((6, len(keep))))
        held = cls.from_frame(sub, g.T_depth_colour)
        return cls(held.names, held.functionals, held.generator, tuple(ratios[j] for j in keep), kept)

    def as_json(self) -> dict:
        """Everything needed to rebuild this frame from a finished run (report.json ``accuracy.held_hand_eye``)."""
        return {"names": list(self.names), "functionals": np.asarray(self.functionals, float).tolist(),
                "generator": np.asarray(self.generator, float).tolist(), "ratios": list(self.ratios),
                "kept": [[n, r] for n, r in self.kept]}

    @classmethod
    def from_json(cls, d: dict | None) -> "HeldHandEye | None":
        """The inverse of ``as_json`` (None: nothing held)."""
        if not d:
            return None
        return cls(tuple(d["names"]), np.asarray(d["functionals"], float), np.asarray(d["generator"], float),
                   tuple(d.get("ratios", ())), tuple((n, float(r)) for n, r in d.get("kept", ())))

    def described(self) -> list[dict]:
        """The directions removed, each with its posterior / prior sigma ratio (None: not known), for report.json."""
        r = list(self.ratios) if len(self.ratios) == len(self.names) else [None] * len(self.names)
        return [{"name": n, "posterior_over_prior_sigma": v} for n, v in zip(self.names, r)]

    @property
    def holds_translation(self) -> bool:
        """Whether the held coordinates span every hand-eye translation: what is left of a translation error after
        removing them is then 0 by construction, not a measurement, and is not scored."""
        Gt = np.asarray(self.generator, float)[3:]
        s = np.linalg.svd(Gt, compute_uv=False)
        return bool(len(s) == 3 and s[-1] > 1e-6 * s[0])

    def removed_from(self, xi: np.ndarray) -> np.ndarray:
        """A hand-eye error (tangent) with its held coordinates removed: ``xi - generator functionals^T xi``."""
        return np.asarray(xi, float) - self.generator @ (self.functionals.T @ np.asarray(xi, float))


HELD_RATIO_MIN = 0.95
"""A held hand-eye direction is removed from the scored figures only when its posterior / prior sigma ratio ``r`` in
the unlocked graph is at least this. Chosen a priori, not fitted: the data's information there is ``1/r^2 - 1`` of the
prior's, so at 0.95 the data could have removed at most ``1 - r^2`` ~ 10 % of a prior-sized error along it; what the
frame forgives is then (nearly) all inseparable. The graph's own threshold to hold a direction (``observability_ratio``
0.5) lets the data carry up to 3x the prior's information: 75 % of such an error would be separable, and scored."""


def _held_name(f: np.ndarray) -> str:
    """A readable name of one held functional (its dominant tangent axes, as the graph names its directions)."""
    from posegraph_map.backend.graph import _direction_name

    return _direction_name(np.asarray(f, float))


HELD_RANK_FRACTION = 0.01
"""A combination of the held coordinates that moves the cameras, beyond what the gauge does, by less than this
fraction of what the most effective one does before the gauge's share is taken out (``||Ac||_2``, the unprojected
size) is left to the gauge (truncated SVD): a held direction that moves every
camera along the base's z axis is the gauge's shift, up to the hand's few-millidegree turns, and fitting it apart
would fit noise (a 5 mm held error there changes the cameras' residuals by 0.05 mm)."""


def fit_base_similarity(C_base: np.ndarray, C_true_base: np.ndarray, with_scale: bool) -> BaseSimilarity:
    """The base-z rotation and shift (and, ``with_scale``, one scale about the base's origin) that best move the
    estimated camera positions ``C_base`` onto the true ones (Nx3, fixed base frame, metres), least squares."""
    from scipy.optimize import least_squares

    if not with_scale:
        x = least_squares(lambda x: (_moved(x, C_base) - C_true_base).ravel(), np.zeros(2)).x
        return BaseSimilarity(float(x[0]), float(x[1]))
    x = least_squares(lambda x: (_moved(x, C_base) - C_true_base).ravel(), np.zeros(3)).x
    return BaseSimilarity(float(x[0]), float(x[1]), float(np.exp(x[2])))


def _moved(x: np.ndarray, A: np.ndarray) -> np.ndarray:
    """``A`` (Nx3, base frame) rotated by x[0] about z, scaled by exp(x[2]) when given, shifted by x[1] along z."""
    R = A @ Rz(x[0]).T
    return (np.exp(x[2]) * R if len(x) > 2 else R) + np.array([0.0, 0.0, x[1]])


def without_base_z_gauge(
    estimated: list[MappedCode], truth: list[QRTruth], T_est: dict[int, np.ndarray], T_true: dict[int, np.ndarray],
    T_world_base_fixed: np.ndarray, map_points_world: np.ndarray | None = None, wall_ply: "Path | WallTruth | None" = None,
    held: HeldHandEye | None = None,
) -> dict:
    """QR RMSE, camera median and map distances (mm) after removing the two degrees of freedom no scan can observe.

    The map frame is the fixed station's base. An error of the arm's joint-1 offset or of its
    d1 rotates every hand pose about that base's z axis or shifts it along it, exactly as a
    different map frame would, so no camera, QR or ICP measurement can reveal it. This fits
    that rotation (deg) and shift (mm) to the camera positions (many, and free of labelling
    mistakes), applies it to cameras and codes, and reports what is left: the part of the
    error the data could have fixed.

    ``held``: hand-eye directions the estimator held at the nominal because this motion cannot
    determine them (``HeldHandEye``); their coordinates are fitted with the gauge and removed as
    well (``removed_held_hand_eye_*``: the correction applied along them, i.e. minus the estimate's error there).
    """
    return _without(estimated, truth, T_est, T_true, T_world_base_fixed, map_points_world, wall_ply, with_scale=False,
                    held=held)


def without_unobservable_scale(
    estimated: list[MappedCode], truth: list[QRTruth], T_est: dict[int, np.ndarray], T_true: dict[int, np.ndarray],
    T_world_base_fixed: np.ndarray, map_points_world: np.ndarray | None = None, wall_ply: "Path | WallTruth | None" = None,
    held: HeldHandEye | None = None,
) -> dict:
    """As ``without_base_z_gauge``, with one more degree of freedom removed: a common length scale about the fixed base.

    Scaling the world, the arm (every DH length, the hand-eye translation, the stations'
    positions) by ``s`` and the depth camera's scale by ``1 / s`` changes no measurement: the
    joint angles are the same, a pinhole projection does not see a scale, and the depth image
    reads the same numbers. Only the priors (the arm's nominal lengths, the stated depth unit)
    hold the map's overall scale. This fits the base-z rotation, shift and that scale to the
    camera positions at once and reports what is left, with ``removed_scale_percent`` (how much
    too large the map was). ``held``: as ``without_base_z_gauge``.
    """
    return _without(estimated, truth, T_est, T_true, T_world_base_fixed, map_points_world, wall_ply, with_scale=True,
                    held=held)


def held_camera_shifts(held: HeldHandEye, T_est: dict[int, np.ndarray], ids: list[int], R_frame_world: np.ndarray) -> np.ndarray:
    """N x 3 x k: each camera's position change (in the frame ``R_frame_world`` turns the world into) per unit of the
    held hand-eye coordinates: ``R_world_camera generator_t`` (a camera moves by ``exp(generator c)`` in its own
    tangent, the right tangent of ``T_world_camera``: rotation first, so its position by ``R v``)."""
    Gt = held.generator[3:]
    return np.stack([R_frame_world @ T_est[i][:3, :3] @ Gt for i in ids])


def rigid_follow(C: np.ndarray, D: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(omega, v, centre)``: the small rigid motion ``p -> p + omega x (p - centre) + v`` that best moves the points
    ``C`` (Nx3) by ``D`` (Nx3), least squares (least norm where the cameras do not fix a rotation, e.g. all on a line).

    What a map built from those cameras does when they move: exact when ``D`` is one translation
    (one hand orientation in every capture), to first order otherwise.
    """
    from posegraph_map.geometry import skew

    centre = C.mean(axis=0)
    A = np.concatenate([np.concatenate([-skew(c - centre), np.eye(3)], axis=1) for c in C])  # omega x r = -[r]x omega
    sol = np.linalg.lstsq(A, D.reshape(-1), rcond=1e-9)[0]
    return sol[:3], sol[3:], centre


def _follow(points: np.ndarray, motion) -> np.ndarray:
    omega, v, centre = motion
    return points + np.cross(omega, points - centre) + v


def _fit_with_held(C: np.ndarray, Ct: np.ndarray, J: np.ndarray, with_scale: bool) -> np.ndarray:
    """``[rotation, shift, (log scale), c...]``: the gauge (and scale) fitted together with the held coordinates ``c``
    (cameras at ``C + J c`` before the gauge), least squares (Gauss-Newton; the model is linear but for the small
    rotation and scale). Where ``c`` and the gauge move the cameras alike (a held direction along the base's z axis,
    as the gauge's shift), the gauge keeps that share: ``c`` is fitted to what the gauge cannot do, by a
    truncated SVD (``HELD_RANK_FRACTION``): ``c`` has no part along what the gauge could do as well."""
    n = 3 if with_scale else 2
    k = J.shape[2]

    def residual(x: np.ndarray) -> np.ndarray:
        return (_moved(x[:n], C + J @ x[n:]) - Ct).ravel()

    x = np.zeros(n + k)
    for _ in range(8):
        r = residual(x)
        eps = 1e-7
        A = np.column_stack([(residual(x + eps * e) - residual(x - eps * e)) / (2 * eps) for e in np.eye(n + k)])
        Ag, Ac = A[:, :n], A[:, n:]
        Q = np.linalg.qr(Ag)[0]
        Pc = Ac - Q @ (Q.T @ Ac)  # what c does that the gauge cannot
        rhs = -(r - Q @ (Q.T @ r)) + Pc @ x[n:]  # for the new c itself: none along the dropped combinations
        c = _truncated_solve(Pc, rhs, HELD_RANK_FRACTION * np.linalg.norm(Ac, 2))
        dg = np.linalg.lstsq(Ag, -(r + Ac @ (c - x[n:])), rcond=None)[0]
        step = np.concatenate([dg, c - x[n:]])
        x = x + step
        if np.max(np.abs(step)) < 1e-12:
            break
    return x


def _truncated_solve(A: np.ndarray, b: np.ndarray, floor: float) -> np.ndarray:
    """Least-norm least squares ``A x = b`` with the singular values of ``A`` below ``floor`` (an absolute size)
    dropped: the held coordinates' projection is truncated against what they do unprojected (``||Ac||``), not against
    its own largest singular value, which is itself ~0 when every held direction is gauge-like."""
    U, s, Vt = np.linalg.svd(A, full_matrices=False)
    keep = s > floor
    return Vt[keep].T @ ((U[:, keep].T @ b) / s[keep])


def _without(estimated, truth, T_est, T_true, T_world_base_fixed, map_points_world, wall_ply, with_scale: bool,
             held: HeldHandEye | None = None) -> dict:
    pairs = match_codes(estimated, truth)
    ids = sorted(set(T_est) & set(T_true))
    if not pairs or not ids:
        return {}
    to_base = invert(T_world_base_fixed)
    P = transform_points(to_base, np.array([e.p_world for e, _ in pairs]))
    Pt = transform_points(to_base, np.array([t.center_world for _, t in pairs]))
    C = transform_points(to_base, np.array([T_est[i][:3, 3] for i in ids]))
    Ct = transform_points(to_base, np.array([T_true[i][:3, 3] for i in ids]))
    held_out: dict = {}
    follow = None
    if held is None:
        fit = fit_base_similarity(C, Ct, with_scale)
        x = np.array([fit.rotation_rad, fit.shift_m] + ([np.log(fit.scale)] if with_scale else []))
    else:  # the held hand-eye coordinates fitted with the gauge; cameras moved by them, codes and map follow rigidly
        J = held_camera_shifts(held, T_est, ids, to_base[:3, :3])
        xc = _fit_with_held(C, Ct, J, with_scale)
        n = 3 if with_scale else 2
        x, c = xc[:n], xc[n:]
        fit = BaseSimilarity(float(x[0]), float(x[1]), float(np.exp(x[2])) if with_scale else 1.0)
        D = J @ c
        follow = rigid_follow(C, D)
        C, P = C + D, _follow(P, follow)
        removed = held.generator @ c
        gauge_only = _without(estimated, truth, T_est, T_true, T_world_base_fixed, map_points_world, wall_ply, with_scale)
        held_out = {"held_hand_eye_directions": held.described(),
                    "held_hand_eye_kept": [{"name": n, "posterior_over_prior_sigma": r} for n, r in held.kept],
                    # nothing hidden: the same frame without the held directions removed (as before they were)
                    "with_held_hand_eye": {k_: gauge_only[k_] for k_ in (
                        "qr_rmse_mm", "camera_position_median_mm", "map_median_mm", "map_p95_mm",
                        "map_wall_within_10mm_fraction", "removed_rotation_about_base_z_deg",
                        "removed_shift_along_base_z_mm", "removed_scale_percent") if k_ in gauge_only},
                    # the correction applied to the estimate's hand-eye along the held directions (minus its error
                    # there): the estimate moved by exp(generator c) lands on what the cameras say
                    "removed_held_hand_eye_translation_mm": [float(v * 1e3) for v in removed[3:]],
                    "removed_held_hand_eye_rotation_deg": [float(np.degrees(v)) for v in removed[:3]]}
    qr = np.linalg.norm(_moved(x, P) - Pt, axis=1) * 1e3
    cam = np.linalg.norm(_moved(x, C) - Ct, axis=1) * 1e3
    extra = {}
    wall_given = isinstance(wall_ply, WallTruth) or (wall_ply is not None and Path(wall_ply).is_file())
    if map_points_world is not None and len(map_points_world) and wall_given:
        M_base = transform_points(to_base, map_points_world)
        if follow is not None:
            M_base = _follow(M_base, follow)
        M = transform_points(T_world_base_fixed, _moved(x, M_base))
        m = map_accuracy(M, wall_ply if isinstance(wall_ply, WallTruth) else Path(wall_ply))
        extra = {"map_median_mm": m["median_mm"], "map_p95_mm": m["p95_mm"],
                 "map_wall_within_10mm_fraction": m["wall_within_10mm_fraction"]}
    out = {
        **extra,
        "qr_rmse_mm": float(np.sqrt(np.mean(qr**2))),
        "camera_position_median_mm": float(np.median(cam)),
        "removed_rotation_about_base_z_deg": float(np.degrees(x[0])),
        "removed_shift_along_base_z_mm": float(x[1] * 1e3),
    }
    if with_scale:
        out["removed_scale_percent"] = fit.removed_scale_percent
    out.update(held_out)
    return out


def identifiable_hand_eye(T_hand_camera_true: np.ndarray, arm_nominal, arm_true) -> np.ndarray | None:
    """The hand-eye that data from this arm can determine, or None when it depends on the joints.

    An error of the last joint's offset or ``d`` moves the true hand frame against the nominal
    one by the same transform at every joint angle, so it is indistinguishable from a change of
    the camera mount: any calibration (ours, OpenCV's) can only find
    ``T6_nominal(q)^-1 T6_true(q) T_hand_camera_true``, whatever ``q``.
    """
    D = [invert(arm_nominal.joint_transforms(q)[-1]) @ arm_true.joint_transforms(q)[-1]
         for q in (np.zeros(arm_nominal.dof), np.full(arm_nominal.dof, 1.0))]
    if not np.allclose(D[0], D[1], atol=1e-9):
        return None
    return D[0] @ T_hand_camera_true


def identifiable_accuracy(
    session, truth, codes: list[MappedCode], T_world_camera: dict[int, np.ndarray], T_hand_camera: np.ndarray,
    map_points_world: np.ndarray | None = None, wall: "WallTruth | None" = None, held: HeldHandEye | None = None,
) -> dict:
    """The figures a method could have reached: ``without_unobservable_base_z``, ``without_unobservable_scale``
    (the common length scale removed as well) and ``hand_eye_identifiable``.

    Each key is present only when it can be computed: the gauge needs a fixed station and
    camera poses, the identifiable hand-eye needs joint columns and ``truth/arm_true.yaml``.
    ``held`` (``HeldHandEye``: the hand-eye directions the estimator reported this motion cannot
    determine): their coordinates are removed too, fitted to the cameras with the gauge, and the
    hand-eye is scored with its held coordinates removed (``hand_eye_identifiable.held``).
    """
    out: dict = {}
    fixed = next((st for st in session.stations.values() if st.fixed), None)
    if fixed is not None and T_world_camera:
        wall = wall if wall is not None else truth.wall_ply if truth.wall_ply.is_file() else None
        out["without_unobservable_base_z"] = without_base_z_gauge(
            codes, truth.qr_codes, T_world_camera, truth.T_world_camera, fixed.T_world_base, map_points_world, wall, held
        )
        out["without_unobservable_scale"] = without_unobservable_scale(
            codes, truth.qr_codes, T_world_camera, truth.T_world_camera, fixed.T_world_base, map_points_world, wall, held
        )
    if truth.arm_yaml is not None and session.has_joints:
        from posegraph_map.kinematics import load_arm

        X_id = identifiable_hand_eye(truth.T_hand_camera, session.load_arm(), load_arm(truth.arm_yaml))
        if X_id is not None:
            out["hand_eye_identifiable"] = pose_accuracy(T_hand_camera, X_id)
            if held is not None:
                scored = pose_accuracy(held_removed_hand_eye(T_hand_camera, X_id, held), X_id)
                if held.holds_translation:  # nothing left to score: 0 by construction is not a met target
                    scored = {**scored, "translation_mm": None, "translation": "held: not scored"}
                out["hand_eye_identifiable"] = {**scored,
                                                "held": list(held.names),
                                                "with_held_translation_mm": out["hand_eye_identifiable"]["translation_mm"],
                                                "with_held_rotation_deg": out["hand_eye_identifiable"]["rotation_deg"]}
    return out


def held_removed_hand_eye(T_hand_camera: np.ndarray, X_identifiable: np.ndarray, held: HeldHandEye) -> np.ndarray:
    """The hand-eye moved along the held directions by its error there, ``X exp(generator functionals^T xi)``
    (``xi = Log(X^-1 X_identifiable)``): what is left of its error lies in the directions the data determine."""
    from posegraph_map.geometry import se3_exp, se3_log

    xi = se3_log(invert(T_hand_camera) @ X_identifiable)
    return T_hand_camera @ se3_exp(xi - held.removed_from(xi))


# --------------------------------------------------------------------------- sigma consistency


def _z2_axes(errors: np.ndarray, variances: np.ndarray, before: np.ndarray | None = None) -> list[float | None]:
    """Mean over rows of error^2 / variance, per column (axis).

    ``before``: the variances as reported, before some coordinates were held fixed; an axis that
    kept less than ``HELD_FRACTION`` of it (or has no variance at all) was held, not estimated: None.
    """
    variances = np.asarray(variances, float)
    floor = np.full_like(variances, 1e-18) if before is None else np.maximum(HELD_FRACTION * np.asarray(before, float), 1e-18)
    out = []
    for e, v, f in zip(np.asarray(errors, float).T, variances.T, floor.T):
        keep = v > f
        out.append(float(np.mean(e[keep] ** 2 / v[keep])) if np.any(keep) else None)
    return out


HELD_FRACTION = 1e-4  # an axis left with less than this share of its variance (1 % of its sigma) counts as held fixed


def _pose_z2(T_est: dict, cov: dict, T_true: dict, G: np.ndarray) -> dict:
    """Per-axis (err/sigma)^2 of poses moved by G (rigid, or a similarity): position along world axes, rotation
    about the pose's own axes."""
    from posegraph_map.geometry import se3_log

    rigid = _is_rigid(G)

    ids = sorted(i for i in set(T_est) & set(T_true) & set(cov) if np.all(np.isfinite(cov[i])) and np.trace(cov[i]) > 0)
    if not ids:
        return {}
    pos_err, pos_var, rot_err, rot_var = [], [], [], []
    for i in ids:
        T = G @ T_est[i] if rigid else moved_pose(G, T_est[i])
        R = T[:3, :3]
        pos_err.append(T[:3, 3] - T_true[i][:3, 3])
        pos_var.append(np.diag(R @ cov[i][3:, 3:] @ R.T))
        rot_err.append(se3_log(invert(T) @ T_true[i])[:3])
        rot_var.append(np.diag(cov[i][:3, :3]))
    return {"count": len(ids), "position_xyz": _z2_axes(np.array(pos_err), np.array(pos_var)),
            "rotation_xyz": _z2_axes(np.array(rot_err), np.array(rot_var))}


def _is_rigid(G: np.ndarray) -> bool:
    return bool(np.isclose(np.linalg.det(G[:3, :3]), 1.0, rtol=0.0, atol=1e-9))


def _rotation_of(G: np.ndarray) -> np.ndarray:
    """The rotation of a rigid transform or a similarity (its scale divided out)."""
    return G[:3, :3] if _is_rigid(G) else G[:3, :3] / np.cbrt(np.linalg.det(G[:3, :3]))


@dataclass
class _Estimate:
    """What ``sigma_consistency`` compares in one frame: estimates and their covariances."""

    codes: list[MappedCode]
    T_world_camera: dict[int, np.ndarray]
    cov_world_camera: dict[int, np.ndarray]
    T_world_base: dict[int, np.ndarray]
    cov_world_base: dict[int, np.ndarray]
    xi_hand_eye: np.ndarray | None  # Log(T_hand_camera^-1 X_true), the hand-eye's error in its tangent
    cov_hand_eye: np.ndarray
    cov_hand_eye_reported: np.ndarray | None = None  # before coordinates were held (None: not held)


def _held_fixed(est: _Estimate, frame, T_hand_camera: np.ndarray, X_identifiable: np.ndarray) -> _Estimate:
    """The estimate moved to where it would be had the unobservable hand-eye coordinates been the true ones,
    with the covariances conditioned on them (``backend.identifiable.IdentifiableFrame``).

    ``c = F^T Log(X_est^-1 X_id)`` is the true value of the coordinates the scan cannot determine;
    every variable moves by its response ``B c`` (a rigid shift of the map for a hand that never
    turns). Codes without an entry in ``frame`` (e.g. placed afterwards from other views) are left out.
    """
    from posegraph_map.geometry import se3_exp, se3_log

    xi = se3_log(invert(T_hand_camera) @ X_identifiable)
    c = frame.functionals.T @ xi
    codes = []
    for e in est.codes:
        k = e.key
        if k in frame.cov_landmarks and np.allclose(frame.p_landmarks[k], e.p_world, atol=1e-9):
            codes.append(MappedCode(e.text, e.p_world + frame.response_landmarks[k] @ c, frame.cov_landmarks[k], k))
    cams = {i: T @ se3_exp(frame.response_cameras[i] @ c) for i, T in est.T_world_camera.items() if i in frame.response_cameras}
    bases = {i: (T @ se3_exp(frame.response_stations[i] @ c) if i in frame.response_stations else T)
             for i, T in est.T_world_base.items()}
    return _Estimate(codes, cams, frame.cov_world_camera, bases, {**est.cov_world_base, **frame.cov_world_base},
                     xi - frame.response_hand_eye @ c, frame.cov_hand_eye, est.cov_hand_eye)


def sigma_consistency(
    session, truth, codes: list[MappedCode], T_world_camera: dict[int, np.ndarray], cov_world_camera: dict[int, np.ndarray],
    T_world_base: dict[int, np.ndarray], cov_world_base: dict[int, np.ndarray], T_hand_camera: np.ndarray,
    cov_hand_eye: np.ndarray, identifiable=None, scale_free=None,
) -> dict:
    """Mean (error / reported sigma)^2 per axis of QR centres, cameras, moving stations and the hand-eye (1 = honest).

    ``identifiable``: the errors the reported covariances are about, i.e. what no scan can
    separate removed. When the graph held unobservable hand-eye directions at the nominal
    (``identifiable``: its ``backend.identifiable.IdentifiableFrame``), the estimate is first moved
    by its response to the true value of those directions and compared with the covariances
    conditioned on them (an axis held fixed reports None); the base-z gauge is the planted one
    (``planted_base_gauge``), or without the true arm fitted to the cameras (as
    ``without_base_z_gauge``; ``gauge`` says which), and the hand-eye is compared with the
    identifiable one. ``truth``: against ``truth/`` as it is, with the covariances as reported
    (the gauge's error has no sigma, since the fixed station defines the map frame).
    ``scale_free`` (the graph's ``backend.identifiable.ScaleFreeFrame``): a third frame, the
    identifiable one with the common length scale removed as well (one scale about the fixed base's
    origin fitted to the camera positions after the gauge, as ``without_unobservable_scale``;
    the hand-eye translation scaled with it), against the covariances with that fit removed.
    """
    from posegraph_map.geometry import make_T, se3_log

    fixed = next((st for st in session.stations.values() if st.fixed), None)
    X_id = None
    if truth.arm_yaml is not None and session.has_joints:
        from posegraph_map.kinematics import load_arm

        X_id = identifiable_hand_eye(truth.T_hand_camera, session.load_arm(), load_arm(truth.arm_yaml))
    as_reported = _Estimate(codes, T_world_camera, cov_world_camera, T_world_base, cov_world_base,
                            se3_log(invert(T_hand_camera) @ truth.T_hand_camera), cov_hand_eye)
    frames = {"truth": (as_reported, np.eye(4))}
    if X_id is not None:
        ident = _held_fixed(as_reported, identifiable, T_hand_camera, X_id) if identifiable is not None else \
            _Estimate(codes, T_world_camera, cov_world_camera, T_world_base, cov_world_base,
                      se3_log(invert(T_hand_camera) @ X_id), cov_hand_eye)
    else:
        ident = _Estimate(codes, T_world_camera, cov_world_camera, T_world_base, cov_world_base, None, cov_hand_eye)
    gauge = None
    if fixed is not None:
        gauge = planted_base_gauge(session, truth)
        if gauge is None:
            g = without_base_z_gauge(ident.codes, truth.qr_codes, ident.T_world_camera, truth.T_world_camera, fixed.T_world_base)
            if g:
                gauge = {"rotation_about_base_z_deg": g["removed_rotation_about_base_z_deg"],
                         "shift_along_base_z_mm": g["removed_shift_along_base_z_mm"], "from": "fitted to the cameras"}
        if gauge:
            G_base = make_T(Rz(np.radians(gauge["rotation_about_base_z_deg"])), [0.0, 0.0, gauge["shift_along_base_z_mm"] * 1e-3])
            frames["identifiable"] = (ident, fixed.T_world_base @ G_base @ invert(fixed.T_world_base))
    if gauge and scale_free is not None:
        frames["scale_free"] = _scale_free_estimate(ident, scale_free, frames["identifiable"][1], T_hand_camera,
                                                    truth, fixed.T_world_base, codes)
    true_stations = {k: st.T_world_base for k, st in truth.stations.items()}
    out: dict = {}
    for name, (est, G) in frames.items():
        entry: dict = {}
        pairs = [(e, t) for e, t in match_codes(est.codes, truth.qr_codes)
                 if e.cov_world is not None and np.all(np.isfinite(e.cov_world))]
        if pairs:
            R = _rotation_of(G)
            err = np.array([transform_points(G, e.p_world) - t.center_world for e, t in pairs])
            var = np.array([np.diag(R @ e.cov_world @ R.T) for e, _ in pairs])
            entry["qr_xyz"] = _z2_axes(err, var)
        entry["cameras"] = _pose_z2(est.T_world_camera, est.cov_world_camera, truth.T_world_camera, G)
        moving = {k: T for k, T in est.T_world_base.items() if k in session.stations and not session.stations[k].fixed}
        if moving:
            entry["stations"] = _pose_z2(moving, est.cov_world_base, true_stations, G)
        if est.xi_hand_eye is not None and np.all(np.isfinite(est.cov_hand_eye)):
            before = None if est.cov_hand_eye_reported is None else np.diag(est.cov_hand_eye_reported)[None, :]
            z2 = _z2_axes(est.xi_hand_eye[None, :], np.diag(est.cov_hand_eye)[None, :], before)
            entry["hand_eye"] = {"rotation_xyz": z2[:3], "translation_xyz": z2[3:]}
        out[name] = entry
    if gauge:
        out["gauge"] = gauge
    if "scale_free" in frames:
        s_ = float(np.cbrt(np.linalg.det(frames["scale_free"][1][:3, :3])))
        out["scale_free"]["removed_scale_percent"] = float((1.0 / s_ - 1.0) * 100.0)
        out["scale_free"]["scale_sigma_percent"] = float(scale_free.scale_sigma * 100.0)
    if identifiable is not None:
        out["held_fixed"] = list(identifiable.directions)
    return out


def _scale_free_estimate(ident: _Estimate, frame, G: np.ndarray, T_hand_camera: np.ndarray, truth,
                         T_world_base_fixed: np.ndarray, codes_as_reported: list[MappedCode]) -> tuple[_Estimate, np.ndarray]:
    """``ident`` with the scale-free covariances (``ScaleFreeFrame``), and ``G`` followed by the common scale about the
    fixed base's origin that best moves its cameras onto the true ones (least squares, closed form). Codes whose
    reported position is not the one the frame's covariance belongs to (placed afterwards from other views) are left
    out, as ``_held_fixed`` does."""
    ids = sorted(set(ident.T_world_camera) & set(truth.T_world_camera))
    o = T_world_base_fixed[:3, 3]
    C = np.array([transform_points(G, ident.T_world_camera[i][:3, 3]) for i in ids]) - o
    Ct = np.array([truth.T_world_camera[i][:3, 3] for i in ids]) - o
    s = float(np.sum(C * Ct) / np.sum(C * C)) if len(ids) else 1.0
    S = np.eye(4)
    S[:3, :3] *= s
    S[:3, 3] = (1.0 - s) * o
    same = {e.key for e in codes_as_reported
            if e.key in frame.p_landmarks and np.allclose(frame.p_landmarks[e.key], e.p_world, atol=1e-9)}
    codes = [MappedCode(e.text, e.p_world, frame.cov_landmarks[e.key], e.key) for e in ident.codes if e.key in same]
    xi = ident.xi_hand_eye
    if xi is not None:  # the hand-eye translation is as long as the arm: scaled with the map
        xi = xi - np.concatenate([np.zeros(3), (s - 1.0) * (T_hand_camera[:3, :3].T @ T_hand_camera[:3, 3])])
    cams = {i: T for i, T in ident.T_world_camera.items() if i in frame.cov_world_camera}
    est = _Estimate(codes, cams, frame.cov_world_camera, ident.T_world_base, {**ident.cov_world_base, **frame.cov_world_base},
                    xi, frame.cov_hand_eye, ident.cov_hand_eye_reported)
    return est, S @ G


def planted_base_gauge(session, truth) -> dict | None:
    """The base-z gauge as the simulator planted it: the true arm's joint-1 offset and d1 against the nominal's.

    In DH form the first joint is ``Rz(theta_1 + offset_1) Tz(d_1) ...``, so an error of its offset
    and d is ``Rz(delta_offset) Tz(delta_d)`` in front of everything: the estimate (which keeps the
    nominal there) is the truth seen from a map frame moved by it, exactly. Unlike a fit to the
    cameras it takes nothing out of the errors being judged (a fit removes two degrees of freedom
    of them, and on several stations it absorbs the stations' own errors). None without
    joints or ``truth/arm_true.yaml``.
    """
    if truth.arm_yaml is None or not session.has_joints:
        return None
    from posegraph_map.kinematics import load_arm

    rotation_rad, shift_m = base_gauge(session.load_arm(), load_arm(truth.arm_yaml))
    return {"rotation_about_base_z_deg": float(np.degrees(rotation_rad)), "shift_along_base_z_mm": float(shift_m * 1e3),
            "from": "planted (truth/arm_true.yaml)"}


def base_gauge(arm_nominal, arm_true) -> tuple[float, float]:
    """(radians, metres): the true arm's joint-1 offset and d1 minus the nominal's; ``Rz Tz`` of them maps the
    nominal arm's base frame to the true one's."""
    nominal, true = arm_nominal.joints[0], arm_true.joints[0]
    return float(true.theta_offset_rad - nominal.theta_offset_rad), float(true.d_m - nominal.d_m)


def station_accuracy(
    T_est: dict[int, np.ndarray], cov_est: dict[int, np.ndarray], T_true: dict[int, np.ndarray],
    T_world_base_fixed: np.ndarray, rotation_about_base_z_deg: float = 0.0, shift_along_base_z_mm: float = 0.0,
    removed_scale_percent: float = 0.0,
) -> dict:
    """Station pose errors after the unobservable base-z gauge (and, with ``removed_scale_percent``, the common
    length scale as ``without_unobservable_scale`` removed it), and their NEES against the reported covariance.

    NEES = xi^T Sigma^-1 xi with xi = Log(T_true^-1 T_est) (rotation first, the tangent the
    covariance is given in); its mean over stations is 6 when the covariances are honest.
    Fixed stations (zero covariance) are left out.
    """
    from posegraph_map.geometry import make_T, se3_log

    G = T_world_base_fixed @ make_T(Rz(np.radians(rotation_about_base_z_deg)), [0.0, 0.0, shift_along_base_z_mm * 1e-3]) \
        @ invert(T_world_base_fixed)
    S = None if removed_scale_percent == 0.0 else BaseSimilarity(
        np.radians(rotation_about_base_z_deg), shift_along_base_z_mm * 1e-3,
        1.0 / (1.0 + removed_scale_percent / 100.0)).in_world(T_world_base_fixed)
    rows = {}
    nees = []
    for sid in sorted(set(T_est) & set(T_true)):
        cov = np.asarray(cov_est.get(sid, np.zeros((6, 6))), float)
        if not np.all(np.isfinite(cov)) or not np.any(cov):
            continue
        # G T_est G^-1: the arm error that is the gauge at the fixed station sits in every station's
        # estimate (T_est = T_true E, the same E = G in base coordinates), so it is removed on both sides
        E = invert(T_world_base_fixed) @ G @ T_world_base_fixed
        T = G @ T_est[sid] if S is None else moved_pose(S, T_est[sid])
        xi = se3_log(invert(T_true[sid]) @ T @ invert(E))
        try:
            e = float(xi @ np.linalg.solve(cov, xi))
        except np.linalg.LinAlgError:
            continue
        nees.append(e)
        sig = np.sqrt(np.clip(np.diag(cov), 0, None))
        rows[str(sid)] = {"translation_mm": float(np.linalg.norm(xi[3:]) * 1e3), "rotation_deg": float(np.degrees(np.linalg.norm(xi[:3]))),
                          "error_mm_xyz": [float(v * 1e3) for v in xi[3:]], "sigma_mm_xyz": [float(v * 1e3) for v in sig[3:]],
                          "nees": e}
    if not nees:
        return {}
    return {"per_station": rows, "nees_mean": float(np.mean(nees)), "nees_expected": 6.0, "stations": len(nees)}
