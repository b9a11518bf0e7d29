"""The pipeline: session -> front-ends -> factor graph -> fusion -> outputs.

``refine(session, config)`` is the algorithm end to end and writes nothing (a Recorder may
be passed to watch it); ``run(session_dir, out_dir, config)`` reads, times, evaluates and
writes every output of the spec atomically (a temporary folder beside OUT, then a rename).

Stages (each timed, each with a progress bar):
1. front-end, per capture on ``workers`` processes: decode and locate QR codes, prepare a
   small camera-frame cloud (the full-resolution images are not kept);
2. ICP edges between overlapping captures (pairs predicted from the arm-prior poses);
3. the factor graph (arm priors, station priors, hand-eye prior, QR landmarks, ICP edges);
4. fusion: the depth images streamed again with the refined poses into a TSDF.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import multiprocessing
import os
import shutil
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from posegraph_map.config import PipelineConfig, config_yaml
from posegraph_map.datatypes import IcpEdge, QRObservation
from posegraph_map.errors import InputError
from posegraph_map.geometry import angle_between_rad, invert, pose_error, se3_log, transform_points
from posegraph_map.progress import Progress
from posegraph_map.session import (
    Session,
    Truth,
    cameras_csv_text,
    load_session,
    load_truth,
    write_hand_eye_yaml,
)

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------- records


@dataclass
class CaptureFrontEnd:
    """What the front-end keeps of one capture (small: no full-resolution image)."""

    capture_id: int
    observations: list[QRObservation]
    cloud: object | None  # clouds.PreparedCloud, None when the depth image is empty
    valid_depth_fraction: float
    timings: dict[str, float]
    qr_rejected: list[str] = field(default_factory=list)


@dataclass
class RunResult:
    """Everything ``refine`` computed; ``report`` is what report.json holds."""

    session: Session
    config: PipelineConfig
    graph: object  # backend.GraphResult
    front_end: dict[int, CaptureFrontEnd]
    edges: list[IcpEdge]
    map_points: np.ndarray
    map_colors: np.ndarray
    seed_T_world_camera: dict[int, np.ndarray]
    seed_qr: dict[str, np.ndarray]
    timings: dict[str, float]
    warnings: list[str]
    report: dict = field(default_factory=dict)


# --------------------------------------------------------------------------- stage 1: front-end

_FRONT: dict = {}


def _front_init(session: Session, config: PipelineConfig) -> None:
    _FRONT["session"] = session
    _FRONT["config"] = config


def _front_one(capture_index: int) -> CaptureFrontEnd:
    from posegraph_map.clouds.prepare import CloudCache, prepare_cloud
    from posegraph_map.qr.detect import detect_codes

    session: Session = _FRONT["session"]
    cfg: PipelineConfig = _FRONT["config"]
    capture = session.captures[capture_index]
    t0 = time.perf_counter()
    color = session.read_color(capture)
    depth = session.read_depth(capture)
    t_read = time.perf_counter() - t0
    valid = float(np.count_nonzero(depth)) / depth.size
    detection = detect_codes(color, session.camera, depth if valid > 0 else None, capture.id, cfg.qr)
    t1 = time.perf_counter()
    cloud = None
    if valid > 0:
        if cfg.cache_dir is not None:
            cache = CloudCache(cfg.cache_dir)
            cloud = cache.get_or_compute(
                [session.root / capture.color, session.root / capture.depth],
                lambda: prepare_cloud(depth, session.camera, color, cfg.clouds),
                extra=cfg.clouds.model_dump_json(),
            )
        else:
            cloud = prepare_cloud(depth, session.camera, color, cfg.clouds)
        if len(cloud) == 0:
            cloud = None
    timings = {"read_s": t_read, "qr_s": detection.timings.get("total", 0.0), "cloud_s": time.perf_counter() - t1}
    rejected = [f"{r.text!r} ({r.reason})" for r in detection.rejected]
    return CaptureFrontEnd(capture.id, detection.observations, cloud, valid, timings, rejected)


def undecoded_views(
    session: Session, graph, observations: list[QRObservation], min_px_per_module: float, margin_px: float = 10.0
) -> dict[int, list[str]]:
    """Captures where refined codes should have been readable but none was decoded.

    A code is expected in a capture when the whole code with its quiet zone projects inside
    the image, faces the camera, and its modules (side / 25) span at least
    ``min_px_per_module`` pixels there.
    A capture that decodes none of the codes it should see is blurred, occluded or badly
    exposed; the list names the codes it missed.
    """
    cam = session.camera
    normals: dict[str, list[np.ndarray]] = {}
    for o in observations:
        T = graph.T_world_camera.get(o.capture_id)
        if o.normal_camera is not None and T is not None:
            normals.setdefault(o.text, []).append(T[:3, :3] @ o.normal_camera)
    decoded: dict[int, set[str]] = {}
    for o in observations:
        decoded.setdefault(o.capture_id, set()).add(o.text)
    out = {}
    for cid, T_world_camera in graph.T_world_camera.items():
        T_camera_world = invert(T_world_camera)
        expected = []
        for lm in graph.landmarks:
            if lm.size_m is None or lm.weakly_determined or lm.text not in normals:
                continue
            p = transform_points(T_camera_world, lm.p_world)
            if p[2] < 0.05:
                continue
            n = T_camera_world[:3, :3] @ np.mean(normals[lm.text], axis=0)
            facing = float(-n @ p / (np.linalg.norm(p) * max(np.linalg.norm(n), 1e-9)))
            u, v = cam.project(p)[0]
            px_per_module = lm.size_m / 25.0 * cam.fx / p[2] * facing
            # the whole code with its quiet zone must be inside the image
            half_px = 0.5 * lm.size_m * (25.0 / 21.0) * np.sqrt(2.0) * cam.fx / p[2] + margin_px
            inside = half_px < u < cam.width - half_px and half_px < v < cam.height - half_px
            if inside and px_per_module >= min_px_per_module:
                expected.append(lm.text)
        if expected and not (set(expected) & decoded.get(cid, set())):
            out[cid] = sorted(set(expected))
    return out


def hand_pose_mismatches(session: Session, arm, config: PipelineConfig) -> dict[int, tuple[float, float]]:
    """Captures whose reported hand pose disagrees with forward kinematics of their joints.

    Returns {capture id: (translation m, rotation rad)} beyond the configured tolerance: the
    controller's pose and its encoders cannot both be right, and the encoders are the raw data.
    """
    out = {}
    for c in session.captures:
        t_err, r_err = pose_error(c.T_base_hand, arm.forward(c.joints_rad))
        if t_err > config.arm.fk_mismatch_translation_m or r_err > config.arm.fk_mismatch_rotation_rad:
            out[c.id] = (t_err, r_err)
    return out


def arm_model_mismatch(session: Session, mismatched: dict[int, tuple[float, float]], config: PipelineConfig) -> str | None:
    """A warning when most reported poses contradict FK: then the arm model, not the captures, is wrong.

    One capture whose controller pose disagrees with its encoders is a glitch; most of them
    disagreeing means the DH table does not describe this arm (another model, another hand
    frame, joints in another convention). The run then trusts the reported poses and uses
    neither FK checks nor self-calibration.
    """
    n = len(session.captures)
    if not mismatched or len(mismatched) <= config.arm.fk_mismatch_majority * n:
        return None
    t_mm = np.median([t for t, _ in mismatched.values()]) * 1e3
    r_deg = np.degrees(np.median([r for _, r in mismatched.values()]))
    using = "FK as arm.source asks" if config.arm.source == "fk" else "the reported poses"
    return (
        f"reported hand poses of {len(mismatched)} of {n} captures disagree with forward kinematics of their joints "
        f"(median {t_mm:.1f} mm / {r_deg:.2f} deg): the arm model {session.arm_model!r} does not describe this arm "
        f"(or the joints use another convention); using {using}, without FK checks or arm self-calibration"
    )


def run_front_end(session: Session, config: PipelineConfig, progress: Progress) -> dict[int, CaptureFrontEnd]:
    n = len(session.captures)
    out: dict[int, CaptureFrontEnd] = {}
    with progress.stage("front-end: QR codes and clouds", total=n) as advance:
        if config.workers <= 1 or n < 4:
            _front_init(session, config)
            try:
                for k in range(n):
                    r = _front_one(k)
                    out[r.capture_id] = r
                    advance(1)
            finally:
                _FRONT.clear()
        else:
            ctx = multiprocessing.get_context("fork")
            with ProcessPoolExecutor(config.workers, mp_context=ctx, initializer=_front_init, initargs=(session, config)) as pool:
                for r in pool.map(_front_one, range(n), chunksize=max(1, min(8, n // (4 * config.workers)))):
                    out[r.capture_id] = r
                    advance(1)
    return out


# --------------------------------------------------------------------------- helpers


def hand_poses(
    session: Session, config: PipelineConfig, mismatched: dict[int, tuple[float, float]] | None = None
) -> tuple[dict[int, np.ndarray], dict[int, np.ndarray], str]:
    """T_base_hand prior and its 6x6 covariance (hand tangent, rotation first) per capture.

    ``mismatched`` (from ``hand_pose_mismatches``; computed when None) lists the captures
    whose reported pose is replaced by FK of their joints.
    """
    source = config.arm.source
    if source == "auto":
        source = "fk" if session.has_joints else "reported"
    if source == "fk" and not session.has_joints:
        raise InputError(session.root / "captures.csv", "arm.source is 'fk' but the session has no joint columns q1..q6")
    poses, covs = {}, {}
    arm = session.load_arm() if session.has_joints else None
    if mismatched is None:
        mismatched = hand_pose_mismatches(session, arm, config) if arm is not None else {}
    base_cov = np.diag([config.arm.sigma_rotation_rad**2] * 3 + [config.arm.sigma_translation_m**2] * 3)
    for c in session.captures:
        if source == "fk":
            poses[c.id] = arm.forward(c.joints_rad)
            covs[c.id] = arm.hand_covariance(c.joints_rad, config.arm.sigma_joint_rad) + 1e-8 * np.eye(6)
        else:
            # a reported pose that contradicts the capture's own encoders is replaced by FK
            poses[c.id] = arm.forward(c.joints_rad) if c.id in mismatched else c.T_base_hand
            covs[c.id] = base_cov
    return poses, covs, source


def self_calibrate_arm(session: Session, graph, cov_hand: dict[int, np.ndarray], config: PipelineConfig, solve):
    """Alternate the graph and a DH-correction fit (``arm_calibration``) until the cost settles."""
    from posegraph_map import arm_calibration as ac

    arm = session.load_arm()
    a = config.arm
    if not a.calibration_sag:
        arm = dataclasses.replace(arm, masses=())
    joints = {c.id: c.joints_rad for c in session.captures}
    sigma = ac.prior_sigmas(arm, a.calibration_sigma_offset_rad, a.calibration_sigma_length_m, a.calibration_sigma_compliance_rad_per_nm)
    delta = np.zeros(len(sigma))
    history = []
    correction = None
    for _ in range(config.arm.calibration_rounds):
        Y_inv = invert(graph.T_hand_camera)
        target = {c.id: invert(graph.T_world_base[c.station]) @ graph.T_world_camera[c.id] @ Y_inv for c in session.captures}
        correction = ac.fit_corrections(arm, joints, target, cov_hand, sigma, delta)
        step = np.max(np.abs((correction.values - delta) / sigma))
        delta = correction.values
        graph = solve({c.id: ac.corrected_forward(arm, delta, joints[c.id]) for c in session.captures})
        history.append(correction.cost_after)
        if step < a.calibration_step_tolerance:  # the corrections have settled (fraction of their prior sigma)
            break
    return graph, {"parameters": correction.as_dict() if correction else {}, "fit_cost_per_round": history}


def seed_method(
    session: Session, front: dict[int, CaptureFrontEnd], T_base_hand: dict[int, np.ndarray]
) -> tuple[dict[int, np.ndarray], dict[str, np.ndarray]]:
    """The seed paper's answer: reported poses, nominal hand-eye, QR centres from depth."""
    T = {
        c.id: session.stations[c.station].T_world_base @ T_base_hand[c.id] @ session.T_hand_camera for c in session.captures
    }
    sums: dict[str, list[np.ndarray]] = {}
    for fe in front.values():
        for o in fe.observations:
            if o.p_camera is not None:
                sums.setdefault(o.text, []).append(transform_points(T[fe.capture_id], o.p_camera))
    return T, {text: np.mean(ps, axis=0) for text, ps in sums.items()}


