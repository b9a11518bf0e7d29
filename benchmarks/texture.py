"""Texture on flat overlaps: does the paint fix what the geometry leaves free? ``python -m benchmarks.texture``.

    python -m benchmarks.texture                                   # /tmp/sim3/large_flat, large, large_s1 + real frames
    python -m benchmarks.texture --sessions /tmp/sim3/large_flat --no-real
    python -m benchmarks.texture --update BENCHMARKS.md            # also replace the texture section
    python -m benchmarks.texture --sessions /tmp/sim3/large --no-real --save-rows a.json   # then --add-rows a.json

Simulated sessions: every capture's cloud is prepared as ``run`` prepares it (the pipeline's
CloudConfig: 1 cm blocks with mean colour). The within-station camera poses are the TRUE ones
perturbed by seeded noise (``--within-noise-mm`` / ``--within-noise-deg``, default 1 mm /
0.05 deg: about what the within-station solve leaves), the stations start at session.yaml's
nominal poses (the crawler prior's real error), so this measures the pair step alone, not the
whole pipeline. Per station pair the project's geometric registration
(``backend.stations.register_stations``) runs first, then the texture step
(``backend.stations.add_texture``); the printed errors are the true residual of T_a_b in the
free directions, in the overlap's plane (du along the wall, dv vertical in mm, roll about the
normal in mrad): before (geometry only) and after (geometry + texture), the claimed sigma, and
accepted / refused with the reason.

Real data (``../shared/data/slambook2_rgbd_5frames``: 5 real 640x480 RGB-D frames with reference
poses of undocumented accuracy): for each consecutive frame pair the largest plane the two frames
share is cut out (RANSAC), the reference T_i_j is perturbed in that plane by a planted
slide / shift / roll, and the texture step alone must take it back; the residual against the
reference is printed.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

from benchmarks.markdown import replace_section

REPO = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("POSEGRAPH_MAP_SHARED_DATA", REPO.parent / "shared" / "data"))
SLAMBOOK = DATA / "slambook2_rgbd_5frames"
BEGIN, END = "<!-- texture:begin -->", "<!-- texture:end -->"
DEFAULT_SESSIONS = "/tmp/sim3/large_flat,/tmp/sim3/large,/tmp/sim3/large_s1"


def _clouds(session, cache: Path | None = None) -> dict:
    """Every capture's cloud as ``run`` prepares it; ``cache``: a pickle of them kept between benchmark runs."""
    import pickle

    from posegraph_map.clouds.prepare import prepare_cloud
    from posegraph_map.config import PipelineConfig

    if cache is not None and cache.is_file():
        return pickle.loads(cache.read_bytes())
    cfg = PipelineConfig().clouds
    out = {}
    for c in session.captures:
        color, depth = session.decode_images(c, *session.read_image_bytes(c))
        if np.count_nonzero(depth) == 0:
            continue
        cloud = prepare_cloud(depth, session.camera, color, cfg)
        if len(cloud):
            out[c.id] = cloud
    if cache is not None:
        cache.parent.mkdir(parents=True, exist_ok=True)
        cache.write_bytes(pickle.dumps(out))
    return out


def _perturb(T: np.ndarray, rng: np.random.Generator, sigma_m: float, sigma_rad: float) -> np.ndarray:
    from posegraph_map.geometry import se3_exp

    return T @ se3_exp(np.r_[rng.normal(0, sigma_rad, 3), rng.normal(0, sigma_m, 3)])


def planar_error(plane, T_est: np.ndarray, T_true: np.ndarray) -> np.ndarray:
    """(du m, dv m, droll rad) of T_est against T_true, as b's points are moved in base a's overlap plane."""
    from posegraph_map.backend.texture import planar_from_transform
    from posegraph_map.geometry import invert

    return planar_from_transform(plane, T_est @ invert(T_true))


