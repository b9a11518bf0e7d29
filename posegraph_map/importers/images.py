"""``posegraph-map import-images DIR SESSION``: a folder of board images with one hand pose each.

The classical calibration layout (ViSP's ``franka_image-N.png`` + ``franka_pose_rPe_N.yaml``,
or images with 4x4 matrix files, or images with one TUM trajectory) becomes a session in the
spec's format, **without depth**. How a depth-less session is represented within spec v1:

* every ``captures.csv`` row names ``depth/none.png``, one all-zero 16-bit PNG of the image
  size (the spec's "0 = no depth"), so every reader of the format loads it unchanged;
* ``session.yaml`` gains two optional keys (the spec lets the project add them):
  ``calibration_target`` (the board, ``BoardTarget.to_yaml``) and ``mount``
  (``eye-in-hand``: the camera on the hand, the board fixed; ``eye-to-hand``: the camera
  fixed, the board on the hand);
* captures.csv keeps the arm's own ``T_base_hand`` either way (with ``eye-to-hand``,
  ``hand_eye`` in session.yaml is not used: the unknowns are ``T_base_camera`` and
  ``T_hand_target``); a ``source`` column names each image.

Images are copied as RGB PNGs (grey images become three equal channels); nothing is resampled.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Literal

import cv2
import numpy as np

from posegraph_map.boards.targets import BoardTarget
from posegraph_map.errors import InputError
from posegraph_map.geometry import EULER_CONVENTIONS, euler_from_matrix
from posegraph_map.importers.intrinsics import read_intrinsics
from posegraph_map.importers.poses import POSE_FORMATS, read_matrix_pose, read_tum, read_visp_pose
from posegraph_map.importers.writing import new_session_folder
from posegraph_map.session import NO_DEPTH, Capture, Session, Station, load_session, read_hand_eye_yaml, write_session

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
MOUNTS = ("eye-in-hand", "eye-to-hand")
Mount = Literal["eye-in-hand", "eye-to-hand"]
DEFAULT_POSE_PATTERNS = {"visp": "*rPe_{n}.yaml", "matrix": "{stem}.txt", "tum": "*.tum"}
TUM_MATCH_S = 0.02  # an image named by its timestamp matches a TUM line this close


@dataclass(frozen=True)
class ImagePose:
    image: Path
    T_base_hand: np.ndarray
    time_s: float
    source: str  # the pose file (and line) it came from


def _natural_key(path: Path) -> list:
    return [(0, int(part), "") if part.isdigit() else (1, 0, part) for part in re.split(r"(\d+)", path.name)]


def list_images(src_dir: Path) -> list[Path]:
    return sorted((p for p in src_dir.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES), key=_natural_key)


def _image_number(image: Path) -> str | None:
    numbers = re.findall(r"\d+", image.stem)
    return numbers[-1] if numbers else None


def _pose_file(src_dir: Path, image: Path, pattern: str) -> Path:
    n = _image_number(image)
    if "{n}" in pattern and n is None:
        raise InputError(image, f"has no number in its name to find its pose file by (pattern {pattern!r})")
    name = pattern.replace("{n}", n or "").replace("{stem}", image.stem)
    matches = sorted(src_dir.glob(name))
    if not matches:
        raise InputError(src_dir / name, f"pose file of {image.name} not found (pattern {pattern!r}; set --pose-pattern)")
    if len(matches) > 1:
        raise InputError(src_dir / name, f"{len(matches)} files match the pose of {image.name}: {', '.join(m.name for m in matches[:4])}")
    return matches[0]


def read_image_poses(src_dir: Path, images: list[Path], poses: str, pattern: str | None) -> list[ImagePose]:
    """Pair every image with its hand pose, as ``--poses`` says."""
    if poses not in POSE_FORMATS:
        raise InputError(None, f"unknown pose format {poses!r} (use one of {', '.join(POSE_FORMATS)})", "--poses")
    pattern = pattern or DEFAULT_POSE_PATTERNS[poses]
    if poses in ("visp", "matrix"):
        reader = read_visp_pose if poses == "visp" else read_matrix_pose
        out = []
        for k, image in enumerate(images):
            path = _pose_file(src_dir, image, pattern)
            out.append(ImagePose(image, reader(path), float(k), path.name))
        return out
    files = sorted(src_dir.glob(pattern)) if not Path(pattern).is_absolute() else [Path(pattern)]
    if len(files) != 1:
        raise InputError(src_dir / pattern, f"{len(files)} files match the TUM trajectory pattern; name one with --pose-pattern")
    traj = read_tum(files[0])
    stamps = np.array([s for s, _ in traj])
    try:
        image_stamps = [float(im.stem) for im in images]
    except ValueError:
        image_stamps = None
    if image_stamps is not None:  # images named by timestamp (TUM RGB-D style): match by stamp
        out = []
        for image, s in zip(images, image_stamps):
            k = int(np.argmin(np.abs(stamps - s)))
            if abs(stamps[k] - s) > TUM_MATCH_S:
                raise InputError(files[0], f"no pose within {TUM_MATCH_S} s of image {image.name} (nearest {stamps[k]!r})")
            out.append(ImagePose(image, traj[k][1], s, f"{files[0].name}:{k + 1}"))
        return out
    if len(traj) != len(images):
        raise InputError(files[0], f"has {len(traj)} poses for {len(images)} images (matched in file-name order, the counts must agree)")
    return [ImagePose(im, T, s, f"{files[0].name}:{k + 1}") for k, (im, (s, T)) in enumerate(zip(images, traj))]


def _read_image(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise InputError(path, "cannot be read as an image")
    if image.dtype != np.uint8:
        raise InputError(path, f"must be an 8-bit image, got {image.dtype}")
    if image.ndim == 2:
        return cv2.cvtColor(image, cv2.COLOR_GRAY2RGB)
    if image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2RGB)
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def import_images(
    src_dir: str | Path,
    session_dir: str | Path,
    poses: str,
    intrinsics: str | Path,
    target: BoardTarget,
    pose_pattern: str | None = None,
    mount: Mount = "eye-in-hand",
    hand_eye_yaml: str | Path | None = None,
    orientation: str = "kinova-euler-xyz",
    progress: Callable[[], None] | None = None,
) -> Session:
    """Convert a folder of board images + hand poses into a depth-less session (see the module docstring)."""
    src_dir, session_dir = Path(src_dir), Path(session_dir)
    if mount not in MOUNTS:
        raise InputError(None, f"unknown mount {mount!r} (use one of {', '.join(MOUNTS)})", "--mount")
    if orientation not in EULER_CONVENTIONS:
        raise InputError(None, f"unknown orientation {orientation!r} (use one of {', '.join(EULER_CONVENTIONS)})", "--orientation")
    if not src_dir.is_dir():
        raise InputError(src_dir, "folder does not exist")
    images = list_images(src_dir)
    if not images:
        raise InputError(src_dir, f"has no images ({', '.join(IMAGE_SUFFIXES)})")
    # 1. everything cheap first, so a bad file writes nothing
    pairs = read_image_poses(src_dir, images, poses, pose_pattern)
    first = _read_image(images[0])
    height, width = first.shape[:2]
    camera = read_intrinsics(intrinsics, width, height)
    T_hand_camera = read_hand_eye_yaml(Path(hand_eye_yaml))[0] if hand_eye_yaml is not None else np.eye(4)

    # 2. images into a temporary folder beside SESSION
    with new_session_folder(session_dir) as tmp:
        if not cv2.imwrite(str(tmp / NO_DEPTH), np.zeros((height, width), np.uint16)):
            raise OSError(f"cannot write {tmp / NO_DEPTH}")
        captures = []
        for k, pair in enumerate(pairs):
            rgb = _read_image(pair.image)
            if rgb.shape[:2] != (height, width):
                raise InputError(pair.image, f"is {rgb.shape[1]}x{rgb.shape[0]}, {images[0].name} is {width}x{height}")
            rel = f"color/{k:06d}.png"
            if not cv2.imwrite(str(tmp / rel), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
                raise OSError(f"cannot write {tmp / rel}")
            T = pair.T_base_hand
            captures.append(
                Capture(
                    id=k, station=0, time_s=pair.time_s, color=rel, depth=NO_DEPTH, hand_xyz_m=T[:3, 3].copy(),
                    hand_angles_rad=euler_from_matrix(T[:3, :3], orientation), T_base_hand=T,
                    extra={"source": f"{pair.image.name} {pair.source}"},
                )
            )
            if progress is not None:
                progress()
        session = Session(
            root=tmp, name=src_dir.name, camera=camera, arm_model="none", orientation=orientation, T_hand_camera=T_hand_camera,
            stations={0: Station(0, np.eye(4))}, captures=captures,
            extra_yaml={"calibration_target": target.to_yaml(), "mount": mount},
        )
        write_session(session, tmp)
        load_session(tmp)  # read back with the reader every other tool uses
    return load_session(session_dir)


def session_target(session: Session) -> BoardTarget | None:
    """The session's ``calibration_target``, or None."""
    from posegraph_map.boards.targets import target_from_yaml

    value = session.extra_yaml.get("calibration_target")
    return None if value is None else target_from_yaml(session.root / "session.yaml", value)


def session_mount(session: Session) -> Mount:
    mount = session.extra_yaml.get("mount", "eye-in-hand")
    if mount not in MOUNTS:
        raise InputError(session.root / "session.yaml", f"unknown mount {mount!r} (use one of {', '.join(MOUNTS)})", "mount")
    return mount