def merged_cloud(
    front: dict[int, CaptureFrontEnd], T_world_camera: dict[int, np.ndarray], max_points: int, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """The prepared clouds moved into the world and concatenated (the seed's pcmerge)."""
    pts, cols = [], []
    for cid, fe in front.items():
        if fe.cloud is None or cid not in T_world_camera:
            continue
        pts.append(transform_points(T_world_camera[cid], fe.cloud.points.astype(np.float64)))
        c = fe.cloud.colors
        cols.append(c if c is not None else np.full((len(fe.cloud), 3), 180, np.uint8))
    if not pts:
        return np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
    P, C = np.concatenate(pts), np.concatenate(cols)
    if len(P) > max_points:
        keep = np.sort(np.random.default_rng(seed).choice(len(P), max_points, replace=False))
        P, C = P[keep], C[keep]
    return P, C


# --------------------------------------------------------------------------- the algorithm


def refine(
    session: Session, config: PipelineConfig | None = None, progress: Progress | None = None, recorder=None, fuse_map: bool = True
) -> RunResult:
    """Refine a loaded session end to end; returns the result and writes nothing.

    ``recorder`` (a ``viz.recorder.Recorder``) watches the captures stream by during fusion;
    ``fuse_map=False`` stops after the graph (hand-eye calibration only).
    """
    from posegraph_map.backend.bearing import place_bearing_landmarks, relocate_in_other_views
    from posegraph_map.backend.fusion import fuse
    from posegraph_map.backend.graph import CaptureInput, StationInput, refine_graph
    from posegraph_map.clouds.pairs import candidate_pairs
    from posegraph_map.clouds.registration import register_pairs

    cfg = config or PipelineConfig()
    progress = progress or Progress()
    if recorder is None:
        from posegraph_map.viz.recorder import NullRecorder

        recorder = NullRecorder()
    timings: dict[str, float] = {}
    warnings: list[str] = []
    if cfg.arm.self_calibrate == "on" and not session.has_joints:  # say so before the long front-end
        raise InputError(session.root / "captures.csv", "arm.self_calibrate is 'on' but the session has no joint columns q1..q6")

    t = time.perf_counter()
    front = run_front_end(session, cfg, progress)
    timings["front_end_s"] = time.perf_counter() - t
    empty = [cid for cid, fe in front.items() if fe.valid_depth_fraction == 0.0]
    if len(empty) == len(front):
        raise InputError(session.root / "captures.csv", "every depth image of the session is empty (all zeros)")

    mismatched = hand_pose_mismatches(session, session.load_arm(), cfg) if session.has_joints else {}
    fk_trusted = session.has_joints
    model_warning = arm_model_mismatch(session, mismatched, cfg)
    if model_warning is not None:
        warnings.append(model_warning)
        mismatched, fk_trusted = {}, False
        if cfg.arm.source == "auto":  # 'auto' would pick FK of the model just found wrong
            cfg = cfg.model_copy(update={"arm": cfg.arm.model_copy(update={"source": "reported"})})
    T_base_hand, cov_hand, source = hand_poses(session, cfg, mismatched)
    seed_T, seed_qr = seed_method(session, front, {c.id: c.T_base_hand for c in session.captures})
    flags: dict[int, list[str]] = {}
    for cid, (t_err, r_err) in mismatched.items():
        flags.setdefault(cid, []).append(
            f"reported hand pose is {t_err * 1e3:.1f} mm / {np.degrees(r_err):.2f} deg from FK of its joints (FK used)"
        )
    for cid in empty:
        flags.setdefault(cid, []).append("depth image is empty (QR bearings and arm prior only, no cloud)")
    for cid, why in sorted(flags.items()):
        warnings.append(f"capture {cid}: " + "; ".join(why))

    t = time.perf_counter()
    edges: list[IcpEdge] = []
    if cfg.use_icp_edges:
        clouds = {cid: fe.cloud for cid, fe in front.items() if fe.cloud is not None}
        poses = {  # ICP starts from the arm prior (FK where the reported pose contradicts the joints)
            c.id: session.stations[c.station].T_world_base @ T_base_hand[c.id] @ session.T_hand_camera
            for c in session.captures if c.id in clouds
        }
        depths = {cid: clouds[cid].median_depth_m for cid in clouds}
        pairs = candidate_pairs(poses, session.camera, cfg.clouds, median_depth_m=depths)
        with progress.stage("ICP edges", total=len(pairs)) as advance:
            last = [0]

            def on_progress(done: int, total: int) -> None:
                advance(done - last[0])
                last[0] = done

            edges = register_pairs(clouds, pairs, poses, cfg.clouds, workers=cfg.workers, progress=on_progress)
        timings["icp_pairs_tried"] = len(pairs)
    timings["icp_s"] = time.perf_counter() - t

    t = time.perf_counter()
    stations_in = [StationInput(s.id, s.T_world_base, s.sigma_translation_m, s.sigma_rotation_rad) for s in session.stations.values()]
    observations = [o for fe in front.values() for o in fe.observations] if cfg.use_qr_factors else []

    def solve(priors: dict[int, np.ndarray]):
        captures_in = [CaptureInput(c.id, c.station, priors[c.id], cov_hand[c.id]) for c in session.captures]
        return refine_graph(captures_in, stations_in, session.T_hand_camera, observations, edges, cfg.backend)

    with progress.stage("factor graph", total=None):
        graph = solve(T_base_hand)
        calibration = None
        if fk_trusted and cfg.arm.self_calibrate != "off":
            graph, calibration = self_calibrate_arm(session, graph, cov_hand, cfg, solve)
    timings["graph_s"] = time.perf_counter() - t
    warnings.extend(graph.warnings)
    for cid, missed in undecoded_views(session, graph, observations, cfg.expected_px_per_module).items():
        why = f"no QR code decoded although {', '.join(missed)} should be readable (blurred or occluded image?)"
        flags.setdefault(cid, []).append(why)
        warnings.append(f"capture {cid}: {why}")

    points, colors = np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
    relocated_codes: dict[str, int] = {}
    if fuse_map:
        t = time.perf_counter()
        recorder.log_setup(session.name, session.camera, graph.T_world_base)

        def frames(advance):
            for c in session.captures:
                color, depth = session.read_color(c), session.read_depth(c)
                T = graph.T_world_camera[c.id]
                quads = [(o.text, o.corners_px) for o in front[c.id].observations]
                recorder.log_capture(c.id, T, T @ invert(graph.T_hand_camera), color, depth, session.camera.depth_scale, quads)
                yield color, depth, T
                advance(1)

        with progress.stage("fusion (TSDF)", total=len(session.captures)) as advance:
            fused = fuse(frames(advance), session.camera, cfg.fusion)
        points, colors = np.asarray(fused.points, dtype=np.float64), _as_uint8(fused.colors)
        timings["fusion_s"] = time.perf_counter() - t
        placed = place_bearing_landmarks(graph, observations, points, cfg.bearing_radius_m)
        if placed:
            log.info("placed %d bearing-only landmark(s) on the fused map: %s", len(placed), placed)
        if cfg.bearing_other_views > 0:
            import cv2

            def read_gray(cid: int) -> np.ndarray:
                return cv2.cvtColor(session.read_color(session.capture_by_id(cid)), cv2.COLOR_RGB2GRAY)

            with_depth = {cid for cid, fe in front.items() if fe.cloud is not None}
            held = {e.i for e in edges} | {e.j for e in edges}
            relocated_codes = relocate_in_other_views(graph, observations, points, session.camera, read_gray, with_depth, held,
                                                cfg.bearing_radius_m, max_views=cfg.bearing_other_views,
                                                station_of={c.id: c.station for c in session.captures},
                                                gate_m=cfg.bearing_relocation_gate_m)
            for key, n in relocated_codes.items():
                log.info("QR %s (decoded only where the arm alone holds the camera) re-placed from %d other view(s)", key, n)

    return RunResult(
        session=session, config=cfg, graph=graph, front_end=front, edges=edges,
        map_points=points, map_colors=colors,
        seed_T_world_camera=seed_T, seed_qr=seed_qr, timings=timings, warnings=warnings,
        report={"hand_pose_source": source, "arm_calibration": calibration, "codes_relocated_from_other_views": relocated_codes,
                "capture_flags": {str(k): v for k, v in sorted(flags.items())}},
    )


def _as_uint8(colors) -> np.ndarray:
    c = np.asarray(colors)
    if c.size and c.dtype != np.uint8:
        c = np.clip(c * (255.0 if c.max() <= 1.0 else 1.0), 0, 255).astype(np.uint8)
    return c


# --------------------------------------------------------------------------- report


def _stats(values) -> dict:
    v = np.asarray(list(values), dtype=float)
    if v.size == 0:
        return {"count": 0}
    return {"count": int(v.size), "median": float(np.median(v)), "max": float(np.max(v))}


def build_report(result: RunResult, truth: Truth | None) -> dict:
    """report.json: counts, stage timings, residuals, warnings, accuracy against truth."""
    from posegraph_map import evaluation as ev

    g = result.graph
    s = result.session
    nominal = s.T_hand_camera
    d_he = invert(nominal) @ g.T_hand_camera
    sig = np.sqrt(np.clip(np.diag(g.cov_hand_eye), 0, None))
    obs_count = sum(len(fe.observations) for fe in result.front_end.values())
    outlier_counts = _count(o.get("type", "?") for o in g.outliers)
    residuals = {k: {**v, "outliers": outlier_counts.get(k, 0)} for k, v in g.residuals.items()}
    report = {
        "session": s.name,
        "captures": {"total": len(s.captures), "used": len(g.T_world_camera),
                     "with_depth": sum(fe.cloud is not None for fe in result.front_end.values())},
        "stations": len(s.stations),
        **result.report,
        "codes": {
            "found": len(g.landmarks),
            "observations": obs_count,
            "bearing_only": sum(o.bearing_only for fe in result.front_end.values() for o in fe.observations),
            "by_decoder": _count(o.decoder for fe in result.front_end.values() for o in fe.observations),
            "rejected": {str(cid): fe.qr_rejected for cid, fe in result.front_end.items() if fe.qr_rejected},
        },
        "icp": {"pairs_tried": int(result.timings.get("icp_pairs_tried", 0)), "edges_kept": len(result.edges),
                "rank_histogram": _count(e.rank for e in result.edges)},
        "hand_eye": {
            "change_translation_mm": float(np.linalg.norm(d_he[:3, 3]) * 1e3),
            "change_rotation_deg": float(np.degrees(angle_between_rad(np.eye(3), d_he[:3, :3]))),
            "sigma_translation_mm": float(np.linalg.norm(sig[3:]) * 1e3),
            "sigma_rotation_deg": float(np.degrees(np.linalg.norm(sig[:3]))),
            "sigma_rotation_deg_xyz": [float(v) for v in np.degrees(sig[:3])],
            "sigma_translation_mm_xyz": [float(v) for v in sig[3:] * 1e3],
            "observability": g.hand_eye_observability,
        },
        "residuals": residuals,
        "outliers": g.outliers,
        "flagged_captures": sorted(set(g.flagged_captures) | {int(k) for k in result.report.get("capture_flags", {})}),
        "optimizer": {"cost_per_iteration": [float(c) for c in g.cost_per_iteration], "variance": g.variance},
        "map_points": int(len(result.map_points)),
        "timings_s": {k: float(v) for k, v in result.timings.items() if k.endswith("_s") and k != "total_s"},
        "total_s": float(result.timings.get("total_s", 0.0)),
        "front_end_per_capture_s": {
            k: _stats(fe.timings[k] for fe in result.front_end.values()) for k in ("read_s", "qr_s", "cloud_s")
        },
        "warnings": result.warnings,
    }
    if truth is not None and result.config.output.evaluate_truth:
        ours_codes = [ev.MappedCode(l.text, l.p_world, l.cov_world) for l in g.landmarks]
        seed_codes = [ev.MappedCode(text, p) for text, p in result.seed_qr.items()]
        seed_pts, _ = merged_cloud(result.front_end, result.seed_T_world_camera, 200_000)
        report["accuracy"] = {
            "posegraph_map": {
                "qr": ev.qr_accuracy(ours_codes, truth.qr_codes),
                "hand_eye": ev.pose_accuracy(g.T_hand_camera, truth.T_hand_camera),
                "cameras": ev.camera_accuracy(g.T_world_camera, truth.T_world_camera),
                "map": ev.map_accuracy(result.map_points, truth.wall_ply) if truth.wall_ply.is_file() else {},
            },
            "seed_method": {
                "qr": ev.qr_accuracy(seed_codes, truth.qr_codes),
                "hand_eye": ev.pose_accuracy(s.T_hand_camera, truth.T_hand_camera),
                "cameras": ev.camera_accuracy(result.seed_T_world_camera, truth.T_world_camera),
                "map": ev.map_accuracy(seed_pts, truth.wall_ply) if truth.wall_ply.is_file() else {},
            },
        }
        for key, codes, T, X, pts in (("posegraph_map", ours_codes, g.T_world_camera, g.T_hand_camera, result.map_points),
                                      ("seed_method", seed_codes, result.seed_T_world_camera, s.T_hand_camera, seed_pts)):
            report["accuracy"][key].update(ev.identifiable_accuracy(s, truth, codes, T, X, pts))
        report["truth"] = truth_summary(report["accuracy"])
    return report


def truth_summary(accuracy: dict) -> dict:
    """The headline figures, each beside the seed method's (``seed_`` prefix), for the summary table."""
    out: dict = {}
    for prefix, key in (("", "posegraph_map"), ("seed_", "seed_method")):
        a = accuracy[key]
        q, he, cam, m = a["qr"], a["hand_eye"], a["cameras"], a.get("map", {})
        out[f"{prefix}qr_error_mm"] = {k: q.get(f"{k}_mm") for k in ("median", "rmse", "max") if f"{k}_mm" in q}
        out[f"{prefix}qr_codes_found"] = q.get("codes_found")
        out[f"{prefix}hand_eye_translation_error_mm"] = he["translation_mm"]
        out[f"{prefix}hand_eye_rotation_error_deg"] = he["rotation_deg"]
        out[f"{prefix}camera_position_error_mm"] = {k: cam.get(f"position_{k}_mm") for k in ("median", "max")}
        out[f"{prefix}camera_rotation_error_deg"] = {k: cam.get(f"rotation_{k}_deg") for k in ("median", "max")}
        if m.get("points"):
            out[f"{prefix}map_to_wall_error_mm"] = {"median": m["median_mm"], "p95": m["p95_mm"]}
        g, hi = a.get("without_unobservable_base_z") or {}, a.get("hand_eye_identifiable") or {}
        # what the data could have fixed (README, "Accuracy on the simulator")
        if "qr_rmse_mm" in g:
            out[f"{prefix}qr_gauge_free_error_mm"] = {"rms": g["qr_rmse_mm"]}
        if "camera_position_median_mm" in g:
            out[f"{prefix}camera_gauge_free_error_mm"] = {"median": g["camera_position_median_mm"]}
        if "map_p95_mm" in g:
            out[f"{prefix}map_gauge_free_error_mm"] = {"p95": g["map_p95_mm"]}
        if hi:
            out[f"{prefix}hand_eye_identifiable_translation_error_mm"] = hi["translation_mm"]
            out[f"{prefix}hand_eye_identifiable_rotation_error_deg"] = hi["rotation_deg"]
    # order: each metric followed by its seed counterpart
    return {k: out[k] for name in [k for k in out if not k.startswith("seed_")] for k in (name, f"seed_{name}")}


def _count(values) -> dict[str, int]:
    out: dict[str, int] = {}
    for v in values:
        out[str(v)] = out.get(str(v), 0) + 1
    return out


# --------------------------------------------------------------------------- writing


def qr_map_csv_text(landmarks) -> str:
    import csv
    import io

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["text", "x", "y", "z", "sigma_x", "sigma_y", "sigma_z", "views", "size"])
    for l in landmarks:
        sig = np.sqrt(np.clip(np.diag(l.cov_world), 0, None))
        size = "" if l.size_m is None or not np.isfinite(l.size_m) else f"{l.size_m:.5f}"
        w.writerow([l.text, *(f"{v:.6f}" for v in l.p_world), *(f"{v:.6f}" for v in sig), l.views, size])
    return buf.getvalue()


