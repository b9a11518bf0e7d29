"""What limits multi-station mapping, against the truth: per station and per station-pair factor.

    posegraph-map simulate three_station /tmp/three --seed 0
    python -m benchmarks.station_diagnosis /tmp/three                      # as run does
    python -m benchmarks.station_diagnosis /tmp/three --no-icp-edges       # without the capture ICP edges
    python -m benchmarks.station_diagnosis /tmp/three --no-stations        # capture edges across stations instead
    python -m benchmarks.station_diagnosis /tmp/three --true-depth-scale   # the camera's true depth scale (truth/)
    python -m benchmarks.station_diagnosis /tmp/three --pair-information   # each pair's weak directions vs the true wall

Prints, in the identifiable frame (the fixed base's unobservable z rotation / shift removed):
every station's pose error in its own base axes (x along the wall, y into it, z up) beside its
reported sigma, and the median camera error within the station (camera in base) and in the
world; every pair factor's error along each of its eigen-directions beside the sigma it
claims, and its chi2 against its rank; the codes decoded from several stations with their
error and sigma; the QR RMSE of the codes of each set of stations; and the scale-free figures
(``evaluation.without_unobservable_scale``) with every station's mean camera error after that
fit, which shows what joins the stations badly once the common length scale is out (on `large`
seed 1: the chain's height). The front-end and the ICP
edges are cached in ``--cache`` (reruns solve only the graph). ``--true-depth-scale`` replaces
session.yaml's depth scale by the simulated camera's (``truth/sensor_errors.yaml``): a diagnosis
of what that common-mode error (which a scan cannot determine) costs the pair factors, never a
result of the method. ``--pair-information`` rebuilds the submaps from the final within-station
poses and gives, per pair factor at its estimate, what the true wall shape (``truth/wall.ply``)
puts in its two least constrained directions beside what was measured and the normal-noise
model the registration subtracts (``pair_information_rows``).
"""

from __future__ import annotations

import argparse
import pickle
from pathlib import Path

import numpy as np


