"""The hand-eye's error against what the planted sensor errors predict through the consider responses.

    python -m benchmarks.consider_check SESSION OUT [SESSION OUT ...]

For each run (``posegraph-map run SESSION --out OUT`` on a simulated session) this prints, per
camera axis (translation mm, rotation mrad, tangent of the estimate: ``Log(X_estimated^-1
X_identifiable)``, as ``report.json``'s sigma consistency scores it):

* the error of OUT's ``hand_eye.yaml`` against the identifiable hand-eye and its reported sigma;
* the error the considered sensor errors predict (``backend/consider.py``), to first order: the
  response per unit of each considered error (``report.json`` ``sensor_consider.
  hand_eye_error_per_unit``) times the value the simulator planted (``truth/sensor_errors.yaml``:
  the depth-scale error, the colour-depth registration ``T_camera_depth``, the colour focal lengths'
  half-difference ``(f_x - f_y) / 2`` (``focal_aspect_error``) and, where the run considers them
  (no camera model), ``f_x`` and ``f_y`` themselves);
* what is left (error minus prediction), the part the graph's own marginal covariance is about, and that
  marginal (the sigma less its considered share, ``marginal_sigma``): ``mean (left / marginal)^2`` judges it.

A diagnosis of the consider model, not a figure of merit: where the prediction follows the error,
the considered share of the sigma is the right size even when (error / sigma)^2 over a few seeds
is small (the planted errors of one seed can cancel along an axis). Needs joint columns and
``truth/arm_true.yaml`` (the identifiable hand-eye).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import yaml


def planted_consider_values(sensor_errors: dict) -> dict[str, float]:
    """The considered parameters (``consider.PARAMETERS`` names) as ``truth/sensor_errors.yaml`` planted them.

    Depth scale: the stated depth unit reads ``1 / (1 + e)`` of the truth, i.e. ``(1 - e)`` to first
    order (``e``: ``depth_scale_error_percent`` / 100), the consider model's convention; the
    registration: ``T_camera_depth = Exp(omega, t)``, rotation vector and translation (first order).
    The focal lengths: ``f_x``, ``f_y`` (``focal_error_percent`` / 100) and their half-difference
    (``focal_aspect_error``, ``(f_x - f_y) / 2``, what a camera model's one focal scale leaves); a run that
    considers only some of them multiplies only those (``predicted_error`` uses the names its responses give).
    """
    from posegraph_map.geometry import rotvec_from_matrix

    T = sensor_errors["T_camera_depth"]
    omega = rotvec_from_matrix(np.asarray(T["rotation"], float))
    t = np.asarray(T["translation"], float)
    out = {"depth_scale_error": float(sensor_errors["depth_scale_error_percent"]) / 100.0}
    if "focal_error_percent" in sensor_errors:
        fx, fy = (float(v) / 100.0 for v in sensor_errors["focal_error_percent"])
        out["focal_x_scale_error"], out["focal_y_scale_error"] = fx, fy
        out["focal_aspect_error"] = (fx - fy) / 2.0
    for i, axis in enumerate("xyz"):
        out[f"registration_rotation_{axis}_rad"] = float(omega[i])
        out[f"registration_translation_{axis}_m"] = float(t[i])
    return out


def predicted_error(per_unit: dict[str, list[float]], planted: dict[str, float]) -> np.ndarray:
    """6-vector (rotation first): sum over the considered errors of response x planted value."""
    out = np.zeros(6)
    for name, col in per_unit.items():
        out += np.asarray(col, float) * planted.get(name, 0.0)
    return out


def check(session_dir: Path, out_dir: Path) -> dict:
    """Error, prediction and sigma (6-vectors, rotation first: rad, m) of one run's hand-eye, per camera axis."""
    from benchmarks.hand_eye_diagnosis import read_hand_eye, true_identifiable_hand_eye
    from posegraph_map.geometry import invert, se3_log
    from posegraph_map.session import load_session

    session = load_session(session_dir, check_files=False)
    X_id = true_identifiable_hand_eye(session_dir, session)
    X, he = read_hand_eye(out_dir / "hand_eye.yaml")
    report = json.loads((out_dir / "report.json").read_text())
    per_unit = (report.get("sensor_consider") or {}).get("hand_eye_error_per_unit")
    if not per_unit:
        raise ValueError(f"{out_dir}/report.json: no sensor_consider.hand_eye_error_per_unit (consider off, or an older run)")
    planted = planted_consider_values(yaml.safe_load((session_dir / "truth" / "sensor_errors.yaml").read_text()))
    error = se3_log(invert(X) @ X_id)
    pred = predicted_error(per_unit, planted)
    sigma = np.sqrt(np.clip(np.diag(np.asarray(he["covariance"], float)), 0, None))
    sigmas = (report.get("sensor_consider") or {}).get("parameters") or {}
    return {"error": error, "predicted": pred, "sigma": sigma, "marginal": marginal_sigma(sigma, per_unit, sigmas)}


def marginal_sigma(sigma: np.ndarray, per_unit: dict[str, list[float]], consider_sigmas: dict[str, float]) -> np.ndarray:
    """The reported sigma less its considered share, per axis: ``sqrt(sigma^2 - sum_k (response_k sigma_k)^2)`` (the
    considered errors are independent, so their shares add), i.e. what the graph's own marginal gives, against which
    the error the planted values do not explain (``left``) is judged."""
    added = np.zeros(6)
    for name, col in per_unit.items():
        added += (np.asarray(col, float) * float(consider_sigmas.get(name, 0.0))) ** 2
    return np.sqrt(np.clip(np.asarray(sigma, float) ** 2 - added, 0.0, None))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("pairs", nargs="+", help="SESSION OUT [SESSION OUT ...]")
    args = ap.parse_args(argv)
    if len(args.pairs) % 2:
        print("error: give SESSION OUT pairs", file=sys.stderr)
        return 2
    rows = []
    print("hand-eye per camera axis x / y / z: translation mm; rotation mrad (error = Log(X_est^-1 X_identifiable))")
    fmt = lambda v: " / ".join(f"{x * 1e3:+.3f}" for x in v[3:]) + ";  " + " / ".join(f"{x * 1e3:+.3f}" for x in v[:3])  # noqa: E731
    for s, o in zip(args.pairs[::2], args.pairs[1::2]):
        r = check(Path(s), Path(o))
        rows.append(r)
        print(f"{s}\n  error      {fmt(r['error'])}\n  predicted  {fmt(r['predicted'])}"
              f"\n  left       {fmt(r['error'] - r['predicted'])}\n  sigma      {fmt(r['sigma'])}"
              f"\n  marginal   {fmt(r['marginal'])}")
    z2 = np.mean([(r["error"] / r["sigma"]) ** 2 for r in rows], axis=0)
    p2 = np.mean([(r["predicted"] / r["sigma"]) ** 2 for r in rows], axis=0)
    both = lambda v: " / ".join(f"{x:.2f}" for x in v[3:]) + ";  " + " / ".join(f"{x:.2f}" for x in v[:3])  # noqa: E731
    print("mean (error / sigma)^2      " + both(z2))
    print("mean (predicted / sigma)^2  " + both(p2))
    left, dropped = mean_left_over_marginal(rows)
    print("mean (left / marginal)^2    " + both(left))
    if dropped.any():
        print("  runs left out (marginal clipped to zero): " + " / ".join(str(int(n)) for n in dropped[3:]) + ";  "
              + " / ".join(str(int(n)) for n in dropped[:3]))
    return 0


def mean_left_over_marginal(rows: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    """Per axis the mean ``((error - predicted) / marginal)^2`` over the runs whose marginal is not clipped to zero,
    and how many runs each axis leaves out (NaN where all are)."""
    import warnings

    z = np.array([((r["error"] - r["predicted"]) / np.where(r["marginal"] > 0, r["marginal"], np.nan)) ** 2
                  for r in rows])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # an axis every run leaves out: NaN, said by the count
        return np.nanmean(z, axis=0), np.isnan(z).sum(axis=0)


if __name__ == "__main__":
    sys.exit(main())
