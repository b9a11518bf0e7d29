"""The seed paper's layout: a folder of organized coloured PCD files, one pose file each.

    DIR/
      scan_000.pcd    organized cloud (WIDTH x HEIGHT = the camera's pixels), camera frame, metres, NaN = no point
      scan_000.txt    T_base_hand of that capture, metres / radians, one of:
                        6 numbers:  x y z a b c   (a b c read with the --angles convention)
                        12 numbers: x y z r11 r12 r13 r21 r22 r23 r31 r32 r33
                        16 numbers: a 4x4 homogeneous matrix, row by row
      ...

``import_pcd_folder`` turns it into a session (``../shared/spec/session-format.md``): the
colour image and a depth image (z / depth_scale as uint16, 0 where there is no point) are
recovered from each cloud, the pinhole intrinsics by least squares from the organized
points (u = fx x/z + cx, v = fy y/z + cy over the valid pixels), and the session is
written whole (a temporary folder beside SESSION, then one rename) or not at all.
"""

from __future__ import annotations

import logging
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from posegraph_map.datatypes import CameraIntrinsics
from posegraph_map.errors import InputError
from posegraph_map.geometry import EULER_CONVENTIONS, EulerConvention, T_from_xyz_euler, euler_from_matrix, make_T, rotation_problem
from posegraph_map.importers.pcd import read_organized_pcd
from posegraph_map.importers.writing import new_session_folder
from posegraph_map.session import (
    MAX_HAND_REACH_M,
    Capture,
    Session,
    Station,
    _read_yaml,
    load_session,
    parse_stations,
    read_hand_eye_yaml,
    write_session,
)

log = logging.getLogger(__name__)

CALIB_DIR = Path(__file__).resolve().parents[2] / "calib"
NOMINAL_HAND_EYE = CALIB_DIR / "hand_eye_nominal.yaml"
POSE_ROTATION_TOLERANCE = 1e-5  # text files often print 6 decimals; the nearest rotation is then used
MAX_POSE_ANGLE_RAD = 2 * math.pi  # an SDK angle beyond a full turn is almost surely degrees
INTRINSICS_RMS_ERROR_PX = 0.5  # a cloud this far from a pinhole is not an organized camera cloud
INTRINSICS_RMS_WARN_PX = 0.05
INTRINSICS_AGREEMENT_PX = 0.1  # per-file fx, fy, cx, cy must agree this well
MIN_VALID_POINTS = 10


@dataclass(frozen=True)
class PoseReading:
    """A pose file's contents: the pose and the numbers to write in captures.csv."""

    T_base_hand: np.ndarray
    xyz_m: np.ndarray
    angles_rad: np.ndarray
    form: int  # 6, 12 or 16 numbers


@dataclass(frozen=True)
class IntrinsicsFit:
    fx: float
    fy: float
    cx: float
    cy: float
    rms_px: float
    valid_points: int


# --------------------------------------------------------------------------- pose files