def main(argv: list[str] | None = None) -> int:
    from posegraph_map import evaluation as ev
    from posegraph_map.config import PipelineConfig
    from posegraph_map.geometry import invert, make_T, se3_log, transform_points
    from posegraph_map.progress import Progress
    from posegraph_map.session import load_session, load_truth
    from posegraph_map.stages.arm_priors import arm_priors
    from posegraph_map.stages.front_end import run_front_end
    from posegraph_map.stages.graph import solve_graph
    from posegraph_map.stages.icp_edges import icp_edges

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("session", type=Path)
    ap.add_argument("--no-icp-edges", action="store_true", help="solve without the capture ICP edges")
    ap.add_argument("--no-stations", action="store_true", help="stations.enabled = false (capture edges across stations)")
    ap.add_argument("--cache", type=Path, default=Path("/tmp/posegraph-map-bench/station-diagnosis"))
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--pair-information", action="store_true",
                    help="per pair factor: the information the true wall shape gives in its weakest directions beside the "
                         "measured one and the normal-noise model's, and the submaps' normal errors (truth/wall.ply)")
    ap.add_argument("--true-depth-scale", action="store_true",
                    help="diagnosis: use the simulated camera's true depth scale (truth/sensor_errors.yaml)")
    args = ap.parse_args(argv)

    session, truth = load_session(args.session), load_truth(args.session)
    cache_name = args.session.resolve().name
    if args.true_depth_scale:
        session = with_true_depth_scale(session, args.session)
        cache_name += "-true-depth-scale"
        print(f"diagnosis: depth scale {session.camera.depth_scale:.7g} m per unit (truth/sensor_errors.yaml)")
    data = PipelineConfig(workers=args.workers).model_dump()
    data["stations"]["enabled"] = not args.no_stations
    cfg = PipelineConfig.model_validate(data)
    progress = Progress()
    cache = args.cache / f"{cache_name}.pkl"
    priors = arm_priors(session, cfg)
    if cache.is_file():
        front, edges = pickle.loads(cache.read_bytes())
    else:
        front = run_front_end(session, cfg, progress, None)
        edges = icp_edges(session, front, priors, cfg, progress, None).edges
        cache.parent.mkdir(parents=True, exist_ok=True)
        cache.write_bytes(pickle.dumps((front, edges)))
    if args.no_icp_edges:
        edges = []
    g_solved = solve_graph(session, front, priors, edges, cfg, progress)
    g = g_solved.graph

    codes = [ev.MappedCode(lm.text, lm.p_world, lm.cov_world) for lm in g.landmarks]
    fixed = next(st for st in session.stations.values() if st.fixed)
    gz = ev.without_base_z_gauge(codes, truth.qr_codes, g.T_world_camera, truth.T_world_camera, fixed.T_world_base)
    E = make_T(ev.Rz(np.radians(gz["removed_rotation_about_base_z_deg"])), [0.0, 0.0, gz["removed_shift_along_base_z_mm"] * 1e-3])
    G = fixed.T_world_base @ E @ invert(fixed.T_world_base)  # world-frame gauge; E is the same in base coordinates
    T_true = {k: st.T_world_base for k, st in truth.stations.items()}
    station_of = {c.id: c.station for c in session.captures}
    np.set_printoptions(precision=2, suppress=True, linewidth=160)
    print(f"identifiable: QR RMSE {gz['qr_rmse_mm']:.2f} mm, camera median {gz['camera_position_median_mm']:.2f} mm")
    print_scale_free(codes, truth, g.T_world_camera, fixed.T_world_base, station_of)
    print_station_nees(g, truth, codes, fixed.T_world_base, gz)
    print("station: error rotation mrad (base x, y, z), translation mm | sigma | camera median mm in base, in world")
    for sid in sorted(g.T_world_base):
        T_est = G @ g.T_world_base[sid] @ invert(E)
        xi = se3_log(invert(T_true[sid]) @ T_est)
        sig = np.sqrt(np.clip(np.diag(g.cov_world_base[sid]), 0, None))
        in_base, in_world = [], []
        for cid, T in g.T_world_camera.items():
            if station_of[cid] != sid:
                continue
            in_base.append(np.linalg.norm((invert(T_est) @ G @ T)[:3, 3] - (invert(T_true[sid]) @ truth.T_world_camera[cid])[:3, 3]))
            in_world.append(np.linalg.norm((G @ T)[:3, 3] - truth.T_world_camera[cid][:3, 3]))
        print(f"  {sid}: {xi[:3] * 1e3} {xi[3:] * 1e3} | {sig[:3] * 1e3} {sig[3:] * 1e3} | "
              f"{np.median(in_base) * 1e3:.1f} {np.median(in_world) * 1e3:.1f}")
    links = g_solved.station_links
    if links is not None:
        scale = 1.0 / (1.0 + ev.without_unobservable_scale(codes, truth.qr_codes, g.T_world_camera, truth.T_world_camera,
                                                          fixed.T_world_base)["removed_scale_percent"] / 100.0)
        print("pair factors: error along each eigen-direction (rotation first) vs its claimed sigma (mm, mrad); "
              "'scale-free' = the relative translation with the common scale removed")
        totals = np.zeros(3)
        for e in links.edges:
            xi = se3_log(invert(invert(T_true[e.a]) @ T_true[e.b]) @ E @ e.T_a_b @ invert(E))
            xs = pair_error_scale_free(T_true[e.a], T_true[e.b], e.T_a_b, E, scale)
            chi, chi_sf = float(xi @ e.information @ xi), float(xs @ e.information @ xs)
            totals += [chi, chi_sf, e.rank]
            print(f"  {e.a}-{e.b}: rank {e.rank}, fitness {e.fitness:.2f}, RMSE {e.inlier_rmse_m * 1e3:.1f} mm, global "
                  f"{e.global_registration}, chi2 {chi:.1f} (scale-free {chi_sf:.1f}); error {xi[:3] * 1e3} {xi[3:] * 1e3}")
            vals, vecs = np.linalg.eigh(e.information)
            for lam, v in zip(vals, vecs.T):
                if lam > 1e-9:
                    print(f"      direction {v} sigma {1e3 / np.sqrt(lam):.2f} error {float(v @ xi) * 1e3:.2f} "
                          f"(scale-free {float(v @ xs) * 1e3:.2f})")
        if totals[2]:
            print(f"  all pair factors: chi2 per rank {totals[0] / totals[2]:.2f} (scale-free {totals[1] / totals[2]:.2f}; "
                  f"1 = honest) over rank {totals[2]:.0f}")
        if args.pair_information:
            print_pair_information(session, front, g, links, truth, T_true, E, config=cfg)
        for p in links.pairs:
            print(f"  pair {p.a}-{p.b}: {p.overlap_m2:.2f} m^2, rank {p.geometry_rank}, shared {p.shared_codes}, "
                  f"undetermined {p.undetermined}")
    truth_of = {q.text: q for q in truth.qr_codes}
    by_stations: dict[tuple, list[float]] = {}
    print("codes decoded from several stations: error mm (world) | sigma mm")
    for lm in g.landmarks:
        if lm.text not in truth_of:
            continue
        st = tuple(sorted({station_of[c] for c in lm.capture_ids}))
        err = transform_points(G, lm.p_world) - truth_of[lm.text].center_world
        by_stations.setdefault(st, []).append(float(np.linalg.norm(err)))
        if len(st) > 1:
            sig = np.sqrt(np.clip(np.diag(lm.cov_world), 0, None)) if lm.cov_world is not None else np.full(3, np.nan)
            print(f"  {lm.text} {list(st)}: {err * 1e3} | {sig * 1e3}")
    for st, errs in sorted(by_stations.items()):
        print(f"codes of stations {list(st)}: {len(errs)}, RMSE {np.sqrt(np.mean(np.square(errs))) * 1e3:.1f} mm")
    return 0


