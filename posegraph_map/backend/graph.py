"""The factor graph that jointly refines camera poses, crawler stations, hand-eye and QR landmarks.

This module owns GTSAM (with ``factors.py``); numpy arrays and the dataclasses below cross
its boundary. The steps, as in GTSAM's examples:

1. Variables (Pose3 right perturbation ``T * Exp(xi)``, rotation first): ``c(i)`` =
   T_world_camera of capture i, ``s(k)`` = T_world_base of each moving station (fixed stations
   are constants: the gauge), ``h(0)`` = T_hand_camera, ``l(j)`` = landmark j's centre (Point3,
   world). Cameras are parameterised directly so that the QR and ICP factors are GTSAM's
   built-in C++ factors; only the arm priors are CustomFactors (FACTS.md: that is the fast mix).
2. Factors: arm prior per capture (CustomFactor, robust), station priors, hand-eye prior, QR
   centre in the camera frame (an auxiliary point ``q(k)`` per observation: a tight
   ReferenceFrameFactorPoint3Pose3 ties it to W^-1 L, a robust PriorFactorPoint3 with the 3x3
   covariance measures it; exact Jacobians, all C++), bearing-only QR (BearingFactor3D,
   robust), ICP edges (BetweenFactorPose3 whose noise model carries information only in the
   constrained directions, robust). Landmarks seen only without depth get a weak prior.
3. Levenberg-Marquardt from the nominal poses, stepped from Python (cost per iteration
   recorded); clear outliers are then down-weighted (noise x ``outlier_inflation``) and the
   graph re-solved.
4. Marginals of the hand-eye, stations and landmarks; hand-eye observability check
   (directions the data do not improve over the prior are named, and kept at the nominal by
   a re-solve with a tight prior there; the reported covariance stays the honest one);
   residual statistics and outliers per factor type.
"""

from __future__ import annotations

import logging
import time
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial

import gtsam
import numpy as np
import scipy.sparse as sp
from scipy.special import gammaincinv

from posegraph_map.backend.association import LandmarkGroup, associate
from posegraph_map.backend.config import BackendConfig
from posegraph_map.backend import variance as vce
from posegraph_map.backend.factors import (
    CAMERA_MODEL_PARAMETERS, arm_model_prior_factor, arm_prior_factor, camera_model_point_factor, icp_noise, pose_sigmas,
    qr_point_factors, robust, scaled_station_prior_factor,
)
from posegraph_map.datatypes import IcpEdge, QRObservation, Station
from posegraph_map.errors import InputError
from posegraph_map.geometry import compose_T_world_camera, invert

log = logging.getLogger(__name__)

Progress = Callable[[str, float], None]

TANGENT_NAMES = (
    "rotation about camera x",
    "rotation about camera y",
    "rotation about camera z",
    "translation along camera x",
    "translation along camera y",
    "translation along camera z",
)


@dataclass
class CaptureInput:
    """One capture: its station, the arm's hand pose and that pose's 6x6 covariance (hand tangent)."""

    id: int
    station: int
    T_base_hand: np.ndarray  # 4x4, reported or forward kinematics
    cov_hand: np.ndarray  # 6x6, hand tangent space, rotation first


@dataclass
class Landmark:
    """A refined QR landmark (one per distinct code; a repeated text gets ``text#2`` ...)."""

    key: str
    text: str
    p_world: np.ndarray  # 3
    cov_world: np.ndarray  # 3x3, m^2 (NaN when marginals were not computed)
    views: int  # distinct captures that saw it
    size_m: float | None
    capture_ids: list[int]
    bearing_only: bool = False
    weakly_determined: bool = False


@dataclass
class GraphResult:
    T_world_camera: dict[int, np.ndarray]
    T_world_base: dict[int, np.ndarray]
    T_hand_camera: np.ndarray
    cov_hand_eye: np.ndarray  # 6x6, rotation first, tangent of T_hand_camera
    landmarks: list[Landmark]
    residuals: dict[str, dict[str, float]]
    outliers: list[dict]
    flagged_captures: list[int]
    hand_eye_observability: dict
    cost_per_iteration: list[float]
    warnings: list[str]
    timings: dict[str, float] = field(default_factory=dict)  # wall seconds per stage; "<stage>_cpu": CPU seconds
    cov_world_base: dict[int, np.ndarray] = field(default_factory=dict)  # 6x6 per station (zeros when fixed)
    solve_stages: list[dict] = field(default_factory=list)  # solve, outlier re-fits, hand-eye lock: iterations, costs
    variance: dict = field(default_factory=dict)  # a-posteriori variance factor: chi2, redundancy, factor
    variance_components: dict = field(default_factory=dict)  # per factor group: scale applied, last omega / redundancy
    arm_model: dict = field(default_factory=dict)  # names, delta (total), covariance of the shared arm-model variable
    camera_model: dict = field(default_factory=dict)  # names, values, covariance of the QR points' camera-model correction
    cov_world_camera: dict[int, np.ndarray] = field(default_factory=dict)  # 6x6 per capture, tangent of W (rotation first)
    sensor_consider: dict = field(default_factory=dict)  # unestimated sensor errors carried into the covariances (consider.py)
    identifiable: object | None = None  # identifiable.IdentifiableFrame when hand-eye directions are unobservable, else None
    scale_free: object | None = None  # identifiable.ScaleFreeFrame: covariances with the common length scale removed
    depth_scale: dict = field(default_factory=dict)  # the estimated depth scale (depth_scale.py): lambda, origin_m, sigma
    # T_world_camera / cov_world_camera are the graph's, the DEPTH camera's (the clouds fix them); T_hand_camera and
    # cov_hand_eye the colour camera's. The registration between them (colour_frame.py; identity when not estimated):
    T_depth_colour: np.ndarray = field(default_factory=lambda: np.eye(4))
    cov_depth_colour_rad2: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))  # its rotation vector's
    # each camera's cross covariance with the camera model, for the colour poses' covariances (None: left out)
    colour_camera_terms: object | None = None  # colour_frame.ColourCameraTerms
    covariances: bool = True  # False: solved with refine_graph(covariances=False), no map covariances (see there)

    def T_world_colour_camera(self) -> dict[int, np.ndarray]:
        """Each capture's colour camera (the spec's ``camera`` frame): ``T_world_camera @ T_depth_colour``."""
        from posegraph_map.backend.colour_frame import colour_camera_poses

        return colour_camera_poses(self.T_world_camera, self.T_depth_colour)

    def cov_world_colour_camera(self) -> dict[int, np.ndarray]:
        """``cov_world_camera`` turned into the colour camera's tangent, with the registration's own variance."""
        from posegraph_map.backend.colour_frame import colour_camera_covariances

        if self.colour_camera_terms is not None:  # with each camera's correlation with the estimated registration
            return self.colour_camera_terms.covariances(self.cov_world_camera, self.T_depth_colour)
        return colour_camera_covariances(self.cov_world_camera, self.T_depth_colour, self.cov_depth_colour_rad2)


@dataclass
class _Record:
    """A factor plus what the report needs: its type, ids, un-robust noise model, degrees of freedom."""

    type: str
    factor: gtsam.NonlinearFactor
    noise: gtsam.noiseModel.Base
    dof: int
    ids: dict
    residual: Callable[[gtsam.Values], np.ndarray] | None = None  # unwhitened error; default the factor's
    robust_k: float | None = None  # kernel threshold when the factor is robust (it may be down-weighted)
    index: int = -1  # position in the graph
    rebuild: Callable[[gtsam.noiseModel.Base], gtsam.NonlinearFactor] | None = None  # same factor, new noise
    components: tuple[tuple[str, tuple[int, ...], float], ...] = ()  # (variance component, whitened rows, dof)
    base_noise: gtsam.noiseModel.Base | None = None  # the configured noise, before variance components
    applied: tuple | None = None  # (row scales, down-weighted) the graph's factor was last given by _apply_scales

    def with_noise(self, noise: gtsam.noiseModel.Base) -> gtsam.NonlinearFactor:
        # CustomFactor cannot be cloned from Python: arm priors are rebuilt instead.
        return self.rebuild(noise) if self.rebuild is not None else self.factor.cloneWithNewNoiseModel(noise)

    def unwhitened(self, values: gtsam.Values) -> np.ndarray:
        return self.factor.unwhitenedError(values) if self.residual is None else self.residual(values)


def _point_residual(camera_key: int, landmark_key: int, p_measured: np.ndarray):
    def residual(values: gtsam.Values) -> np.ndarray:
        return values.atPose3(camera_key).transformTo(values.atPoint3(landmark_key)) - p_measured

    return residual


def _point_residual_camera_model(camera_key: int, landmark_key: int, p_measured: np.ndarray, names=CAMERA_MODEL_PARAMETERS,
                                 normal_camera: np.ndarray | None = None):
    from posegraph_map.backend.factors import camera_model_columns

    Kp = camera_model_columns(p_measured, tuple(names), normal_camera)

    def residual(values: gtsam.Values) -> np.ndarray:
        predicted = values.atPose3(camera_key).transformTo(values.atPoint3(landmark_key))
        return predicted + Kp @ values.atVector(K) - p_measured

    return residual


def _surface_normal(obs, config: BackendConfig) -> np.ndarray | None:
    """The code's surface normal in the camera, when the camera model cuts its columns with the surface."""
    if not config.camera_model_surface_cut or obs.normal_camera is None:
        return None
    return np.asarray(obs.normal_camera, float)


def camera_model_names(config: BackendConfig, depth_scale_estimated: bool) -> tuple[str, ...]:
    """The camera model's parameters (none when it is off); without the depth scale when the graph estimates it for all."""
    if not config.camera_model:
        return ()
    return tuple(n for n in config.camera_model_parameters if not (depth_scale_estimated and n == "depth_scale_error"))