def prepare_out_dir(out: Path, overwrite: bool) -> Path:
    """A fresh temporary folder beside OUT; checks that OUT may be written."""
    out = Path(out)
    if out.exists():
        if not out.is_dir():
            raise InputError(out, "exists and is not a folder")
        if any(out.iterdir()):
            if not overwrite:
                raise InputError(out, "already exists and is not empty; pass --overwrite to replace an earlier run's output")
            if not (out / "report.json").is_file():
                raise InputError(out, "is not an earlier posegraph-map output (no report.json); refusing to replace it")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    return tmp


def commit_out_dir(tmp: Path, out: Path) -> None:
    out = Path(out)
    if out.exists():
        old = out.parent / f".{out.name}.old-{os.getpid()}"
        os.replace(out, old)
        os.replace(tmp, out)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, out)


def write_outputs(result: RunResult, folder: Path) -> None:
    import open3d as o3d

    g = result.graph
    (folder / "qr_map.csv").write_text(qr_map_csv_text(g.landmarks))
    used = {cid: T for cid, T in g.T_world_camera.items()}
    (folder / "cameras.csv").write_text(cameras_csv_text(used))
    write_hand_eye_yaml(
        folder / "hand_eye.yaml", g.T_hand_camera, g.cov_hand_eye,
        comment="refined T_hand_camera (camera optical frame in the hand frame), metres;\n"
        "covariance: 6x6, rotation first (rad^2, m^2), tangent space of this estimate (GTSAM Pose3).",
    )
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(result.map_points))
    if len(result.map_colors) == len(result.map_points):
        pcd.colors = o3d.utility.Vector3dVector(result.map_colors.astype(np.float64) / 255.0)
    if not o3d.io.write_point_cloud(str(folder / "map.ply"), pcd, write_ascii=False):
        raise OSError(f"could not write {folder / 'map.ply'}")
    (folder / "config.yaml").write_text(config_yaml(result.config))
    from posegraph_map.exports import write_exports  # cameras.tum (evo) and hand_eye.easy_handeye.yaml

    write_exports(folder, used, {c.id: c.time_s for c in result.session.captures}, g.T_hand_camera)