def pair_error_scale_free(T_world_a_true: np.ndarray, T_world_b_true: np.ndarray, T_a_b: np.ndarray, E: np.ndarray,
                          scale: float) -> np.ndarray:
    """A pair factor's error (tangent of T_a_b, rotation first) in the identifiable frame (``E`` the base-z gauge
    removed, as for the stations) after the common length scale is removed too: the relative translation times
    ``scale`` (``evaluation.BaseSimilarity`` scales every position about the fixed base, so a relative one by the
    same factor; the rotation is unchanged)."""
    from posegraph_map.geometry import invert, se3_log

    T = E @ np.asarray(T_a_b, float) @ invert(E)
    T[:3, 3] *= scale
    return se3_log(invert(invert(T_world_a_true) @ T_world_b_true) @ T)


def scale_free_station_errors(T_est: dict, T_true: dict, T_world_base_fixed: np.ndarray, station_of: dict) -> tuple:
    """The scale-free fit (``evaluation.fit_base_similarity`` with the scale) and, per station, the mean camera
    position error after it (mm, fixed base axes: x, y horizontal, z up): {station: (mean xyz, count)}."""
    from posegraph_map.evaluation import Rz, fit_base_similarity
    from posegraph_map.geometry import invert, transform_points

    ids = sorted(set(T_est) & set(T_true))
    to_base = invert(T_world_base_fixed)
    C = transform_points(to_base, np.array([T_est[i][:3, 3] for i in ids]))
    Ct = transform_points(to_base, np.array([T_true[i][:3, 3] for i in ids]))
    fit = fit_base_similarity(C, Ct, True)
    E = (fit.scale * C @ Rz(fit.rotation_rad).T + np.array([0.0, 0.0, fit.shift_m]) - Ct) * 1e3  # BaseSimilarity's map
    st = np.array([station_of[i] for i in ids])
    return fit, {int(k): (E[st == k].mean(axis=0), int(np.sum(st == k))) for k in sorted(set(st.tolist()))}


def print_scale_free(codes, truth, T_est: dict, T_world_base_fixed: np.ndarray, station_of: dict) -> None:
    """The scale-free figures (``evaluation.without_unobservable_scale``) and what is left per station."""
    from posegraph_map import evaluation as ev

    sf = ev.without_unobservable_scale(codes, truth.qr_codes, T_est, truth.T_world_camera, T_world_base_fixed)
    fit, per_station = scale_free_station_errors(T_est, truth.T_world_camera, T_world_base_fixed, station_of)
    print(f"scale-free: QR RMSE {sf['qr_rmse_mm']:.2f} mm, camera median {sf['camera_position_median_mm']:.2f} mm "
          f"(map {fit.removed_scale_percent:+.3f} % too large)")
    print("  mean camera error after the scale, per station (mm, fixed base axes x, y, z):")
    for k, (m, n) in per_station.items():
        print(f"    {k}: {m[0]:+6.1f} {m[1]:+6.1f} {m[2]:+6.1f}  ({n} cameras)")