def camera_model_prior_sigmas(config: BackendConfig, names) -> np.ndarray:
    by = {"depth_scale_error": config.camera_model_sigma_depth_scale, "focal_scale_error": config.camera_model_sigma_focal_scale,
          "radial_k1": config.camera_model_sigma_k1, "principal_point_x_rad": config.camera_model_sigma_principal_point_rad,
          "principal_point_y_rad": config.camera_model_sigma_principal_point_rad,
          "registration_roll_rad": config.camera_model_sigma_registration_roll_rad,
          "focal_aspect_error": (config.camera_model_sigma_focal_aspect if config.camera_model_sigma_focal_aspect is not None
                                 else config.consider_sigma_focal_scale / np.sqrt(2.0))}
    return np.array([by[n] for n in names], dtype=float)


def C(capture_id: int) -> int:
    return gtsam.symbol("c", capture_id)


def S(station_id: int) -> int:
    return gtsam.symbol("s", station_id)


def L(landmark_index: int) -> int:
    return gtsam.symbol("l", landmark_index)


_STATION_LANDMARK_STRIDE = 1_000_000  # landmark indices stay below it


def station_landmark_key(landmark_index: int, station_id: int) -> int:
    """A shared code as one station's data place it (``shared_code_station_sigma_m``): an 'l' key past every landmark."""
    return gtsam.symbol("l", _STATION_LANDMARK_STRIDE * (1 + station_id) + landmark_index)


def is_station_landmark_key(key: int) -> bool:
    """Whether ``key`` is a ``station_landmark_key``."""
    sym = gtsam.Symbol(key)
    return sym.chr() == ord("l") and sym.index() >= _STATION_LANDMARK_STRIDE


def Q(observation_index: int) -> int:
    """Auxiliary camera-frame point of one QR observation."""
    return gtsam.symbol("q", observation_index)


H = gtsam.symbol("h", 0)
A = gtsam.symbol("a", 0)  # the shared arm-model correction (a vector)
K = gtsam.symbol("k", 0)  # the shared camera-model correction of QR points (a vector, factors.CAMERA_MODEL_PARAMETERS)
O = gtsam.symbol("o", 0)  # the odometry's frame (the fixed base as the station priors see it): backend.odometry_frame_free


# --------------------------------------------------------------------------- validation


def _check_inputs(captures: list[CaptureInput], stations: list[Station]) -> dict[int, Station]:
    by_id = {}
    for st in stations:
        if st.id in by_id:
            raise InputError(None, f"station id {st.id} appears twice", "stations")
        if st.id < 0 or st.sigma_translation_m < 0 or st.sigma_rotation_rad < 0:
            raise InputError(None, "station ids and sigmas must be non-negative", f"station {st.id}")
        by_id[st.id] = st
    if not any(st.fixed for st in stations):
        raise InputError(None, "no station has both sigmas 0: nothing fixes the map frame", "stations")
    seen = set()
    for cap in captures:
        if cap.id in seen or cap.id < 0:
            raise InputError(None, f"capture id {cap.id} is negative or repeated", "captures")
        seen.add(cap.id)
        if cap.station not in by_id:
            raise InputError(None, f"unknown station {cap.station}", f"capture {cap.id}")
        if np.asarray(cap.cov_hand).shape != (6, 6) or not np.all(np.linalg.eigvalsh(cap.cov_hand) > 0):
            raise InputError(None, "cov_hand must be a 6x6 positive definite matrix", f"capture {cap.id}")
    return by_id


# --------------------------------------------------------------------------- graph


def _build(
    captures, stations, T_hand_camera_nominal, qr, groups: list[LandmarkGroup], edges, config: BackendConfig, warnings,
    arm_model=None,
    station_edges=(),
    scale_origin: np.ndarray | None = None,
) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values, list[_Record], int]:
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    records: list[_Record] = []

    def add(record: _Record) -> int:
        graph.add(record.factor)
        record.index = graph.size() - 1
        records.append(record)
        return record.index

    # hand-eye
    values.insert(H, gtsam.Pose3(T_hand_camera_nominal))
    he_noise = pose_sigmas(config.hand_eye_sigma_rotation_rad, config.hand_eye_sigma_translation_m)
    he_prior = gtsam.PriorFactorPose3(H, gtsam.Pose3(T_hand_camera_nominal), he_noise)
    he_index = add(_Record("hand_eye", he_prior, he_noise, 6, {}))

    # stations (with the depth scale: the metric prior scaled about the map origin, depth_scale.py)
    T_world_odometry = _odometry_frame(values, stations, config, scale_origin, add)
    for st in stations.values():
        if st.fixed:
            continue
        values.insert(S(st.id), gtsam.Pose3(st.T_world_base))
        noise = pose_sigmas(
            max(st.sigma_rotation_rad, config.station_min_sigma), max(st.sigma_translation_m, config.station_min_sigma)
        )
        make = None
        if scale_origin is not None:
            make = partial(scaled_station_prior_factor, station_key=S(st.id), model_key=A,
                           T_world_base_prior=st.T_world_base, origin=scale_origin)
            factor = make(noise)
        elif T_world_odometry is not None:  # the prior as a pose in the odometry's frame (see _odometry_frame)
            factor = gtsam.BetweenFactorPose3(O, S(st.id), gtsam.Pose3(invert(T_world_odometry) @ st.T_world_base), noise)
        else:
            factor = gtsam.PriorFactorPose3(S(st.id), gtsam.Pose3(st.T_world_base), noise)
        add(_Record("station", factor, noise, 6, {"station": st.id}, rebuild=make,
                    components=(("station_rotation", (0, 1, 2), 3.0), ("station_translation", (3, 4, 5), 3.0))))

    # the shared arm-model variable (corrections of the identified arm parameters) and its prior
    if arm_model is not None:
        k = len(arm_model.names)
        values.insert(A, np.zeros(k))
        noise = gtsam.noiseModel.Diagonal.Sigmas(np.asarray(arm_model.prior_sigma, float))
        add(_Record("arm_model", gtsam.PriorFactorVector(A, -np.asarray(arm_model.delta0, float), noise), noise, k, {}))

    # cameras and arm priors
    arm_components = (("arm_rotation", (0, 1, 2), 3.0), ("arm_translation", (3, 4, 5), 3.0))
    for cap in captures:
        st = stations[cap.station]
        T_base_hand = cap.T_base_hand if arm_model is None else arm_model.T_base_hand[cap.id]
        T_world_camera = compose_T_world_camera(st.T_world_base, T_base_hand, T_hand_camera_nominal)
        values.insert(C(cap.id), gtsam.Pose3(T_world_camera))
        base = gtsam.noiseModel.Gaussian.Covariance(np.asarray(cap.cov_hand, dtype=float))
        noise = robust(base, config.robust_kernel, config.arm_robust_k)
        where = {"T_world_base_fixed": st.T_world_base} if st.fixed else {"station_key": S(st.id)}
        if arm_model is None:
            make = partial(arm_prior_factor, camera_key=C(cap.id), hand_eye_key=H, T_base_hand=T_base_hand, **where)
        else:
            make = partial(arm_model_prior_factor, camera_key=C(cap.id), hand_eye_key=H, model_key=A,
                           T_base_hand=T_base_hand, jacobian=arm_model.jacobian[cap.id], **where)
        add(_Record("arm", make(noise), base, 6, {"capture": cap.id, "station": st.id}, robust_k=config.arm_robust_k,
                    rebuild=make, components=arm_components))

    # the camera model (depth scale, focal length, radial distortion) shared by every QR point
    camera_names = camera_model_names(config, scale_origin is not None)
    camera_model = bool(camera_names) and any(not (o.bearing_only or o.p_camera is None) for o in qr)
    if camera_model:
        sig = camera_model_prior_sigmas(config, camera_names)
        values.insert(K, np.zeros(len(sig)))
        noise = gtsam.noiseModel.Diagonal.Sigmas(sig)
        add(_Record("camera_model", gtsam.PriorFactorVector(K, np.zeros(len(sig)), noise), noise, len(sig), {}))

    # landmarks
    floor = config.qr_min_sigma_m**2 * np.eye(3)
    station_of = {cap.id: cap.station for cap in captures}
    for j, group in enumerate(groups):
        values.insert(L(j), group.p_world_init)
        if group.bearing_only:
            noise = gtsam.noiseModel.Isotropic.Sigma(3, group.prior_sigma_m or config.bearing_landmark_prior_sigma_m)
            prior = gtsam.PriorFactorPoint3(L(j), group.p_world_init, noise)
            add(_Record("landmark_prior", prior, noise, 3, {"landmark": group.key}))
        seen_from = sorted({station_of[qr[i].capture_id] for i in group.observation_indices if qr[i].capture_id in station_of})
        per_station = {}
        if config.shared_code_station_sigma_m > 0 and len(seen_from) > 1 and not group.bearing_only:
            for sid in seen_from:
                key = station_landmark_key(j, sid)
                values.insert(key, group.p_world_init)
                noise = gtsam.noiseModel.Isotropic.Sigma(3, config.shared_code_station_sigma_m)
                add(_Record("shared_code_station", gtsam.BetweenFactorPoint3(L(j), key, np.zeros(3), noise), noise, 3,
                            {"landmark": group.key, "station": sid}))
                per_station[sid] = key
        for index in group.observation_indices:
            obs = qr[index]
            lm_key = per_station.get(station_of.get(obs.capture_id), L(j))
            ids = {"capture": obs.capture_id, "observation": index, "landmark": group.key}
            if obs.bearing_only or obs.p_camera is None:
                base = gtsam.noiseModel.Isotropic.Sigma(2, float(np.hypot(obs.bearing_sigma_rad, config.bearing_min_sigma_rad)))
                factor = gtsam.BearingFactor3D(
                    C(obs.capture_id), lm_key, gtsam.Unit3(np.asarray(obs.ray_camera, float)),
                    robust(base, config.robust_kernel, config.qr_robust_k),
                )
                add(_Record("qr_bearing", factor, base, 2, ids, robust_k=config.qr_robust_k,
                            components=(("qr_bearing", (0, 1), 2.0),)))
            else:
                # p_camera = W^-1 L with exact Jacobians (factors.qr_point_factors); GTSAM's
                # BearingRangeFactor3D has an approximate bearing Jacobian away from zero error,
                # with which LM stalled short of the minimum (measured: cost 9746.7 vs 9744.6).
                own = config.qr_default_sigma_m**2 * np.eye(3) if obs.cov_p_camera is None else obs.cov_p_camera
                cov = floor + np.asarray(own, dtype=float)
                p_measured = np.asarray(obs.p_camera, float)
                values.insert(Q(index), p_measured)  # at the measurement: robust kernels see small errors at the start
                tie, factor, base = qr_point_factors(
                    Q(index), C(obs.capture_id), lm_key, p_measured, cov, config.qr_tie_sigma_m, config.robust_kernel, config.qr_robust_k
                )
                graph.add(tie)
                residual = _point_residual(C(obs.capture_id), lm_key, p_measured)
                make = None
                if camera_model:
                    make = partial(camera_model_point_factor, aux_key=Q(index), model_key=K, p_camera=p_measured,
                                   names=camera_names, normal_camera=_surface_normal(obs, config))
                    factor = make(robust(base, config.robust_kernel, config.qr_robust_k))
                    residual = _point_residual_camera_model(C(obs.capture_id), lm_key, p_measured, camera_names,
                                                            _surface_normal(obs, config))
                add(_Record("qr_point", factor, base, 3, ids, residual, robust_k=config.qr_robust_k, rebuild=make,
                            components=(("qr_point", (0, 1, 2), 3.0),)))

    # ICP edges
    known = {cap.id for cap in captures}
    for k, edge in enumerate(edges):
        if edge.i not in known or edge.j not in known:
            warnings.append(f"ICP edge {edge.i}-{edge.j} names an unknown capture: ignored")
            continue
        if edge.rank <= 0 or not np.any(edge.information):
            continue
        base = icp_noise(np.asarray(edge.information, float), config.icp_information_epsilon)
        factor = gtsam.BetweenFactorPose3(
            C(edge.i), C(edge.j), gtsam.Pose3(np.asarray(edge.T_i_j, float)), robust(base, config.robust_kernel, config.icp_robust_k)
        )
        add(_Record("icp", factor, base, int(edge.rank), {"edge": k, "i": edge.i, "j": edge.j}, robust_k=config.icp_robust_k,
                    components=(("icp", tuple(range(6)), float(edge.rank)),)))
    for rec in station_pair_records(station_edges, stations, config):
        add(rec)
    return graph, values, records, he_index