def read_pose_file(path: str | Path, angles: EulerConvention = "kinova-euler-xyz") -> PoseReading:
    """T_base_hand from a 6-, 12- or 16-number text file (metres, radians). Raises InputError."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "pose file is missing (each STEM.pcd needs a STEM.txt with its hand pose)")
    text = "\n".join(line.split("#", 1)[0] for line in path.read_text(errors="replace").splitlines())
    tokens = [t for t in re.split(r"[\s,;]+", text) if t]
    values = []
    for k, token in enumerate(tokens):
        try:
            values.append(float(token))
        except ValueError:
            raise InputError(path, f"{token!r} is not a number", f"value {k + 1}") from None
    v = np.array(values)
    if v.size not in (6, 12, 16):
        raise InputError(
            path,
            f"has {v.size} numbers; expected 6 (x y z and three angles), 12 (x y z and a 3x3 rotation row by row) "
            "or 16 (a 4x4 matrix row by row)",
        )
    if not np.all(np.isfinite(v)):
        raise InputError(path, f"has NaN or infinite values: {v.tolist()}")
    if v.size == 6:
        xyz, a = v[:3], v[3:]
        if np.any(np.abs(a) > MAX_POSE_ANGLE_RAD):
            raise InputError(path, f"angles {a.tolist()} are beyond a full turn: are these degrees? (radians wanted)")
        R = None
    elif v.size == 12:
        xyz, R = v[:3], v[3:].reshape(3, 3)
    else:
        M = v.reshape(4, 4)
        if np.max(np.abs(M[3] - [0.0, 0.0, 0.0, 1.0])) > 1e-9:
            raise InputError(path, f"last row of the 4x4 matrix is {M[3].tolist()}, not [0, 0, 0, 1]")
        xyz, R = M[:3, 3], M[:3, :3]
    reach = float(np.linalg.norm(xyz))
    if reach > MAX_HAND_REACH_M:
        raise InputError(path, f"hand position |p| = {reach:.4g} m is beyond any arm's reach: are these millimetres? (metres wanted)")
    if R is None:
        return PoseReading(T_from_xyz_euler(xyz, a, angles), xyz, a, 6)
    problem = rotation_problem(R, POSE_ROTATION_TOLERANCE)
    if problem is not None:
        raise InputError(path, f"{problem}: {R.tolist()}")
    U, _, Vt = np.linalg.svd(R)
    R = U @ Vt  # the nearest rotation (changes entries by at most the tolerance)
    a = euler_from_matrix(R, angles)
    return PoseReading(T_from_xyz_euler(xyz, a, angles), xyz, a, int(v.size))


# --------------------------------------------------------------------------- clouds -> images and intrinsics


def valid_mask(points_hw3: np.ndarray) -> np.ndarray:
    """Pixels with a point: finite x, y, z and z > 0."""
    return np.all(np.isfinite(points_hw3), axis=2) & (points_hw3[..., 2] > 0)


def fit_intrinsics(points_hw3: np.ndarray, path: Path) -> IntrinsicsFit | None:
    """Pinhole fx, fy, cx, cy by least squares; None when the cloud has too few points."""
    ok = valid_mask(points_hw3)
    n = int(ok.sum())
    if n < MIN_VALID_POINTS:
        return None
    v_px, u_px = np.nonzero(ok)
    p = points_hw3[ok].astype(np.float64)
    result = []
    residuals = []
    for ratio, pixel, axis in ((p[:, 0] / p[:, 2], u_px, "x"), (p[:, 1] / p[:, 2], v_px, "y")):
        if np.ptp(ratio) < 1e-9:
            raise InputError(path, f"the valid points all lie on one {'column' if axis == 'x' else 'row'}: cannot recover the intrinsics")
        A = np.stack([ratio, np.ones_like(ratio)], axis=1)
        (f, c), *_ = np.linalg.lstsq(A, pixel.astype(np.float64), rcond=None)
        result.append((float(f), float(c)))
        residuals.append(A @ [f, c] - pixel)
    rms = float(np.sqrt(np.mean(np.concatenate(residuals) ** 2)))
    (fx, cx), (fy, cy) = result
    if fx <= 0 or fy <= 0 or rms > INTRINSICS_RMS_ERROR_PX:
        raise InputError(
            path,
            f"points are not a pinhole projection of the pixel grid (fit fx {fx:.4g}, fy {fy:.4g}, RMS {rms:.3g} px): "
            "is it an organized camera-frame cloud?",
        )
    if rms > INTRINSICS_RMS_WARN_PX:
        log.warning("%s: pinhole fit RMS %.3f px (lens distortion in the cloud?)", path, rms)
    return IntrinsicsFit(fx, fy, cx, cy, rms, n)


def depth_from_points(points_hw3: np.ndarray, depth_scale_m: float, path: Path) -> np.ndarray:
    """HxW uint16 depth = round(z / depth_scale), 0 where there is no point."""
    ok = valid_mask(points_hw3)
    z_units = np.zeros(points_hw3.shape[:2], dtype=np.float64)
    z_units[ok] = np.round(points_hw3[..., 2][ok].astype(np.float64) / depth_scale_m)
    if z_units.max(initial=0) > np.iinfo(np.uint16).max:
        raise InputError(
            path, f"depth {z_units.max() * depth_scale_m:.3f} m does not fit a 16-bit image at depth_scale {depth_scale_m} m (max {65535 * depth_scale_m:.3f} m)"
        )
    return z_units.astype(np.uint16)


# --------------------------------------------------------------------------- the importer


def _stations_from_yaml(path: Path, stems: list[str]) -> tuple[dict[int, Station], list[int]]:
    """Stations (session.yaml schema, a list or under ``stations:``) and each capture's station.

    With more than one station, ``capture_stations: {STEM: station id}`` must name every capture.
    """
    data = _read_yaml(path)
    entries = data.get("stations") if isinstance(data, dict) else data
    stations = parse_stations(path, entries)
    if not any(s.fixed for s in stations.values()):
        raise InputError(path, "no station has both sigmas 0, so nothing fixes the map frame", "stations")
    if len(stations) == 1:
        return stations, [next(iter(stations))] * len(stems)
    mapping = data.get("capture_stations") if isinstance(data, dict) else None
    if not isinstance(mapping, dict):
        raise InputError(path, "has several stations, so it needs 'capture_stations: {STEM: station id}' for every capture", "capture_stations")
    assigned = []
    for stem in stems:
        if stem not in mapping:
            raise InputError(path, f"no station given for capture '{stem}'", "capture_stations")
        if mapping[stem] not in stations:
            raise InputError(path, f"capture '{stem}': station {mapping[stem]!r} is not one of {sorted(stations)}", "capture_stations")
        assigned.append(int(mapping[stem]))
    return stations, assigned


def _write_images(folder: Path, index: int, rgb: np.ndarray, depth: np.ndarray) -> tuple[str, str]:
    import cv2

    color_rel, depth_rel = f"color/{index:06d}.png", f"depth/{index:06d}.png"
    for rel, image in ((color_rel, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)), (depth_rel, depth)):
        if not cv2.imwrite(str(folder / rel), image):
            raise OSError(f"cannot write {folder / rel}")
    return color_rel, depth_rel


def _natural_key(path: Path) -> list:
    return [(0, int(part), "") if part.isdigit() else (1, 0, part) for part in re.split(r"(\d+)", path.name)]


def list_clouds(src_dir: str | Path) -> list[Path]:
    """The folder's .pcd files in natural file-name order (scan_2 before scan_10)."""
    src_dir = Path(src_dir)
    if not src_dir.is_dir():
        return []
    return sorted((p for p in src_dir.iterdir() if p.suffix.lower() == ".pcd" and p.is_file()), key=_natural_key)


