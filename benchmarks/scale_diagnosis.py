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

A diagnosis, not a figure of merit: the targets are stated in the identifiable frame, which
keeps the scale. It separates what joins the stations (left after the scale) from what fixes the
map's length reference (the scale itself).
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import numpy as np


def _read_codes(path: Path):
    from posegraph_map.evaluation import MappedCode

    with path.open(newline="") as f:
        return [MappedCode(r["text"], np.array([float(r[c]) for c in "xyz"]), None) for r in csv.DictReader(f)]


def gauge_fit(C: np.ndarray, C_true: np.ndarray, P: np.ndarray, P_true: np.ndarray, with_scale: bool) -> dict:
    """Fit the base-z rotation and shift (and, ``with_scale``, one scale about the base origin) to the cameras.

    ``C``/``P`` (Nx3, base frame, metres): estimated camera positions and code centres; ``*_true``
    the truth's. Returns the QR RMSE and camera median (mm) after the fit and the map's scale error
    in percent (positive: the estimated map is too large).
    """
    from scipy.optimize import least_squares

    from posegraph_map.evaluation import Rz

    def moved(x, A):
        return np.exp(x[2]) * (A @ Rz(x[0]).T) + np.array([0.0, 0.0, x[1]])

    def full(x):
        return x if with_scale else np.array([x[0], x[1], 0.0])

    x = full(least_squares(lambda x: (moved(full(x), C) - C_true).ravel(), np.zeros(3 if with_scale else 2)).x)
    return {
        "qr_rmse_mm": float(np.sqrt(np.mean(np.sum((moved(x, P) - P_true) ** 2, axis=1))) * 1e3),
        "camera_position_median_mm": float(np.median(np.linalg.norm(moved(x, C) - C_true, axis=1)) * 1e3),
        "scale_error_percent": float(np.expm1(-x[2]) * 100.0),  # the fit shrinks the map by exp(x2): it was exp(-x2) large
    }


def diagnose(session_dir: Path, out_dir: Path) -> dict:
    """The identifiable QR RMSE and camera median (mm), without and with a common scale, and that scale."""
    from posegraph_map.evaluation import match_codes
    from posegraph_map.geometry import invert, transform_points
    from posegraph_map.session import load_session, load_truth, read_cameras_csv

    session, truth = load_session(session_dir), load_truth(session_dir)
    if truth is None:
        raise SystemExit(f"{session_dir}: no truth/ folder")
    fixed = next(st for st in session.stations.values() if st.fixed)
    to_base = invert(fixed.T_world_base)
    T_est = read_cameras_csv(out_dir / "cameras.csv")
    ids = sorted(set(T_est) & set(truth.T_world_camera))
    pairs = match_codes(_read_codes(out_dir / "qr_map.csv"), truth.qr_codes)
    C = transform_points(to_base, np.array([T_est[i][:3, 3] for i in ids]))
    Ct = transform_points(to_base, np.array([truth.T_world_camera[i][:3, 3] for i in ids]))
    P = transform_points(to_base, np.array([e.p_world for e, _ in pairs]))
    Pt = transform_points(to_base, np.array([t.center_world for _, t in pairs]))
    out = {"codes": len(pairs), "cameras": len(ids)}
    for name, with_scale in (("identifiable", False), ("identifiable_and_scale", True)):
        out[name] = gauge_fit(C, Ct, P, Pt, with_scale)
    planted = session_dir / "truth" / "sensor_errors.yaml"
    if planted.is_file():
        import yaml

        out["planted_depth_scale_error_percent"] = yaml.safe_load(planted.read_text()).get("depth_scale_error_percent")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("session", type=Path)
    ap.add_argument("outs", type=Path, nargs="+", help="run output folders of that session")
    args = ap.parse_args(argv)
    print("run | codes | identifiable QR RMSE / camera median mm | + common scale removed: QR / camera mm | "
          "map scale error % | planted depth-scale error %")
    for out_dir in args.outs:
        d = diagnose(args.session, out_dir)
        a, b = d["identifiable"], d["identifiable_and_scale"]
        planted = d.get("planted_depth_scale_error_percent")
        print(f"{out_dir} | {d['codes']} | {a['qr_rmse_mm']:.2f} / {a['camera_position_median_mm']:.2f} | "
              f"{b['qr_rmse_mm']:.2f} / {b['camera_position_median_mm']:.2f} | {b['scale_error_percent']:+.3f} | "
              f"{'-' if planted is None else f'{planted:+.3f}'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