def _odometry_frame(values, stations: dict[int, Station], config: BackendConfig, scale_origin, add):
    """The frame the station priors (the crawler's odometry) are given in, as a variable free about the fixed base's z.

    The arm's rotation about its base z axis (joint 1's zero) is left out of the arm model as the map frame's gauge
    (``arm_model.GAUGE_REASONS``): with the fixed station it turns the whole map. But it turns every station's cameras
    about that station's own base, so the data's map is the true one turned about the fixed base, its moving stations'
    positions turned with it, which the odometry's priors (in the true frame) resist: the chain bends (``large`` seed 3:
    joint 1 off by 0.15 degrees, every station pair then 5 mm off towards the wall in the identifiable frame, station
    NEES 18). So the priors are given relative to this frame: the fixed base's pose with its rotation about base z free
    (``odometry_frame_sigma_rotation_rad``, a priori; the other five held), which the priors and the data then place.
    The arm's base height (the other gauge parameter) is not freed: it lifts every station's cameras by the same
    vertical shift, which bends nothing. Returns the frame's nominal (the fixed base's pose), or None where it does not
    apply (off, one station, several fixed stations, the depth-scale model)."""
    fixed = [st for st in stations.values() if st.fixed]
    if not config.odometry_frame_free or scale_origin is not None or len(fixed) != 1 or len(stations) < 2:
        return None
    T = np.asarray(fixed[0].T_world_base, float)
    values.insert(O, gtsam.Pose3(T))
    held = 1e-6  # rad, m: the five directions the data's map frame shares with the odometry's
    noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([held, held, config.odometry_frame_sigma_rotation_rad, held, held, held]))
    add(_Record("odometry_frame", gtsam.PriorFactorPose3(O, gtsam.Pose3(T), noise), noise, 1, {}))
    return T


def station_pair_records(station_edges, stations: dict[int, Station], config: BackendConfig) -> list[_Record]:
    """One factor per registered station pair (``backend.stations.StationEdge``): T_a_b between s(a) and s(b).

    Its information carries only the directions the shared wall constrains. When station a
    is the fixed one, the factor is a prior on s(b) at T_world_base_a T_a_b (same tangent).
    """
    out = []
    for e in station_edges:
        sa, sb = stations.get(e.a), stations.get(e.b)
        if sa is None or sb is None or (sa.fixed and sb.fixed) or e.rank <= 0:
            continue
        T_a_b, info, a, b = np.asarray(e.T_a_b, float), np.asarray(e.information, float), e.a, e.b
        if sb.fixed:  # make b the moving one: T_b_a Exp(-Ad(T_a_b) xi) = (T_a_b Exp(xi))^-1
            A = -gtsam.Pose3(T_a_b).AdjointMap()
            A_inv = np.linalg.inv(A)
            info = A_inv.T @ info @ A_inv
            T_a_b, a, b, sa, sb = np.linalg.inv(T_a_b), b, a, sb, sa
        base = icp_noise(0.5 * (info + info.T), config.icp_information_epsilon)
        noise = robust(base, config.robust_kernel, config.icp_robust_k)
        if sa.fixed:
            factor = gtsam.PriorFactorPose3(S(b), gtsam.Pose3(sa.T_world_base @ T_a_b), noise)
        else:
            factor = gtsam.BetweenFactorPose3(S(a), S(b), gtsam.Pose3(T_a_b), noise)
        out.append(_Record("station_pair", factor, base, int(e.rank), {"station_a": a, "station_b": b, "T_a_b": T_a_b},
                           robust_k=config.icp_robust_k))
    return out


class _Damping:
    """LM's damping factors ``sqrt(lambda) I`` on every variable, one graph per lambda, kept for every solve of a
    graph with these variables (rebuilding them was 2 % of the graph stage on 418 captures)."""

    def __init__(self, values: gtsam.Values):
        self.dims = {key: _dim(values, key) for key in values.keys()}
        self.graphs: dict[int, gtsam.GaussianFactorGraph] = {}

    def __call__(self, exponent: int) -> gtsam.GaussianFactorGraph:  # lambda = 10**exponent
        if exponent not in self.graphs:
            g = gtsam.GaussianFactorGraph()
            root = np.sqrt(10.0**exponent)
            for key, d in self.dims.items():
                g.add(gtsam.JacobianFactor(key, root * np.eye(d), np.zeros(d), gtsam.noiseModel.Unit.Create(d)))
            self.graphs[exponent] = g
        return self.graphs[exponent]


def _solve(graph: gtsam.NonlinearFactorGraph, initial: gtsam.Values, config: BackendConfig, progress, stage: str,
           damping: _Damping | None = None):
    """Levenberg-Marquardt from ``initial``; returns the values and the cost after every accepted step.

    Driven from Python (linearize, damp with lambda*I, solve, accept or raise lambda). GTSAM's
    own LevenbergMarquardtOptimizer calls the Python CustomFactors back from C++ and was ~14x
    slower here: 1000 captures / 5963 QR / 999 ICP, 5 iterations each, same final cost to 1e-11:
    21.3 s CPU vs 1.5 s CPU (measured 2026-12-13, 2 cores). ``damping``: the damping graphs of earlier solves
    of the same variables.
    """
    ordering = gtsam.Ordering.ColamdNonlinearFactorGraph(graph)
    damping = _Damping(initial) if damping is None else damping

    values = initial
    cost = float(graph.error(values))
    costs = [cost]
    exponent = int(round(np.log10(config.lm_initial_lambda)))
    max_exponent = int(round(np.log10(config.lm_max_lambda)))
    for iteration in range(config.max_iterations):
        linear = graph.linearize(values)
        accepted = converged = False
        while exponent <= max_exponent:
            damped = linear.clone()
            damped.push_back(damping(exponent))
            try:
                delta = damped.optimize(ordering)
            except RuntimeError as err:  # GTSAM's indeterminant-system check: damp harder
                log.debug("LM step at lambda 1e%d failed (%s); raising lambda", exponent, str(err).strip()[:80])
                exponent += 1
                continue
            candidate = values.retract(delta)
            candidate_cost = float(graph.error(candidate))
            if candidate_cost < cost:
                accepted = True
                break
            predicted = linear.error(gtsam.VectorValues.Zero(delta)) - linear.error(delta)
            if predicted <= config.absolute_error_tol or predicted <= config.relative_error_tol * cost:
                converged = True  # the model promises nothing more: at the minimum
                break
            exponent += 1
        if progress is not None:
            progress(stage, (iteration + 1) / config.max_iterations)
        if not accepted and not converged and iteration == 0:
            # after a re-weighting (outliers, variance components) the start is often the minimum already
            (log.warning if stage == "solve" else log.debug)(
                "%s: no Levenberg-Marquardt step lowered the cost; keeping the initial values", stage)
        if not accepted or converged:
            break
        decrease = cost - candidate_cost
        values, cost = candidate, candidate_cost
        costs.append(cost)
        exponent = max(exponent - 1, -12)
        if decrease <= config.absolute_error_tol or decrease <= config.relative_error_tol * costs[-2]:
            break
    if progress is not None:
        progress(stage, 1.0)
    return values, costs


def _dim(values: gtsam.Values, key: int) -> int:
    c = gtsam.Symbol(key).chr()
    if c in (ord("a"), ord("k")):
        return len(values.atVector(key))
    return 3 if c in (ord("l"), ord("q")) else 6


class _Marginals:
    """``gtsam.Marginals`` with each variable's marginal covariance computed once (the report, the identifiable and
    the scale-free frames each ask for every camera's and code's: GTSAM recomputes it on every call)."""

    def __init__(self, marginals: gtsam.Marginals):
        self._marginals = marginals
        self._cache: dict[int, np.ndarray] = {}

    def marginalCovariance(self, key: int) -> np.ndarray:  # noqa: N802 (GTSAM's name)
        if key not in self._cache:
            self._cache[key] = np.asarray(self._marginals.marginalCovariance(key))
        return self._cache[key].copy()

    def jointMarginalCovariance(self, keys):  # noqa: N802
        return self._marginals.jointMarginalCovariance(keys)


