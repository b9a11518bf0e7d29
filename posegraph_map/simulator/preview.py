"""Small preview PNGs of a session (README material): a near image, a far image, a depth image."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from posegraph_map.session import load_session


def colourise_depth(depth_units: np.ndarray, depth_scale: float, max_m: float = 1.5) -> np.ndarray:
    """RGB uint8 turbo colour map of a depth image, black where there is no depth."""
    import cv2

    z = depth_units.astype(np.float32) * depth_scale
    scaled = np.clip(z / max_m * 255.0, 0, 255).astype(np.uint8)
    bgr = cv2.applyColorMap(scaled, cv2.COLORMAP_TURBO)
    bgr[depth_units == 0] = 0
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def write_previews(session_root: Path, out_dir: Path, prefix: str, width_px: int = 480, near_id: int | None = None, far_id: int | None = None) -> list[Path]:
    """Write PREFIX_near.png, PREFIX_far.png and PREFIX_depth.png (the far capture's depth), downscaled."""
    import cv2

    session = load_session(session_root)
    with open(Path(session_root) / "truth" / "joints.csv") as fh:
        kind = {int(r["id"]): r["kind"] for r in csv.DictReader(fh)}
    ids = [c.id for c in session.captures]
    near_id = near_id if near_id is not None else next(i for i in ids if kind[i] == "near")
    far_id = far_id if far_id is not None else next(i for i in ids if kind[i] == "far")
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    near = session.capture_by_id(near_id)
    far = session.capture_by_id(far_id)
    images = {
        "near": session.read_color(near),
        "far": session.read_color(far),
        "depth": colourise_depth(session.read_depth(far), session.camera.depth_scale),
    }
    for name, rgb in images.items():
        h = int(round(rgb.shape[0] * width_px / rgb.shape[1]))
        small = cv2.resize(rgb, (width_px, h), interpolation=cv2.INTER_AREA)
        if name != "depth":  # sensor noise does not compress: keep previews small
            small = (np.round(small / 4.0) * 4).clip(0, 255).astype(np.uint8)
        path = out_dir / f"{prefix}_{name}.png"
        cv2.imwrite(str(path), cv2.cvtColor(small, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 9])
        written.append(path)
    return written