def colored_icp(shading_a, shading_b, T_a_b: np.ndarray, voxel_m: float = 0.01) -> np.ndarray:
    """Open3D's coloured ICP (Park et al. 2017) of b's shared shading onto a's from T_a_b; returns its T_a_b.

    Grey per point is each capture's luma over its median (the same gain normalisation), so
    exposure differences do not pull; the overlap is cropped to 3 cm of the other station.
    """
    import open3d as o3d
    from scipy.spatial import cKDTree

    from posegraph_map.geometry import transform_points

    pa, ga = shading_a
    pb, gb = shading_b
    pb_a = transform_points(T_a_b, pb)
    da, _ = cKDTree(pb_a).query(pa, k=1, distance_upper_bound=0.03)
    db, _ = cKDTree(pa).query(pb_a, k=1, distance_upper_bound=0.03)

    def cloud(P, g):
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
        c = np.clip(0.5 * g, 0, 1)
        pc.colors = o3d.utility.Vector3dVector(np.repeat(c[:, None], 3, axis=1))
        pc = pc.voxel_down_sample(voxel_m)
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=4 * voxel_m, max_nn=30))
        return pc

    ka, kb = np.isfinite(da), np.isfinite(db)
    if ka.sum() < 100 or kb.sum() < 100:
        return T_a_b
    src, tgt = cloud(pb[kb], gb[kb]), cloud(pa[ka], ga[ka])
    reg = o3d.pipelines.registration
    res = reg.registration_colored_icp(src, tgt, 2 * voxel_m, T_a_b, reg.TransformationEstimationForColoredICP(),
                                       reg.ICPConvergenceCriteria(relative_fitness=1e-6, relative_rmse=1e-6, max_iteration=50))
    return np.asarray(res.transformation).copy()


def measure_session(folder: Path, seed: int, noise_mm: float, noise_deg: float, cache_dir: Path | None = None) -> list[dict]:
    from posegraph_map.backend.stations import StationPairsConfig, add_texture, register_stations, station_submaps
    from posegraph_map.backend.texture import TextureConfig, WallPlane, station_shading
    from posegraph_map.geometry import invert, transform_points
    from posegraph_map.session import load_session, load_truth

    session, truth = load_session(folder), load_truth(folder)
    import hashlib

    key = hashlib.sha1(str(folder.resolve()).encode()).hexdigest()[:10]
    clouds = _clouds(session, None if cache_dir is None else cache_dir / f"{folder.name}-{key}.pkl")
    rng = np.random.default_rng(seed)
    station_of = {c.id: c.station for c in session.captures}
    T_nominal = {sid: st.T_world_base for sid, st in session.stations.items()}
    T_true = {sid: st.T_world_base for sid, st in truth.stations.items()}
    T_world_camera = {}
    for cid in clouds:
        s = station_of[cid]
        T_base_cam = invert(T_true[s]) @ truth.T_world_camera[cid]
        T_world_camera[cid] = T_nominal[s] @ _perturb(T_base_cam, rng, noise_mm * 1e-3, np.radians(noise_deg))
    cfg = StationPairsConfig()
    submaps = station_submaps(clouds, T_world_camera, T_nominal, station_of, cfg)
    t = time.perf_counter()
    edges, _ = register_stations(submaps, T_nominal, cfg)
    t_geo = time.perf_counter() - t
    t = time.perf_counter()
    tex_edges, reports = add_texture(edges, clouds, T_world_camera, T_nominal, station_of,
                                     TextureConfig(enabled=True))
    t_tex = time.perf_counter() - t
    by_pair = {tuple(r["stations"]): r for r in reports}
    rows = []
    for e, et in zip(edges, tex_edges):
        T_ab_true = invert(T_true[e.a]) @ T_true[e.b]
        # the overlap's plane in base a, from the submaps (for the error's axes only)
        pa = submaps[e.a].cloud.points.astype(np.float64)
        pb = transform_points(e.T_a_b, submaps[e.b].cloud.points.astype(np.float64))
        from scipy.spatial import cKDTree

        d, _ = cKDTree(pb).query(pa, k=1, distance_upper_bound=0.03)
        plane = WallPlane.fit(pa[np.isfinite(d)]) if np.isfinite(d).sum() > 10 else None
        T_ab_nom = invert(T_nominal[e.a]) @ T_nominal[e.b]
        rep = by_pair.get((e.a, e.b))
        row = {"session": folder.name, "pair": f"{e.a}-{e.b}", "geometry_rank": e.rank, "rank_after": et.rank,
               "texture": "full rank by geometry" if rep is None else (("accepted" if rep["accepted"] else "refused: ") +
                                                                     ("" if rep["accepted"] else rep["reason"])),
               "correlation": None if rep is None else rep["correlation"],
               "sigma": None if rep is None else rep["sigma_mm_mm_mrad"]}
        if plane is not None:
            row["prior"] = (planar_error(plane, T_ab_nom, T_ab_true) * 1e3).tolist()
            row["before"] = (planar_error(plane, e.T_a_b, T_ab_true) * 1e3).tolist()
            row["after"] = (planar_error(plane, et.T_a_b, T_ab_true) * 1e3).tolist()
            if e.rank < 6:
                def shade(sid):
                    Tbw = invert(T_nominal[sid])
                    return station_shading(clouds, {c: Tbw @ T_world_camera[c] for c in clouds if station_of[c] == sid})

                row["colored_icp"] = (planar_error(plane, colored_icp(shade(e.a), shade(e.b), e.T_a_b), T_ab_true) * 1e3).tolist()
        rows.append(row)
    for r in rows:
        r["seconds"] = {"geometry_s": round(t_geo, 1), "texture_s": round(t_tex, 1)}
    return rows


