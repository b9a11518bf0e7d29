"""Every method of the benchmark, run on one session's shared front-end.

The front-end (QR codes and prepared clouds of every capture) is computed once by
posegraph-map's full run and reused by every other method, so differences in the tables
come from the methods and not from the decoder. Each runner returns a ``MethodOutcome``
(camera poses, QR centres, maps, hand-eye) that ``metrics.evaluate`` scores identically.

Methods:

* ``paper method``: the paper's method (``posegraph_map.paper_method``): reported hand poses,
  nominal hand-eye, QR centres from depth, clouds merged as they are;
* ``opencv-<m>``: classical calibration first (``cv2.calibrateHandEye`` with method m, or
  ``calibrateRobotWorldHandEye`` for ``rw-shah`` / ``rw-li``) on the QR code seen in most
  captures of one station, then the paper's merge with that hand-eye;
* ``o3d-multiway``: Open3D's multiway registration from the reported poses, nominal hand-eye;
* ``posegraph-map`` and its ablations.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np

from benchmarks import opencv_handeye as cvhe
from posegraph_map.config import PipelineConfig
from posegraph_map.evaluation import MappedCode
from posegraph_map.geometry import compose_T_world_camera
from posegraph_map.paper_method import depth_qr_centres as paper_qr_centres
from posegraph_map.paper_method import merged_cloud, paper_method
from posegraph_map.pipeline import RunResult, refine
from posegraph_map.session import Session

log = logging.getLogger(__name__)

MAP_POINTS = 200_000  # points kept of every merged cloud (map_accuracy samples as many)


@dataclass
class MethodOutcome:
    """What one method produced, in the world frame."""

    name: str
    family: str  # "paper", "opencv", "open3d", "posegraph-map", "ablation"
    T_hand_camera: np.ndarray | None
    T_world_camera: dict[int, np.ndarray]
    codes: list[MappedCode]
    map_points: np.ndarray  # the method's deliverable map (fused for posegraph-map, merged otherwise)
    merged_points: np.ndarray  # the prepared clouds merged with the method's poses
    seconds: float  # end to end, including the shared front-end
    detail: dict = field(default_factory=dict)
    error: str | None = None


def depth_qr_centres(front: dict, T_world_camera: dict[int, np.ndarray]) -> list[MappedCode]:
    """QR centres from depth moved into the world and averaged per text (the paper's rule)."""
    return [MappedCode(text, p) for text, p in paper_qr_centres(front, T_world_camera).items()]


def _merged(front: dict, T_world_camera: dict[int, np.ndarray]) -> np.ndarray:
    return merged_cloud(front, T_world_camera, MAP_POINTS)[0]


def _compose(session: Session, T_base_hand: dict[int, np.ndarray], X: np.ndarray) -> dict[int, np.ndarray]:
    return {c.id: compose_T_world_camera(session.stations[c.station].T_world_base, T_base_hand[c.id], X) for c in session.captures}


# --------------------------------------------------------------------------- the paper's method


def paper_method_outcome(result: RunResult, front_end_s: float) -> MethodOutcome:
    paper = paper_method(result.session, result.front_end)
    merged = _merged(result.front_end, paper.T_world_camera)
    codes = [MappedCode(t, p) for t, p in paper.qr_centres.items()]
    return MethodOutcome(
        "paper method", "paper", result.session.T_hand_camera, paper.T_world_camera, codes, merged, merged, front_end_s
    )


# --------------------------------------------------------------------------- OpenCV


def opencv_outcomes(
    result, T_base_hand: dict[int, np.ndarray], front_end_s: float, target_source: cvhe.TargetSource = "board",
    methods=cvhe.ALL_METHODS,
) -> list[MethodOutcome]:
    """Calibrate with each OpenCV method on the best (station, code) target, then merge."""
    session: Session = result.session
    front = result.front_end
    t = time.perf_counter()
    observations = {cid: fe.observations for cid, fe in front.items()}
    stations = {c.id: c.station for c in session.captures}
    if target_source == "board":
        nominal = {c.id: session.T_world_camera_nominal(c) for c in session.captures}
        views = cvhe.collect_board_views(observations, stations, T_base_hand, nominal, session.camera)
    else:
        views = cvhe.collect_target_views(observations, stations, T_base_hand, session.camera, target_source)
    collect_s = time.perf_counter() - t
    out = []
    if not views or len(views[0]) < 3:
        msg = "no QR code seen in 3 or more captures of one station"
        return [MethodOutcome(f"opencv-{m}", "opencv", None, {}, [], np.zeros((0, 3)), np.zeros((0, 3)), front_end_s, error=msg)
                for m in methods]
    target = views[0]
    estimates = cvhe.calibrate_all(target, methods)
    for m in methods:
        est = estimates[m]
        detail = {"target": target.text, "station": target.station, "views": len(target), "target_source": target_source}
        if est.T_hand_camera is None:
            out.append(MethodOutcome(f"opencv-{m}", "opencv", None, {}, [], np.zeros((0, 3)), np.zeros((0, 3)),
                                     front_end_s, detail, est.error))
            continue
        t = time.perf_counter()
        T = _compose(session, T_base_hand, est.T_hand_camera)
        codes = depth_qr_centres(front, T)
        merged = _merged(front, T)
        seconds = front_end_s + collect_s + est.seconds + time.perf_counter() - t
        out.append(MethodOutcome(f"opencv-{m}", "opencv", est.T_hand_camera, T, codes, merged, merged, seconds, detail))
    return out


# --------------------------------------------------------------------------- Open3D multiway


def multiway_outcome(result, front_end_s: float) -> MethodOutcome:
    from benchmarks.multiway import multiway_registration
    from posegraph_map.clouds.pairs import candidate_pairs

    session: Session = result.session
    front = result.front_end
    t = time.perf_counter()
    clouds = {cid: (fe.cloud.points, fe.cloud.normals) for cid, fe in front.items() if fe.cloud is not None}
    init = {c.id: session.T_world_camera_nominal(c) for c in session.captures}
    poses = {cid: init[cid] for cid in clouds}
    depths = {cid: front[cid].cloud.median_depth_m for cid in clouds}
    pairs = [(i, j) for i, j, _ in candidate_pairs(poses, session.camera, result.config.clouds, median_depth_m=depths)]
    mw = multiway_registration(clouds, init, pairs, reference_id=session.captures[0].id)
    codes = depth_qr_centres(front, mw.T_world_camera)
    merged = _merged(front, mw.T_world_camera)
    detail = {"pairs": mw.pairs_tried, "nodes_optimised": mw.nodes_optimised, "odometry_edges": mw.odometry_edges, "loop_edges": mw.loop_edges,
              "edges_kept": mw.edges_after_pruning, **mw.timings}
    return MethodOutcome("open3d-multiway", "open3d", session.T_hand_camera, mw.T_world_camera, codes, merged, merged,
                         front_end_s + time.perf_counter() - t, detail)


# --------------------------------------------------------------------------- posegraph-map and ablations


def _fixed_hand_eye_backend(backend) -> dict:
    fields = type(backend).model_fields
    for name, value in (("fix_hand_eye", True), ("hand_eye_fixed", True), ("estimate_hand_eye", False)):
        if name in fields:
            return {name: value}
    # no switch: a prior so tight the hand-eye cannot move (and no observability lock on top)
    return {"hand_eye_sigma_translation_m": 1e-5, "hand_eye_sigma_rotation_rad": 1e-5, "lock_unobservable": False}


ABLATIONS: dict[str, str] = {
    "no-icp": "without ICP edges",
    "no-qr": "without QR factors",
    "fixed-hand-eye": "hand-eye fixed at nominal",
    "no-robust": "without robust kernels",
}


def ablation_config(base: PipelineConfig, ablation: str) -> PipelineConfig:
    if ablation == "no-icp":
        return base.model_copy(update={"use_icp_edges": False})
    if ablation == "no-qr":
        return base.model_copy(update={"use_qr_factors": False})
    if ablation == "fixed-hand-eye":
        return base.model_copy(update={"backend": base.backend.model_copy(update=_fixed_hand_eye_backend(base.backend))})
    if ablation == "no-robust":
        return base.model_copy(update={"backend": base.backend.model_copy(update={"robust_kernel": "none"})})
    raise ValueError(f"unknown ablation {ablation!r}; use one of {tuple(ABLATIONS)}")


def posegraph_outcome(result, name: str, family: str, seconds: float) -> MethodOutcome:
    g = result.graph
    codes = [MappedCode(l.text, l.p_world, l.cov_world, l.key) for l in g.landmarks]
    detail = {"edges": len(result.edges), "timings_s": dict(result.timings), "warnings": len(result.warnings)}
    sig = np.sqrt(np.clip(np.diag(np.asarray(g.cov_hand_eye, dtype=float)), 0, None))
    if sig.size == 6 and np.all(np.isfinite(sig)):  # the solver's own 1-sigma (rotation first)
        detail["hand_eye_sigma_mm"] = float(np.linalg.norm(sig[3:]) * 1e3)
        detail["hand_eye_sigma_deg"] = float(np.degrees(np.linalg.norm(sig[:3])))
    if not codes:  # without QR factors there are no landmarks: QR centres from depth with the refined poses
        codes = depth_qr_centres(result.front_end, g.T_world_camera)
        detail["qr_from"] = "depth with the refined poses"
    merged = _merged(result.front_end, g.T_world_camera)  # the clouds are the depth camera's
    # scored as the colour camera (cameras.csv, the truth's frame), as report.json does
    return MethodOutcome(name, family, g.T_hand_camera, g.T_world_colour_camera(), codes, result.map_points, merged, seconds,
                         detail)


def ablation_outcome(full_result, ablation: str, front_end_s: float) -> MethodOutcome:
    cfg = ablation_config(full_result.config, ablation)
    t = time.perf_counter()
    res = refine(full_result.session, cfg, front_end=full_result.front_end)
    seconds = front_end_s + time.perf_counter() - t
    return posegraph_outcome(res, f"posegraph-map {ABLATIONS[ablation]}", "ablation", seconds)