def _marginals(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, warnings: list[str]) -> _Marginals | None:
    """Marginals at ``values``; when GTSAM finds the system indeterminant, retry with a 1 km / 1000 rad prior
    on every variable (it changes nothing measurable, but lets a nearly free variable report a huge sigma)."""
    try:
        return _Marginals(gtsam.Marginals(graph, values))
    except RuntimeError as err:
        regularised = gtsam.NonlinearFactorGraph(graph)
        for key in values.keys():
            if gtsam.Symbol(key).chr() in (ord("a"), ord("k")):
                n = len(values.atVector(key))
                regularised.add(gtsam.PriorFactorVector(key, values.atVector(key), gtsam.noiseModel.Isotropic.Sigma(n, 1e3)))
            elif gtsam.Symbol(key).chr() in (ord("l"), ord("q")):
                regularised.add(gtsam.PriorFactorPoint3(key, values.atPoint3(key), gtsam.noiseModel.Isotropic.Sigma(3, 1e3)))
            else:
                regularised.add(gtsam.PriorFactorPose3(key, values.atPose3(key), gtsam.noiseModel.Isotropic.Sigma(6, 1e3)))
        try:
            marginals = _Marginals(gtsam.Marginals(regularised, values))
        except RuntimeError as err2:
            warnings.append(f"marginal covariances unavailable: {str(err2).strip().splitlines()[0]}")
            return None
        warnings.append(f"marginals needed a weak regularising prior ({str(err).strip().splitlines()[0]})")
        return marginals


# --------------------------------------------------------------------------- observability


def _observability(cov_prior: np.ndarray, cov_post: np.ndarray, config: BackendConfig) -> tuple[dict, list[np.ndarray]]:
    """Compare the hand-eye posterior with its prior; return the report and unobservable directions.

    In prior-whitened coordinates (z = P^-1/2 xi) the posterior covariance has eigenvalues
    lambda; sqrt(lambda) is posterior/prior sigma of that direction. Directions with a ratio
    above the threshold are unobservable; each returned vector is unit in whitened coordinates.
    """
    prior_sigma = np.sqrt(np.diag(cov_prior))
    post_sigma = np.sqrt(np.clip(np.diag(cov_post), 0, None))
    Pm = np.diag(1.0 / prior_sigma)
    M = Pm @ cov_post @ Pm
    lam, V = np.linalg.eigh(0.5 * (M + M.T))
    ratios = np.sqrt(np.clip(lam, 0, None))
    unobservable = [v for ratio, v in zip(ratios, V.T) if ratio > config.observability_ratio]
    names = _subspace_names(np.array(unobservable).T) if unobservable else []
    report = {
        "directions": {
            name: {"prior_sigma": float(p), "posterior_sigma": float(q), "ratio": float(q / p)}
            for name, p, q in zip(TANGENT_NAMES, prior_sigma, post_sigma)
        },
        "eigen_ratios": [float(r) for r in ratios],
        "unobservable": names,
        "threshold_ratio": config.observability_ratio,
        "locked_to_nominal": False,
    }
    return report, unobservable


def _subspace_names(U: np.ndarray) -> list[str]:
    """Readable names of the span of U's orthonormal columns (prior-whitened tangent coordinates).

    A tangent axis that lies (almost) inside the span is named by itself; what is left of the
    span is named as a signed combination of axes.
    """
    inside = [k for k in range(6) if np.linalg.norm(U.T @ np.eye(6)[k]) > 0.9]
    names = [TANGENT_NAMES[k] for k in inside]
    if len(inside) < U.shape[1]:
        E = np.eye(6)[:, inside]
        rest = U - E @ (E.T @ U)  # the part of the span orthogonal to the named axes
        u_, s_, _ = np.linalg.svd(rest, full_matrices=False)
        for v in u_[:, : U.shape[1] - len(inside)].T:
            names.append(_direction_name(v))
    return names


def _direction_name(v: np.ndarray) -> str:
    v = v / np.linalg.norm(v)
    v = v if v[np.argmax(np.abs(v))] > 0 else -v
    order = np.argsort(-np.abs(v))
    if abs(v[order[0]]) > 0.9:
        return TANGENT_NAMES[order[0]]
    parts = [f"{v[k]:+.2f} {TANGENT_NAMES[k]}" for k in order if abs(v[k]) > 0.2]
    return "combination: " + ", ".join(parts)


def _lock_prior(T_hand_camera_nominal, cov_prior, directions, config) -> gtsam.PriorFactorPose3:
    Pm = np.diag(1.0 / np.sqrt(np.diag(cov_prior)))
    info = np.linalg.inv(cov_prior)
    for v in directions:
        a = Pm @ v
        info = info + np.outer(a, a) / config.lock_sigma_fraction**2
    return gtsam.PriorFactorPose3(H, gtsam.Pose3(T_hand_camera_nominal), gtsam.noiseModel.Gaussian.Information(info))


# --------------------------------------------------------------------------- residuals


def _gates(records: list[_Record], config: BackendConfig) -> dict[int, float]:
    """Squared whitened error beyond which a factor of each dof is an outlier (chi-square quantile)."""
    # chi-square quantile, as scipy.stats.chi2.ppf computes it (importing scipy.stats costs ~1 s)
    return {dof: float(2.0 * gammaincinv(dof / 2, config.outlier_probability)) for dof in {rec.dof for rec in records}}


def _whitened_sq(rec: _Record, values: gtsam.Values) -> float:
    w = rec.noise.whiten(rec.unwhitened(values))
    return float(w @ w)


def _down_weight(graph, records, values, config, down_weighted: set[int]) -> list[_Record]:
    """Replace the noise of robust factors beyond the outlier gate by one ``outlier_inflation`` times wider.

    A Huber kernel bounds an outlier's pull but does not remove it (a 5 cm / 5 deg arm glitch
    still moved the hand-eye by 4 mm on the simulated 'faults' session); the re-fit after this
    makes it harmless while keeping the variable determined.
    """
    gates = _gates(records, config)
    new = [
        rec for rec in records
        if rec.robust_k is not None and rec.index not in down_weighted
        and (sq := _whitened_sq(rec, values)) > gates[rec.dof] and sq > config.refit_min_whitened_error**2
    ]
    for rec in new:
        wide = gtsam.noiseModel.Gaussian.SqrtInformation(rec.noise.R() / config.outlier_inflation)
        graph.replace(rec.index, rec.with_noise(robust(wide, config.robust_kernel, rec.robust_k)))
        down_weighted.add(rec.index)
    return new


def _residuals(records: list[_Record], values: gtsam.Values, config: BackendConfig, down_weighted: set[int]):
    """Per-type residual statistics, the outliers, and the variance factor, from one pass over the factors."""
    by_type: dict[str, list[tuple[float, int]]] = defaultdict(list)
    outliers = []
    gates = _gates(records, config)
    chi2_inliers, dof_inliers = 0.0, 0
    for rec in records:
        sq = _whitened_sq(rec, values)
        by_type[rec.type].append((sq, rec.dof))
        if sq <= gates[rec.dof] and rec.index not in down_weighted:
            chi2_inliers += sq
            dof_inliers += rec.dof
        if sq > gates[rec.dof]:
            outliers.append({
                "type": rec.type, **rec.ids, "whitened_error": float(np.sqrt(sq)), "dof": rec.dof,
                "down_weighted": rec.index in down_weighted,
            })
    stats = {}
    for kind, rows in by_type.items():
        sq = np.array([r[0] for r in rows])
        dof = np.array([r[1] for r in rows])
        norms = np.sqrt(sq)
        stats[kind] = {
            "count": int(len(rows)),
            "rms_whitened": float(np.sqrt(np.mean(sq))),
            "median_whitened": float(np.median(norms)),
            "max_whitened": float(np.max(norms)),
            "chi2_per_dof": float(np.sum(sq) / max(int(np.sum(dof)), 1)),
        }
    outliers.sort(key=lambda o: -o["whitened_error"])
    return stats, outliers, _variance_factor(chi2_inliers, dof_inliers, values)


def _variance_factor(chi2: float, dof: int, values: gtsam.Values) -> dict:
    """A-posteriori variance factor chi2 / redundancy over the inlier factors (textbook least-squares adjustment).

    Redundancy = the inliers' degrees of freedom minus the variables' dimensions (each QR
    observation's auxiliary point is cancelled by its tight tie). Near 1 when the configured
    sigmas match the residuals; below 1 when they are conservative. Reported, not applied: it
    cannot see errors the data do not constrain (the arm's common-mode error, a station's
    prior-only directions), and scaling by it made the sigmas of ``large`` 2-4x too small.
    """
    dims = sum(0 if gtsam.Symbol(key).chr() == ord("q") else _dim(values, key) for key in values.keys())
    redundancy = dof - dims
    factor = float(chi2 / redundancy) if redundancy > 0 else None  # None: no redundancy, nothing to tell
    return {"chi2": float(chi2), "redundancy": int(redundancy), "variance_factor": factor}


# --------------------------------------------------------------------------- variance components


def _apply_scales(graph, records: list[_Record], scales: dict[str, float], config: BackendConfig, down_weighted: set[int]) -> None:
    """Give every factor with variance components its configured noise times the components' variance factors."""
    for rec in records:
        if not rec.components:
            continue
        if rec.base_noise is None:
            rec.base_noise = rec.noise
        d = np.ones(rec.base_noise.dim())
        for name, rows, _ in rec.components:
            d[list(rows)] = np.sqrt(scales.get(name, 1.0))
        applied = (tuple(d), rec.index in down_weighted)
        if rec.applied == applied:  # the factor in the graph has this noise already
            continue
        rec.applied = applied
        R = np.asarray(rec.base_noise.R()) / d[:, None]
        rec.noise = gtsam.noiseModel.Gaussian.SqrtInformation(R)
        effective = gtsam.noiseModel.Gaussian.SqrtInformation(R / config.outlier_inflation) if rec.index in down_weighted else rec.noise
        graph.replace(rec.index, rec.with_noise(effective if rec.robust_k is None else robust(effective, config.robust_kernel, rec.robust_k)))


