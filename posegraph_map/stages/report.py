"""report.json: counts, stage timings, residuals, warnings, and accuracy against truth when known.

With ``truth/`` the paper's method (``paper_method``) is scored beside posegraph-map; every
headline figure X then has its ``paper_method_X`` counterpart in ``report["truth"]``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from posegraph_map.geometry import angle_between_rad, invert
from posegraph_map.session import Truth
from posegraph_map.stages.front_end import cache_summary

PAPER_PREFIX = "paper_method_"
"""Prefix of the paper method's figures in ``report["truth"]`` (the summary table reads it)."""


def build_report(result, truth: Truth | None) -> dict:
    """The whole report of a ``RunResult`` (``truth``: the session's, or None)."""
    g = result.graph
    s = result.session
    d_he = invert(s.T_hand_camera) @ g.T_hand_camera
    sig = np.sqrt(np.clip(np.diag(g.cov_hand_eye), 0, None))
    front = result.front_end
    outlier_counts = _count(o.get("type", "?") for o in g.outliers)
    residuals = {k: {**v, "outliers": outlier_counts.get(k, 0)} for k, v in g.residuals.items()}
    capture_flags = {str(k): v for k, v in result.capture_flags.items()}
    report = {
        "session": s.name,
        "captures": {"total": len(s.captures), "used": len(g.T_world_camera),
                     "with_depth": sum(fe.cloud is not None for fe in front.values())},
        "stations": len(s.stations),
        "hand_pose_source": result.arm_priors.source,
        "arm_calibration": result.arm_calibration,
        "camera_model": _camera_model(g.camera_model),
        "depth_scale": _depth_scale(getattr(g, "depth_scale", None), s.camera.depth_scale),
        "sensor_consider": g.sensor_consider or None,
        "identifiable_frame": identifiable_summary(g.identifiable),
        "codes_relocated_from_other_views": result.relocated_codes,
        "capture_flags": capture_flags,
        "codes": {
            "found": len(g.landmarks),
            "observations": sum(len(fe.observations) for fe in front.values()),
            "bearing_only": sum(o.bearing_only for fe in front.values() for o in fe.observations),
            "by_decoder": _count(o.decoder for fe in front.values() for o in fe.observations),
            "rejected": {str(cid): fe.qr_rejected for cid, fe in front.items() if fe.qr_rejected},
        },
        "icp": {"pairs_tried": result.icp_pairs_tried, "edges_kept": len(result.edges),
                "rank_histogram": _count(e.rank for e in result.edges)},
        "hand_eye": {
            "change_translation_mm": float(np.linalg.norm(d_he[:3, 3]) * 1e3),
            "change_rotation_deg": float(np.degrees(angle_between_rad(np.eye(3), d_he[:3, :3]))),
            "sigma_translation_mm": float(np.linalg.norm(sig[3:]) * 1e3),
            "sigma_rotation_deg": float(np.degrees(np.linalg.norm(sig[:3]))),
            "sigma_rotation_deg_xyz": [float(v) for v in np.degrees(sig[:3])],
            "sigma_translation_mm_xyz": [float(v) for v in sig[3:] * 1e3],
            "observability": g.hand_eye_observability,
        },
        "residuals": residuals,
        "outliers": g.outliers,
        "flagged_captures": sorted(set(g.flagged_captures) | {int(k) for k in capture_flags}),
        "optimizer": {"cost_per_iteration": [float(c) for c in g.cost_per_iteration], "variance": g.variance},
        "map_points": int(len(result.map_points)),
        "timings_s": {k: float(v) for k, v in result.timings.items() if k.endswith("_s") and k != "total_s"},
        "total_s": float(result.timings.get("total_s", 0.0)),
        "front_end_per_capture_s": {
            k: _stats(fe.timings[k] for fe in front.values()) for k in ("read_s", "qr_s", "cloud_s")
        },
        "cache": cache_summary(result.config, front),
        "warnings": result.warnings,
        "station_links": result.station_links.as_report() if result.station_links is not None else None,
        "advice": result.station_links.advice if result.station_links is not None else [],
    }
    if truth is not None and result.config.output.evaluate_truth:
        report["accuracy"] = accuracy(result, truth)
        report["truth"] = truth_summary(report["accuracy"])
    return report