def print_station_nees(g, truth, codes, T_world_base_fixed: np.ndarray, gz: dict) -> None:
    """Every moving station's NEES against its reported covariance (``evaluation.station_accuracy``; 6 = honest), in
    the identifiable frame and in the scale-free one (with the scale-free frame's covariances), as report.json has."""
    from posegraph_map import evaluation as ev

    T_true = {k: st.T_world_base for k, st in truth.stations.items()}
    a = ev.station_accuracy(g.T_world_base, g.cov_world_base, T_true, T_world_base_fixed,
                            gz["removed_rotation_about_base_z_deg"], gz["removed_shift_along_base_z_mm"])
    sf = ev.without_unobservable_scale(codes, truth.qr_codes, g.T_world_camera, truth.T_world_camera, T_world_base_fixed)
    cov = g.scale_free.cov_world_base if getattr(g, "scale_free", None) is not None else g.cov_world_base
    b = ev.station_accuracy(g.T_world_base, cov, T_true, T_world_base_fixed, sf["removed_rotation_about_base_z_deg"],
                            sf["removed_shift_along_base_z_mm"], removed_scale_percent=sf["removed_scale_percent"])
    if a and b:
        per_station = ", ".join(f"{k}: {v['nees']:.0f}" for k, v in b["per_station"].items())
        print(f"station NEES mean (6 = honest): identifiable {a['nees_mean']:.1f}, scale-free {b['nees_mean']:.1f} "
              f"(scale-free per station {per_station})")


def true_wall_normals(wall_ply: Path, points_world: np.ndarray) -> np.ndarray:
    """Unit normals (N x 3, world) of the true wall mesh's faces nearest to ``points_world``."""
    import open3d as o3d

    mesh = o3d.t.io.read_triangle_mesh(str(wall_ply))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(mesh)
    ans = scene.compute_closest_points(o3d.core.Tensor(np.asarray(points_world, np.float32)))
    n = ans["primitive_normals"].numpy().astype(np.float64)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def pair_information_rows(sub_a, sub_b, T_a_b: np.ndarray, T_world_a_true: np.ndarray, wall_ply: Path, config) -> dict:
    """What one station pair's registration sees against the truth, at ``T_a_b`` (the factor's estimate).

    The overlap cropped and matched as the pair registration's final step does (crop margin, final gate, normal
    agreement, Huber weights); each match's true wall normal (``T_world_a_true``: base a of the estimate in the world
    of the truth); the submaps' normal errors; and, in the directions the true wall shape constrains least (the
    vertical shift left out), the information that shape gives (the measured points with the true normals) beside the
    information measured and the normal-noise model subtracted from it (``calibrated_noise_information``).
    """
    from scipy.spatial import cKDTree

    from posegraph_map.backend.stations import overlap_plane
    from posegraph_map.clouds.config import CloudConfig
    from posegraph_map.clouds.information import (
        calibrated_noise_information, debiased_edge_information, point_to_plane_jacobians, scale_matrix,
    )
    from posegraph_map.geometry import invert, transform_points

    cfg, reg = config.stations, CloudConfig().registration

    def crop(points: np.ndarray, near: np.ndarray) -> np.ndarray:
        d, _ = cKDTree(near).query(points, k=1, distance_upper_bound=cfg.crop_margin_m)
        return np.isfinite(d)

    Pa, Na = sub_a.cloud.points.astype(np.float64), sub_a.cloud.normals.astype(np.float64)
    Pb, Nb = sub_b.cloud.points.astype(np.float64), sub_b.cloud.normals.astype(np.float64)
    keep_b = crop(Pb, transform_points(invert(T_a_b), Pa))
    Pb, Nb = Pb[keep_b], Nb[keep_b]
    keep_a = crop(Pa, transform_points(T_a_b, Pb))
    Pa, Na = Pa[keep_a], Na[keep_a]
    dist, idx = cKDTree(Pa).query(transform_points(T_a_b, Pb), k=1, distance_upper_bound=cfg.icp_end_gate_m)
    ok = np.isfinite(dist)
    p, q, n_i = Pb[ok], Pa[idx[ok]], Na[idx[ok]]
    n_j = Nb[ok] @ T_a_b[:3, :3].T
    agree = np.abs(np.einsum("ij,ij->i", n_i, n_j)) > np.cos(reg.max_normal_angle_rad)
    p, q, n_i, n_j = p[agree], q[agree], n_i[agree], n_j[agree]
    r = np.abs(np.einsum("ij,ij->i", n_i, transform_points(T_a_b, p) - q))
    w = np.where(r <= reg.huber_m, 1.0, reg.huber_m / np.maximum(r, 1e-12))

    n_true = true_wall_normals(wall_ply, transform_points(T_world_a_true, q)) @ T_world_a_true[:3, :3]
    n_true *= np.sign(np.einsum("ij,ij->i", n_true, n_i))[:, None]
    dominant = np.median(n_true, axis=0)
    dominant /= np.linalg.norm(dominant)
    curved = np.degrees(np.arccos(np.clip(n_true @ dominant, -1, 1))) > 2.0

    def angle_deg(n):
        return np.degrees(np.arccos(np.clip(np.abs(np.einsum("ij,ij->i", n, n_true)), -1, 1)))

    # the measured information's whitening (residual sigma, correlated-noise factor) and length, as the pair factor's
    edge = debiased_edge_information(T_a_b, p, q, n_i, n_j @ T_a_b[:3, :3], CloudConfig().information, cfg.submap_voxel_m, w)
    scale = 1.0 / edge.sigma_residual_m**2 / edge.sample_factor
    J = point_to_plane_jacobians(T_a_b, p, n_i)
    H = (J * w[:, None]).T @ J
    bias = calibrated_noise_information(H, T_a_b, p, n_i, n_j, w) * scale
    J_geo = point_to_plane_jacobians(T_a_b, p, n_true)
    H_geo = (J_geo * w[:, None]).T @ J_geo * scale
    H = H * scale
    D = scale_matrix(edge.truncated.length_m)
    B = np.eye(6)[:, :5]  # every direction but the vertical shift (base z), which no vertical wall constrains
    vals, vecs = np.linalg.eigh(B.T @ D @ H_geo @ D @ B)
    weakest = []
    for lam, v in list(zip(vals, (B @ vecs).T))[:2]:
        weakest.append((v, float(lam), float(v @ D @ H @ D @ v), float(v @ D @ bias @ D @ v)))
    return {"matches": len(p), "curved_fraction": float(curved.mean()), "normal_error_a_deg": float(np.median(angle_deg(n_i))),
            "normal_error_b_deg": float(np.median(angle_deg(n_j))),
            "normal_error_a_curved_deg": float(np.median(angle_deg(n_i)[curved])) if curved.any() else float("nan"),
            "normal_error_b_curved_deg": float(np.median(angle_deg(n_j)[curved])) if curved.any() else float("nan"),
            "plane_rms_b_crop_mm": overlap_plane(Pb)[2] * 1e3, "plane_rms_matches_mm": overlap_plane(q)[2] * 1e3,
            "weakest": weakest}


