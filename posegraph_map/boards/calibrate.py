"""``posegraph-map calibrate`` on a session with a calibration target: the classical board workflow.

1. detect the board in every capture's colour image (captures without it are skipped and named);
2. undistort the corners, PnP per view (the start values), resolve a chessboard's half-turn
   ambiguity per view;
3. refine the hand-eye, the board and the cameras in one graph (``boards.graph``).

Eye-to-hand sessions (``mount: eye-to-hand``: the camera fixed, the board on the hand) are the
same problem with the hand poses inverted: the graph's "hand-eye" is then ``T_base_camera`` and
its "board pose" ``T_hand_target``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from posegraph_map.boards.config import BoardConfig
from posegraph_map.boards.detect import BoardDetection, board_pose_pnp, detect_board, undistort_pixels
from posegraph_map.boards.graph import BoardGraphResult, BoardView, refine_board_graph
from posegraph_map.boards.targets import BoardTarget
from posegraph_map.errors import InputError
from posegraph_map.geometry import angle_between_rad, invert
from posegraph_map.session import Session

log = logging.getLogger(__name__)


@dataclass
class BoardCalibration:
    """What ``calibrate_board_session`` found: the graph's result plus the views it used."""

    target: BoardTarget
    mount: str
    graph: BoardGraphResult
    used: list[int]  # capture ids with the board found
    skipped: list[int]  # capture ids without it
    pnp_rms_px: dict[int, float]
    flipped: list[int] = field(default_factory=list)  # chessboard views read from the opposite corner
    warnings: list[str] = field(default_factory=list)

    @property
    def eye_on_hand(self) -> bool:
        return self.mount == "eye-in-hand"


def _rotation_angle(T: np.ndarray) -> float:
    return angle_between_rad(np.eye(3), T[:3, :3])


def resolve_half_turns(views: list[BoardView], detections: list[BoardDetection], target: BoardTarget, K: np.ndarray) -> list[int]:
    """Relabel chessboard views that OpenCV read from the opposite corner; return their indices.

    Hand-eye motion keeps rotation angles: the camera turns between two views by the same
    angle as the hand (A X = X B), whatever X is. A view read half-turned breaks that against
    the first view; relabelling it restores it.
    """
    if not target.symmetric or len(views) < 2:
        return []
    flipped = []
    ref = views[0]
    for k in range(1, len(views)):
        hand_angle = _rotation_angle(invert(ref.T_world_hand) @ views[k].T_world_hand)
        as_read = abs(_rotation_angle(ref.T_camera_board @ invert(views[k].T_camera_board)) - hand_angle)
        other = detections[k].half_turned(target)
        T_other, _ = board_pose_pnp(other, target, K)
        turned = abs(_rotation_angle(ref.T_camera_board @ invert(T_other)) - hand_angle)
        if turned < as_read:
            detections[k] = other
            views[k].points_board = other.points_board(target)
            views[k].corners_px = other.corners_px
            views[k].T_camera_board = T_other
            flipped.append(k)
    return flipped


def calibrate_board_session(
    session: Session, target: BoardTarget, mount: str = "eye-in-hand", config: BoardConfig | None = None, progress=None
) -> BoardCalibration:
    """Detect ``target`` in every capture and refine the hand-eye (see the module docstring)."""
    config = config or BoardConfig()
    stations = {c.station for c in session.captures}
    if len(stations) != 1:
        raise InputError(session.root / "captures.csv", f"board calibration needs every capture at one station, got stations {sorted(stations)}")
    T_world_base = session.stations[stations.pop()].T_world_base
    cam = session.camera
    K = cam.K
    views, detections, used, skipped, rms = [], [], [], [], {}
    for capture in session.captures:
        det = detect_board(session.read_color(capture), target)
        if progress is not None:
            progress()
        if det is None:
            skipped.append(capture.id)
            continue
        det = BoardDetection(det.ids, undistort_pixels(det.corners_px, K, cam.distortion))
        pose = board_pose_pnp(det, target, K)
        if pose is None:
            skipped.append(capture.id)
            continue
        T_camera_board, rms[capture.id] = pose
        T_world_hand = T_world_base @ capture.T_base_hand
        if mount == "eye-to-hand":
            T_world_hand = invert(T_world_hand)  # see the module docstring
        views.append(BoardView(capture.id, T_world_hand, det.points_board(target), det.corners_px, T_camera_board, capture.time_s))
        detections.append(det)
        used.append(capture.id)
    if len(views) < 3:
        raise InputError(
            session.root, f"the target {target.spec} was found in {len(views)} of {len(session.captures)} captures; "
            "hand-eye calibration needs at least 3"
        )
    flipped = resolve_half_turns(views, detections, target, K)
    graph = refine_board_graph(views, K, session.T_hand_camera if mount == "eye-in-hand" else np.eye(4), config)
    warnings = list(graph.warnings)
    if skipped:
        warnings.insert(0, f"target not found in captures {skipped}")
    return BoardCalibration(target, mount, graph, used, skipped, rms, [views[k].capture_id for k in flipped], warnings)


def calibration_report(cal: BoardCalibration) -> dict:
    """A JSON-ready summary of a board calibration."""
    g = cal.graph
    sig = np.sqrt(np.clip(np.diag(g.cov_hand_eye), 0, None))
    d = invert(g.T_hand_camera_start) @ g.T_hand_camera
    return {
        "target": cal.target.spec,
        "mount": cal.mount,
        "estimate": "T_hand_camera" if cal.eye_on_hand else "T_base_camera",
        "views_used": cal.used,
        "views_without_target": cal.skipped,
        "chessboard_views_relabelled": cal.flipped,
        "hand_eye": {"T": g.T_hand_camera.tolist(), "covariance": g.cov_hand_eye.tolist(),
                     "sigma_rotation_deg": np.degrees(sig[:3]).tolist(), "sigma_translation_mm": (sig[3:] * 1e3).tolist()},
        "board": {"T": g.T_world_board.tolist(), "frame": "T_world_board" if cal.eye_on_hand else "T_hand_target",
                  "covariance": g.cov_board.tolist()},
        "closed_form_start": {"method": "opencv park", "T": g.T_hand_camera_start.tolist(),
                              "change_mm": float(np.linalg.norm(d[:3, 3]) * 1e3), "change_deg": float(np.degrees(_rotation_angle(d)))},
        "sigmas_estimated": g.sigmas, "variance_factors": g.variance_factors, "redundancy": g.redundancy,
        "pnp_rms_px": cal.pnp_rms_px, "reprojection_rms_px": g.reprojection_rms_px,
        "arm_residual_mm_deg": g.arm_residual, "observability": g.observability, "outliers": g.outliers,
        "iterations": g.iterations, "warnings": cal.warnings,
    }