def identifiable_summary(frame) -> dict | None:
    """The sigmas with the unobservable hand-eye directions held (``backend.identifiable``), or None when none is."""
    if frame is None:
        return None

    def mm(cov: np.ndarray) -> list[float]:
        return [float(v) for v in np.sqrt(np.clip(np.diag(cov), 0, None)) * 1e3]

    return {
        "held_fixed": list(frame.directions),
        "why": "the data cannot tell these hand-eye directions (kept at the nominal): they move the whole map rigidly. "
               "These sigmas are relative to that shift; the codes' sigmas in qr_map.csv carry its prior.",
        "code_sigma_mm_xyz": {key: mm(cov) for key, cov in frame.cov_landmarks.items()},
        "camera_position_sigma_mm_median_camera_axes": [float(v) for v in np.median(
            [mm(c[3:, 3:]) for c in frame.cov_world_camera.values()], axis=0)] if frame.cov_world_camera else None,
    }


METHODS = ("posegraph_map", "paper_method")


@dataclass(frozen=True)
class _MethodScore:
    """One method's figures against the truth (the paper's method computed here too): a task of its own, as the two
    methods' scores do not depend on each other (the wall read once by the caller; each process builds its own Open3D
    scene of it: a forked task does not share the scene)."""

    result: object  # pipeline.RunResult
    truth: Truth
    wall: object = None  # evaluation.WallMesh read once by the caller (None: no wall truth)
    held: object = None  # evaluation.HeldHandEye: the hand-eye directions the graph held (None: none), from the caller

    def __call__(self, key: str) -> dict:
        from posegraph_map import evaluation as ev
        from posegraph_map.paper_method import merged_cloud, paper_method

        result, truth = self.result, self.truth
        g, s = result.graph, result.session
        if key == "posegraph_map":
            codes = _mapped_codes(g)
            # the truth's cameras are the colour camera's, as hand_eye.yaml is
            T, X, pts = g.T_world_colour_camera(), g.T_hand_camera, result.map_points
        else:
            paper = paper_method(s, result.front_end)
            codes = [ev.MappedCode(text, p) for text, p in paper.qr_centres.items()]
            T, X = paper.T_world_camera, s.T_hand_camera
            pts = merged_cloud(result.front_end, paper.T_world_camera, 200_000)[0]
        wall = self.wall.truth() if self.wall is not None else None  # the scene: once per process
        held = self.held  # the hand-eye directions this motion cannot determine: removed for both methods alike
        return {
            "qr": ev.qr_accuracy(codes, truth.qr_codes),
            "hand_eye": ev.pose_accuracy(X, truth.T_hand_camera),
            "cameras": ev.camera_accuracy(T, truth.T_world_camera),
            "map": ev.map_accuracy(pts, wall) if wall is not None else {},
            **ev.identifiable_accuracy(s, truth, codes, T, X, pts, wall, held),
        }


def _read_wall(truth: Truth):
    from posegraph_map import evaluation as ev

    return ev.WallMesh.read(truth.wall_ply) if truth.wall_ply.is_file() else None


def _mapped_codes(graph) -> list:
    from posegraph_map import evaluation as ev

    return [ev.MappedCode(l.text, l.p_world, l.cov_world, l.key) for l in graph.landmarks]


def accuracy(result, truth: Truth) -> dict:
    """posegraph-map and the paper's method against the truth, side by side (the two methods scored at once, on two
    forked processes when ``config.workers`` allows: the same figures)."""
    from posegraph_map import evaluation as ev
    from posegraph_map.executors import default_local_executor

    g, s = result.graph, result.session
    ours_codes = _mapped_codes(g)
    # not forked beside a Ray driver (its client threads are no state to copy into a child)
    executor = default_local_executor(min(len(METHODS), result.config.workers), min_parallel=len(METHODS))
    # the wall PLY read and sampled once, here (the forked tasks share it copy-on-write); its scene built once per
    # process: once serially (workers 1, or beside Ray), once in each of the two forked tasks
    wall = _read_wall(truth)
    # the hand-eye directions the graph held, once for both methods' identifiable frames (None: none)
    held = ev.HeldHandEye.from_graph(g)
    out = dict(zip(METHODS, executor.map(_MethodScore(result, truth, wall, held), METHODS, chunksize=1)))
    # and in report.json, to rebuild that frame from the run
    out["posegraph_map"]["held_hand_eye_frame"] = held.as_json() if held is not None else None
    out["posegraph_map"]["sigma_consistency"] = graph_sigma_consistency(s, truth, ours_codes, g)
    stations_T = {"posegraph_map": (g.T_world_base, g.cov_world_base),
                  "paper_method": ({sid: st.T_world_base for sid, st in s.stations.items()},
                                   {sid: np.diag([st.sigma_rotation_rad**2] * 3 + [st.sigma_translation_m**2] * 3)
                                    for sid, st in s.stations.items()})}
    for key, (T_base, cov_base) in stations_T.items():
        out[key].update(station_accuracy(s, truth, out[key], T_base, cov_base))
    sf = getattr(g, "scale_free", None)
    stations_T["posegraph_map"] = (g.T_world_base, {**g.cov_world_base, **(sf.cov_world_base if sf is not None else {})})
    for key, (T_base, cov_base) in stations_T.items():
        free = station_accuracy(s, truth, out[key], T_base, cov_base, scale_free=True)
        if free:
            out[key]["stations_without_unobservable_scale"] = free["stations"]
    return out


