"""Shared fixtures.

``tiny_session`` is a factory that writes a small, valid session (spec version 1) with
synthetic PNG images into ``tmp_path`` and returns its folder::

    def test_something(tiny_session):
        root = tiny_session()                                   # 3 captures, 32x24, 1 station
        root = tiny_session("s2", n_captures=5, n_stations=2, with_joints=True, empty_depth_ids=(1,))
        root = tiny_session("csv_only", images=False, n_captures=1000)   # load with check_files=False
        session = load_session(root)

``build_tiny_session(root, ...)`` returns the same ``Session`` object without writing it
(change it, then ``write_session`` it yourself); ``write_tiny_images(session)`` writes its
images. All randomness is seeded.
"""

from __future__ import annotations

import os
from pathlib import Path

import posegraph_map  # noqa: F401  (before numpy: its one-BLAS-thread default, posegraph_map/__init__)

import numpy as np
import pytest

from posegraph_map.datatypes import CameraIntrinsics
from posegraph_map.geometry import T_from_xyz_euler, euler_from_matrix, make_T
from posegraph_map.session import Capture, Session, Station, read_hand_eye_yaml, write_session

CALIB_DIR = Path(__file__).resolve().parents[1] / "calib"
TINY_DEPTH_M = 0.8  # the synthetic wall's distance from the camera


def tiny_camera(width: int = 32, height: int = 24) -> CameraIntrinsics:
    """A D435-like pinhole scaled down (fx = 0.72 width, centred principal point)."""
    return CameraIntrinsics(width, height, 0.72 * width, 0.72 * width, (width - 1) / 2, (height - 1) / 2, (0.0,) * 5, 0.001)


def build_tiny_session(
    root: Path,
    n_captures: int = 3,
    width: int = 32,
    height: int = 24,
    n_stations: int = 1,
    with_joints: bool = False,
    orientation: str = "kinova-euler-xyz",
    seed: int = 0,
    name: str = "tiny",
) -> Session:
    """A valid Session object (nothing written). Station 0 is fixed; others 1.2 m apart, sigma 5 cm."""
    rng = np.random.default_rng(seed)
    T_hand_camera, _ = read_hand_eye_yaml(CALIB_DIR / "hand_eye_nominal.yaml")
    stations = {
        s: Station(s, make_T(t=[1.2 * s, 0.0, 0.0]), 0.0 if s == 0 else 0.05, 0.0 if s == 0 else 0.02) for s in range(n_stations)
    }
    arm = None
    if with_joints:
        from posegraph_map.kinematics import load_arm

        arm = load_arm("kinova-j2n6s300")
    captures = []
    for i in range(n_captures):
        joints = None
        if arm is not None:
            joints = rng.uniform(-np.pi, np.pi, 6)
            T = arm.forward(joints)  # the reported pose agrees with forward kinematics
            xyz, angles = T[:3, 3], euler_from_matrix(T[:3, :3], orientation)  # type: ignore[arg-type]
        else:
            xyz = np.array([0.4, -0.2, 0.5]) + rng.normal(0, 0.05, 3)
            angles = np.array([1.6, 1.1, 0.1]) + rng.normal(0, 0.1, 3)
        captures.append(
            Capture(
                id=i, station=i % n_stations, time_s=0.5 * i, color=f"color/{i:04d}.png", depth=f"depth/{i:04d}.png",
                hand_xyz_m=np.asarray(xyz, float), hand_angles_rad=np.asarray(angles, float),
                T_base_hand=T_from_xyz_euler(xyz, angles, orientation),  # type: ignore[arg-type]
                joints_rad=joints,
            )
        )
    return Session(
        root=Path(root), name=name, camera=tiny_camera(width, height), arm_model="kinova-j2n6s300", orientation=orientation,
        T_hand_camera=T_hand_camera, stations=stations, captures=captures,
    )


def tiny_images(camera: CameraIntrinsics, index: int, empty_depth: bool = False, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(RGB uint8 HxWx3, depth uint16 HxW) of a slightly tilted plane at about 0.8 m."""
    rng = np.random.default_rng(seed * 1000 + index)
    h, w = camera.height, camera.width
    rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    v, u = np.mgrid[0:h, 0:w]
    depth_m = TINY_DEPTH_M + 0.002 * (u - w / 2) + 0.001 * (v - h / 2) + 0.01 * index
    depth = np.zeros((h, w), np.uint16) if empty_depth else np.round(depth_m / camera.depth_scale).astype(np.uint16)
    return rgb, depth


def write_tiny_images(session: Session, empty_depth_ids: tuple[int, ...] = (), seed: int = 0) -> None:
    """Write every capture's colour and depth PNG under ``session.root``."""
    import cv2

    empty = set(empty_depth_ids)
    for c in session.captures:
        rgb, depth = tiny_images(session.camera, c.id, c.id in empty, seed)
        for rel, image in ((c.color, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)), (c.depth, depth)):
            path = session.root / rel
            path.parent.mkdir(parents=True, exist_ok=True)
            if not cv2.imwrite(str(path), image):
                raise OSError(f"cannot write {path}")


def make_tiny_session(root: Path, images: bool = True, empty_depth_ids: tuple[int, ...] = (), **kwargs) -> Path:
    """Write a tiny valid session into ``root`` (created); return ``root``."""
    session = build_tiny_session(root, **kwargs)
    if images:
        write_tiny_images(session, empty_depth_ids, kwargs.get("seed", 0))
    write_session(session, root)
    return Path(root)


@pytest.fixture
def tiny_session(tmp_path):
    """Factory: ``tiny_session(name="session", images=True, empty_depth_ids=(), **build_tiny_session kwargs) -> Path``."""

    def make(name: str = "session", images: bool = True, empty_depth_ids: tuple[int, ...] = (), **kwargs) -> Path:
        return make_tiny_session(tmp_path / name, images=images, empty_depth_ids=empty_depth_ids, **kwargs)

    return make


@pytest.fixture(autouse=True, scope="session")
def _private_cache_home(tmp_path_factory):
    """Every test (and every command a test starts) caches under a temporary XDG_CACHE_HOME, never ~/.cache."""
    old = os.environ.get("XDG_CACHE_HOME")
    os.environ["XDG_CACHE_HOME"] = str(tmp_path_factory.mktemp("xdg-cache"))
    yield
    if old is None:
        os.environ.pop("XDG_CACHE_HOME", None)
    else:
        os.environ["XDG_CACHE_HOME"] = old