# --------------------------------------------------------------------------- real frames


def _slambook_frame(k: int):
    import cv2

    from posegraph_map.clouds.prepare import prepare_cloud
    from posegraph_map.config import PipelineConfig
    from posegraph_map.datatypes import CameraIntrinsics

    K = CameraIntrinsics(width=640, height=480, fx=518.0, fy=519.0, cx=325.5, cy=253.5)
    color = cv2.cvtColor(cv2.imread(str(SLAMBOOK / "color" / f"{k}.png")), cv2.COLOR_BGR2RGB)
    depth = cv2.imread(str(SLAMBOOK / "depth" / f"{k}.pgm"), cv2.IMREAD_UNCHANGED)
    cfg = PipelineConfig().clouds
    # the pipeline's 1 cm blocks, without its 6000-point cap (a 640x480 frame at 2 m covers ~5 m^2)
    cloud = prepare_cloud(depth, K, color, cfg.prepare.model_copy(update={"max_points": 200_000}))
    return cloud


def _slambook_poses() -> list[np.ndarray]:
    from posegraph_map.geometry import T_from_xyz_quat

    rows = [list(map(float, line.split())) for line in (SLAMBOOK / "pose.txt").read_text().split("\n") if line.strip()]
    return [T_from_xyz_quat(np.array(r[:3]), np.array(r[3:7])) for r in rows]  # T_world_camera, quaternion x y z w


def shared_plane(points_i: np.ndarray, points_j_in_i: np.ndarray, seed: int = 0, tol_m: float = 0.01):
    """Indices (into i, into j) of the largest plane the two clouds share (RANSAC on i's shared points)."""
    from scipy.spatial import cKDTree

    d, _ = cKDTree(points_j_in_i).query(points_i, k=1, distance_upper_bound=0.02)
    shared = np.flatnonzero(np.isfinite(d))
    if len(shared) < 100:
        return None
    rng = np.random.default_rng(seed)
    P = points_i[shared]
    best = None
    for _ in range(300):
        s = P[rng.choice(len(P), 3, replace=False)]
        n = np.cross(s[1] - s[0], s[2] - s[0])
        if np.linalg.norm(n) < 1e-9:
            continue
        n /= np.linalg.norm(n)
        inl = np.abs((P - s[0]) @ n) < tol_m
        if best is None or inl.sum() > best[0].sum():
            best = (inl, n, s[0])
    inl, n, p0 = best
    keep_i = shared[inl]
    dj = np.abs((points_j_in_i - p0) @ n) < tol_m
    dd, _ = cKDTree(points_i[keep_i]).query(points_j_in_i, k=1, distance_upper_bound=0.02)
    keep_j = np.flatnonzero(dj & np.isfinite(dd))
    return keep_i, keep_j, n


PLANTED = ((0.02, -0.012, float(np.radians(1.0))), (-0.01, 0.01, float(np.radians(-0.6))), (0.0, 0.0, 0.0))