def graph_sigma_consistency(session, truth: Truth, codes, graph) -> dict:
    """``evaluation.sigma_consistency`` of a solved graph, its cameras compared as the colour camera (the truth's
    cameras are the colour camera's, as hand_eye.yaml is) with the covariances of every frame turned to match."""
    from posegraph_map import evaluation as ev

    g = graph
    return ev.sigma_consistency(
        session, truth, codes, g.T_world_colour_camera(), g.cov_world_colour_camera(), g.T_world_base, g.cov_world_base,
        g.T_hand_camera, g.cov_hand_eye, identifiable=colour_camera_frame(g.identifiable, g),
        scale_free=colour_camera_frame(getattr(g, "scale_free", None), g),
    )


def colour_camera_frame(frame, graph):
    """An ``IdentifiableFrame`` / ``ScaleFreeFrame`` (or None) with its camera covariances and responses turned into the
    colour camera's tangent (``colour_frame.colour_camera_covariance``), as the camera poses compared are the colour's."""
    from dataclasses import replace

    from posegraph_map.backend import colour_frame as cf

    if frame is None:
        return None
    D = getattr(graph, "T_depth_colour", np.eye(4))
    terms = getattr(frame, "colour_camera_terms", None)  # with each camera's cross terms with the registration
    changes = {"cov_world_camera": terms.covariances(frame.cov_world_camera, D) if terms is not None else
               cf.colour_camera_covariances(frame.cov_world_camera, D, graph.cov_depth_colour_rad2)}
    if hasattr(frame, "response_cameras"):
        changes["response_cameras"] = cf.colour_camera_responses(frame.response_cameras, D)
    return replace(frame, **changes)


def station_accuracy(session, truth: Truth, accuracy_of_method: dict, T_world_base: dict, cov_world_base: dict,
                     scale_free: bool = False) -> dict:
    """``{"stations": ...}``: station errors and NEES in the identifiable frame (several stations only), else {};
    ``scale_free``: in the frame of ``without_unobservable_scale`` (the common length scale removed too)."""
    from posegraph_map import evaluation as ev

    fixed = next((st for st in session.stations.values() if st.fixed), None)
    if fixed is None or len(session.stations) < 2 or not truth.stations:
        return {}
    g = accuracy_of_method.get("without_unobservable_scale" if scale_free else "without_unobservable_base_z") or {}
    if scale_free and not g:
        return {}
    return {"stations": ev.station_accuracy(
        T_world_base, cov_world_base, {sid: st.T_world_base for sid, st in truth.stations.items()}, fixed.T_world_base,
        g.get("removed_rotation_about_base_z_deg", 0.0), g.get("removed_shift_along_base_z_mm", 0.0),
        **({"removed_scale_percent": g.get("removed_scale_percent", 0.0)} if scale_free else {}),
    )}


