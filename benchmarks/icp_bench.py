"""ICP engines side by side on wall pairs and the 3DMatch demo pair; pool vs threads.

    .venv/bin/python -m benchmarks.icp_bench              # all, ~1-2 min on 2 cores
    .venv/bin/python -m benchmarks.icp_bench --pairs 10   # quicker

For each synthetic pair (D435 640x480 at 0.6-1.0 m, seeded noise, arm-prior guess = truth
perturbed by 1 cm / 1 deg) it reports per engine: milliseconds per pair, the error in
the directions the geometry constrains (the range of this package's information at the
truth) and the slide in the unconstrained ones. Engines: this package's degeneracy-aware
Gauss-Newton, Open3D point-to-plane (Tukey), kiss-icp point-to-point (voxel map) with
its default 500 iterations and with 50.
"""

from __future__ import annotations

import argparse
import os
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from posegraph_map.clouds import CloudConfig, prepare_cloud, register_all, register_pair
from posegraph_map.clouds.registration import icp_gauss_newton, icp_open3d
from posegraph_map.testing import D435_640
from posegraph_map.testing.clouds import CylinderWall, PlaneWall, random_view_pair, render_depth
from posegraph_map.geometry import invert, perturb, se3_log

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "geotransformer_3dmatch_demo"


def kiss_icp_align(source, target, T_init: np.ndarray, iterations: int, voxel_m: float = 0.01) -> np.ndarray:
    from kiss_icp.mapping import VoxelHashMap
    from kiss_icp.registration import Registration

    voxel_map = VoxelHashMap(voxel_size=voxel_m, max_distance=10.0, max_points_per_voxel=20)
    voxel_map.add_points(target.points.astype(np.float64))
    reg = Registration(max_num_iterations=iterations, convergence_criterion=1e-4, max_num_threads=1)
    return reg.align_points_to_map(source.points.astype(np.float64), voxel_map, T_init, 0.05, 0.01)


def split_error(T_true: np.ndarray, T_est: np.ndarray, information: np.ndarray) -> tuple[float, float, float]:
    """(range translation mm, range rotation deg, null-space size as mm) of the error."""
    e = se3_log(invert(T_true) @ T_est)
    w, V = np.linalg.eigh(information)
    keep = w > 1e-9 * w.max()
    P = V[:, keep] @ V[:, keep].T
    er, en = P @ e, e - P @ e
    return 1000 * np.linalg.norm(er[3:]), np.degrees(np.linalg.norm(er[:3])), 1000 * np.linalg.norm(en[3:])


def synthetic_pairs(n: int, surface, cfg: CloudConfig, seed0: int):
    out = []
    for s in range(n):
        rng = np.random.default_rng(seed0 + s)
        T_w_i, T_w_j = random_view_pair(rng)
        ci = prepare_cloud(render_depth(surface, T_w_i, D435_640, rng), D435_640, None, cfg)
        cj = prepare_cloud(render_depth(surface, T_w_j, D435_640, rng), D435_640, None, cfg)
        T_true = invert(T_w_i) @ T_w_j
        out.append((ci, cj, T_true, perturb(T_true, 0.01, np.radians(1.0), rng), T_w_i, T_w_j))
    return out


def bench_engines(pairs, cfg: CloudConfig) -> dict[str, list[tuple[float, float, float, float]]]:
    rows: dict[str, list] = {"gauss-newton": [], "open3d": [], "kiss-500": [], "kiss-50": []}
    for ci, cj, T_true, T_init, _, _ in pairs:
        ref = register_pair(0, 1, ci, cj, T_true, cfg)  # the information at the truth defines the range
        if ref.edge is None:
            continue
        info = ref.edge.information
        for name in rows:
            t = time.perf_counter()
            if name == "gauss-newton":
                T = icp_gauss_newton(cj, ci, T_init, cfg).T_i_j
            elif name == "open3d":
                T = icp_open3d(cj, ci, T_init, cfg).T_i_j
            else:
                T = kiss_icp_align(cj, ci, T_init, int(name.split("-")[1]))
            ms = 1000 * (time.perf_counter() - t)
            rows[name].append((ms, *split_error(T_true, T, info)))
    return rows


