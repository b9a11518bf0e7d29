"""How much of a run's error is one common length scale, against the truth.

    python -m benchmarks.scale_diagnosis SESSION OUT [OUT ...]

No scan can tell a depth camera whose depth reads ``1 + e`` long from an arm whose links are all
``1 + e`` long: scaling the arm (its link lengths, the hand-eye offset) and the depth camera
together about the fixed station's base changes no measurement. Only the priors (the arm's
nominal lengths, the depth unit session.yaml states) hold the map's overall scale, and an arm
and a D435 as built are each a few tenths of a percent off. Over a long wall that common scale is
the largest error left once the stations are joined consistently: 0.3 % is 16 mm at 5.5 m from
the map's centre.

For each run folder (``posegraph-map run SESSION --out OUT``) this prints, from OUT's
``qr_map.csv`` and ``cameras.csv`` and SESSION's ``truth/``:

* the identifiable figures as ``report.json`` gives them (the fixed base's unobservable rotation
  about z and shift along z removed, fitted to the camera positions);
* the same with one more fitted degree of freedom, a uniform scale about the fixed base's
  origin, and that scale (percent; positive: the map is too large);
* the planted depth-scale error (``truth/sensor_errors.yaml``, the simulator's) where there is one.

Both fits are the library's (``posegraph_map.evaluation``), the same report.json gives as
``without_unobservable_base_z`` and ``without_unobservable_scale``: this reads a finished run's CSVs,
so it needs no re-run. It separates what joins the stations (left after the scale) from what fixes
the map's length reference (the scale itself).

Whether the scan determines that scale, by the graph's own covariance (a run with
``--set backend.depth_scale=true``, whose report.json has ``depth_scale.common_scale``): the common
scale's posterior / prior sigma (``backend.depth_scale.common_scale_ratio``: along the direction that
scales the arm model's lengths and the world and the depth camera's scale the other way, the priors'
functional, as the held hand-eye directions' ratio is computed), and whether it is held by the same
a-priori rule (``evaluation.HELD_RATIO_MIN``, 0.95); the measurements' information along it relative to
the priors', and which priors hold it (the depth scale's own 0.4 %, the arm model's length priors, the
stations' odometry, the hand-eye's). Beside it, from the truth: the planted depth-scale error and the
as-built arm's own effective scale (``arm_effective_scale``: one similarity fitted between the true and
the nominal arm's hand positions, and camera positions with each one's hand-eye, at the session's
encoder angles).
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np


def _read_codes(path: Path):
    from posegraph_map.evaluation import MappedCode

    with path.open(newline="") as f:
        return [MappedCode(r["text"], np.array([float(r[c]) for c in "xyz"]), None) for r in csv.DictReader(f)]


def diagnose(session_dir: Path, out_dir: Path) -> dict:
    """The identifiable QR RMSE and camera median (mm), without and with a common scale, and that scale
    (``evaluation.without_base_z_gauge`` and ``evaluation.without_unobservable_scale``, as report.json has them)."""
    from posegraph_map import evaluation as ev
    from posegraph_map.session import load_session, load_truth, read_cameras_csv

    session, truth = load_session(session_dir), load_truth(session_dir)
    if truth is None:
        raise SystemExit(f"{session_dir}: no truth/ folder")
    fixed = next(st for st in session.stations.values() if st.fixed)
    T_est = read_cameras_csv(out_dir / "cameras.csv")
    codes = _read_codes(out_dir / "qr_map.csv")
    args = (codes, truth.qr_codes, T_est, truth.T_world_camera, fixed.T_world_base)
    report = out_dir / "report.json"  # the held hand-eye directions the run removed, as it wrote them
    held = ev.HeldHandEye.from_json(json.loads(report.read_text()).get("accuracy", {}).get("posegraph_map", {}).get("held_hand_eye_frame")) \
        if report.is_file() else None
    out = {"codes": len(ev.match_codes(codes, truth.qr_codes)), "cameras": len(set(T_est) & set(truth.T_world_camera)),
           "identifiable": ev.without_base_z_gauge(*args, held=held),
           "identifiable_and_scale": ev.without_unobservable_scale(*args, held=held)}
    planted = session_dir / "truth" / "sensor_errors.yaml"
    if planted.is_file():
        import yaml

        out["planted_depth_scale_error_percent"] = yaml.safe_load(planted.read_text()).get("depth_scale_error_percent")
    if truth.arm_yaml is not None and Path(truth.arm_yaml).is_file():
        from posegraph_map.kinematics import load_arm

        q = [c.joints_rad for c in session.captures if c.joints_rad is not None]  # the encoder angles, both arms
        out["arm_effective_scale_percent"] = arm_effective_scale(session.load_arm(), load_arm(truth.arm_yaml), q,
                                                                 session.T_hand_camera, truth.T_hand_camera)
    if report.is_file():
        ds = json.loads(report.read_text()).get("depth_scale")
        if ds and ds.get("common_scale"):
            cs = ds["common_scale"]
            out["common_scale"] = {**cs, "held": bool(cs["ratio"] >= ev.HELD_RATIO_MIN),
                                   "depth_scale_error_percent": 100 * ds["depth_scale_error"],
                                   "depth_scale_sigma_percent": 100 * ds["sigma"]}
    return out


def _similarity_scale(p_model: np.ndarray, p_true: np.ndarray) -> float:
    """``s`` of the least-squares similarity ``p_true ~ s R p_model + t`` (Umeyama 1991)."""
    a, b = p_model - p_model.mean(axis=0), p_true - p_true.mean(axis=0)
    U, S, Vt = np.linalg.svd(b.T @ a / len(a))
    d = np.ones(3)
    d[-1] = np.sign(np.linalg.det(U @ Vt))
    return float((S * d).sum() / (a * a).sum() * len(a))


def arm_effective_scale(nominal, true, q_rad: list[np.ndarray], T_hand_camera_nominal: np.ndarray,
                        T_hand_camera_true: np.ndarray) -> dict:
    """How much larger the as-built arm (``kinematics.DHArm``) is than the nominal one (percent), over these joint
    angles: one similarity (rotation, shift, scale: the base's gauge and height absorbed) fitted between the nominal
    and the true arm's hand positions, and between their camera positions (each arm with its own hand-eye)."""
    M_nom, M_true = [nominal.forward(qi) for qi in q_rad], [true.forward(qi) for qi in q_rad]
    hand = _similarity_scale(np.array([M[:3, 3] for M in M_nom]), np.array([M[:3, 3] for M in M_true]))
    cam = _similarity_scale(np.array([(M @ T_hand_camera_nominal)[:3, 3] for M in M_nom]),
                            np.array([(M @ T_hand_camera_true)[:3, 3] for M in M_true]))
    return {"hand": 100 * (hand - 1), "camera": 100 * (cam - 1), "captures": len(q_rad)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("session", type=Path)
    ap.add_argument("outs", type=Path, nargs="+", help="run output folders of that session")
    args = ap.parse_args(argv)
    print("run | codes | identifiable QR RMSE / camera median mm | + common scale removed: QR / camera mm | "
          "map scale error % | planted depth-scale error % | arm effective scale %: hand / camera")
    rows = []
    for out_dir in args.outs:
        d = diagnose(args.session, out_dir)
        rows.append((out_dir, d))
        a, b = d["identifiable"], d["identifiable_and_scale"]
        planted = d.get("planted_depth_scale_error_percent")
        arm = d.get("arm_effective_scale_percent")
        arm_text = "-" if arm is None else f"{arm['hand']:+.3f} / {arm['camera']:+.3f}"
        print(f"{out_dir} | {d['codes']} | {a['qr_rmse_mm']:.2f} / {a['camera_position_median_mm']:.2f} | "
              f"{b['qr_rmse_mm']:.2f} / {b['camera_position_median_mm']:.2f} | {b['removed_scale_percent']:+.3f} | "
              f"{'-' if planted is None else f'{planted:+.3f}'} | "
              f"{arm_text}")
    scaled = [(o, d["common_scale"]) for o, d in rows if "common_scale" in d]
    if scaled:
        from posegraph_map.evaluation import HELD_RATIO_MIN

        print(f"\ncommon scale in the depth-scale graph (held: posterior / prior sigma >= {HELD_RATIO_MIN}, "
              "evaluation.HELD_RATIO_MIN)")
        print("run | posterior / prior sigma | held | prior sigma % | posterior sigma % | measurements' information / "
              "priors' | priors' shares: depth scale / arm lengths / stations / hand-eye | arm fit | depth-scale "
              "estimate % (sigma)")
        for out_dir, c in scaled:
            f = c["by_factor"]
            print(f"{out_dir} | {c['ratio']:.4f} | {'held' if c['held'] else 'determined'} | {100 * c['prior_sigma']:.3f} | "
                  f"{100 * c['posterior_sigma']:.3f} | {c['data_over_prior_information']:.1e} | "
                  f"{f.get('depth_scale_prior', 0):.2f} / {f.get('arm_model', 0):.2f} / {f.get('station', 0):.2f} / "
                  f"{f.get('hand_eye', 0):.2f} | {c['arm_fit']:.1e} | {c['depth_scale_error_percent']:+.3f} "
                  f"({c['depth_scale_sigma_percent']:.3f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