def truth_summary(accuracy: dict) -> dict:
    """The headline figures, each followed by the paper method's (``paper_method_`` prefix), for the summary table."""
    out: dict = {}
    for prefix, key in (("", "posegraph_map"), (PAPER_PREFIX, "paper_method")):
        a = accuracy[key]
        q, he, cam, m = a["qr"], a["hand_eye"], a["cameras"], a.get("map", {})
        out[f"{prefix}qr_error_mm"] = {k: q.get(f"{k}_mm") for k in ("median", "rmse", "max") if f"{k}_mm" in q}
        out[f"{prefix}qr_codes_found"] = q.get("codes_found")
        out[f"{prefix}hand_eye_translation_error_mm"] = he["translation_mm"]
        out[f"{prefix}hand_eye_rotation_error_deg"] = he["rotation_deg"]
        out[f"{prefix}camera_position_error_mm"] = {k: cam.get(f"position_{k}_mm") for k in ("median", "max")}
        out[f"{prefix}camera_rotation_error_deg"] = {k: cam.get(f"rotation_{k}_deg") for k in ("median", "max")}
        if m.get("points"):
            out[f"{prefix}map_to_wall_error_mm"] = {"median": m["median_mm"], "p95": m["p95_mm"]}
        g, hi = a.get("without_unobservable_base_z") or {}, a.get("hand_eye_identifiable") or {}
        # what the data could have fixed (README, "Accuracy on the simulator")
        if "qr_rmse_mm" in g:
            out[f"{prefix}qr_gauge_free_error_mm"] = {"rms": g["qr_rmse_mm"]}
        if "camera_position_median_mm" in g:
            out[f"{prefix}camera_gauge_free_error_mm"] = {"median": g["camera_position_median_mm"]}
        if "map_p95_mm" in g:
            out[f"{prefix}map_gauge_free_error_mm"] = {"p95": g["map_p95_mm"]}
        sf = a.get("without_unobservable_scale") or {}
        # the same with the common length scale no scan separates removed (README, "The scale-free frame")
        if "qr_rmse_mm" in sf:
            out[f"{prefix}qr_scale_free_error_mm"] = {"rms": sf["qr_rmse_mm"]}
            out[f"{prefix}camera_scale_free_error_mm"] = {"median": sf["camera_position_median_mm"]}
        if "map_p95_mm" in sf:
            out[f"{prefix}map_scale_free_error_mm"] = {"median": sf["map_median_mm"], "p95": sf["map_p95_mm"]}
            out[f"{prefix}map_scale_free_within_10mm_fraction"] = sf["map_wall_within_10mm_fraction"]
        if "removed_scale_percent" in sf:
            out[f"{prefix}scale_removed_percent"] = sf["removed_scale_percent"]
        if hi:
            out[f"{prefix}hand_eye_identifiable_translation_error_mm"] = hi["translation_mm"]
            out[f"{prefix}hand_eye_identifiable_rotation_error_deg"] = hi["rotation_deg"]
    # order: each metric followed by the paper method's
    return {k: out[k] for name in [k for k in out if not k.startswith(PAPER_PREFIX)] for k in (name, PAPER_PREFIX + name)}


def json_default(o):
    """``json.dumps(default=...)`` for numpy arrays and scalars and paths."""
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _count(values) -> dict[str, int]:
    out: dict[str, int] = {}
    for v in values:
        out[str(v)] = out.get(str(v), 0) + 1
    return out


def _stats(values) -> dict:
    v = np.asarray(list(values), dtype=float)
    if v.size == 0:
        return {"count": 0}
    return {"count": int(v.size), "median": float(np.median(v)), "max": float(np.max(v))}


def _depth_scale(ds: dict | None, stated_m: float) -> dict | None:
    """The estimated depth scale (backend/depth_scale.py): error, sigma, prior sigma, corrected metres per unit."""
    if not ds:
        return None
    return {"depth_scale_error": ds["depth_scale_error"], "sigma": ds["sigma"], "prior_sigma": ds["prior_sigma"],
            "determined_by_data": ds["determined"], "stated_m_per_unit": stated_m,
            "estimated_m_per_unit": stated_m / ds["lambda"], "scaled_about_m": ds["origin_m"],
            # the common length scale (depth camera and arm together) no scan separates: its posterior / prior sigma
            "common_scale": ds.get("common_scale")}


def _camera_model(cm: dict) -> dict | None:
    """The QR points' camera-model correction: value, posterior and prior sigma of each parameter."""
    if not cm:
        return None
    sig = np.sqrt(np.clip(np.diag(cm["cov"]), 0, None))
    return {n: {"value": float(v), "sigma": float(s_), "prior_sigma": float(p), "determined_by_data": bool(s_ <= 0.5 * p)}
            for n, v, s_, p in zip(cm["names"], cm["values"], sig, cm["prior_sigma"])}
