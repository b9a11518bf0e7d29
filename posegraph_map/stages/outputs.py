"""What ``pipeline.run`` writes: the spec's files, the recording's results, the wall map."""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np

from posegraph_map.config import config_yaml
from posegraph_map.datatypes import IcpEdge
from posegraph_map.errors import InputError
from posegraph_map.geometry import invert, se3_log
from posegraph_map.session import Truth, cameras_csv_text, write_hand_eye_yaml


def qr_map_csv_text(landmarks) -> str:
    """qr_map.csv: text, centre (m), 1-sigma per axis (m), views, side length (m, empty when unknown)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["text", "x", "y", "z", "sigma_x", "sigma_y", "sigma_z", "views", "size"])
    for l in landmarks:
        sig = np.sqrt(np.clip(np.diag(l.cov_world), 0, None))
        size = "" if l.size_m is None or not np.isfinite(l.size_m) else f"{l.size_m:.5f}"
        w.writerow([l.text, *(f"{v:.6f}" for v in l.p_world), *(f"{v:.6f}" for v in sig), l.views, size])
    return buf.getvalue()


def write_outputs(result, folder: Path) -> None:
    """qr_map.csv, cameras.csv, hand_eye.yaml, map.ply, config.yaml and the exports of a ``RunResult`` into ``folder``."""
    import open3d as o3d

    from posegraph_map.exports import write_exports

    g = result.graph
    used = g.T_world_colour_camera()  # the spec's camera frame, the colour camera's (the map stays fused with the depth's)
    (folder / "qr_map.csv").write_text(qr_map_csv_text(g.landmarks))
    (folder / "cameras.csv").write_text(cameras_csv_text(used))
    write_hand_eye_yaml(
        folder / "hand_eye.yaml", g.T_hand_camera, g.cov_hand_eye,
        comment="refined T_hand_camera (camera optical frame in the hand frame), metres;\n"
        "covariance: 6x6, rotation first (rad^2, m^2), tangent space of this estimate (GTSAM Pose3).",
    )
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(result.map_points))
    if len(result.map_colors) == len(result.map_points):
        pcd.colors = o3d.utility.Vector3dVector(result.map_colors.astype(np.float64) / 255.0)
    if not o3d.io.write_point_cloud(str(folder / "map.ply"), pcd, write_ascii=False):
        raise OSError(f"could not write {folder / 'map.ply'}")
    (folder / "config.yaml").write_text(config_yaml(result.config))
    # cameras.tum (evo) and hand_eye.easy_handeye.yaml
    write_exports(folder, used, {c.id: c.time_s for c in result.session.captures}, g.T_hand_camera)


def record_results(result, recorder, truth: Truth | None) -> None:
    """Landmarks (beside the true centres when known), the map before / after, ICP edges, the optimizer's cost."""
    from posegraph_map.paper_method import merged_cloud

    g, cfg = result.graph, result.config
    if g.landmarks:
        truth_p = None
        if truth is not None:
            from posegraph_map.evaluation import MappedCode, match_codes

            codes = [MappedCode(l.text, l.p_world) for l in g.landmarks]
            matched = {id(c): t for c, t in match_codes(codes, truth.qr_codes)}
            truth_p = np.array([matched[id(c)].center_world if id(c) in matched else np.full(3, np.nan) for c in codes])
        recorder.log_landmarks(
            [l.key for l in g.landmarks], np.array([l.p_world for l in g.landmarks]),
            np.array([l.cov_world for l in g.landmarks]), truth_p,
        )
    nominal = {c.id: result.session.T_world_camera_nominal(c) for c in result.session.captures}
    recorder.log_map("before", *merged_cloud(result.front_end, nominal, cfg.output.display_points))
    n = len(result.map_points)
    if n > cfg.output.display_points:
        keep = np.sort(np.random.default_rng(0).choice(n, cfg.output.display_points, replace=False))
        recorder.log_map("after", result.map_points[keep], result.map_colors[keep])
    else:
        recorder.log_map("after", result.map_points, result.map_colors)
    if result.edges:
        segs = [(g.T_world_camera[e.i][:3, 3], g.T_world_camera[e.j][:3, 3]) for e in result.edges]
        res = np.array([_edge_whitened(e, g.T_world_camera) for e in result.edges])
        outl = {(o.get("i"), o.get("j")) for o in g.outliers if o.get("type") == "icp"}
        recorder.log_edges("icp", segs, res, np.array([(e.i, e.j) in outl for e in result.edges]))
    recorder.log_optimizer(list(g.cost_per_iteration), None)


def _edge_whitened(edge: IcpEdge, T: dict[int, np.ndarray]) -> float:
    r = se3_log(invert(edge.T_i_j) @ invert(T[edge.i]) @ T[edge.j])
    return float(np.sqrt(max(r @ edge.information @ r, 0.0)))


def write_wall_map(result, path: Path) -> None:
    """wall_map.png: the map seen from the cameras' mean position, with the codes labelled."""
    from posegraph_map.viz.wall_map import WallCode, WallMark, render_wall_map

    codes = [WallCode(l.text, l.p_world, l.size_m or 0.02) for l in result.graph.landmarks]
    viewpoint = np.mean([T[:3, 3] for T in result.graph.T_world_camera.values()], axis=0)
    marks = []
    links = getattr(result, "station_links", None)
    if links is not None:  # scan-plan advice: where a shared code would fix what a station pair leaves free
        marks = [WallMark(p.centre_world if p.centre_world is not None else _wall_point_between(result, p.a, p.b),
                          f"stations {p.a}-{p.b}: add a shared code") for p in links.pairs if p.advice]
    render_wall_map(result.map_points, result.map_colors, codes, path, viewpoint_world=viewpoint, marks=marks)


def _wall_point_between(result, a: int, b: int) -> np.ndarray:
    """The map point nearest (in plan) to the midpoint of two stations' bases, 0.3 m above it (advice marks)."""
    T = result.graph.T_world_base
    mid = 0.5 * (T[a][:3, 3] + T[b][:3, 3])
    pts = result.map_points
    if len(pts) == 0:
        return mid
    p = pts[int(np.argmin(np.linalg.norm(pts[:, :2] - mid[:2], axis=1)))].copy()
    p[2] = mid[2] + 0.3
    return p


def check_out_dir(out: Path, overwrite: bool) -> None:
    """Refuse an OUT that is a file, or holds anything but an earlier run's output (that only with ``overwrite``)."""
    if not out.exists():
        return
    if not out.is_dir():
        raise InputError(out, "exists and is not a folder")
    if any(out.iterdir()):
        if not overwrite:
            raise InputError(out, "already exists and is not empty; pass --overwrite to replace an earlier run's output")
        if not (out / "report.json").is_file():
            raise InputError(out, "is not an earlier posegraph-map output (no report.json); refusing to replace it")