def print_pair_information(session, front, g, links, truth, T_true: dict, E: np.ndarray, config) -> None:
    """``pair_information_rows`` for every pair factor, on submaps rebuilt from the final within-station poses."""
    from posegraph_map.backend.depth_scale import sensor_world_poses
    from posegraph_map.backend.stations import station_submaps

    station_of = {c.id: c.station for c in session.captures}
    clouds = {cid: fe.cloud for cid, fe in front.items() if fe.cloud is not None}
    subs = station_submaps(clouds, sensor_world_poses(g.T_world_camera, g.depth_scale),
                           sensor_world_poses(g.T_world_base, g.depth_scale), station_of, config.stations)
    print("pair information against the true wall (at each factor's estimate; information in its scaled tangent):")
    for e in links.edges:
        r = pair_information_rows(subs[e.a], subs[e.b], e.T_a_b, T_true[e.a] @ E, truth.wall_ply, config)
        print(f"  {e.a}-{e.b}: {r['matches']} matches, {r['curved_fraction'] * 100:.0f} % on curved wall; overlap plane RMS "
              f"{r['plane_rms_b_crop_mm']:.1f} mm (b's crop) / {r['plane_rms_matches_mm']:.1f} mm (matches); normal error "
              f"median a {r['normal_error_a_deg']:.2f} deg, b {r['normal_error_b_deg']:.2f} deg (on the curved matches "
              f"{r['normal_error_a_curved_deg']:.2f} / {r['normal_error_b_curved_deg']:.2f})")
        for v, geo, measured, noise in r["weakest"]:
            print(f"      direction {v}: true shape {geo:.3g}, measured {measured:.3g}, noise model {noise:.3g}")


def with_true_depth_scale(session, folder: Path):
    """The session with its camera's depth scale replaced by the simulated one (``as_built.depth_scale``)."""
    import dataclasses

    import yaml

    errors = yaml.safe_load((folder / "truth" / "sensor_errors.yaml").read_text())
    camera = dataclasses.replace(session.camera, depth_scale=float(errors["as_built"]["depth_scale"]))
    return dataclasses.replace(session, camera=camera)


if __name__ == "__main__":
    raise SystemExit(main())
