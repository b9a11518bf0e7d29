"""The multi-station table of BENCHMARKS.md: posegraph-map, the paper's method and Open3D multiway on `large` and its variants.

    python -m benchmarks.multistation                      # large seeds 0, 1 + large_no_overlap, large_flat, five_station (seed 0)
    python -m benchmarks.multistation --runs large@0,large_flat@0 --resolution 640x480

Each run is ``SCENARIO@SEED`` or ``SCENARIO@SEED=FOLDER`` (a session already simulated with
``posegraph-map simulate SCENARIO FOLDER --seed SEED``); other sessions are simulated into
the cache first (as the main benchmark does), every method is scored by ``benchmarks.metrics.evaluate`` (the project's
evaluation), and the section between the multi-station markers of BENCHMARKS.md is
replaced (the rest of the file is left as it is). Figures: truth frame, identifiable
frame (``without_unobservable_base_z``: the fixed base's z rotation / shift removed) and scale-free
frame (``without_unobservable_scale``: one common length scale about the fixed base removed too).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

from benchmarks.markdown import replace_section
from benchmarks.sessions import capture_count, ensure_session

REPO = Path(__file__).resolve().parents[1]
BEGIN, END = "<!-- multi-station:begin -->", "<!-- multi-station:end -->"
DEFAULT_RUNS = "large@0,large@1,large_no_overlap@0,large_flat@0,five_station@0"
METHODS = {"posegraph-map": "**posegraph-map**"}


def measure(scenario: str, seed: int, cache: Path, resolution: str | None, workers: int, folder: Path | None = None) -> dict:
    """Every method on one simulated session, plus posegraph-map's station links, advice and station NEES."""
    from benchmarks.baselines import multiway_outcome, paper_method_outcome, posegraph_outcome
    from benchmarks.metrics import evaluate
    from posegraph_map.config import PipelineConfig
    from posegraph_map.evaluation import HeldHandEye
    from posegraph_map.pipeline import refine
    from posegraph_map.session import load_session, load_truth
    from posegraph_map.stages.report import accuracy

    overrides = {"imaging.resolution": resolution} if resolution else None
    if folder is None:
        folder = ensure_session(scenario, cache, seed, 1.0, overrides)
    session, truth = load_session(folder), load_truth(folder)
    load_before = os.getloadavg()[0]
    t, c = time.perf_counter(), time.process_time()
    full = refine(session, PipelineConfig(workers=workers))
    total_s, cpu_s = time.perf_counter() - t, time.process_time() - c
    front_s = float(full.timings.get("front_end_s", 0.0))
    outcomes = [posegraph_outcome(full, "posegraph-map", "posegraph-map", total_s), paper_method_outcome(full, front_s),
                multiway_outcome(full, front_s)]
    held = HeldHandEye.from_graph(full.graph)  # as the accuracy benchmark: one frame for every row (None: nothing held)
    rows = [evaluate(o, truth, session, held) for o in outcomes]
    acc = accuracy(full, truth)
    links = full.station_links.as_report() if full.station_links is not None else {}
    gauge = acc["posegraph_map"].get("without_unobservable_base_z") or {}
    fixed = next(st for st in session.stations.values() if st.fixed)
    factor_errors = pair_factor_errors(
        full.station_links.edges if full.station_links is not None else [],
        {sid: st.T_world_base for sid, st in truth.stations.items()}, fixed.T_world_base,
        gauge.get("removed_rotation_about_base_z_deg", 0.0), gauge.get("removed_shift_along_base_z_mm", 0.0))
    return {
        "scenario": scenario, "seed": seed, "folder": str(folder), "commit": code_commit(), "resolution": f"{session.camera.width}x{session.camera.height}", "captures": capture_count(folder),
        "stations": len(session.stations), "codes_true": len(truth.qr_codes), "seconds": total_s, "cpu_seconds_main": cpu_s,
        "timings_s": {k: float(v) for k, v in full.timings.items()},
        "load_average": [load_before, os.getloadavg()[0]], "rows": rows, "station_links": links,
        "advice": full.station_links.advice if full.station_links is not None else [],
        "station_nees": acc["posegraph_map"].get("stations", {}), "pair_factor_errors": factor_errors,
        "station_nees_scale_free": acc["posegraph_map"].get("stations_without_unobservable_scale", {}),
        "undetermined_warnings": [w for w in full.warnings if "not determined by the data" in w],
    }