def _variance_components(graph, records, values, config: BackendConfig, progress, down_weighted: set[int], scales: dict[str, float],
                         damping: _Damping | None = None):
    """Re-estimate each group's variance factor from its residuals and re-solve until all are ~1 (``variance.py``).

    Outliers (down-weighted factors) do not inform their group's noise. A group with less
    redundancy than ``vce_min_redundancy`` keeps its scale. Returns the values, the scales and
    one record per round.
    """
    history: list[dict] = []
    if scales:
        _apply_scales(graph, records, scales, config, down_weighted)
        values, _ = _solve(graph, values, config, progress, "solve (variance components)", damping)
    for _ in range(config.vce_rounds):
        A_, b = vce.whitened_system(graph, values)
        offsets = vce.factor_row_offsets(graph)
        rows: dict[str, list[int]] = defaultdict(list)
        dof: dict[str, float] = defaultdict(float)
        for rec in records:
            if rec.index in down_weighted:
                continue
            for name, r, d in rec.components:
                rows[name].extend(int(offsets[rec.index]) + k for k in r)
                dof[name] += d
        est = vce.estimate(A_, b, {n: vce.Component(np.array(rows[n]), dof[n]) for n in rows})
        history.append({n: {"omega": e.omega, "redundancy": e.redundancy, "factor": e.factor} for n, e in est.items()})
        changed = False
        for name, e in est.items():
            if e.factor is None or e.redundancy < config.vce_min_redundancy:
                continue
            f = float(np.clip(e.factor, 1.0 / config.vce_max_step, config.vce_max_step))
            new = max(scales.get(name, 1.0) * f, config.vce_min_scale)
            if abs(new / scales.get(name, 1.0) - 1.0) > config.vce_tolerance:
                scales[name] = new
                changed = True
        if not changed:
            break
        _apply_scales(graph, records, scales, config, down_weighted)
        values, _ = _solve(graph, values, config, progress, "solve (variance components)", damping)
    return values, scales, history


# --------------------------------------------------------------------------- entry point


def refine_graph(
    captures: list[CaptureInput],
    stations: list[Station],
    T_hand_camera_nominal: np.ndarray,
    qr: list[QRObservation],
    edges: list[IcpEdge],
    config: BackendConfig | None = None,
    progress: Progress | None = None,
    arm_model=None,
    variance_scales: dict[str, float] | None = None,
    station_edges=(),
    covariances: bool = True,
) -> GraphResult:
    """Jointly refine camera poses, stations, hand-eye and QR landmarks; see the module docstring.

    ``arm_model`` (``arm_model.ArmModelInput``): the arm priors share one arm-model correction
    variable instead of using each capture's ``T_base_hand``. ``variance_scales``: starting
    variance factors per group (from an earlier solve); re-estimated when
    ``config.variance_components`` is on. ``station_edges`` (``backend.stations.StationEdge``): one
    factor per registered station pair (outside the variance components: its sigmas are its own).
    ``covariances=False``: the same estimates, variance components, hand-eye observability, camera-model and
    arm-model results (with their covariances), but no covariances of the cameras, stations and codes, no
    consider terms (the hand-eye's covariance is its marginal alone), no identifiable or scale-free frame
    (``GraphResult.covariances`` False): for a solve that is read only for those (the arm self-calibration's
    first pass, a solve redone with more factors).
    """
    config = config or BackendConfig()
    timings: dict[str, float] = {}
    warnings: list[str] = []
    t0, c0 = time.perf_counter(), time.process_time()
    by_station = _check_inputs(captures, stations)
    T_hand_camera_nominal = np.asarray(T_hand_camera_nominal, dtype=float)
    T_wc_nominal = {
        cap.id: compose_T_world_camera(by_station[cap.station].T_world_base, cap.T_base_hand, T_hand_camera_nominal)
        for cap in captures
    }
    groups, assoc_warnings = associate(qr, T_wc_nominal, config)
    warnings += assoc_warnings
    scale_origin, graph_arm_model = None, arm_model
    if config.depth_scale:
        fixed = [st for st in stations if st.fixed]
        if len(fixed) == 1:
            from posegraph_map.backend.depth_scale import augmented_arm_model

            scale_origin = np.asarray(fixed[0].T_world_base, float)[:3, 3].copy()
            graph_arm_model = augmented_arm_model(arm_model, {c.id: c.T_base_hand for c in captures}, config.depth_scale_sigma)
        else:
            warnings.append(f"depth scale not estimated: {len(fixed)} fixed stations (scaling about one would move the others)")
    timings["association"] = time.perf_counter() - t0
    timings["association_cpu"] = time.process_time() - c0

    t0, c0 = time.perf_counter(), time.process_time()
    graph, initial, records, he_index = _build(
        captures, by_station, T_hand_camera_nominal, qr, groups, edges, config, warnings, graph_arm_model, station_edges,
        scale_origin,
    )
    if scale_origin is not None and arm_model is not None and config.depth_scale_arm_scale_sigma > 0:
        _add_arm_scale_prior(graph, records, graph_arm_model, {c.id: c.station for c in captures}, config, warnings)
    timings["build"] = time.perf_counter() - t0
    timings["build_cpu"] = time.process_time() - c0
    log.info("graph: %d factors, %d variables", graph.size(), initial.size())

    t0, c0 = time.perf_counter(), time.process_time()
    damping = _Damping(initial)
    values, costs = _solve(graph, initial, config, progress, "solve", damping)
    stages = [{"stage": "solve", "iterations": len(costs) - 1, "cost_start": costs[0], "cost_end": costs[-1]}]
    timings["solve"] = time.perf_counter() - t0
    timings["solve_cpu"] = time.process_time() - c0

    t0, c0 = time.perf_counter(), time.process_time()
    down_weighted: set[int] = set()
    for round_ in range(config.outlier_refit_rounds):
        new = _down_weight(graph, records, values, config, down_weighted)
        if not new:
            break
        log.info("re-fit %d: %d outlier factor(s) down-weighted", round_ + 1, len(new))
        values, refit_costs = _solve(graph, values, config, progress, "solve (outliers down-weighted)", damping)
        costs += refit_costs[1:]
        stages.append({"stage": f"refit {round_ + 1}", "down_weighted": len(new), "iterations": len(refit_costs) - 1,
                       "cost_start": refit_costs[0], "cost_end": refit_costs[-1]})
    timings["refit"] = time.perf_counter() - t0
    timings["refit_cpu"] = time.process_time() - c0

    t0, c0 = time.perf_counter(), time.process_time()
    scales = dict(variance_scales or {})
    vce_history: list[dict] = []
    if config.variance_components:
        values, scales, vce_history = _variance_components(graph, records, values, config, progress, down_weighted, scales,
                                                                  damping)
        stages.append({"stage": "variance components", "rounds": len(vce_history)})
    elif scales:
        _apply_scales(graph, records, scales, config, down_weighted)
        values, _ = _solve(graph, values, config, progress, "solve (given variance components)", damping)
    timings["variance_components"] = time.perf_counter() - t0
    timings["variance_components_cpu"] = time.process_time() - c0

    cov_prior = np.diag([config.hand_eye_sigma_rotation_rad**2] * 3 + [config.hand_eye_sigma_translation_m**2] * 3)
    marginals = None
    t0, c0 = time.perf_counter(), time.process_time()
    if config.compute_marginals:
        marginals = _marginals(graph, values, warnings)
    timings["marginals"] = time.perf_counter() - t0
    timings["marginals_cpu"] = time.process_time() - c0

    cov_hand_eye = np.full((6, 6), np.nan)
    observability: dict = {"unobservable": [], "locked_to_nominal": False}
    unobservable: list[np.ndarray] = []
    if marginals is not None:
        cov_hand_eye = marginals.marginalCovariance(H)
        observability, unobservable = _observability(cov_prior, cov_hand_eye, config)
        if unobservable:
            warnings.append(
                "hand-eye not observable from this motion in: " + "; ".join(observability["unobservable"])
                + (" (kept at the nominal)" if config.lock_unobservable else " (estimate there is prior + noise)")
            )
            if config.lock_unobservable:
                t0, c0 = time.perf_counter(), time.process_time()
                locked = gtsam.NonlinearFactorGraph(graph)
                locked.replace(he_index, _lock_prior(T_hand_camera_nominal, cov_prior, unobservable, config))
                values, costs_locked = _solve(locked, values, config, progress, "solve (hand-eye locked)", damping)
                costs += costs_locked[1:]
                stages.append({"stage": "hand-eye locked", "iterations": len(costs_locked) - 1,
                               "cost_start": costs_locked[0], "cost_end": costs_locked[-1]})
                observability["locked_to_nominal"] = True
                # Covariances from the graph with the honest (unlocked) prior, in the tangent of the
                # final estimate: the unobservable directions keep the prior's sigma.
                marginals = _marginals(graph, values, warnings) or marginals
                cov_hand_eye = marginals.marginalCovariance(H)
                timings["solve_locked"] = time.perf_counter() - t0
                timings["solve_locked_cpu"] = time.process_time() - c0

    t0, c0 = time.perf_counter(), time.process_time()
    map_marginals = marginals if covariances else None  # the cameras', stations' and codes' covariances
    landmarks = _landmarks(groups, qr, values, map_marginals, config, warnings)
    cov_world_base = _station_covariances(stations, map_marginals, config, warnings)
    cov_world_camera = {} if map_marginals is None else {cap.id: marginals.marginalCovariance(C(cap.id)) for cap in captures}
    camera_result: dict = {}
    if values.exists(K):
        names = camera_model_names(config, scale_origin is not None)
        n = len(names)
        camera_result = {"names": list(names), "values": np.asarray(values.atVector(K), float),
                         "cov": marginals.marginalCovariance(K) if marginals is not None else np.full((n, n), np.nan),
                         "prior_sigma": list(camera_model_prior_sigmas(config, names))}
        ratio = np.sqrt(np.clip(np.diag(camera_result["cov"]), 0, None)) / camera_model_prior_sigmas(config, names)
        drop = {n: r for n, r in zip(names, ratio) if not r <= config.observability_ratio and n in config.camera_model_drop_undetermined}
        if drop:  # solved again without them (e.g. the registration roll when the hand never turns)
            kept = tuple(n for n in config.camera_model_parameters if n not in drop)
            again = config.model_copy(update={"camera_model_parameters": kept} if kept else {"camera_model": False})
            result = refine_graph(captures, stations, T_hand_camera_nominal, qr, edges, again, progress, arm_model,
                                  variance_scales, station_edges, covariances)
            result.warnings.insert(0, "camera model: dropped " + ", ".join(f"{n} ({r:.2f} of its prior sigma)" for n, r in drop.items())
                                   + ": the data do not determine it; solved again without it")
            return result
        weak = [f"{n} ({r:.2f} of its prior sigma)" for n, r in zip(names, ratio) if not r <= config.observability_ratio]
        if weak:
            warnings.append("camera model: the data hardly determine " + ", ".join(weak) + " (estimate is mostly the prior's 0)")
    arm_result: dict = {}
    cov_a = None
    if graph_arm_model is not None:
        n_a = len(graph_arm_model.names)
        cov_a = marginals.marginalCovariance(A) if marginals is not None else np.full((n_a, n_a), np.nan)
    if arm_model is not None:
        x = np.asarray(values.atVector(A), dtype=float)
        k = len(arm_model.names)
        arm_result = {"names": list(arm_model.names), "delta": np.asarray(arm_model.delta0, float) + x[:k],
                      "cov": cov_a[:k, :k], "prior_sigma": np.asarray(arm_model.prior_sigma, float)}
    consider_report: dict = {}
    system = _Linearised(graph, values)  # the final linearisation, factorised once for every covariance below
    considered = (_consider_sensor_errors(system, values, records, qr, edges, config,
                                          depth_scale_estimated=scale_origin is not None) if map_marginals is not None else None)
    if considered is not None:
        consider_report = considered.add_to(values, landmarks, cov_world_camera, cov_world_base)
        cov_hand_eye = cov_hand_eye + considered.added(H)
    colour = _colour_hand_eye(camera_result, marginals, considered, config)
    if considered is not None:
        # first order: the reported hand-eye's error Log(X_est^-1 X_true), rotation first, per unit of each considered
        # error (the sign of consider.sensitivities' columns; the colour hand-eye's through its composition, as its
        # covariance); benchmarks.consider_check reads it
        per_unit = considered.S[considered.columns[H]]
        if colour is not None:
            J_h, J_k = colour[0].tangent_maps()
            per_unit = J_h @ per_unit + J_k @ considered.S[considered.columns[K]]
        consider_report["hand_eye_error_per_unit"] = {
            n: [float(v) for v in per_unit[:, j]] for j, n in enumerate(considered.names)}
    # the colour poses' correlations with the registration (colour_frame.ColourCameraTerms); in metres only, so not
    # with the depth-scale variable (its sensor-world covariances are rescaled afterwards)
    colour_cam = None if colour is None or scale_origin is not None or map_marginals is None else \
        (colour[0], _camera_model_covariance_columns(system, considered))
    identifiable = held = None
    if map_marginals is not None and unobservable:
        identifiable, held = _identifiable_frame(system, values, marginals, considered, cov_prior, unobservable,
                                                 observability["unobservable"], landmarks, cov_world_base, colour_cam)
    fixed_station = next((st for st in stations if st.fixed), None)
    scale_free = None
    if map_marginals is not None and fixed_station is not None:
        scale_free = _scale_free_frame(system, values, marginals, considered, held, landmarks, cov_world_base,
                                       fixed_station.T_world_base[:3, 3], colour_cam)
    colour_terms = None
    if colour_cam is not None:
        colour_terms = _colour_camera_terms(colour_cam[0], values, system.columns, colour_cam[1],
                                            None if considered is None else considered.S,
                                            None if considered is None else considered.sigmas)
    T_world_camera = {cap.id: values.atPose3(C(cap.id)).matrix() for cap in captures}
    T_world_base = {st.id: (st.T_world_base.copy() if st.fixed else values.atPose3(S(st.id)).matrix()) for st in stations}
    T_hand_camera = values.atPose3(H).matrix()
    depth_scale_result: dict = {}
    common_scale = None
    if scale_origin is not None and map_marginals is not None and fixed_station is not None:
        common_scale = _common_scale(system, values, records, graph_arm_model, fixed_station.T_world_base)
    if scale_origin is not None:  # (the identifiable frame above stays in the sensor world: 0.2-0.5 % off in scale)
        depth_scale_result, cov_hand_eye = _to_metric(
            system, values, map_marginals, cov_a, scale_origin, config, T_world_camera, T_world_base, T_hand_camera,
            cov_hand_eye, cov_world_camera, cov_world_base, landmarks, stations, warnings,
        )
        if common_scale is not None:
            depth_scale_result["common_scale"] = common_scale
    T_depth_colour, cov_depth_colour = np.eye(4), np.zeros((3, 3))
    if colour is not None:  # the graph's hand-eye is the depth camera's (colour_frame.py)
        colour_he, extra = colour
        T_hand_camera = colour_he.hand_eye(T_hand_camera)
        cov_hand_eye = colour_he.covariance(cov_hand_eye, *extra)
        T_depth_colour = colour_he.T_depth_colour
        cov_depth_colour = colour_he.registration_covariance(extra[1])
        observability["colour_depth_registration"] = {
            "rotation_rad": [float(v) for v in colour_he.rotation_vector_rad],
            "sigma_rad": [float(v) for v in np.sqrt(np.clip(np.diag(cov_depth_colour), 0, None))],
            "note": "T_depth_colour's rotation vector (colour camera axes): the roll from the camera model's "
                    "registration_roll_rad, the turns about x and y the prior share of its principal-point columns; "
                    "T_hand_camera is the colour camera's = the graph's depth-camera hand-eye composed with it",
        }
    residuals, outliers, variance = _residuals(records, values, config, down_weighted)
    flagged = sorted({o["capture"] for o in outliers if o["type"] == "arm"})
    if flagged:
        warnings.append(f"arm pose of capture(s) {flagged} disagrees with the other data beyond its covariance")
    n_qr = sum(1 for o in outliers if o["type"].startswith("qr"))
    if n_qr:
        warnings.append(f"{n_qr} QR observation(s) are outliers")
    timings["report"] = time.perf_counter() - t0
    timings["report_cpu"] = time.process_time() - c0

    return GraphResult(
        T_world_camera=T_world_camera,
        T_world_base=T_world_base,
        T_hand_camera=T_hand_camera,
        cov_hand_eye=cov_hand_eye,
        landmarks=landmarks,
        residuals=residuals,
        outliers=outliers,
        flagged_captures=flagged,
        hand_eye_observability=observability,
        cost_per_iteration=costs,
        solve_stages=stages,
        warnings=warnings,
        timings=timings,
        cov_world_base=cov_world_base,
        variance=variance,
        variance_components={"scales": scales, "rounds": vce_history},
        arm_model=arm_result,
        camera_model=camera_result,
        cov_world_camera=cov_world_camera,
        sensor_consider=consider_report,
        identifiable=identifiable,
        scale_free=scale_free,
        depth_scale=depth_scale_result,
        T_depth_colour=T_depth_colour,
        cov_depth_colour_rad2=cov_depth_colour,
        colour_camera_terms=colour_terms,
        covariances=covariances,
    )