def measure_real(planted=PLANTED) -> list[dict]:
    """Per consecutive frame pair and planted start: the texture step's residual against the reference pose."""
    from posegraph_map.backend.texture import (TextureConfig, WallPlane, capture_grey, planar_from_transform,
                                               planar_to_transform, tangent_from_planar, texture_pair)
    from posegraph_map.geometry import invert, se3_exp, transform_points

    if not (SLAMBOOK / "pose.txt").is_file():
        return []
    poses = _slambook_poses()
    frames = {k: _slambook_frame(k) for k in range(1, 6)}
    rows = []
    for i in range(1, 5):
        j = i + 1
        T_i_j = invert(poses[i - 1]) @ poses[j - 1]
        ci, cj = frames[i], frames[j]
        pi, pj = ci.points.astype(np.float64), cj.points.astype(np.float64)
        sel = shared_plane(pi, transform_points(T_i_j, pj))
        if sel is None or len(sel[0]) < 300 or len(sel[1]) < 300:
            n = 0 if sel is None else min(len(sel[0]), len(sel[1]))
            rows.append({"pair": f"{i}-{j}", "texture": f"no shared plane of 300 points ({n})", "plane_points": n})
            continue
        ki, kj, _ = sel
        # the shading in each camera frame (one capture each: its own gain taken out)
        sh_i = (pi[ki], capture_grey(ci.colors[ki]))
        sh_j = (pj[kj], capture_grey(cj.colors[kj]))
        plane = WallPlane.fit(np.concatenate([pi[ki], transform_points(T_i_j, pj[kj])]), up=np.array([0.0, -1.0, 0.0]))
        free = np.column_stack([tangent_from_planar(plane, T_i_j, e) for e in np.eye(3)])
        for start in planted:
            T_start = planar_to_transform(plane, np.array(start)) @ T_i_j
            pair = texture_pair(sh_i, sh_j, T_start, free, TextureConfig(enabled=True), max_plane_rms_m=0.01)
            T_after = T_start @ se3_exp(pair.xi)
            r = pair.alignment
            # the same alignment with every check off: where the paint alone would have put it
            lenient = TextureConfig(enabled=True, min_correlation=0.05, max_patch_disagreement_m=1.0,
                                    max_forward_backward_m=1.0, max_sigma_m=1.0)
            loose = texture_pair(sh_i, sh_j, T_start, free, lenient, max_plane_rms_m=0.01)
            rows.append({
                "unchecked": (planar_from_transform(plane, T_start @ se3_exp(loose.xi) @ invert(T_i_j)) * 1e3).tolist(),
                "unchecked_patch_mm": round(loose.alignment.patch_disagreement_m * 1e3, 1),
                "pair": f"{i}-{j}", "plane_points": int(min(len(ki), len(kj))),
                "before": (planar_from_transform(plane, T_start @ invert(T_i_j)) * 1e3).tolist(),
                "after": (planar_from_transform(plane, T_after @ invert(T_i_j)) * 1e3).tolist(),
                "texture": "accepted" if r.accepted else f"refused: {r.reason}",
                "sigma": [None if not np.isfinite(s) else round(float(s) * 1e3, 2) for s in r.sigmas],
                "correlation": round(r.correlation, 3),
            })
    return rows


# --------------------------------------------------------------------------- output


def _fmt3(v) -> str:
    if v is None:
        return "-"
    return " / ".join("-" if x is None else f"{x:.1f}" for x in v)


def summary(rows: list[dict]) -> list[str]:
    """One line per session: accepted / refused, better / worse in the free directions, errors beyond 3 claimed sigma."""
    out = []
    for name in dict.fromkeys(r["session"] for r in rows):
        rs = [r for r in rows if r["session"] == name and r["texture"] != "full rank by geometry"]
        acc = [r for r in rs if r["texture"] == "accepted"]
        worse, better, beyond = 0, 0, 0
        for r in acc:
            b, a = np.abs(r["before"]), np.abs(r["after"])
            for k, s in enumerate(r["sigma"]):
                if s is None:
                    continue
                worse += a[k] > b[k] + 1.0
                better += a[k] < b[k] - 1.0
                beyond += a[k] > 3 * s
        out.append(f"- `{name}`: {len(rs)} pairs with free directions, texture accepted on {len(acc)}, refused on "
                   f"{len(rs) - len(acc)}; in the directions it claimed: {better} better, {worse} worse (by > 1 mm or "
                   f"1 mrad), {beyond} with the true error beyond 3 claimed sigma.")
    return out