def run(
    session_dir: str | Path,
    out: str | Path,
    config: PipelineConfig | None = None,
    progress: Progress | None = None,
    recorder_mode: str = "save",
    recorder_url: str | None = None,
    overwrite: bool = False,
) -> RunResult:
    """``posegraph-map run``: refine and write every output of the spec into OUT."""
    from posegraph_map.viz.recorder import make_recorder

    cfg = config or PipelineConfig()
    progress = progress or Progress()
    out = Path(out)
    t_all = time.perf_counter()
    t = time.perf_counter()
    session = load_session(session_dir)
    truth = load_truth(session_dir) if cfg.output.evaluate_truth else None
    load_s = time.perf_counter() - t
    tmp = prepare_out_dir(out, overwrite)
    try:
        mode = recorder_mode if cfg.output.recording else "none"
        recorder = make_recorder(mode, tmp / "recording.rrd", recorder_url)
        result = refine(session, cfg, progress, recorder)
        result.timings["load_s"] = load_s
        t = time.perf_counter()
        write_outputs(result, tmp)
        result.timings["write_s"] = time.perf_counter() - t
        t = time.perf_counter()
        _record_results(result, recorder, truth, cfg)
        recording_s = time.perf_counter() - t
        if cfg.output.wall_map:
            t = time.perf_counter()
            _write_wall_map(result, tmp / "wall_map.png")
            result.timings["wall_map_s"] = time.perf_counter() - t
        result.timings["recording_s"] = recording_s
        result.timings["total_s"] = time.perf_counter() - t_all
        result.report = build_report(result, truth)
        t = time.perf_counter()
        from posegraph_map.viz.summary import summary_markdown

        recorder.log_summary(summary_markdown(result.report))
        recorder.close()
        result.timings["recording_s"] += time.perf_counter() - t
        result.report["timings_s"]["recording_s"] = result.timings["recording_s"]
        (tmp / "report.json").write_text(json.dumps(result.report, indent=2, default=json_default))
        commit_out_dir(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return result


def json_default(o):
    """``json.dumps(default=...)`` for numpy arrays and scalars and paths."""
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _record_results(result: RunResult, recorder, truth: Truth | None, cfg: PipelineConfig) -> None:
    g = result.graph
    if g.landmarks:
        truth_p = None
        if truth is not None:
            from posegraph_map.evaluation import MappedCode, match_codes

            codes = [MappedCode(l.text, l.p_world) for l in g.landmarks]
            matched = {id(c): t for c, t in match_codes(codes, truth.qr_codes)}
            truth_p = np.array([matched[id(c)].center_world if id(c) in matched else np.full(3, np.nan) for c in codes])
        recorder.log_landmarks(
            [l.key for l in g.landmarks], np.array([l.p_world for l in g.landmarks]),
            np.array([l.cov_world for l in g.landmarks]), truth_p,
        )
    before = merged_cloud(result.front_end, result.seed_T_world_camera, cfg.output.display_points)
    recorder.log_map("before", *before)
    n = len(result.map_points)
    if n > cfg.output.display_points:
        keep = np.sort(np.random.default_rng(0).choice(n, cfg.output.display_points, replace=False))
        recorder.log_map("after", result.map_points[keep], result.map_colors[keep])
    else:
        recorder.log_map("after", result.map_points, result.map_colors)
    if result.edges:
        segs = [(g.T_world_camera[e.i][:3, 3], g.T_world_camera[e.j][:3, 3]) for e in result.edges]
        res = np.array([_edge_whitened(e, g.T_world_camera) for e in result.edges])
        outl = {(o.get("i"), o.get("j")) for o in g.outliers if o.get("type") == "icp"}
        recorder.log_edges("icp", segs, res, np.array([(e.i, e.j) in outl for e in result.edges]))
    recorder.log_optimizer(list(g.cost_per_iteration), None)


def _edge_whitened(edge: IcpEdge, T: dict[int, np.ndarray]) -> float:
    r = se3_log(invert(edge.T_i_j) @ invert(T[edge.i]) @ T[edge.j])
    return float(np.sqrt(max(r @ edge.information @ r, 0.0)))


def _write_wall_map(result: RunResult, path: Path) -> None:
    from posegraph_map.viz.wall_map import WallCode, render_wall_map

    codes = [WallCode(l.text, l.p_world, l.size_m or 0.02) for l in result.graph.landmarks]
    viewpoint = np.mean([T[:3, 3] for T in result.graph.T_world_camera.values()], axis=0)
    render_wall_map(result.map_points, result.map_colors, codes, path, viewpoint_world=viewpoint)


def calibrate(session_dir: str | Path, out_file: str | Path, config: PipelineConfig | None = None, progress: Progress | None = None) -> RunResult:
    """``posegraph-map calibrate``: the same graph, no fusion; writes only the hand-eye YAML."""
    cfg = (config or PipelineConfig()).model_copy(deep=True)
    session = load_session(session_dir)
    result = refine(session, cfg, progress, fuse_map=False)
    out_file = Path(out_file)
    out_file.parent.mkdir(parents=True, exist_ok=True)
    write_hand_eye_yaml(
        out_file, result.graph.T_hand_camera, result.graph.cov_hand_eye,
        comment=f"T_hand_camera refined by posegraph-map calibrate from {Path(session_dir).name};\n"
        "covariance: 6x6, rotation first (rad^2, m^2), tangent space of this estimate.",
    )
    return result
