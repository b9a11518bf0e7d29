"""The focal lengths' half-difference estimated or not: per seed, before against after, beside the planted value.

    python -m benchmarks.aspect_check BEFORE_CACHE AFTER_CACHE [--seeds 0-3] [--scenarios paper,faults,degenerate]
    python -m benchmarks.aspect_check --runs BEFORE_OUT:AFTER_OUT:SESSION ...   # posegraph-map run outputs

A cache is what ``python -m benchmarks --accuracy-only --seeds ... --seeds-only --cache CACHE`` wrote
(``CACHE/results-accuracy/accuracy-SCENARIO-sSEED.json`` and the sessions ``CACHE/SCENARIO-sSEED-x1-base``); a run
is ``posegraph-map run SESSION --out OUT`` (``OUT/report.json``). Per seed it prints the planted focal errors
(``truth/sensor_errors.yaml`` ``focal_error_percent``), their half-difference ``d = (fx% - fy%) / 200``, whether
they differ in sign, the camera model's estimate of ``d`` with its sigma (after; ``camera_model.focal_aspect_error``),
and before -> after the identifiable and scale-free figures: identifiable hand-eye rotation (deg) and translation
(mm), gauge-free and scale-free QR RMSE and camera position median (mm), and the identifiable hand-eye rotation z
``(err / sigma)^2``. The truth is read here (evaluation), never by the library.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import yaml

from benchmarks.sigma_seeds import parse_seeds

FIGURES = (("he_deg", "HE rot deg", 4), ("he_mm", "HE t mm", 3), ("qr_gf", "QR gf mm", 3), ("qr_sf", "QR sf mm", 3),
           ("cam_gf", "cam gf mm", 3), ("cam_sf", "cam sf mm", 3), ("rz_chi2", "HE rz (e/s)^2", 2))


def planted(session: Path) -> dict:
    """fx%, fy% as built against stated, their half-difference d (a fraction) and whether they differ in sign."""
    errors = yaml.safe_load((session / "truth" / "sensor_errors.yaml").read_text())
    fx, fy = (float(v) for v in errors["focal_error_percent"])
    return {"fx_percent": fx, "fy_percent": fy, "d": (fx - fy) / 200.0, "opposite": fx * fy < 0}


def _from_point(point: dict) -> dict:
    row = next(r for r in point["rows"] if r["method"] == "posegraph-map")
    ident = point["sigma_consistency"]["identifiable"]["hand_eye"]["rotation_xyz"]
    cm = (point.get("camera_model") or {}).get("focal_aspect_error")
    return {"he_deg": row["identifiable_hand_eye_deg"], "he_mm": row["identifiable_hand_eye_mm"],
            "qr_gf": row["gauge_free_qr_rmse_mm"], "qr_sf": row["scale_free_qr_rmse_mm"],
            "cam_gf": row["gauge_free_camera_median_mm"], "cam_sf": row["scale_free_camera_median_mm"],
            "rz_chi2": ident[2], "d_hat": None if cm is None else cm["value"], "d_sigma": None if cm is None else cm["sigma"]}


def _from_report(out: Path) -> dict:
    rep = json.loads((out / "report.json").read_text())
    acc = rep["accuracy"]["posegraph_map"]
    g, sf, he = acc["without_unobservable_base_z"], acc["without_unobservable_scale"], acc["hand_eye_identifiable"]
    cm = (rep.get("camera_model") or {}).get("focal_aspect_error")
    t = he.get("translation_mm")
    return {"he_deg": he["rotation_deg"], "he_mm": t if isinstance(t, (int, float)) else math.nan,
            "qr_gf": g["qr_rmse_mm"], "qr_sf": sf["qr_rmse_mm"], "cam_gf": g["camera_position_median_mm"],
            "cam_sf": sf["camera_position_median_mm"],
            "rz_chi2": acc["sigma_consistency"]["identifiable"]["hand_eye"]["rotation_xyz"][2],
            "d_hat": None if cm is None else cm["value"], "d_sigma": None if cm is None else cm["sigma"]}


def compare(label: str, truth: dict, before: dict, after: dict) -> dict:
    return {"label": label, **truth, "before": before, "after": after}


def table(rows: list[dict]) -> str:
    head = ("seed", "fx%", "fy%", "opp", "d %", "d_hat % (sigma)") + tuple(f"{t} before->after" for _, t, _ in FIGURES)
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        a = r["after"]
        est = "-" if a["d_hat"] is None else f"{100 * a['d_hat']:+.3f} ({100 * a['d_sigma']:.3f})"
        cells = [r["label"], f"{r['fx_percent']:+.3f}", f"{r['fy_percent']:+.3f}", "yes" if r["opposite"] else "",
                 f"{100 * r['d']:+.3f}", est]
        cells += [f"{r['before'][k]:.{n}f} -> {a[k]:.{n}f}" for k, _, n in FIGURES]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def summary(rows: list[dict]) -> str:
    out = []
    for name, sel in (("opposite-sign", [r for r in rows if r["opposite"]]), ("same-sign", [r for r in rows if not r["opposite"]]),
                      ("all", rows)):
        if not sel:
            continue
        parts = []
        for k, t, n in FIGURES:
            b = np.nanmean([r["before"][k] for r in sel])
            a = np.nanmean([r["after"][k] for r in sel])
            worse = sum(r["after"][k] > r["before"][k] for r in sel)
            parts.append(f"{t} {b:.{n}f} -> {a:.{n}f} ({worse}/{len(sel)} worse)")
        est = [r for r in sel if r["after"]["d_hat"] is not None]
        if est:
            left = np.mean([abs(r["after"]["d_hat"] - r["d"]) for r in est]) * 100
            parts.append(f"mean |d_hat - d| {left:.3f} % vs mean |d| {np.mean([abs(r['d']) for r in est]) * 100:.3f} %")
        out.append(f"{name} ({len(sel)}): " + "; ".join(parts))
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("before", nargs="?", type=Path)
    ap.add_argument("after", nargs="?", type=Path)
    ap.add_argument("--seeds", default="0-3")
    ap.add_argument("--scenarios", default="paper,faults,degenerate")
    ap.add_argument("--runs", nargs="*", default=[], help="BEFORE_OUT:AFTER_OUT:SESSION triples (posegraph-map run outputs)")
    args = ap.parse_args(argv)
    rows = []
    if args.before is not None and args.after is not None:
        for scenario in args.scenarios.split(","):
            for seed in parse_seeds(args.seeds):
                name = f"accuracy-{scenario}-s{seed}.json"
                b, a = args.before / "results-accuracy" / name, args.after / "results-accuracy" / name
                if not (b.is_file() and a.is_file()):
                    continue
                session = args.after / f"{scenario}-s{seed}-x1-base"
                rows.append(compare(f"{scenario} s{seed}", planted(session), _from_point(json.loads(b.read_text())),
                                    _from_point(json.loads(a.read_text()))))
    for triple in args.runs:
        b, a, s = (Path(p) for p in triple.split(":"))
        rows.append(compare(s.name, planted(s), _from_report(b), _from_report(a)))
    if not rows:
        ap.error("nothing to compare")
    print(table(rows))
    print()
    print(summary(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