def section(sim_rows: list[dict], real_rows: list[dict], args) -> str:
    lines = [BEGIN, "## Texture on flat overlaps", "",
             f"Generated by `python -m benchmarks.texture` ({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}). "
             "Per station pair: the true residual of T_a_b in the overlap's plane, du along the wall / dv vertical (mm) / "
             "roll about the normal (mrad): at the crawler prior (session.yaml), after the geometric submap registration "
             "(before texture) and after the texture step; the texture's claimed sigma in the same units (- = not "
             f"constrained). Within-station poses: true + {args.within_noise_mm} mm / {args.within_noise_deg} deg noise "
             "(seeded), so this is the pair step alone. The last column: Open3D's coloured ICP (Park et al. 2017) on the "
             "same gain-normalised shading, from the geometric estimate, for comparison (not used by the pipeline).", "",
             "| session | pair | geometry rank | prior error | before texture | after texture | claimed sigma | ECC correlation | texture | open3d coloured ICP from 'before' |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in sim_rows:
        lines.append(f"| `{r['session']}` | {r['pair']} | {r['geometry_rank']} -> {r['rank_after']} | {_fmt3(r.get('prior'))} | "
                     f"{_fmt3(r.get('before'))} | {_fmt3(r.get('after'))} | {_fmt3(r.get('sigma'))} | "
                     f"{'-' if r.get('correlation') is None else r['correlation']} | {r['texture']} | {_fmt3(r.get('colored_icp'))} |")
    lines += [""] + summary(sim_rows)
    if real_rows:
        lines += ["", "Real frames (`../shared/data/slambook2_rgbd_5frames`, 640x480, reference poses of undocumented "
                  "accuracy): the largest shared plane of each consecutive pair (RANSAC, 1 cm), the reference T_i_j moved in "
                  "that plane by a planted error; residual against the reference after the texture step (du / dv mm / "
                  "roll mrad). Clouds: the pipeline's 1 cm blocks without its 6000-point cap.", "",
                  "| frames | plane points | planted | after texture | claimed sigma | ECC correlation | texture | checks off: after | checks off: patch disagreement mm |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for r in real_rows:
            lines.append(f"| {r['pair']} | {r.get('plane_points')} | {_fmt3(r.get('before'))} | {_fmt3(r.get('after'))} | "
                         f"{_fmt3(r.get('sigma'))} | {r.get('correlation', '-')} | {r['texture']} | {_fmt3(r.get('unchecked'))} | "
                         f"{r.get('unchecked_patch_mm', '-')} |")
    lines += ["", END]
    return "\n".join(lines)


def write_section(md: Path, text_section: str) -> None:
    replace_section(md, text_section, BEGIN, END)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sessions", default=DEFAULT_SESSIONS, help=f"comma-separated session folders (default {DEFAULT_SESSIONS})")
    p.add_argument("--no-real", action="store_true", help="skip the real frames")
    p.add_argument("--within-noise-mm", type=float, default=1.0)
    p.add_argument("--within-noise-deg", type=float, default=0.05)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--cloud-cache", type=Path, default=None, help="keep the prepared clouds here between runs")
    p.add_argument("--save-rows", type=Path, default=None, help="also write the measured rows as JSON")
    p.add_argument("--add-rows", default="", help="comma-separated JSON files of --save-rows to put in the table too")
    p.add_argument("--update", type=Path, default=None, help="replace the texture section of this markdown file")
    args = p.parse_args(argv)
    sim_rows = []
    for s in [x for x in args.sessions.split(",") if x]:
        folder = Path(s)
        if not (folder / "session.yaml").is_file():
            print(f"{folder}: no session, skipped")
            continue
        sim_rows += measure_session(folder, args.seed, args.within_noise_mm, args.within_noise_deg, args.cloud_cache)
    real_rows = [] if args.no_real else measure_real()
    if args.save_rows is not None:
        args.save_rows.write_text(json.dumps({"sim": sim_rows, "real": real_rows}))
    for f in [x for x in args.add_rows.split(",") if x]:
        saved = json.loads(Path(f).read_text())
        sim_rows += saved["sim"]
        real_rows += saved["real"]
    text = section(sim_rows, real_rows, args)
    print(text)
    if args.update is not None:
        write_section(args.update, text)


if __name__ == "__main__":
    main()