def _colour_hand_eye(camera_result: dict, marginals, considered, config: BackendConfig):
    """The colour-depth registration the camera model implies (``colour_frame.py``) and the covariance blocks its
    composition with the graph's hand-eye needs, or None (off, no camera model, no turn column, no marginals)."""
    from posegraph_map.backend import colour_frame

    if not config.colour_hand_eye or not camera_result or marginals is None:
        return None
    colour = colour_frame.colour_hand_eye(camera_result["names"], camera_result["values"],
                                          config.consider_sigma_principal_point_rad, config.consider_sigma_registration_rad)
    if not np.any(colour.G):
        return None
    joint = marginals.jointMarginalCovariance(gtsam.KeyVector([H, K]))
    cov_hk, cov_kk = np.asarray(joint.at(H, K)), np.asarray(joint.at(K, K))
    s_h = s_k = None
    if considered is not None:
        s_h = considered.S[considered.columns[H]] * considered.sigmas
        s_k = considered.S[considered.columns[K]] * considered.sigmas
    return colour, (cov_hk, cov_kk, s_h, s_k)


def _add_arm_scale_prior(graph, records, graph_arm_model, station_of, config: BackendConfig, warnings) -> None:
    """The arm's overall length scale as the length reference: one prior on its share of the arm model (depth_scale.py)."""
    from posegraph_map.backend.depth_scale import arm_scale_functional
    from posegraph_map.backend.factors import linear_combination_prior_factor

    k = len(graph_arm_model.names) - 1
    c, fit = arm_scale_functional(graph_arm_model, station_of)
    if not np.any(c):
        return
    c_full = np.append(c, 0.0)
    offset = float(c @ np.asarray(graph_arm_model.delta0, float)[:k])
    noise = gtsam.noiseModel.Isotropic.Sigma(1, config.depth_scale_arm_scale_sigma)
    factor = linear_combination_prior_factor(noise, A, c_full, offset)
    graph.add(factor)
    records.append(_Record("arm_scale", factor, noise, 1, {"fit": fit}, index=graph.size() - 1))


class _Linearised:
    """The graph's whitened system at ``values`` (``variance.whitened_system``), its columns per key and its
    factorised normal matrix (``normal.NormalSystem``), each made when first needed and then shared."""

    def __init__(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values):
        self.graph, self.values = graph, values
        self._A = self._columns = self._normal = None

    @property
    def A(self) -> sp.csr_matrix:
        if self._A is None:
            self._A, _ = vce.whitened_system(self.graph, self.values)
        return self._A

    @property
    def columns(self) -> dict[int, slice]:
        if self._columns is None:
            from posegraph_map.backend import consider

            self._columns = consider.key_columns(self.values)
        return self._columns

    @property
    def normal(self):
        if self._normal is None:
            from posegraph_map.backend.normal import NormalSystem

            self._normal = NormalSystem(self.A)
        return self._normal


