"""Classical hand-eye calibration with OpenCV: the baseline easy_handeye / MoveIt users run.

Eye in hand, the target fixed in the arm's base frame. Frames follow the project's
``T_a_b`` convention (``p_a = T_a_b @ p_b``); OpenCV's names translate as

* ``calibrateHandEye(R_gripper2base, t_gripper2base, R_target2cam, t_target2cam)``:
  gripper2base is ``T_base_hand`` (a point in the hand frame to the base frame), target2cam
  is ``T_camera_target``; it returns cam2gripper, i.e. ``T_hand_camera``;
* ``calibrateRobotWorldHandEye(R_world2cam, t_world2cam, R_base2gripper, t_base2gripper)``:
  "world" is the calibration target, so world2cam is ``T_camera_target`` and base2gripper is
  ``T_hand_base``; it returns base2world = ``T_target_base`` and gripper2cam = ``T_camera_hand``.

With no chessboard on the wall the target is built from the QR codes, in one of three ways:

* ``"board"``: every code is part of one rigid board whose geometry comes from a first merge
  (reported poses, nominal hand-eye); a capture's board pose is PnP on the corners of every
  board code it sees (most views: every capture that sees any code);
* ``"pnp"``: the code seen in the most captures of one station; its pose per capture from
  ``solvePnP(IPPE_SQUARE)`` on the refined corners with the side length measured from depth;
* ``"depth"``: the same code, its pose from the front-end's depth-plane frame.

One station's captures are used (one base, one rigid target, as AX = XB needs). OpenCV
reports no uncertainty; none is made up here.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Literal

import cv2
import numpy as np

from posegraph_map.datatypes import CameraIntrinsics, QRObservation
from posegraph_map.geometry import invert, make_T

log = logging.getLogger(__name__)

HAND_EYE_METHODS: dict[str, int] = {
    "tsai": cv2.CALIB_HAND_EYE_TSAI,
    "park": cv2.CALIB_HAND_EYE_PARK,
    "horaud": cv2.CALIB_HAND_EYE_HORAUD,
    "andreff": cv2.CALIB_HAND_EYE_ANDREFF,
    "daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS,
}
ROBOT_WORLD_METHODS: dict[str, int] = {
    "shah": cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH,
    "li": cv2.CALIB_ROBOT_WORLD_HAND_EYE_LI,
}
# every method by its benchmark name: "tsai" ... "daniilidis", "rw-shah", "rw-li"
ALL_METHODS: tuple[str, ...] = tuple(HAND_EYE_METHODS) + tuple(f"rw-{m}" for m in ROBOT_WORLD_METHODS)

TargetSource = Literal["pnp", "depth", "board"]


class HandEyeError(RuntimeError):
    """OpenCV could not calibrate (too few views, degenerate motion, or an OpenCV error)."""


# --------------------------------------------------------------------------- OpenCV wrappers


def _split(Ts: Sequence[np.ndarray]) -> tuple[list[np.ndarray], list[np.ndarray]]:
    return [np.ascontiguousarray(T[:3, :3], dtype=np.float64) for T in Ts], [
        np.ascontiguousarray(T[:3, 3].reshape(3, 1), dtype=np.float64) for T in Ts
    ]


def _check_pairs(T_base_hand: Sequence[np.ndarray], T_camera_target: Sequence[np.ndarray]) -> None:
    if len(T_base_hand) != len(T_camera_target):
        raise ValueError(f"{len(T_base_hand)} hand poses but {len(T_camera_target)} target poses")
    if len(T_base_hand) < 3:
        raise HandEyeError(f"hand-eye calibration needs at least 3 views, got {len(T_base_hand)}")


def calibrate_hand_eye(
    T_base_hand: Sequence[np.ndarray], T_camera_target: Sequence[np.ndarray], method: str = "park"
) -> np.ndarray:
    """``T_hand_camera`` from ``cv2.calibrateHandEye`` (eye in hand, target fixed in the base).

    ``method``: one of ``HAND_EYE_METHODS`` (tsai, park, horaud, andreff, daniilidis).
    """
    if method not in HAND_EYE_METHODS:
        raise ValueError(f"unknown hand-eye method {method!r}; use one of {tuple(HAND_EYE_METHODS)}")
    _check_pairs(T_base_hand, T_camera_target)
    R_g, t_g = _split(T_base_hand)
    R_t, t_t = _split(T_camera_target)
    try:
        R, t = cv2.calibrateHandEye(R_g, t_g, R_t, t_t, method=HAND_EYE_METHODS[method])
    except cv2.error as err:
        raise HandEyeError(f"cv2.calibrateHandEye({method}) failed: {err}") from err
    return _checked(R, t, f"calibrateHandEye({method})")


def calibrate_robot_world_hand_eye(
    T_base_hand: Sequence[np.ndarray], T_camera_target: Sequence[np.ndarray], method: str = "shah"
) -> tuple[np.ndarray, np.ndarray]:
    """``(T_hand_camera, T_base_target)`` from ``cv2.calibrateRobotWorldHandEye``.

    ``method``: one of ``ROBOT_WORLD_METHODS`` (shah, li).
    """
    if method not in ROBOT_WORLD_METHODS:
        raise ValueError(f"unknown robot-world method {method!r}; use one of {tuple(ROBOT_WORLD_METHODS)}")
    _check_pairs(T_base_hand, T_camera_target)
    R_w2c, t_w2c = _split(T_camera_target)  # "world" = the target
    R_b2g, t_b2g = _split([invert(T) for T in T_base_hand])  # base2gripper = T_hand_base
    try:
        R_b2w, t_b2w, R_g2c, t_g2c = cv2.calibrateRobotWorldHandEye(
            R_w2c, t_w2c, R_b2g, t_b2g, method=ROBOT_WORLD_METHODS[method]
        )
    except cv2.error as err:
        raise HandEyeError(f"cv2.calibrateRobotWorldHandEye({method}) failed: {err}") from err
    T_camera_hand = _checked(R_g2c, t_g2c, f"calibrateRobotWorldHandEye({method})")
    T_target_base = _checked(R_b2w, t_b2w, f"calibrateRobotWorldHandEye({method})")
    return invert(T_camera_hand), invert(T_target_base)


def _checked(R: np.ndarray, t: np.ndarray, what: str) -> np.ndarray:
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64).reshape(3)
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        raise HandEyeError(f"{what} returned NaN")
    # OpenCV's rotations are orthonormal to about 1e-9; re-project so check_rotation passes downstream
    U, _, Vt = np.linalg.svd(R)
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    return make_T(R, t)


def calibrate(T_base_hand: Sequence[np.ndarray], T_camera_target: Sequence[np.ndarray], method: str) -> np.ndarray:
    """``T_hand_camera`` by any name of ``ALL_METHODS`` ("park", "rw-shah", ...)."""
    if method.startswith("rw-"):
        return calibrate_robot_world_hand_eye(T_base_hand, T_camera_target, method[3:])[0]
    return calibrate_hand_eye(T_base_hand, T_camera_target, method)


# --------------------------------------------------------------------------- QR code as target

# corners TL, TR, BR, BL in IPPE_SQUARE's required order, in a frame with y up, z out of the
# wall; CODE_FROM_IPPE turns it into the QRObservation code frame (x along the top edge, y down,
# z into the wall): a half turn about x.
_CODE_FROM_IPPE = np.diag([1.0, -1.0, -1.0])


def code_pose_pnp(obs: QRObservation, camera: CameraIntrinsics, size_m: float | None = None) -> np.ndarray | None:
    """``T_camera_code`` from ``solvePnP(SOLVEPNP_IPPE_SQUARE)`` on the four corners.

    ``size_m`` defaults to the side length the front-end measured from depth; None when
    neither is known or PnP fails.
    """
    s = size_m if size_m is not None else obs.size_m
    if s is None or not np.isfinite(s) or s <= 0:
        return None
    h = s / 2.0
    obj = np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])
    img = np.asarray(obs.corners_px, dtype=np.float64).reshape(4, 1, 2)
    ok, rvec, tvec = cv2.solvePnP(obj, img, camera.K, np.asarray(camera.distortion, float), flags=cv2.SOLVEPNP_IPPE_SQUARE)
    if not ok:
        return None
    R, _ = cv2.Rodrigues(rvec)
    return make_T(R @ _CODE_FROM_IPPE, tvec.reshape(3))


def code_pose_depth(obs: QRObservation) -> np.ndarray | None:
    """``T_camera_code`` from the front-end: depth-plane centre and frame (None when bearing-only)."""
    if obs.p_camera is None or obs.R_camera_code is None:
        return None
    return make_T(obs.R_camera_code, obs.p_camera)


@dataclass
class TargetViews:
    """The views one calibration uses: one code seen from one station."""

    text: str
    station: int
    capture_ids: list[int] = field(default_factory=list)
    T_base_hand: list[np.ndarray] = field(default_factory=list)
    T_camera_target: list[np.ndarray] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.capture_ids)


def collect_target_views(
    observations: Mapping[int, Sequence[QRObservation]],
    stations: Mapping[int, int],
    T_base_hand: Mapping[int, np.ndarray],
    camera: CameraIntrinsics,
    target_source: TargetSource = "pnp",
) -> list[TargetViews]:
    """Views of every (station, code text) pair, most views first.

    ``observations``: capture id -> its decoded codes; ``stations``: capture id -> station id;
    ``T_base_hand``: the reported hand pose per capture. A text seen twice in one capture
    (a repeated text) is ambiguous there and skipped. The size used for PnP is the median of
    that code's depth-measured sizes (one printed code has one size).
    """
    sizes: dict[tuple[int, str], list[float]] = {}
    for cid, obs_list in observations.items():
        for o in obs_list:
            if o.size_m is not None and np.isfinite(o.size_m):
                sizes.setdefault((stations[cid], o.text), []).append(float(o.size_m))
    views: dict[tuple[int, str], TargetViews] = {}
    for cid in sorted(observations):
        counts: dict[str, int] = {}
        for o in observations[cid]:
            counts[o.text] = counts.get(o.text, 0) + 1
        for o in observations[cid]:
            if counts[o.text] > 1:
                continue
            key = (stations[cid], o.text)
            if target_source == "pnp":
                size = float(np.median(sizes[key])) if key in sizes else None
                T = code_pose_pnp(o, camera, size)
            else:
                T = code_pose_depth(o)
            if T is None:
                continue
            v = views.setdefault(key, TargetViews(o.text, key[0]))
            v.capture_ids.append(cid)
            v.T_base_hand.append(T_base_hand[cid])
            v.T_camera_target.append(T)
    return sorted(views.values(), key=lambda v: (-len(v), v.station, v.text))


@dataclass
class BoardCode:
    """One code of a QR "board": its pose in the board frame and its side length."""

    T_board_code: np.ndarray
    size_m: float

    def corners_board(self) -> np.ndarray:
        """4x3 corners TL, TR, BR, BL in the board frame (code frame: x along the top edge, y down)."""
        h = self.size_m / 2.0
        c = np.array([[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]])
        return c @ self.T_board_code[:3, :3].T + self.T_board_code[:3, 3]


def board_from_merge(
    observations: Mapping[int, Sequence[QRObservation]], T_board_camera: Mapping[int, np.ndarray]
) -> dict[str, BoardCode]:
    """Every code as part of one rigid board, placed by a first merge.

    ``T_board_camera`` are first-guess camera poses (the reported arm poses and nominal
    hand-eye); each code's centre is the mean of its depth centres moved by them, its frame the
    chordal mean of its depth-plane frames, its size the median measured size. Texts seen
    twice in one capture are left out (ambiguous).
    """
    acc: dict[str, list[tuple[np.ndarray, np.ndarray, float | None]]] = {}
    bad: set[str] = set()
    for cid, obs_list in observations.items():
        if cid not in T_board_camera:
            continue
        texts = [o.text for o in obs_list]
        bad.update(t for t in texts if texts.count(t) > 1)
        T = T_board_camera[cid]
        for o in obs_list:
            if o.p_camera is None or o.R_camera_code is None:
                continue
            acc.setdefault(o.text, []).append((T[:3, :3] @ o.R_camera_code, T[:3, :3] @ o.p_camera + T[:3, 3], o.size_m))
    board = {}
    for text, items in acc.items():
        sizes = [s for _, _, s in items if s is not None and np.isfinite(s)]
        if text in bad or not sizes:
            continue
        U, _, Vt = np.linalg.svd(sum(R for R, _, _ in items))
        R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
        board[text] = BoardCode(make_T(R, np.mean([p for _, p, _ in items], axis=0)), float(np.median(sizes)))
    return board


def board_pose(obs_list: Sequence[QRObservation], board: Mapping[str, BoardCode], camera: CameraIntrinsics) -> np.ndarray | None:
    """``T_camera_board`` from every board code a capture sees (None when it sees none).

    The largest code's IPPE_SQUARE pose gives the first guess; with more codes, iterative PnP
    on all their corners refines it.
    """
    seen = [(o, board[o.text]) for o in obs_list if o.text in board]
    if not seen:
        return None
    o0, b0 = max(seen, key=lambda ob: ob[1].size_m)
    T_camera_code = code_pose_pnp(o0, camera, b0.size_m)
    if T_camera_code is None:
        return None
    T = T_camera_code @ invert(b0.T_board_code)
    if len(seen) == 1:
        return T
    obj = np.concatenate([b.corners_board() for _, b in seen])
    img = np.concatenate([np.asarray(o.corners_px, float).reshape(4, 2) for o, _ in seen]).reshape(-1, 1, 2)
    rvec, _ = cv2.Rodrigues(T[:3, :3])
    ok, rvec, tvec = cv2.solvePnP(obj, img, camera.K, np.asarray(camera.distortion, float), rvec, T[:3, 3].reshape(3, 1).copy(),
                                  useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        return T
    return make_T(cv2.Rodrigues(rvec)[0], tvec.reshape(3))


def collect_board_views(
    observations: Mapping[int, Sequence[QRObservation]],
    stations: Mapping[int, int],
    T_base_hand: Mapping[int, np.ndarray],
    T_board_camera: Mapping[int, np.ndarray],
    camera: CameraIntrinsics,
) -> list[TargetViews]:
    """Views of the all-codes board per station, most views first (text ``"board"``)."""
    board = board_from_merge(observations, T_board_camera)
    views: dict[int, TargetViews] = {}
    for cid in sorted(observations):
        T = board_pose(observations[cid], board, camera)
        if T is None:
            continue
        v = views.setdefault(stations[cid], TargetViews("board", stations[cid]))
        v.capture_ids.append(cid)
        v.T_base_hand.append(T_base_hand[cid])
        v.T_camera_target.append(T)
    return sorted(views.values(), key=lambda v: (-len(v), v.station))


@dataclass
class HandEyeEstimate:
    """One OpenCV method's answer (None with ``error`` set when it failed)."""

    method: str
    T_hand_camera: np.ndarray | None
    seconds: float
    views: int
    error: str | None = None


def calibrate_all(views: TargetViews, methods: Sequence[str] = ALL_METHODS) -> dict[str, HandEyeEstimate]:
    """Run every method on the same views; failures are recorded, not raised."""
    out: dict[str, HandEyeEstimate] = {}
    for m in methods:
        t = time.perf_counter()
        try:
            X = calibrate(views.T_base_hand, views.T_camera_target, m)
            out[m] = HandEyeEstimate(m, X, time.perf_counter() - t, len(views))
        except HandEyeError as err:
            log.warning("hand-eye %s failed: %s", m, err)
            out[m] = HandEyeEstimate(m, None, time.perf_counter() - t, len(views), str(err))
    return out
