"""Camera intrinsics files: ViSP's camera XML, OpenCV's FileStorage YAML, ROS camera_info YAML.

Every reader returns ``CameraIntrinsics`` (OpenCV pixel-centre convention, distortion as
OpenCV's k1 k2 p1 p2 k3) and raises ``InputError`` naming the file and key.

ViSP's ``perspectiveProjWithDistortion`` model maps an undistorted normalised point to
pixels as ``u = u0 + px x (1 + kud r^2)``: that is OpenCV's k1 = kud with the other
coefficients zero. (``kdu``, the inverse mapping, is not needed.)
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import yaml

from posegraph_map.datatypes import CameraIntrinsics
from posegraph_map.errors import InputError


def read_intrinsics(path: str | Path, width: int | None = None, height: int | None = None, depth_scale_m: float = 0.001) -> CameraIntrinsics:
    """Read ViSP XML (``.xml``) or OpenCV / ROS YAML; ``width``/``height`` fill a file that lacks them."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "intrinsics file does not exist")
    if path.suffix.lower() == ".xml":
        cam = _visp_xml(path)
    else:
        cam = _yaml(path)
    w = cam.get("width") or width
    h = cam.get("height") or height
    if not w or not h:
        raise InputError(path, "gives no image size and none was supplied", "image_width")
    if width and height and (w, h) != (width, height):
        raise InputError(path, f"is for {w}x{h} images, the images are {width}x{height}", "image_width")
    dist = tuple(float(d) for d in cam.get("distortion", (0.0,) * 5))
    for key in ("fx", "fy", "cx", "cy"):
        value = cam.get(key)
        if value is None or not math.isfinite(value):
            raise InputError(path, f"missing or not a number: {value!r}", key)
    if cam["fx"] <= 0 or cam["fy"] <= 0:
        raise InputError(path, f"focal lengths must be positive, got fx {cam['fx']}, fy {cam['fy']}", "fx")
    return CameraIntrinsics(int(w), int(h), cam["fx"], cam["fy"], cam["cx"], cam["cy"], dist, depth_scale_m)  # type: ignore[arg-type]


def _float(path: Path, key: str, text: str | None) -> float:
    try:
        return float(text)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise InputError(path, f"{text!r} is not a number", key) from None


def _visp_xml(path: Path) -> dict:
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as err:
        raise InputError(path, f"is not valid XML ({err})") from None
    camera = root.find("camera")
    if camera is None:
        raise InputError(path, "has no <camera> element (not a ViSP camera file?)", "camera")
    models = camera.findall("model")
    if not models:
        raise InputError(path, "has no <model> element", "camera/model")
    # prefer the model with distortion when both are given (ViSP writes both after a calibration)
    model = next((m for m in models if (m.findtext("type") or "").strip() == "perspectiveProjWithDistortion"), models[0])
    out = {
        "fx": _float(path, "px", model.findtext("px")), "fy": _float(path, "py", model.findtext("py")),
        "cx": _float(path, "u0", model.findtext("u0")), "cy": _float(path, "v0", model.findtext("v0")),
    }
    if model.findtext("kud") is not None:
        out["distortion"] = (_float(path, "kud", model.findtext("kud")), 0.0, 0.0, 0.0, 0.0)
    for key, tag in (("width", "image_width"), ("height", "image_height")):
        if camera.findtext(tag) is not None:
            out[key] = int(_float(path, tag, camera.findtext(tag)))
    return out


def _distortion(path: Path, key: str, values) -> tuple:
    d = [float(v) for v in np.asarray(values, dtype=float).reshape(-1)]
    if len(d) > 5 and any(abs(v) > 0 for v in d[5:]):
        raise InputError(path, f"{len(d)} distortion coefficients with non-zero k4..: only k1 k2 p1 p2 k3 are supported", key)
    return tuple((d + [0.0] * 5)[:5])


def _yaml(path: Path) -> dict:
    text = path.read_text(errors="replace")
    if text.lstrip().startswith("%YAML:1.0") or "!!opencv-matrix" in text:
        return _opencv_filestorage(path)
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as err:
        raise InputError(path, f"is not valid YAML ({str(err).splitlines()[0]})") from None
    if not isinstance(data, dict):
        raise InputError(path, "is not a mapping of intrinsics")
    K = None
    for key in ("camera_matrix", "K", "cameraMatrix", "k"):
        if key in data:
            K = data[key]["data"] if isinstance(data[key], dict) else data[key]
            kname = key
            break
    if K is None:
        raise InputError(path, "has no camera_matrix (or K) entry", "camera_matrix")
    try:
        K = np.asarray(K, dtype=float).reshape(3, 3)
    except ValueError:
        raise InputError(path, "must hold 9 numbers (a 3x3 matrix)", kname) from None
    out = {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2]}
    for key in ("distortion_coefficients", "D", "dist_coeffs", "distCoeffs", "d"):
        if key in data:
            value = data[key]["data"] if isinstance(data[key], dict) else data[key]
            out["distortion"] = _distortion(path, key, value)
            break
    for key, names in (("width", ("image_width", "width")), ("height", ("image_height", "height"))):
        for name in names:
            if name in data:
                out[key] = int(data[name])
                break
    return out


def _opencv_filestorage(path: Path) -> dict:
    import cv2

    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    try:
        K = None
        for key in ("camera_matrix", "K", "cameraMatrix"):
            node = fs.getNode(key)
            if not node.empty():
                K = node.mat()
                break
        if K is None or K.shape != (3, 3):
            raise InputError(path, "has no 3x3 camera_matrix (or K)", "camera_matrix")
        out = {"fx": float(K[0, 0]), "fy": float(K[1, 1]), "cx": float(K[0, 2]), "cy": float(K[1, 2])}
        for key in ("distortion_coefficients", "D", "dist_coeffs", "distCoeffs"):
            node = fs.getNode(key)
            if not node.empty():
                out["distortion"] = _distortion(path, key, node.mat())
                break
        for key, name in (("width", "image_width"), ("height", "image_height")):
            node = fs.getNode(name)
            if not node.empty():
                out[key] = int(node.real())
        return out
    finally:
        fs.release()
