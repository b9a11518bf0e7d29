"""Per-capture flags and the run's warnings, each worded once, in the order the stages found them."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from posegraph_map.datatypes import QRObservation
from posegraph_map.geometry import invert, transform_points
from posegraph_map.session import Session
from posegraph_map.stages.arm_priors import ArmPriors


@dataclass(frozen=True)
class CaptureFlags:
    """What is wrong with single captures (id -> reasons, sorted by id), and every warning of the run."""

    flags: dict[int, list[str]]
    warnings: list[str]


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


def capture_flags(priors: ArmPriors, empty_depth: list[int], graph_warnings: list[str],
                  undecoded: dict[int, list[str]]) -> CaptureFlags:
    """The arm-model warning, the captures' own problems, the graph's warnings, the undecoded views."""
    warnings = [priors.model_warning] if priors.model_warning is not None else []
    flags: dict[int, list[str]] = {}
    for cid, (t_err, r_err) in priors.mismatched.items():
        flags.setdefault(cid, []).append(
            f"reported hand pose is {t_err * 1e3:.1f} mm / {np.degrees(r_err):.2f} deg from FK of its joints (FK used)"
        )
    for cid in empty_depth:
        flags.setdefault(cid, []).append("depth image is empty (QR bearings and arm prior only, no cloud)")
    for cid, why in sorted(flags.items()):
        warnings.append(f"capture {cid}: " + "; ".join(why))
    warnings.extend(graph_warnings)
    for cid, missed in undecoded.items():
        why = f"no QR code decoded although {', '.join(missed)} should be readable (blurred or occluded image?)"
        flags.setdefault(cid, []).append(why)
        warnings.append(f"capture {cid}: {why}")
    return CaptureFlags(dict(sorted(flags.items())), warnings)
