"""Real-data checks: ``python -m benchmarks.real_data [--update BENCHMARKS.md]``.

Reads the third-party sets in ``../shared/data`` (never copied into the repository):

* ViSP's Franka + D435 eye-in-hand set (8 chessboard views): ``import-images`` then the board
  ``calibrate`` against ViSP's published eMc;
* ViSP's eye-to-hand set (one AprilTag 36h11 on the hand): against ViSP's rMc and eMo;
* the JHU handeye_calib_camodocal pose pairs (42 tip / AR-marker poses, eye-to-hand): the same
  graph on measured poses against OpenCV's methods and camodocal's stored answer.

Prints the "Real data" section of BENCHMARKS.md; ``--update FILE`` puts it into FILE in place
of the old one. Every figure comes from the library functions the CLI calls.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from benchmarks import opencv_handeye as he
from posegraph_map.boards.calibrate import calibrate_board_session
from posegraph_map.boards.graph import BoardView, rotation_mean, refine_board_graph
from posegraph_map.boards.targets import parse_target
from posegraph_map.geometry import angle_between_rad, invert, make_T, matrix_from_rotvec
from posegraph_map.importers.images import import_images
from posegraph_map.importers.poses import read_opencv_pose_pairs
from posegraph_map.session import load_session

REPO = Path(__file__).resolve().parents[1]
# ../shared/data beside the repository (as in CI); POSEGRAPH_MAP_SHARED_DATA points elsewhere (a git worktree)
DATA = Path(os.environ.get("POSEGRAPH_MAP_SHARED_DATA", REPO.parent / "shared" / "data"))
VISP = DATA / "visp_handeye_franka_d435"
JHU = DATA / "jhu_camodocal_handeye_pairs"
SECTION = "## Real data"

# ViSP's published answers (EXPECTED_visp_doc_output.txt in each folder): [t m, theta-u rad]
VISP_EMC = ([0.05771519632, -0.03392488515, -0.04227690244], [0.001783530191, 0.009173747947, 1.581782359])
VISP_RMC = ([0.9540358034, -0.05123574465, 0.4762201018], [-1.104108108, -1.112745553, 1.289540899])
EYE_IN_HAND_BOUND = (1.5, 0.15)  # mm, deg: the bound against ViSP's eMc


def pose_of(t_tu) -> np.ndarray:
    return make_T(matrix_from_rotvec(np.array(t_tu[1])), np.array(t_tu[0]))


def difference(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """(mm, deg) between two poses: translation distance and rotation angle."""
    d = invert(T_a) @ T_b
    return float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3]) * 1e3), float(np.degrees(angle_between_rad(np.eye(3), d[:3, :3])))


def covered(T_est: np.ndarray, cov: np.ndarray, T_ref: np.ndarray) -> dict:
    """Tangent difference (rotation first) whitened per axis by the covariance, and its Mahalanobis distance."""
    import gtsam

    xi = gtsam.Pose3.Logmap(gtsam.Pose3(T_est).between(gtsam.Pose3(T_ref)))
    sigma = np.sqrt(np.diag(cov))
    z = xi / sigma
    return {"max_abs_z": float(np.max(np.abs(z))), "mahalanobis": float(np.sqrt(xi @ np.linalg.solve(cov, xi))),
            "sigma_mm": (sigma[3:] * 1e3).tolist(), "sigma_deg": np.degrees(sigma[:3]).tolist()}


def _board_session(src: Path, target: str, mount: str, work: Path):
    session_dir = work / src.name
    import_images(src, session_dir, "visp", src / "franka_camera.xml", parse_target(target), mount=mount)
    return load_session(session_dir)


def visp_eye_in_hand(work: Path) -> dict:
    src = VISP / "data-eye-in-hand"
    t0 = time.perf_counter()
    session = _board_session(src, "chessboard:9x6:0.0236", "eye-in-hand", work)
    cal = calibrate_board_session(session, parse_target("chessboard:9x6:0.0236"))
    seconds = time.perf_counter() - t0
    g = cal.graph
    ref = pose_of(VISP_EMC)
    mm, deg = difference(g.T_hand_camera, ref)
    hands = [session.capture_by_id(cid).T_base_hand for cid in cal.used]
    # OpenCV's methods on the same detections (the PnP start poses of the graph's views)
    from posegraph_map.boards.detect import board_pose_pnp, detect_board

    target = parse_target("chessboard:9x6:0.0236")
    targets = [board_pose_pnp(detect_board(session.read_color(session.capture_by_id(cid)), target), target, session.camera.K)[0]
               for cid in cal.used]
    opencv = {m: difference(he.calibrate(hands, targets, m), ref) for m in he.ALL_METHODS}
    return {"mm": mm, "deg": deg, "cover": covered(g.T_hand_camera, g.cov_hand_eye, ref), "views": len(cal.used),
            "reproj_px": float(np.sqrt(np.mean(np.square(list(g.reprojection_rms_px.values()))))),
            "arm_median": tuple(np.median(np.array(list(g.arm_residual.values())), axis=0)),
            "sigmas": g.sigmas, "start": difference(g.T_hand_camera_start, ref), "opencv": opencv, "seconds": seconds,
            "warnings": cal.warnings}


def visp_eye_to_hand(work: Path) -> dict:
    src = VISP / "data-eye-to-hand"
    target = "apriltag:1x1:0.048:0:36h11:10"
    t0 = time.perf_counter()
    session = _board_session(src, target, "eye-to-hand", work)
    cal = calibrate_board_session(session, parse_target(target), mount="eye-to-hand")
    seconds = time.perf_counter() - t0
    g = cal.graph
    ref = pose_of(VISP_RMC)
    mm, deg = difference(g.T_hand_camera, ref)
    return {"mm": mm, "deg": deg, "cover": covered(g.T_hand_camera, g.cov_hand_eye, ref), "views": len(cal.used),
            "reproj_px": float(np.sqrt(np.mean(np.square(list(g.reprojection_rms_px.values()))))),
            "arm_median": tuple(np.median(np.array(list(g.arm_residual.values())), axis=0)),
            "start": difference(g.T_hand_camera_start, ref), "seconds": seconds, "warnings": cal.warnings,
            "t": g.T_hand_camera[:3, 3].tolist()}


def _mean_pose(Ts: list[np.ndarray]) -> np.ndarray:
    return make_T(rotation_mean([T[:3, :3] for T in Ts]), np.mean([T[:3, 3] for T in Ts], axis=0))


def pair_consistency(pairs, T_base_camera: np.ndarray, T_hand_marker: np.ndarray) -> tuple[float, float]:
    """Median (deg, mm) between each measured marker pose and camera^-1 . tip . marker."""
    rot, tr = [], []
    for T_base_hand, T_camera_marker in pairs:
        d = invert(invert(T_base_camera) @ T_base_hand @ T_hand_marker) @ T_camera_marker
        rot.append(np.degrees(angle_between_rad(np.eye(3), d[:3, :3])))
        tr.append(np.linalg.norm(d[:3, 3]) * 1e3)
    return float(np.median(rot)), float(np.median(tr))


def jhu_pairs() -> dict:
    pairs = read_opencv_pose_pairs(JHU / "TransformPairsInput.yml")
    fs = cv2.FileStorage(str(JHU / "CalibratedTransform.yml"), cv2.FILE_STORAGE_READ)
    Y_camodocal = fs.getNode("ArmTipToMarkerTagTransform").mat()
    fs.release()
    t0 = time.perf_counter()
    views = [BoardView(i, invert(T1), T_camera_board=T2) for i, (T1, T2) in enumerate(pairs)]  # eye-to-hand: hand inverted
    g = refine_board_graph(views, np.eye(3), np.eye(4))
    seconds = time.perf_counter() - t0
    Z, Y = g.T_hand_camera, g.T_world_board  # T_base_camera, T_hand_marker
    rows = {"posegraph-map": {"consistency": pair_consistency(pairs, Z, Y), "Y_vs_camodocal": difference(Y, Y_camodocal),
                              "vs_graph": (0.0, 0.0)}}
    Z_cam = _mean_pose([T1 @ Y_camodocal @ invert(T2) for T1, T2 in pairs])
    rows["camodocal (stored)"] = {"consistency": pair_consistency(pairs, Z_cam, Y_camodocal), "Y_vs_camodocal": (0.0, 0.0),
                                  "vs_graph": difference(Y_camodocal, Y)}
    for m in he.ALL_METHODS:
        Zm = he.calibrate([invert(T1) for T1, _ in pairs], [T2 for _, T2 in pairs], m)
        Ym = _mean_pose([invert(T1) @ Zm @ T2 for T1, T2 in pairs])
        rows[f"opencv-{m}"] = {"consistency": pair_consistency(pairs, Zm, Ym), "Y_vs_camodocal": difference(Ym, Y_camodocal),
                               "vs_graph": difference(Ym, Y)}
    sig = np.sqrt(np.diag(g.cov_board))
    return {"rows": rows, "pairs": len(pairs), "seconds": seconds, "sigmas": g.sigmas,
            "Y_sigma_mm": (sig[3:] * 1e3).tolist(), "Y_sigma_deg": np.degrees(sig[:3]).tolist(), "warnings": g.warnings}


def _verdict(ok: bool) -> str:
    return "**met**" if ok else "**not met**"


def section(ein: dict | None, eth: dict | None, jhu: dict | None) -> str:
    md = [SECTION, "",
          "Third-party recordings of real robots in `../shared/data` (read in place, never copied: the ViSP sets are "
          "GPL-2.0-or-later, the JHU pairs BSD-2-Clause). Regenerate this section with "
          "`python -m benchmarks.real_data --update BENCHMARKS.md`; the same figures are asserted by "
          "`tests/test_real_data.py`. Differences are translation distance and rotation angle.", ""]
    if ein is not None:
        c = ein["cover"]
        ok_bound = ein["mm"] < EYE_IN_HAND_BOUND[0] and ein["deg"] < EYE_IN_HAND_BOUND[1]
        ok_cover = c["max_abs_z"] < 3.0
        md += ["### ViSP Franka + D435, eye in hand (8 chessboard views)", "",
               "    posegraph-map import-images ../shared/data/visp_handeye_franka_d435/data-eye-in-hand /tmp/franka \\",
               "        --poses visp --intrinsics ../shared/data/visp_handeye_franka_d435/data-eye-in-hand/franka_camera.xml \\",
               "        --target chessboard:9x6:0.0236",
               "    posegraph-map calibrate /tmp/franka --out /tmp/franka_hand_eye.yaml --report /tmp/franka_calib.json", "",
               "| figure | value | bound | |", "|---|---|---|---|",
               f"| eMc against ViSP's published eMc | {ein['mm']:.3f} mm, {ein['deg']:.4f} deg | 1.5 mm, 0.15 deg | {_verdict(ok_bound)} |",
               f"| difference in the estimate's own sigmas (largest axis; Mahalanobis) | {c['max_abs_z']:.2f} sigma; {c['mahalanobis']:.2f} "
               f"| 3 sigma covers it | {_verdict(ok_cover)} |",
               f"| 1-sigma of eMc (x, y, z) | {', '.join(f'{v:.2f}' for v in c['sigma_mm'])} mm; "
               f"{', '.join(f'{v:.3f}' for v in c['sigma_deg'])} deg | | |",
               f"| closed-form start (OpenCV Park) against ViSP | {ein['start'][0]:.3f} mm, {ein['start'][1]:.4f} deg | | |",
               f"| corner reprojection RMS | {ein['reproj_px']:.3f} px ({ein['views']} views) | | |",
               f"| arm against refined camera, median | {ein['arm_median'][0]:.2f} mm, {ein['arm_median'][1]:.3f} deg "
               "(ViSP: 5.4 mm, 0.46 deg mean residual) | | |",
               f"| sigmas estimated from the residuals | corner {ein['sigmas']['corner_px']:.3f} px, arm "
               f"{ein['sigmas']['arm_translation_m'] * 1e3:.2f} mm / {np.degrees(ein['sigmas']['arm_rotation_rad']):.3f} deg | | |",
               f"| import + calibrate time | {ein['seconds']:.1f} s | | |", "",
               "OpenCV's methods on the same corners (PnP per view) against ViSP's eMc: "
               + ", ".join(f"{m} {v[0]:.2f} mm / {v[1]:.3f} deg" for m, v in ein["opencv"].items()) + ".", "",
               "The graph weighs the arm against the corners with sigmas it estimates from the residuals (variance "
               "components), so it is not the same estimator as ViSP's; the two differ by a fraction of the estimate's "
               "own sigma. The covariance carries the arm's few-millimetre inconsistency (ViSP's own residuals), not "
               "just the pixel noise.", ""]
    if eth is not None:
        c = eth["cover"]
        md += ["### ViSP Franka + D435, eye to hand (one AprilTag 36h11, id 10, 48 mm, on the hand)", "",
               "    posegraph-map import-images ../shared/data/visp_handeye_franka_d435/data-eye-to-hand /tmp/tag \\",
               "        --poses visp --intrinsics ../shared/data/visp_handeye_franka_d435/data-eye-to-hand/franka_camera.xml \\",
               "        --target apriltag:1x1:0.048:0:36h11:10 --mount eye-to-hand",
               "    posegraph-map calibrate /tmp/tag --out /tmp/tag_base_camera.yaml", "",
               "| figure | value |", "|---|---|",
               f"| rMc (T_base_camera) against ViSP's published rMc | {eth['mm']:.2f} mm, {eth['deg']:.3f} deg |",
               f"| in the estimate's own sigmas (largest axis; Mahalanobis) | {c['max_abs_z']:.2f} sigma; {c['mahalanobis']:.2f} |",
               f"| 1-sigma of rMc (x, y, z) | {', '.join(f'{v:.2f}' for v in c['sigma_mm'])} mm; "
               f"{', '.join(f'{v:.3f}' for v in c['sigma_deg'])} deg |",
               f"| closed-form start (OpenCV Park) against ViSP | {eth['start'][0]:.2f} mm, {eth['start'][1]:.3f} deg |",
               f"| tag-corner reprojection RMS | {eth['reproj_px']:.3f} px ({eth['views']} views) |",
               f"| arm against refined tag pose, median | {eth['arm_median'][0]:.2f} mm, {eth['arm_median'][1]:.3f} deg |", "",
               "ViSP computes its tag poses with its own detector; here they come from OpenCV's AprilTag detector and the "
               "four corners of one 48 mm tag enter the graph directly. ViSP's rMc is a reference, not the truth: its own "
               "residuals are 0.51 deg / 2.35 mm per view, so the sigma count above (ours alone) overstates the "
               "disagreement; no bound is set by the issue for this set.", ""]
    if jhu is not None:
        md += [f"### JHU handeye_calib_camodocal pose pairs ({jhu['pairs']} tip / AR-marker poses, eye to hand)", "",
               "    python -m benchmarks.real_data      # no images: the measured marker poses enter the graph as pose factors", "",
               "No ground truth exists; each method is scored by how well its (T_base_camera, T_tip_marker) explains "
               "the measured marker poses (median over the 42 pairs), and compared with camodocal's stored "
               "T_tip_marker (`CalibratedTransform.yml`).", "",
               "| method | median pose residual deg / mm | T_tip_marker vs camodocal's mm / deg | vs posegraph-map mm / deg |",
               "|---|---|---|---|"]
        for name, r in jhu["rows"].items():
            md.append(f"| {name} | {r['consistency'][0]:.2f} / {r['consistency'][1]:.1f} | {r['Y_vs_camodocal'][0]:.1f} / "
                      f"{r['Y_vs_camodocal'][1]:.2f} | {r['vs_graph'][0]:.1f} / {r['vs_graph'][1]:.2f} |")
        s = jhu["sigmas"]
        md += ["", f"posegraph-map's T_tip_marker 1-sigma: {', '.join(f'{v:.2f}' for v in jhu['Y_sigma_mm'])} mm, "
               f"{', '.join(f'{v:.2f}' for v in jhu['Y_sigma_deg'])} deg; marker-pose sigmas estimated from the residuals: "
               f"{np.degrees(s['pose_rotation_rad']):.2f} deg, {s['pose_translation_m'] * 1e3:.2f} mm per axis; "
               f"{jhu['seconds']:.2f} s.", ""]
    return "\n".join(md).rstrip() + "\n"


def update_file(path: Path, text: str) -> None:
    """Replace the file's "## Real data" section (up to the next "## " heading) with ``text``, or append it."""
    old = path.read_text() if path.exists() else ""
    pattern = re.compile(r"^## Real data\n.*?(?=^## |\Z)", re.S | re.M)
    new = pattern.sub(lambda _: text + "\n", old) if pattern.search(old) else old.rstrip() + "\n\n" + text
    path.write_text(new.rstrip() + "\n")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--update", type=Path, help="put the section into this Markdown file (e.g. BENCHMARKS.md)")
    args = parser.parse_args(argv)
    if not DATA.is_dir():
        print(f"{DATA} is absent: nothing to check", file=sys.stderr)
        return 1
    with tempfile.TemporaryDirectory() as tmp:
        ein = visp_eye_in_hand(Path(tmp)) if (VISP / "data-eye-in-hand").is_dir() else None
        eth = visp_eye_to_hand(Path(tmp)) if (VISP / "data-eye-to-hand").is_dir() else None
    jhu = jhu_pairs() if JHU.is_dir() else None
    text = section(ein, eth, jhu)
    print(text)
    if args.update:
        update_file(args.update, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
