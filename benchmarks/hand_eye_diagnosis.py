"""Where a run's hand-eye rotation error comes from, against the truth.

    python -m benchmarks.hand_eye_diagnosis SESSION OUT [SESSION OUT ...]

For each run (``posegraph-map run SESSION --out OUT``) this prints, per camera axis (millidegrees,
right tangent of the identifiable hand-eye: ``Log(X_identifiable^-1 X_estimated)``):

* the error of OUT's ``hand_eye.yaml`` against the identifiable colour hand-eye
  (``evaluation.identifiable_hand_eye``, what ``report.json`` scores) and its reported sigma;
* the colour-depth registration the simulator planted (``truth/sensor_errors.yaml``
  ``T_camera_depth``), as the turn a depth-camera hand-eye would show: ``Log(R_camera_depth)``;
* the error against the identifiable *depth* hand-eye ``X_identifiable T_camera_depth``;
* the registration the run estimated (``report.json`` ``hand_eye.observability.
  colour_depth_registration``, the turn of ``T_depth_colour``) against the planted one
  (``-Log(R_camera_depth)``).

It also prints each run's arm-prior noise as the variance components left it (``report.json``
``arm_calibration.variance_scales`` times the configured ``arm.sigma_*``) beside the scatter of
the arm-prior residual at the truth: per capture ``Log(FK_cal(q)^-1 G^-1 S^-1 W_true X_id^-1)``
with ``FK_cal`` the run's calibrated arm, ``G`` the planted base-z gauge, ``W_true`` the true
(colour) camera pose, its mean over the captures (a hand-eye-like constant) removed.

And the QR points' noise at the truth: each QR centre the front-end measured (camera frame) against
the true code centre seen from the true camera, after a least-squares fit of six common sensor
errors (``factors.camera_model_columns``: depth scale, focal length, k1, principal point, roll),
whitened by the front-end's covariance (with ``backend.qr_min_sigma_m``): chi^2 per degree of
freedom, to set beside the run's QR variance component.

A diagnosis, not a figure of merit: the graph's camera variables sit where the depth clouds are
(the capture ICP edges hold the hand-eye rotation), so a hand-eye estimated without the
registration is off by it; the colour camera's turns about x and y against the depth camera
are one thing with its principal-point error (``backend/colour_frame.py``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import yaml


def _pose(data: dict) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.asarray(data["rotation"], float)
    T[:3, 3] = np.asarray(data["translation"], float)
    return T


def read_hand_eye(path: Path) -> tuple[np.ndarray, dict]:
    """A hand_eye.yaml's ``T_hand_camera`` and the whole file (covariance and all)."""
    data = yaml.safe_load(Path(path).read_text())
    return _pose(data), data


def true_identifiable_hand_eye(session_dir: Path, session) -> np.ndarray:
    """The simulated session's identifiable hand-eye (``evaluation.identifiable_hand_eye`` of truth/)."""
    from posegraph_map.evaluation import identifiable_hand_eye
    from posegraph_map.kinematics import load_arm

    X_true, _ = read_hand_eye(session_dir / "truth" / "hand_eye.yaml")
    X_id = identifiable_hand_eye(X_true, session.load_arm(), load_arm(session_dir / "truth" / "arm_true.yaml"))
    if X_id is None:
        raise ValueError(f"{session_dir}: the identifiable hand-eye depends on the joints")
    return X_id