def report(title: str, rows) -> None:
    print(f"\n{title}")
    print(f"{'engine':14s} {'ms/pair':>8s} {'range err mm (med/p95)':>24s} {'range err deg (med/p95)':>24s} {'slide mm (med/max)':>20s}")
    for name, r in rows.items():
        a = np.array(r)
        if len(a) == 0:
            continue
        print(f"{name:14s} {np.median(a[:, 0]):8.1f} {np.median(a[:, 1]):11.2f} / {np.percentile(a[:, 1], 95):8.2f}"
              f" {np.median(a[:, 2]):11.3f} / {np.percentile(a[:, 2], 95):8.3f} {np.median(a[:, 3]):9.1f} / {a[:, 3].max():7.1f}")


def bench_parallel(pairs, cfg: CloudConfig) -> None:
    clouds, poses, jobs = {}, {}, []
    for k, (ci, cj, _, _, T_w_i, T_w_j) in enumerate(pairs):
        clouds[2 * k], clouds[2 * k + 1] = ci, cj
        poses[2 * k], poses[2 * k + 1] = T_w_i, T_w_j
        jobs.append((2 * k, 2 * k + 1))
    jobs = jobs * max(1, 40 // len(jobs))
    t = time.perf_counter()
    register_all(clouds, jobs, poses, cfg, workers=1)
    serial = time.perf_counter() - t
    t = time.perf_counter()
    register_all(clouds, jobs, poses, cfg, workers=2)
    procs = time.perf_counter() - t

    def one(job):
        i, j = job
        return register_pair(i, j, clouds[i], clouds[j], invert(poses[i]) @ poses[j], cfg)

    t = time.perf_counter()
    with ThreadPoolExecutor(2) as pool:
        list(pool.map(one, jobs))
    threads = time.perf_counter() - t
    n = len(jobs)
    print(f"\nparallel, {n} pairs: serial {1000 * serial / n:.1f} ms/pair, 2 processes {1000 * procs / n:.1f} ms/pair, "
          f"2 threads {1000 * threads / n:.1f} ms/pair (load average {os.getloadavg()[0]:.1f})")


def bench_3dmatch(cfg_root: CloudConfig) -> None:
    if not DATA.is_dir():
        print("\n3DMatch pair: data folder absent, skipped")
        return
    from scipy.spatial import cKDTree

    from posegraph_map.clouds import InformationConfig, PreparedCloud, PrepareConfig, RegistrationConfig
    from posegraph_map.clouds.prepare import estimate_normals
    from posegraph_map.geometry import pose_error, se3_exp, transform_points

    cfg = CloudConfig(
        prepare=PrepareConfig(voxel_size_m=0.025),
        registration=RegistrationConfig(max_correspondence_start_m=0.1, max_correspondence_end_m=0.04, huber_m=0.01,
                                        max_inlier_rmse_m=0.03, max_correction_translation_m=0.2),
        information=InformationConfig(normal_noise_floor_factor=0.0),  # see tests/test_clouds_registration.py
    )
    from posegraph_map.clouds.registration import orthonormalized

    src, ref, gt = (np.load(DATA / f"{n}.npy") for n in ("src", "ref", "gt"))
    gt = orthonormalized(gt)  # the file's rotation is 7e-5 off orthonormal (0.6 deg of fake angle error)

    def frag(p):
        nrm, ok = estimate_normals(p, 30, 0.1)
        return PreparedCloud(p[ok].astype(np.float32), nrm[ok].astype(np.float32))

    cr, cs = frag(ref), frag(src)
    tree = cKDTree(ref)
    opt = register_pair(0, 1, cr, cs, gt, cfg).edge
    frac = lambda T: float(np.mean(tree.query(transform_points(T, src))[0] < 0.025))  # noqa: E731
    t_gap, r_gap = pose_error(opt.T_i_j, gt)
    print(f"\n3DMatch demo pair: ICP optimum from gt is {1000 * t_gap:.1f} mm / {np.degrees(r_gap):.2f} deg from gt; "
          f"inliers within 2.5 cm: optimum {frac(opt.T_i_j):.3f}, gt {frac(gt):.3f}; rank {opt.rank}; "
          f"gt - optimum in the tangent {np.array2string(se3_log(invert(opt.T_i_j) @ gt), precision=4)}")
    for name in ("gauss-newton", "open3d"):
        errs_gt, errs_opt, ms = [], [], []
        for seed in range(10):
            rng = np.random.default_rng(seed)
            w, v = rng.normal(size=3), rng.normal(size=3)
            T0 = gt @ se3_exp(np.concatenate([np.radians(2) * w / np.linalg.norm(w), 0.02 * v / np.linalg.norm(v)]))
            t = time.perf_counter()
            T = icp_gauss_newton(cs, cr, T0, cfg).T_i_j if name == "gauss-newton" else icp_open3d(cs, cr, T0, cfg).T_i_j
            ms.append(1000 * (time.perf_counter() - t))
            errs_gt.append(pose_error(T, gt))
            errs_opt.append(pose_error(T, opt.T_i_j))
        eg, eo = np.array(errs_gt), np.array(errs_opt)
        ok_gt = int(np.sum((eg[:, 0] < 0.01) & (eg[:, 1] < np.radians(1))))
        ok_opt = int(np.sum((eo[:, 0] < 0.01) & (eo[:, 1] < np.radians(1))))
        print(f"  {name:13s} {np.median(ms):6.0f} ms; within 1 cm/1 deg of gt {ok_gt}/10 (median {1000 * np.median(eg[:, 0]):.1f} mm,"
              f" {np.degrees(np.median(eg[:, 1])):.2f} deg); of the optimum {ok_opt}/10 (max {1000 * eo[:, 0].max():.1f} mm,"
              f" {np.degrees(eo[:, 1].max()):.2f} deg)")


def read_truth_cameras(path: Path) -> dict[int, np.ndarray]:
    import csv

    from posegraph_map.geometry import T_from_xyz_quat

    with path.open() as fh:
        return {
            int(r["id"]): T_from_xyz_quat(
                np.array([float(r["x"]), float(r["y"]), float(r["z"])]),
                np.array([float(r["qx"]), float(r["qy"]), float(r["qz"]), float(r["qw"])]),  # x, y, z, w
            )
            for r in csv.DictReader(fh)
        }


def bench_session(root: Path, workers: int, cfg: CloudConfig | None = None) -> None:
    """Prepare, pair and register a simulated session; errors of kept edges against truth/."""
    from posegraph_map.clouds import candidate_pairs
    from posegraph_map.session import load_session

    cfg = cfg or CloudConfig()
    session = load_session(root)
    t = time.perf_counter()
    clouds, nominal = {}, {}
    for c in session.captures:
        depth = session.read_depth(c)
        if not np.any(depth):
            continue
        clouds[c.id] = prepare_cloud(depth, session.camera, session.read_color(c), cfg)
        nominal[c.id] = session.T_world_camera_nominal(c)
    t_prep = time.perf_counter() - t
    t = time.perf_counter()
    pairs = candidate_pairs(nominal, session.camera, cfg, {k: v.median_depth_m for k, v in clouds.items()})
    t_pairs = time.perf_counter() - t
    t = time.perf_counter()
    results = register_all(clouds, pairs, nominal, cfg, workers=workers)
    t_icp = time.perf_counter() - t
    truth = read_truth_cameras(root / "truth" / "cameras.csv")
    kept = [r.edge for r in results if r.edge is not None]
    reasons: dict[str, int] = {}
    for r in results:
        if r.edge is None:
            text = r.rejected or "?"
            key = next((k for k in ("inliers", "fitness", "overlap", "RMSE", "moved", "turned", "too few points")
                        if k in text), text)
            reasons[key] = reasons.get(key, 0) + 1
    z_max, t_err, r_err, t_prior, r_prior, ranks = [], [], [], [], [], []
    for e in kept:
        T_true = invert(truth[e.i]) @ truth[e.j]
        err = se3_log(invert(T_true) @ e.T_i_j)
        prior = se3_log(invert(T_true) @ (invert(nominal[e.i]) @ nominal[e.j]))
        w, V = np.linalg.eigh(e.information)
        keep = w > 1e-9 * w.max()
        z_max.append(float(np.max(np.abs(np.sqrt(w[keep]) * (V[:, keep].T @ err)))))
        P = V[:, keep] @ V[:, keep].T
        t_err.append(1000 * np.linalg.norm((P @ err)[3:]))
        r_err.append(np.degrees(np.linalg.norm((P @ err)[:3])))
        t_prior.append(1000 * np.linalg.norm((P @ prior)[3:]))
        r_prior.append(np.degrees(np.linalg.norm((P @ prior)[:3])))
        ranks.append(e.rank)
    n = len(session.captures)
    print(f"\nsession {root} ({n} captures, {len(clouds)} clouds, {session.camera.width}x{session.camera.height}):")
    print(f"  prepare {t_prep:.1f} s ({1000 * t_prep / max(len(clouds), 1):.0f} ms/capture, "
          f"{np.mean([len(c) for c in clouds.values()]):.0f} points/capture); pairs {t_pairs:.2f} s")
    print(f"  pairs tried {len(pairs)}, kept {len(kept)}; rejected by {reasons}")
    print(f"  ICP {t_icp:.1f} s total with {workers} workers = {1000 * t_icp / max(len(pairs), 1):.0f} ms/pair wall, "
          f"{1000 * np.median([r.seconds for r in results]):.0f} ms/pair median in a worker")
    if kept:
        print(f"  ranks {dict(zip(*np.unique(ranks, return_counts=True)))}")
        print(f"  kept edges, constrained directions vs truth: translation median {np.median(t_err):.2f} mm, "
              f"p95 {np.percentile(t_err, 95):.2f} mm; rotation median {np.median(r_err):.3f} deg, "
              f"p95 {np.percentile(r_err, 95):.3f} deg")
        print(f"  (arm prior in the same directions: {np.median(t_prior):.2f} mm, {np.median(r_prior):.3f} deg median)")
        print(f"  whitened error within 3 sigma in every constrained direction: {np.mean(np.array(z_max) < 3):.1%} of edges")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--pairs", type=int, default=20, help="synthetic pairs per surface")
    parser.add_argument("--session", type=Path, action="append", help="also run over a simulated session (repeatable)")
    parser.add_argument("--only-sessions", action="store_true", help="skip the synthetic and 3DMatch parts")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--config-json", default="{}", help="CloudConfig overrides for the sessions, as JSON")
    args = parser.parse_args()
    session_cfg = CloudConfig.model_validate_json(args.config_json)
    if args.only_sessions:
        for root in args.session or []:
            bench_session(root, args.workers, session_cfg)
        return
    cfg = CloudConfig()
    print(f"load average at start {os.getloadavg()[0]:.1f} (2 cores)")
    plane = synthetic_pairs(args.pairs, PlaneWall(), cfg, 5000)
    report(f"flat wall, {args.pairs} pairs", bench_engines(plane, cfg))
    cyl = synthetic_pairs(args.pairs, CylinderWall(0.5), cfg, 6000)
    report(f"cylinder r=0.5 m, {args.pairs} pairs", bench_engines(cyl, cfg))
    bench_parallel(plane, cfg)
    bench_3dmatch(cfg)
    for root in args.session or []:
        bench_session(root, args.workers, session_cfg)


if __name__ == "__main__":
    main()
