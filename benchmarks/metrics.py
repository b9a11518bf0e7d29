"""One scoring function for every method: the project's evaluation module, nothing else."""

from __future__ import annotations

import numpy as np

from posegraph_map import evaluation as ev
from posegraph_map.session import Truth

from benchmarks.baselines import MethodOutcome


def evaluate(outcome: MethodOutcome, truth: Truth, session=None, held: "ev.HeldHandEye | None" = None) -> dict:
    """Flat row of figures (mm, deg, s) for one method; NaN where a method has no answer.

    With the ``session``, also the figures no method can beat: after removing the fixed base's
    unobservable z rotation and shift (``gauge_free_*``), and the hand-eye error against the
    identifiable hand-eye (``identifiable_hand_eye_*``), and with the common length scale no scan
    separates removed as well (``scale_free_*``, ``removed_scale_percent``); see ``posegraph_map.evaluation``.
    ``held``: the hand-eye directions the estimator held because the motion cannot determine them
    (``evaluation.HeldHandEye``, the same for every method), removed in those frames too.
    """
    nan = float("nan")
    row: dict = {"method": outcome.name, "family": outcome.family, "seconds": outcome.seconds, "error": outcome.error}
    qr = ev.qr_accuracy(outcome.codes, truth.qr_codes)
    row.update(
        qr_rmse_mm=qr.get("rmse_mm", nan), qr_median_mm=qr.get("median_mm", nan), qr_max_mm=qr.get("max_mm", nan),
        codes_found=qr.get("codes_found", 0), codes_true=qr.get("codes_true", len(truth.qr_codes)),
        codes_reported=qr.get("codes_reported", 0),
    )
    if outcome.T_hand_camera is not None:
        he = ev.pose_accuracy(outcome.T_hand_camera, truth.T_hand_camera)
        row.update(hand_eye_mm=he["translation_mm"], hand_eye_deg=he["rotation_deg"])
    else:
        row.update(hand_eye_mm=nan, hand_eye_deg=nan)
    cams = ev.camera_accuracy(outcome.T_world_camera, truth.T_world_camera) if outcome.T_world_camera else {}
    row.update(
        camera_position_median_mm=cams.get("position_median_mm", nan), camera_position_max_mm=cams.get("position_max_mm", nan),
        camera_rotation_median_deg=cams.get("rotation_median_deg", nan), camera_rotation_max_deg=cams.get("rotation_max_deg", nan),
    )
    has_wall = truth.wall_ply.is_file()
    m = ev.map_accuracy(outcome.map_points, truth.wall_ply) if has_wall and len(outcome.map_points) else {}
    row.update(map_median_mm=m.get("median_mm", nan), map_p95_mm=m.get("p95_mm", nan), map_points=m.get("points", 0))
    if outcome.merged_points is outcome.map_points:
        row.update(merged_median_mm=row["map_median_mm"], merged_p95_mm=row["map_p95_mm"])
    else:
        mm = ev.map_accuracy(outcome.merged_points, truth.wall_ply) if has_wall and len(outcome.merged_points) else {}
        row.update(merged_median_mm=mm.get("median_mm", nan), merged_p95_mm=mm.get("p95_mm", nan))
    extra = {}
    if session is not None:
        X = outcome.T_hand_camera if outcome.T_hand_camera is not None else session.T_hand_camera
        extra = ev.identifiable_accuracy(session, truth, outcome.codes, outcome.T_world_camera, X, outcome.map_points,
                                         held=held)
    g, he = extra.get("without_unobservable_base_z", {}), extra.get("hand_eye_identifiable", {})
    row.update(gauge_free_qr_rmse_mm=g.get("qr_rmse_mm", nan), gauge_free_camera_median_mm=g.get("camera_position_median_mm", nan),
               gauge_free_map_p95_mm=g.get("map_p95_mm", nan),
               # NaN where the held directions cover the translation: not scored (``translation``: "held: not scored")
               identifiable_hand_eye_mm=_number(he.get("translation_mm", nan)),
               identifiable_hand_eye_deg=he.get("rotation_deg", nan),
               held_hand_eye=_held_label(held) if he.get("held") else "",
               gauge_free_wall_within_10mm=g.get("map_wall_within_10mm_fraction", nan),
               gauge_rotation_deg=g.get("removed_rotation_about_base_z_deg", nan),
               gauge_shift_mm=g.get("removed_shift_along_base_z_mm", nan),
               gauge_free_removed_held_translation_mm=_norm_mm(g.get("removed_held_hand_eye_translation_mm")))
    sf = extra.get("without_unobservable_scale", {})
    row.update(scale_free_qr_rmse_mm=sf.get("qr_rmse_mm", nan), scale_free_camera_median_mm=sf.get("camera_position_median_mm", nan),
               scale_free_map_p95_mm=sf.get("map_p95_mm", nan),
               scale_free_wall_within_10mm=sf.get("map_wall_within_10mm_fraction", nan),
               removed_scale_percent=sf.get("removed_scale_percent", nan),
               scale_free_removed_held_translation_mm=_norm_mm(sf.get("removed_held_hand_eye_translation_mm")))
    row["detail"] = outcome.detail
    return row


def _number(v) -> float:
    return float("nan") if v is None else float(v)


def _norm_mm(v) -> float:
    """The norm of the held hand-eye translation a frame removed (mm), NaN when it removed none."""
    return float(np.linalg.norm(v)) if v is not None else float("nan")


def _held_label(held: "ev.HeldHandEye") -> str:
    """Short name of the held hand-eye directions: "translation" when they span every translation, else a count."""
    if held.holds_translation and len(held.names) == 3:
        return "translation"
    return f"{len(held.names)} direction" + ("s" if len(held.names) > 1 else "")


def ratio(a: float, b: float) -> float:
    """a / b, NaN when either is missing or b is 0."""
    if not (np.isfinite(a) and np.isfinite(b)) or b == 0:
        return float("nan")
    return float(a / b)