def diagnose(session_dir: Path, out_dir: Path) -> dict:
    """Per-axis rotation errors (rad) of OUT's hand-eye against the colour and the depth identifiable hand-eye."""
    from posegraph_map.geometry import invert, rotvec_from_matrix
    from posegraph_map.session import load_session

    session = load_session(session_dir, check_files=False)
    X_id = true_identifiable_hand_eye(session_dir, session)
    X, he = read_hand_eye(out_dir / "hand_eye.yaml")
    sensor = yaml.safe_load((session_dir / "truth" / "sensor_errors.yaml").read_text())
    R_cd = np.asarray(sensor["T_camera_depth"]["rotation"], float)
    registration = rotvec_from_matrix(R_cd)
    X_id_depth = X_id.copy()
    X_id_depth[:3, :3] = X_id[:3, :3] @ R_cd
    report = json.loads((out_dir / "report.json").read_text())
    estimated = report.get("hand_eye", {}).get("observability", {}).get("colour_depth_registration")
    return {
        "error_colour_rad": rotvec_from_matrix(invert(X_id)[:3, :3] @ X[:3, :3]),
        "sigma_rad": np.sqrt(np.clip(np.diag(np.asarray(he["covariance"], float))[:3], 0, None)),
        "planted_registration_rad": registration,
        "error_depth_rad": rotvec_from_matrix(invert(X_id_depth)[:3, :3] @ X[:3, :3]),
        "estimated_T_depth_colour_rad": None if estimated is None else np.asarray(estimated["rotation_rad"], float),
        "planted_T_depth_colour_rad": -registration,
    }


def arm_noise(session_dir: Path, out_dir: Path) -> dict:
    """Std per axis (rad, m) of the arm-prior residual at the truth, and the arm sigmas the run's variance components gave."""
    from posegraph_map import arm_model as am
    from posegraph_map.config import load_config
    from posegraph_map.evaluation import base_gauge, identifiable_hand_eye
    from posegraph_map.geometry import Rz, invert, make_T, se3_log
    from posegraph_map.kinematics import load_arm
    from posegraph_map.session import load_session, load_truth

    session, truth = load_session(session_dir, check_files=False), load_truth(session_dir)
    arm, arm_true = session.load_arm(), load_arm(truth.arm_yaml)
    X_id = identifiable_hand_eye(truth.T_hand_camera, arm, arm_true)
    rotation, shift = base_gauge(arm, arm_true)
    G_inv = invert(make_T(Rz(rotation), [0.0, 0.0, shift]))
    report = json.loads((out_dir / "report.json").read_text())
    cal = report["arm_calibration"]
    identified = cal["identified"]
    params = [p for p in am.candidate_parameters(arm, True) if p.name in identified]
    delta = np.array([identified[p.name]["value"] for p in params])
    res = []
    for c in session.captures:
        S = session.stations[c.station]
        if not S.fixed or c.id not in truth.T_world_camera:
            continue
        hand_true = G_inv @ invert(S.T_world_base) @ truth.T_world_camera[c.id] @ invert(X_id)
        res.append(se3_log(invert(am.forward(arm, params, delta, c.joints_rad)) @ hand_true))
    res = np.array(res)
    cfg = load_config(out_dir / "config.yaml")
    scales = cal.get("variance_scales", {})
    return {
        "captures": len(res),
        "std_rotation_rad": res[:, :3].std(axis=0), "std_translation_m": res[:, 3:].std(axis=0),
        "vce_sigma_rotation_rad": cfg.arm.sigma_rotation_rad * np.sqrt(scales.get("arm_rotation", 1.0)),
        "vce_sigma_translation_m": cfg.arm.sigma_translation_m * np.sqrt(scales.get("arm_translation", 1.0)),
    }