def code_commit(repo: Path = REPO) -> str:
    """The commit of the code measured (short hash, ``+dirty`` with uncommitted changes to anything but the markdown
    files and the plots under docs/benchmarks/, which the benchmarks themselves rewrite), or '?' outside git."""
    import subprocess

    try:
        head = subprocess.run(["git", "-C", str(repo), "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              check=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(repo), "status", "--porcelain", "--untracked-files=no", "--", ".",
                                ":(exclude)*.md", ":(exclude)docs/benchmarks/*.png"], capture_output=True, text=True, check=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "?"
    return head + ("+dirty" if dirty else "")


def pair_factor_errors(edges, T_world_base_true: dict, T_world_base_fixed: np.ndarray, rotation_about_base_z_deg: float,
                       shift_along_base_z_mm: float) -> list[dict]:
    """Each station-pair factor against the truth: chi2 = xi^T H xi (xi = Log(T_a_b_true^-1 T_a_b)) over its rank.

    ``xi`` is taken in the identifiable frame (the arm error that is the map frame's gauge sits in
    every station estimate, as in ``evaluation.station_accuracy``); chi2 / rank near 1 means the
    factor's sigmas are honest, far above 1 that it claims more than the overlap determines.
    """
    from posegraph_map.evaluation import Rz
    from posegraph_map.geometry import invert, make_T, se3_log

    E = make_T(Rz(np.radians(rotation_about_base_z_deg)), [0.0, 0.0, shift_along_base_z_mm * 1e-3])
    out = []
    for e in edges:
        if e.a not in T_world_base_true or e.b not in T_world_base_true:
            continue
        T_true = invert(T_world_base_true[e.a]) @ T_world_base_true[e.b]
        xi = se3_log(invert(T_true) @ E @ np.asarray(e.T_a_b) @ invert(E))
        chi2 = float(xi @ np.asarray(e.information) @ xi)
        out.append({"stations": [e.a, e.b], "rank": int(e.rank), "chi2": chi2, "chi2_per_rank": chi2 / max(e.rank, 1),
                    "error_mrad_mm": [float(v * 1e3) for v in xi], "global_registration": bool(e.global_registration)})
    return out


def _f(v, digits: int = 1) -> str:
    return "–" if v is None or not np.isfinite(v) else f"{v:.{digits}f}"


def table(results: list[dict]) -> str:
    lines = [
        BEGIN, "## Multi-station mapping: `large` and its variants", "",
        "Generated by `python -m benchmarks.multistation` (" + time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
        + (", this table: `python -m benchmarks.multistation --keep --runs "
           + ",".join(f"{r['scenario']}@{r['seed']}={r['folder']}" for r in results if r.get("folder")) + "`"
           if any(r.get("folder") for r in results) else "")
        + "). Identifiable frame = after removing the fixed base's z rotation / shift that no scan can observe "
        "(`without_unobservable_base_z` in report.json); within 10 mm = share of the true wall's area with a map point "
        "within 10 mm (identifiable frame). Scale-free = the identifiable frame with one common length scale about "
        "the fixed base removed as well (`without_unobservable_scale`: no scan separates the map's scale from the "
        "arm's and the depth camera's together; README, 'The scale-free frame'); scale removed = how much too large "
        "the map was. Time: posegraph-map's `refine` wall clock (machine load in brackets).", "",
        "| session | method | QR RMSE mm | QR RMSE identifiable mm | QR RMSE scale-free mm | camera median mm "
        "| camera median identifiable mm | camera median scale-free mm | map p95 mm | map p95 identifiable mm "
        "| map p95 scale-free mm | wall within 10 mm | wall within 10 mm scale-free | scale removed % | codes found |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        name = f"`{r['scenario']}` seed {r['seed']} ({r['captures']} captures, {r['stations']} stations, {r['resolution']})"
        for row in r["rows"]:
            nan = float("nan")
            lines.append(
                f"| {name} | {METHODS.get(row['method'], row['method'])} | {_f(row['qr_rmse_mm'], 2)} | "
                f"{_f(row['gauge_free_qr_rmse_mm'], 2)} | {_f(row.get('scale_free_qr_rmse_mm', nan), 2)} | "
                f"{_f(row['camera_position_median_mm'], 2)} | {_f(row['gauge_free_camera_median_mm'], 2)} | "
                f"{_f(row.get('scale_free_camera_median_mm', nan), 2)} | {_f(row['map_p95_mm'], 2)} | "
                f"{_f(row['gauge_free_map_p95_mm'], 2)} | {_f(row.get('scale_free_map_p95_mm', nan), 2)} | "
                f"{_f(100 * row.get('gauge_free_wall_within_10mm', nan), 0)} % | "
                f"{_f(100 * row.get('scale_free_wall_within_10mm', nan), 0)} % | {_f(row.get('removed_scale_percent', nan), 3)} | "
                f"{row['codes_found']}/{row['codes_true']} |"
            )
            name = ""
    lines += ["", "| session | code | refine s (load) | station pairs registered | pairs with undetermined directions | "
              "stations not determined beyond their prior | station NEES mean (6 = honest) | pair factors: chi2 / rank "
              "against the truth (1 = honest) | station errors mm (translation, identifiable) | advice |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        links = r.get("station_links") or {}
        free = [f"{p['stations'][0]}-{p['stations'][1]}: {', '.join(p['undetermined'])}" for p in links.get("pairs", []) if p["undetermined"]]
        nees = (r.get("station_nees") or {}).get("nees_mean")
        nees_sf = (r.get("station_nees_scale_free") or {}).get("nees_mean")
        advice = "<br>".join(r.get("advice") or []) or "none"
        chi = ", ".join(f"{f['stations'][0]}-{f['stations'][1]}: {f['chi2_per_rank']:.1f} (rank {f['rank']})"
                        for f in r.get("pair_factor_errors") or []) or "–"
        per = (r.get("station_nees") or {}).get("per_station") or {}
        st_err = ", ".join(f"{k}: {v['translation_mm']:.0f}" for k, v in per.items()) or "–"
        lines.append(
            f"| `{r['scenario']}` seed {r['seed']} | {r.get('commit', '?')} | {r['seconds']:.0f} ({r['load_average'][0]:.0f}-{r['load_average'][1]:.0f}) | "
            f"{len(links.get('factors', []))} | {'<br>'.join(free) or 'none'} | {len(r['undetermined_warnings'])} | {_f(nees, 2)}"
            f"{f' (scale-free {nees_sf:.2f})' if nees_sf is not None else ''} | "
            f"{chi} | {st_err} | {advice} |"
        )
    lines += target_lines(results, "gauge_free", "identifiable frame, as report.json names it: the base-z gauge and the held hand-eye directions removed, the common scale kept")
    lines += target_lines(results, "scale_free", "scale-free frame: the common length scale removed too, which no scan separates: held by the same rule as the hand-eye directions, posterior / prior sigma >= 0.95; README 'The scale-free frame'")
    lines += ["", "The other targets of issue 14 (five_station was the held-out check; the pair-registration changes of 2026-12-18 were diagnosed on it too, see README):", "",
              "| session | every moving station determined beyond its prior | undetermined directions named, with advice "
              "| QR RMSE identifiable vs the paper's method | QR RMSE scale-free vs the paper's method |", "|---|---|---|---|---|"]
    for r in results:
        if r["scenario"] == "large":
            continue
        ours = next(x for x in r["rows"] if x["method"] == "posegraph-map")
        paper = next(x for x in r["rows"] if x["method"] != "posegraph-map" and "multiway" not in x["method"])
        q, qp = ours["gauge_free_qr_rmse_mm"], paper["gauge_free_qr_rmse_mm"]
        qs, qps = ours.get("scale_free_qr_rmse_mm", float("nan")), paper.get("scale_free_qr_rmse_mm", float("nan"))
        links = r.get("station_links") or {}
        named = [p for p in links.get("pairs", []) if p["undetermined"]]
        n_und = len(r["undetermined_warnings"])
        lines.append(f"| `{r['scenario']}` seed {r['seed']} | {'yes' if n_und == 0 else f'no: {n_und} not'} | "
                     f"{len(named)} pair(s) named, {len(r.get('advice') or [])} advice | {q:.2f} vs {qp:.2f} mm: "
                     f"{'not worse' if q <= qp else '**worse**'} | {_f(qs, 2)} vs {_f(qps, 2)} mm: "
                     f"{'not worse' if qs <= qps else '**worse**' if qs > qps else '–'} |")
    lines += ["", END]
    return "\n".join(lines)


def target_lines(results: list[dict], frame: str, title: str) -> list[str]:
    """Issue 14's targets on every `large` run, scored in one frame (``gauge_free`` or ``scale_free`` row keys)."""
    nan = float("nan")
    lines = ["", f"Targets of issue 14 on `large` ({title}):", "",
             "| session | QR RMSE <= 5 mm | >= 5x the paper's method | camera median <= 4 mm | map p95 <= 8 mm "
             "| >= 90 % of the wall within 10 mm | <= 90 s end to end |", "|---|---|---|---|---|---|---|"]
    for r in results:
        if r["scenario"] != "large":
            continue
        ours = next(x for x in r["rows"] if x["method"] == "posegraph-map")
        paper = next(x for x in r["rows"] if x["method"] != "posegraph-map" and "multiway" not in x["method"])
        q, qp = ours.get(f"{frame}_qr_rmse_mm", nan), paper.get(f"{frame}_qr_rmse_mm", nan)
        cov = ours.get(f"{frame}_wall_within_10mm", nan)
        cam, p95, secs = ours.get(f"{frame}_camera_median_mm", nan), ours.get(f"{frame}_map_p95_mm", nan), r["seconds"]
        cells = [(q <= 5, f"{q:.2f} mm"), (qp / q >= 5, f"{qp / q:.1f}x"), (cam <= 4, f"{cam:.2f} mm"),
                 (p95 <= 8, f"{p95:.2f} mm"), (cov >= 0.9, f"{100 * cov:.0f} %"),
                 (secs <= 90, f"{secs:.0f} s (load {r['load_average'][0]:.0f})")]
        lines.append(f"| `large` seed {r['seed']} | " + " | ".join(f"{t} {'met' if ok else '**not met**'}" for ok, t in cells) + " |")
    return lines


def write_section(md: Path, section: str) -> None:
    replace_section(md, section, BEGIN, END)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", default=DEFAULT_RUNS, help=f"comma-separated SCENARIO@SEED (default {DEFAULT_RUNS})")
    p.add_argument("--resolution", default=None, help="colour resolution override, e.g. 640x480 (default: the scenario's)")
    p.add_argument("--cache", type=Path, default=Path("/tmp/posegraph-map-bench"), help="simulated sessions and results")
    p.add_argument("--out", type=Path, default=REPO / "BENCHMARKS.md", help="markdown file whose multi-station section is replaced")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--keep", action="store_true", help="keep the earlier runs of CACHE/results/multistation.json "
                   "(runs named again are replaced): measure sessions one at a time, one table")
    args = p.parse_args(argv)
    out = args.cache / "results" / "multistation.json"
    results = json.loads(out.read_text()) if args.keep and out.is_file() else []
    for run in [r for r in args.runs.split(",") if r and r != "none"]:  # --runs none --keep: rewrite the table only
        run, _, folder = run.partition("=")
        scenario, _, seed = run.partition("@")
        print(f"multi-station: {scenario} seed {seed or 0}", flush=True)
        r = measure(scenario, int(seed or 0), args.cache, args.resolution, args.workers, Path(folder) if folder else None)
        results = [x for x in results if (x["scenario"], x["seed"]) != (scenario, r["seed"])] + [r]
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(results, indent=2, default=float))
    write_section(args.out, table(results))
    print(f"wrote the multi-station section of {args.out}")


if __name__ == "__main__":
    main()