def _common_scale(system: _Linearised, values, records, graph_arm_model, T_world_base_fixed) -> dict:
    """The common length scale's posterior / prior sigma in the sensor-world graph (``depth_scale.common_scale_ratio``
    along ``depth_scale.common_scale_generator``), with each factor type's share of the information along it."""
    from posegraph_map.backend import depth_scale as ds

    v = ds.common_scale_generator(values, system.columns, graph_arm_model, T_world_base_fixed)
    offsets = vce.factor_row_offsets(system.graph)
    kinds = np.full(int(offsets[-1]), "qr_tie", dtype=object)  # the QR points' ties carry no record
    for rec in records:
        kinds[offsets[rec.index]:offsets[rec.index + 1]] = rec.type
        if rec.type == "arm_model":  # its last entry is the depth scale's own prior (depth_scale.augmented_arm_model)
            kinds[offsets[rec.index + 1] - 1] = "depth_scale_prior"
    prior = np.array([k in ds.PRIOR_FACTOR_TYPES or k == "depth_scale_prior" for k in kinds])
    groups = {str(k): np.flatnonzero(kinds == k) for k in dict.fromkeys(kinds)}
    out = ds.common_scale_ratio(system.A, v, prior, system.normal, groups)
    out["arm_fit"] = ds.arm_scale_reproduction(graph_arm_model).fit
    return out


def _to_metric(system: _Linearised, values, marginals, cov_a, origin, config: BackendConfig, T_world_camera, T_world_base,
               T_hand_camera, cov_hand_eye, cov_world_camera, cov_world_base, landmarks, stations, warnings):
    """The sensor-world solution back in metres, in place (``depth_scale.py``); returns (report dict, hand-eye cov)."""
    from posegraph_map.backend import consider
    from posegraph_map.backend import depth_scale as ds

    x = float(np.asarray(values.atVector(A), float)[-1])
    lam = 1.0 + x
    var = float(cov_a[-1, -1])
    cross = None
    if marginals is not None and np.isfinite(var):
        columns = system.columns
        e = np.zeros(system.A.shape[1])
        e[columns[A].stop - 1] = 1.0
        cross = system.normal.solve(e)  # column of N^-1: covariance of every variable with x
        var = float(cross[columns[A].stop - 1])

    def pose_cov(cov, key, T):
        if cross is None or not np.all(np.isfinite(cov)):
            return cov
        return ds.metric_pose_covariance(cov, cross[columns[key]], var, T, lam, origin)

    for cid, T in list(T_world_camera.items()):
        if cid in cov_world_camera:
            cov_world_camera[cid] = pose_cov(cov_world_camera[cid], C(cid), T)
        T_world_camera[cid] = ds.scale_pose(T, 1.0 / lam, origin)
    for st in stations:
        if st.fixed:
            continue
        T = T_world_base[st.id]
        if st.id in cov_world_base:
            cov_world_base[st.id] = pose_cov(cov_world_base[st.id], S(st.id), T)
        T_world_base[st.id] = ds.scale_pose(T, 1.0 / lam, origin)
    cov_hand_eye = pose_cov(cov_hand_eye, H, T_hand_camera)
    T_hand_camera[:] = ds.scale_relative(T_hand_camera, 1.0 / lam)
    for j, lm in enumerate(landmarks):
        if cross is not None and values.exists(L(j)) and np.all(np.isfinite(lm.cov_world)):
            lm.cov_world = ds.metric_point_covariance(lm.cov_world, cross[columns[L(j)]], var, lm.p_world, lam, origin)
        lm.p_world = ds.scale_point(lm.p_world, 1.0 / lam, origin)
    sigma = float(np.sqrt(var)) if np.isfinite(var) and var > 0 else float("nan")
    determined = bool(sigma <= config.observability_ratio * config.depth_scale_sigma)
    if not determined:
        warnings.append(
            f"depth scale hardly determined by the data: {100 * ds.depth_scale_error(lam):+.3f} % +- {100 * sigma:.3f} % "
            f"(prior {100 * config.depth_scale_sigma:.2f} %); a length reference (calibrated arm, odometry) fixes it"
        )
    return {"lambda": lam, "origin_m": origin.tolist(), "depth_scale_error": ds.depth_scale_error(lam),
            "sigma": sigma, "prior_sigma": float(config.depth_scale_sigma), "determined": determined}, cov_hand_eye


@dataclass
class _Considered:
    """The unestimated sensor errors' linear response of every variable (``consider.sensitivities``) at their sigmas."""

    S: np.ndarray  # n x k
    columns: dict[int, slice]
    names: tuple[str, ...]
    sigmas: np.ndarray
    cov_columns_model: np.ndarray | None = None  # n x k_model: the camera model's columns of the graph's covariance

    def added(self, key: int) -> np.ndarray:
        from posegraph_map.backend import consider

        return consider.added_covariance(self.S, self.columns, key, self.sigmas)

    def add_to(self, values, landmarks, cov_world_camera: dict, cov_world_base: dict) -> dict:
        """Add the considered share to landmark, camera and moving-station covariances in place; the report."""
        added_rms = []
        for j, lm in enumerate(landmarks):
            if values.exists(L(j)) and np.all(np.isfinite(lm.cov_world)):
                add = self.added(L(j))
                lm.cov_world = lm.cov_world + add
                added_rms.append(np.sqrt(np.trace(add)))
        for cid in list(cov_world_camera):
            cov_world_camera[cid] = cov_world_camera[cid] + self.added(C(cid))
        station_rms = []
        for sid in list(cov_world_base):
            if values.exists(S(sid)) and np.all(np.isfinite(cov_world_base[sid])):
                add = self.added(S(sid))
                cov_world_base[sid] = cov_world_base[sid] + add
                station_rms.append(np.sqrt(np.trace(add[3:, 3:])))
        return {
            "parameters": {n: float(s) for n, s in zip(self.names, self.sigmas)},
            "landmark_added_sigma_median_m": float(np.median(added_rms)) if added_rms else None,
            "station_added_sigma_median_m": float(np.median(station_rms)) if station_rms else None,
        }


def _consider_sensor_errors(system: _Linearised, values, records, qr, edges, config: BackendConfig,
                            depth_scale_estimated: bool = False) -> _Considered | None:
    """The unestimated sensor errors' response of every variable (``consider.py``), or None when off or nothing is measured.

    What the camera model or the depth-scale variable estimates is not considered again. A
    station-pair registration is a rigid fit between two stations' clouds: the depth scale and the
    registration move it as they move a capture ICP edge (``consider.icp_columns``).
    """
    from posegraph_map.backend import consider

    if not config.consider_sensor_errors:
        return None
    names = consider.considered_names(camera_model_names(config, depth_scale_estimated) if values.exists(K) else (),
                                      depth_scale_estimated)
    rows_qr, rows_icp = [], []
    offsets = vce.factor_row_offsets(system.graph)
    for rec in records:
        if rec.type == "qr_point":
            k = rec.ids["observation"]
            rows_qr.append((int(offsets[rec.index]), Q(k), np.asarray(qr[k].p_camera, float), _surface_normal(qr[k], config)))
        elif rec.type == "icp":
            e = edges[rec.ids["edge"]]
            rows_icp.append((int(offsets[rec.index]), C(e.j), np.asarray(e.T_i_j, float)))
        elif rec.type == "station_pair" and "T_a_b" in rec.ids:
            rows_icp.append((int(offsets[rec.index]), S(rec.ids["station_b"]), np.asarray(rec.ids["T_a_b"], float)))
    if not rows_qr and not rows_icp:
        return None
    sig = consider.ConsiderSigmas(config.consider_sigma_depth_scale, config.consider_sigma_focal_scale,
                                  config.consider_sigma_principal_point_rad, config.consider_sigma_k1,
                                  config.consider_sigma_registration_rad, config.consider_sigma_registration_m)
    sigmas = np.array([sig.of(n) for n in names])
    columns = system.columns
    if not values.exists(K):
        return _Considered(consider.sensitivities(system.A, columns, rows_qr, rows_icp, names, normal=system.normal),
                           columns, names, sigmas)
    S_, cov_xk = consider.sensitivities(system.A, columns, rows_qr, rows_icp, names,
                                        extra_rhs=_unit_columns(system.A.shape[1], columns[K]), normal=system.normal)
    return _Considered(S_, columns, names, sigmas, cov_xk)


def _unit_columns(n: int, cols: slice) -> np.ndarray:
    E = np.zeros((n, cols.stop - cols.start))
    E[cols, :] = np.eye(cols.stop - cols.start)
    return E


def _camera_model_covariance_columns(system: _Linearised, considered: _Considered | None) -> np.ndarray:
    """n x k: the camera model's columns of the solved graph's covariance (from the consider solve when there was one)."""
    if considered is not None and considered.cov_columns_model is not None:
        return considered.cov_columns_model
    return system.normal.solve(_unit_columns(system.A.shape[1], system.columns[K]))


def _colour_hand_eye_in_frame(colour_he, cov_depth: np.ndarray, columns, cov_xk: np.ndarray, S_: np.ndarray | None,
                              sigmas, adjust, P: np.ndarray | None = None) -> np.ndarray:
    """A frame's (held / scale-free) covariance of the colour hand-eye, composed as hand_eye.yaml's is
    (``ColourHandEye.covariance``) from the frame's depth hand-eye covariance ``cov_depth`` (consider share
    included, projected by ``P`` when given) and the frame's cross covariances with the camera model."""
    h, kk = columns[H], columns[K]
    cross, cov_k = adjust(cov_xk[h], H), adjust(cov_xk[kk], K)
    s_h = s_k = None
    if S_ is not None:
        s_h, s_k = S_[h] * sigmas, S_[kk] * sigmas
    if P is not None:
        cross = P @ cross
        s_h = None if s_h is None else P @ s_h
    return colour_he.covariance(cov_depth, cross, cov_k, s_h, s_k)


