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
              f"{b['qr_rmse_mm']:.2f} / {b['camera_position_median_mm']:.2f} | {b['removed_scale_percent']:+.3f} | "
              f"{'-' if planted is None else f'{planted:+.3f}'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