def qr_noise(session_dir: Path) -> dict:
    """Whitened chi^2 per dof of the front-end's QR points at the truth, after fitting the common sensor errors."""
    from posegraph_map.backend.factors import camera_model_columns
    from posegraph_map.config import load_config
    from posegraph_map.geometry import invert
    from posegraph_map.progress import Progress
    from posegraph_map.session import load_session, load_truth
    from posegraph_map.stages.front_end import run_front_end

    session, truth = load_session(session_dir), load_truth(session_dir)
    cfg = load_config(None)
    centres = {q.text: q.center_world for q in truth.qr_codes}
    names = ("depth_scale_error", "focal_scale_error", "radial_k1", "principal_point_x_rad", "principal_point_y_rad",
             "registration_roll_rad")
    rows, rhs = [], []
    for cid, fe in run_front_end(session, cfg, Progress()).items():
        for o in fe.observations:
            if o.p_camera is None or o.bearing_only or o.text not in centres or cid not in truth.T_world_camera:
                continue
            p_true = (invert(truth.T_world_camera[cid]) @ np.r_[centres[o.text], 1.0])[:3]
            own = o.cov_p_camera if o.cov_p_camera is not None else cfg.backend.qr_default_sigma_m**2 * np.eye(3)
            L = np.linalg.cholesky(np.linalg.inv(own + cfg.backend.qr_min_sigma_m**2 * np.eye(3))).T
            rows.append(L @ camera_model_columns(p_true, names))
            rhs.append(L @ (np.asarray(o.p_camera, float) - p_true))
    A, b = np.vstack(rows), np.concatenate(rhs)
    k = np.linalg.lstsq(A, b, rcond=None)[0]
    r = b - A @ k
    return {"observations": len(rows), "chi2_per_dof": float(r @ r / (len(b) - len(k))), "fitted": dict(zip(names, k))}


def _mdeg(v) -> str:
    return "n/a" if v is None else " ".join(f"{x:+7.1f}" for x in np.degrees(v) * 1e3)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.hand_eye_diagnosis", description=__doc__.splitlines()[0])
    parser.add_argument("pairs", nargs="+", help="SESSION OUT [SESSION OUT ...]")
    args = parser.parse_args(argv)
    if len(args.pairs) % 2:
        parser.error("give SESSION OUT pairs")
    norms = {"colour": [], "depth": []}
    for s, o in zip(args.pairs[::2], args.pairs[1::2]):
        d = diagnose(Path(s), Path(o))
        norms["colour"].append(np.linalg.norm(d["error_colour_rad"]))
        norms["depth"].append(np.linalg.norm(d["error_depth_rad"]))
        print(f"{s} -> {o}  (millidegrees about camera x y z)")
        print(f"  error vs identifiable colour hand-eye   {_mdeg(d['error_colour_rad'])}   |{np.degrees(norms['colour'][-1]):.3f} deg|"
              f"   sigma {_mdeg(d['sigma_rad'])}")
        print(f"  planted registration Log(R_camera_depth) {_mdeg(d['planted_registration_rad'])}")
        print(f"  error vs identifiable depth hand-eye    {_mdeg(d['error_depth_rad'])}   |{np.degrees(norms['depth'][-1]):.3f} deg|")
        print(f"  T_depth_colour estimated {_mdeg(d['estimated_T_depth_colour_rad'])}   planted {_mdeg(d['planted_T_depth_colour_rad'])}")
        a = arm_noise(Path(s), Path(o))
        print(f"  arm prior at the truth ({a['captures']} captures at the fixed station): std rotation "
              f"{' '.join(f'{v * 1e3:.2f}' for v in a['std_rotation_rad'])} mrad, translation "
              f"{' '.join(f'{v * 1e3:.2f}' for v in a['std_translation_m'])} mm; variance components: "
              f"{a['vce_sigma_rotation_rad'] * 1e3:.2f} mrad, {a['vce_sigma_translation_m'] * 1e3:.2f} mm")
        q = qr_noise(Path(s))
        qr_scale = json.loads((Path(o) / "report.json").read_text())["arm_calibration"].get("variance_scales", {}).get("qr_point")
        print(f"  QR points at the truth ({q['observations']}), common sensor errors fitted: whitened chi2/dof "
              f"{q['chi2_per_dof']:.2f}; the run's QR variance component {qr_scale:.2f}")
    print(f"mean rotation error: vs colour {np.degrees(np.mean(norms['colour'])):.3f} deg, "
          f"vs depth {np.degrees(np.mean(norms['depth'])):.3f} deg")
    return 0


if __name__ == "__main__":
    sys.exit(main())