def _colour_camera_terms(colour_he, values, columns, cov_xk: np.ndarray, S_: np.ndarray | None, sigmas,
                         adjust=None):
    """``colour_frame.ColourCameraTerms`` of every camera: its cross covariance with the camera model and the camera
    model's covariance, the consider share (sensitivities ``S_``, at ``sigmas``) included. ``adjust(cross, key)`` turns a
    graph cross covariance block (rows of ``key``, columns of the camera model) into a frame's (held / scale-free)."""
    from posegraph_map.backend.colour_frame import ColourCameraTerms

    adjust = adjust or (lambda block, key: block)
    kk = columns[K]
    cov_model = adjust(cov_xk[kk], K)
    s_k = None if S_ is None else S_[kk] * sigmas
    if s_k is not None:
        cov_model = cov_model + s_k @ s_k.T
    cross = {}
    for key in values.keys():
        sym = gtsam.Symbol(key)
        if sym.chr() != ord("c"):
            continue
        block = adjust(cov_xk[columns[key]], key)
        if s_k is not None:
            block = block + (S_[columns[key]] * sigmas) @ s_k.T
        cross[int(sym.index())] = block
    return ColourCameraTerms(colour_he.G, colour_he.split_variance_rad2, 0.5 * (cov_model + cov_model.T), cross)


def _identifiable_frame(system: _Linearised, values, marginals, considered: _Considered | None, cov_prior, unobservable,
                        names, landmarks, cov_world_base, colour_cam=None) -> tuple[object, tuple]:
    """Covariances (consider share included) with the unobservable hand-eye coordinates held fixed, and every
    variable's response to them (``identifiable.py``), from the solved graph's own linearisation; and
    ``(B, M, conditioned consider sensitivities, F)`` for ``_scale_free_frame``."""
    from posegraph_map.backend import consider, identifiable as ident

    F = ident.functionals(cov_prior, unobservable)
    columns = system.columns
    B, M = ident.response(system.A, columns, H, F, system.normal)
    S_held = None if considered is None else ident.conditioned_sensitivities(considered.S, B, F, columns[H])

    def cov(key: int) -> np.ndarray:
        c = ident.conditioned(marginals.marginalCovariance(key), B[columns[key]], M)
        return c if S_held is None else c + consider.added_covariance(S_held, columns, key, considered.sigmas)

    B_h = B[columns[H]]
    P = np.eye(6) - B_h @ F.T  # F^T P = 0: the held coordinates get exactly no variance (rounding left none either)
    frame = ident.IdentifiableFrame(list(names), F, P @ cov(H) @ P.T, B_h)
    for j, lm in enumerate(landmarks):
        if values.exists(L(j)):
            frame.cov_landmarks[lm.key] = cov(L(j))
            frame.response_landmarks[lm.key] = B[columns[L(j)]]
            frame.p_landmarks[lm.key] = np.asarray(lm.p_world, float).copy()
    for key in values.keys():
        sym = gtsam.Symbol(key)
        if sym.chr() == ord("c"):
            frame.cov_world_camera[int(sym.index())] = cov(key)
            frame.response_cameras[int(sym.index())] = B[columns[key]]
    for sid in cov_world_base:
        if values.exists(S(sid)):
            frame.cov_world_base[sid] = cov(S(sid))
            frame.response_stations[sid] = B[columns[S(sid)]]
    if colour_cam is not None:  # the colour poses and hand-eye with their cross terms, conditioned as the covariances are
        sig = None if considered is None else considered.sigmas

        def adjust(block: np.ndarray, key: int) -> np.ndarray:
            return block - B[columns[key]] @ M @ B[columns[K]].T

        frame.colour_camera_terms = _colour_camera_terms(colour_cam[0], values, columns, colour_cam[1], S_held, sig, adjust)
        frame.cov_hand_eye = _colour_hand_eye_in_frame(colour_cam[0], frame.cov_hand_eye, columns, colour_cam[1], S_held,
                                                       sig, adjust, P)
    return frame, (B, M, S_held, F)


def _scale_free_frame(system: _Linearised, values, marginals, considered: _Considered | None, held, landmarks,
                      cov_world_base, origin: np.ndarray, colour_cam=None) -> object:
    """Covariances (consider share included; with the held hand-eye coordinates held, when there are any) of what is
    left once the common length scale fitted to the cameras is removed (``identifiable.ScaleFreeFrame``)."""
    from posegraph_map.backend import consider, identifiable as ident

    columns = system.columns
    n = system.A.shape[1]
    cameras = {int(gtsam.Symbol(k).index()): k for k in values.keys() if gtsam.Symbol(k).chr() == ord("c")}
    T_cam = {cid: values.atPose3(k).matrix() for cid, k in cameras.items()}
    f = ident.scale_functional(n, {cid: columns[k] for cid, k in cameras.items()}, T_cam, origin)
    g = np.zeros(n)
    for cid, k in cameras.items():
        g[columns[k]] = ident.scale_generator_pose(T_cam[cid], origin)
    for sid in cov_world_base:
        if values.exists(S(sid)):
            g[columns[S(sid)]] = ident.scale_generator_pose(values.atPose3(S(sid)).matrix(), origin)
    for j, lm in enumerate(landmarks):
        if values.exists(L(j)):
            g[columns[L(j)]] = np.asarray(lm.p_world, float) - origin
    for key in values.keys():  # a shared code as each station places it
        if is_station_landmark_key(key):
            g[columns[key]] = np.asarray(values.atPoint3(key), float) - origin
    g[columns[H]] = ident.scale_generator_hand_eye(values.atPose3(H).matrix())
    u = system.normal.solve(f)  # Sigma f
    S_ = None if considered is None else considered.S
    if held is not None:
        B, M, S_held, _ = held
        u = u - B @ (M @ (B.T @ f))  # Sigma f with the held coordinates held
        S_ = S_held
    v = float(f @ u)
    S_free = None if S_ is None else ident.sensitivities_without_scale(S_, f, g)

    def cov(key: int) -> np.ndarray:
        c = marginals.marginalCovariance(key)
        if held is not None:
            c = ident.conditioned(c, held[0][columns[key]], held[1])
        c = ident.without_scale(c, g[columns[key]], u[columns[key]], v)
        return c if S_free is None else c + consider.added_covariance(S_free, columns, key, considered.sigmas)

    c_he = cov(H)
    if held is not None:
        P = np.eye(6) - held[0][columns[H]] @ held[3].T  # as the identifiable frame: none along the held coordinates
        c_he = P @ c_he @ P.T
    frame = ident.ScaleFreeFrame(np.asarray(origin, float).copy(), float(np.sqrt(max(v, 0.0))), c_he)
    for j, lm in enumerate(landmarks):
        if values.exists(L(j)):
            frame.cov_landmarks[lm.key] = cov(L(j))
            frame.p_landmarks[lm.key] = np.asarray(lm.p_world, float).copy()
    for cid, k in cameras.items():
        frame.cov_world_camera[cid] = cov(k)
    for sid in cov_world_base:
        if values.exists(S(sid)):
            frame.cov_world_base[sid] = cov(S(sid))
    if colour_cam is not None:  # the colour poses' cross terms with the same fit removed (g is 0 on the camera model)
        kk = columns[K]

        def adjust(block: np.ndarray, key: int) -> np.ndarray:
            c_ = columns[key]
            if held is not None:
                block = block - held[0][c_] @ held[1] @ held[0][kk].T
            return block - np.outer(g[c_], u[kk]) - np.outer(u[c_], g[kk]) + v * np.outer(g[c_], g[kk])

        sig = None if considered is None else considered.sigmas
        frame.colour_camera_terms = _colour_camera_terms(colour_cam[0], values, columns, colour_cam[1], S_free, sig, adjust)
        frame.cov_hand_eye = _colour_hand_eye_in_frame(colour_cam[0], frame.cov_hand_eye, columns, colour_cam[1], S_free,
                                                       sig, adjust, P if held is not None else None)
    return frame


def _station_covariances(stations, marginals, config: BackendConfig, warnings: list[str]) -> dict[int, np.ndarray]:
    """Marginal 6x6 covariance of each station (zeros when fixed); warn where the data add nothing to its prior."""
    out = {}
    for st in stations:
        if st.fixed:
            out[st.id] = np.zeros((6, 6))
            continue
        if marginals is None:
            out[st.id] = np.full((6, 6), np.nan)
            continue
        cov = marginals.marginalCovariance(S(st.id))
        out[st.id] = cov
        prior = np.array([max(st.sigma_rotation_rad, config.station_min_sigma)] * 3
                         + [max(st.sigma_translation_m, config.station_min_sigma)] * 3)
        ratio = np.sqrt(np.clip(np.diag(cov), 0, None)) / prior
        weak = [name.replace("camera", "base") for name, r in zip(TANGENT_NAMES, ratio) if r > config.observability_ratio]
        if weak:
            warnings.append(
                f"station {st.id} is not determined by the data beyond its prior in: {'; '.join(weak)} "
                "(no QR code or constraining ICP edge links it to the fixed station there)"
            )
    return out


def _landmarks(groups, qr, values, marginals, config, warnings) -> list[Landmark]:
    landmarks = []
    weak_sigmas: dict[str, float] = {}
    for j, group in enumerate(groups):
        cov = np.full((3, 3), np.nan) if marginals is None else marginals.marginalCovariance(L(j))
        capture_ids = sorted({qr[i].capture_id for i in group.observation_indices})
        sizes = [qr[i].size_m for i in group.observation_indices if qr[i].size_m is not None]
        largest_sigma_m = float(np.sqrt(np.max(np.linalg.eigvalsh(cov)))) if np.isfinite(cov).all() else float("nan")
        weak = bool(largest_sigma_m > config.weak_landmark_sigma_m)
        if weak and not group.notes:
            weak_sigmas[group.key] = largest_sigma_m
        landmarks.append(
            Landmark(
                key=group.key,
                text=group.text,
                p_world=np.asarray(values.atPoint3(L(j)), dtype=float),
                cov_world=cov,
                views=len(capture_ids),
                size_m=float(np.median(sizes)) if sizes else None,
                capture_ids=capture_ids,
                bearing_only=group.bearing_only,
                weakly_determined=weak or bool(group.notes),
            )
        )
    if weak_sigmas:
        listed = ", ".join(f"{key!r} {sigma:.3f} m" for key, sigma in sorted(weak_sigmas.items()))
        warnings.append(
            f"{len(weak_sigmas)} landmark(s) weakly determined (largest 1-sigma above "
            f"{config.weak_landmark_sigma_m:.3f} m): {listed}"
        )
    return landmarks