def import_pcd_folder(
    src_dir: str | Path,
    session_dir: str | Path,
    angles: EulerConvention = "kinova-euler-xyz",
    station_yaml: str | Path | None = None,
    hand_eye_yaml: str | Path | None = None,
    depth_scale_m: float = 0.001,
    progress: Callable[[], None] | None = None,
) -> Session:
    """Convert a folder of organized PCD + pose files into a session at ``session_dir``.

    Captures are ordered by file name, numbers compared as numbers (id = time = index). Writes nothing unless everything
    reads; refuses to overwrite an existing ``session_dir``. Returns the loaded session.
    """
    src_dir, session_dir = Path(src_dir), Path(session_dir)
    if angles not in EULER_CONVENTIONS:
        raise InputError(None, f"unknown angle convention {angles!r} (use one of {', '.join(EULER_CONVENTIONS)})", "--angles")
    if not (0 < depth_scale_m <= 0.1):
        raise InputError(None, f"{depth_scale_m} metres per depth unit is implausible (D435: 0.001)", "--depth-scale")
    if session_dir.exists():
        raise InputError(session_dir, "already exists; refusing to overwrite (choose a new SESSION folder)")
    if not src_dir.is_dir():
        raise InputError(src_dir, "folder does not exist")
    clouds = list_clouds(src_dir)
    if not clouds:
        raise InputError(src_dir, "has no .pcd files")

    # 1. everything cheap first, so a bad pose file writes nothing
    poses = [read_pose_file(p.with_suffix(".txt"), angles) for p in clouds]
    stems = [p.stem for p in clouds]
    if station_yaml is not None:
        stations, station_of = _stations_from_yaml(Path(station_yaml), stems)
    else:
        stations, station_of = {0: Station(0, np.eye(4))}, [0] * len(clouds)
    T_hand_camera, _ = read_hand_eye_yaml(Path(hand_eye_yaml) if hand_eye_yaml is not None else NOMINAL_HAND_EYE)

    # 2. clouds -> images in a temporary folder beside SESSION
    with new_session_folder(session_dir) as tmp:
        captures: list[Capture] = []
        fits: list[tuple[Path, IntrinsicsFit]] = []
        shape = None
        for k, (cloud, pose, station) in enumerate(zip(clouds, poses, station_of)):
            points, rgb = read_organized_pcd(cloud)
            if shape is None:
                shape = points.shape[:2]
            elif points.shape[:2] != shape:
                raise InputError(cloud, f"is {points.shape[1]}x{points.shape[0]}, the first cloud ({clouds[0].name}) is {shape[1]}x{shape[0]}")
            fit = fit_intrinsics(points, cloud)
            if fit is None:
                log.warning("%s: fewer than %d valid points; not used for the intrinsics", cloud, MIN_VALID_POINTS)
            else:
                if fits:
                    _check_agreement(fits[0], (cloud, fit))
                fits.append((cloud, fit))
            depth = depth_from_points(points, depth_scale_m, cloud)
            color_rel, depth_rel = _write_images(tmp, k, rgb, depth)
            captures.append(
                Capture(
                    id=k, station=station, time_s=float(k), color=color_rel, depth=depth_rel, hand_xyz_m=pose.xyz_m,
                    hand_angles_rad=pose.angles_rad, T_base_hand=pose.T_base_hand, extra={"source": cloud.name},
                )
            )
            if progress is not None:
                progress()
        if not fits:
            raise InputError(src_dir, f"no cloud has {MIN_VALID_POINTS} or more valid points: cannot recover the intrinsics")
        weights = np.array([f.valid_points for _, f in fits], dtype=float)
        mean = {k: float(np.average([getattr(f, k) for _, f in fits], weights=weights)) for k in ("fx", "fy", "cx", "cy")}
        height, width = shape  # type: ignore[misc]  # set by the first cloud
        camera = CameraIntrinsics(int(width), int(height), mean["fx"], mean["fy"], mean["cx"], mean["cy"], (0.0,) * 5, depth_scale_m)
        log.info("intrinsics from %d clouds: %s (worst RMS %.4f px)", len(fits), mean, max(f.rms_px for _, f in fits))
        session = Session(
            root=tmp, name=src_dir.name, camera=camera, arm_model="kinova-j2n6s300", orientation=angles,
            T_hand_camera=T_hand_camera, stations=stations, captures=captures,  # captures.csv 'source' names each cloud
        )
        write_session(session, tmp)
        load_session(tmp)  # read back with the reader every other tool uses
    return load_session(session_dir)


def _check_agreement(first: tuple[Path, IntrinsicsFit], other: tuple[Path, IntrinsicsFit]) -> None:
    (p0, f0), (p1, f1) = first, other
    for key in ("fx", "fy", "cx", "cy"):
        a, b = getattr(f0, key), getattr(f1, key)
        if abs(a - b) > INTRINSICS_AGREEMENT_PX:
            raise InputError(
                p1, f"its points give {key} = {b:.4f} px but {p0.name} gives {a:.4f} px: the clouds do not come from one camera setting"
            )
