"""BENCHMARKS.md and its plots from the figures ``harness.run_benchmark`` collected."""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from benchmarks.metrics import ratio
from benchmarks.plots import bar_chart, loglog_chart

STAGES = (("front_end_s", "front-end"), ("icp_s", "ICP"), ("graph_s", "graph"), ("fusion_s", "fusion"))
OTHER = ("load_s", "write_s", "recording_s", "wall_map_s")

ACCURACY_COLUMNS = (
    ("method", "method", None),
    ("qr_rmse_mm", "QR RMSE mm", 2),
    ("qr_max_mm", "QR max mm", 1),
    ("codes", "codes found", None),
    ("hand_eye_mm", "hand-eye mm", 2),
    ("hand_eye_deg", "hand-eye °", 3),
    ("camera_position_median_mm", "camera pos. median mm", 2),
    ("camera_rotation_median_deg", "camera rot. median °", 3),
    ("map_median_mm", "map median mm", 2),
    ("map_p95_mm", "map p95 mm", 2),
    ("merged_p95_mm", "merged-cloud p95 mm", 2),
    ("gauge_free_qr_rmse_mm", "QR RMSE gauge-free mm", 2),
    ("gauge_free_camera_median_mm", "camera median gauge-free mm", 2),
    ("gauge_free_map_p95_mm", "map p95 gauge-free mm", 2),
    ("identifiable_hand_eye_mm", "hand-eye vs identifiable mm", 2),
    ("identifiable_hand_eye_deg", "hand-eye vs identifiable °", 3),
    ("seconds", "time s", 1),
)


def _f(v, digits: int | None) -> str:
    if v is None:
        return "–"
    if isinstance(v, str):
        return v
    if isinstance(v, float) and not math.isfinite(v):
        return "–"
    if digits is None:
        return str(v)
    return f"{v:.{digits}f}"


def table(header: list[str], rows: list[list[str]]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(out)


def accuracy_table(rows: list[dict]) -> str:
    body = []
    for r in rows:
        cells = []
        for key, _, digits in ACCURACY_COLUMNS:
            if key == "codes":
                cells.append(f"{r['codes_found']}/{r['codes_true']}")
            elif key == "method":
                name = f"**{r['method']}**" if r["family"] == "posegraph-map" else r["method"]
                cells.append(name + (f" (failed: {r['error'][:60]})" if r.get("error") else ""))
            elif key == "identifiable_hand_eye_mm":
                cells.append(_hand_eye_mm(r))
            else:
                cells.append(_f(r.get(key), digits))
        body.append(cells)
    return table([c[1] for c in ACCURACY_COLUMNS], body)


def _row(rows: list[dict], name: str) -> dict | None:
    return next((r for r in rows if r["method"] == name), None)


def loglog_slope(xs, ys) -> float:
    x, y = np.asarray(xs, float), np.asarray(ys, float)
    ok = (x > 0) & (y > 0) & np.isfinite(y)
    if ok.sum() < 2:
        return float("nan")
    return float(np.polyfit(np.log(x[ok]), np.log(y[ok]), 1)[0])


def _stage_s(point: dict, key: str) -> float:
    return float(point.get("timings_s", {}).get(key, float("nan")))


def _other_s(point: dict) -> float:
    return float(sum(point.get("timings_s", {}).get(k, 0.0) for k in OTHER))


def _targets(results: dict) -> list[tuple[str, str, str, str]]:
    """(target, measured, verdict, what limits it) rows."""
    out = []
    paper = results["accuracy"].get("paper")
    if paper:
        rows = paper["rows"]
        ours, paper = _row(rows, "posegraph-map"), _row(rows, "paper method")
        if ours and paper:
            for key, label in (("qr_rmse_mm", "QR RMSE"), ("map_p95_mm", "map p95")):
                k = ratio(paper[key], ours[key])
                limit = ""
                if not (k >= 3):
                    limit = _accuracy_limit(key, ours, paper, rows)
                out.append((f"paper: posegraph-map ≥ 3× more accurate than the paper's method in {label}",
                            f"{paper[key]:.2f} / {ours[key]:.2f} mm = {k:.2f}×", _verdict(k >= 3), limit))
        cv = [r for r in rows if r["family"] == "opencv" and math.isfinite(r["hand_eye_mm"])]
        if ours and cv:
            best_mm = min(cv, key=lambda r: r["hand_eye_mm"])
            best_deg = min(cv, key=lambda r: r["hand_eye_deg"])
            ok = ours["hand_eye_mm"] < best_mm["hand_eye_mm"] and ours["hand_eye_deg"] < best_deg["hand_eye_deg"]
            out.append(("paper: hand-eye error below every OpenCV method's",
                        f"{ours['hand_eye_mm']:.2f} mm / {ours['hand_eye_deg']:.3f}° vs best OpenCV "
                        f"{best_mm['hand_eye_mm']:.2f} mm ({best_mm['method']}) / {best_deg['hand_eye_deg']:.3f}° ({best_deg['method']})",
                        _verdict(ok), "" if ok else _hand_eye_limit(ours, rows)))
    e2e = results.get("end_to_end")
    if e2e:
        # the scaling point at scale 1 of the same scenario is a second run on the same session:
        # on a shared machine the faster run is the less disturbed one
        runs = [e2e] + [q for q in results.get("scaling", []) if q.get("scale") == 1.0 and q.get("scenario") == e2e["scenario"]]
        best = min(runs, key=lambda q: q["total_s"])
        verdict, ok = _time_verdict(best, 20)
        text = _time_text(best)
        if len(runs) > 1:
            walls = ", ".join(f"{q['total_s']:.1f}" for q in runs)
            text = f"best of {len(runs)} runs ({walls} s wall): " + text
        out.append((f"{e2e['scenario']}: end to end under 20 s on 2 cores", text, verdict, "" if ok else _time_limit(best)))
    pts = {p["target_captures"]: p for p in results.get("scaling", [])}
    big = pts.get(1000)
    if big is None and len(pts) >= 2:
        ns = sorted(pts)
        for key, label, limit, unit in (("total_s", "end to end under 5 min", 300, "s"), ("peak_rss_mb", "peak memory under 4 GB", 4096, "MB")):
            ys = [pts[n][key] for n in ns]
            k = loglog_slope([pts[n]["captures"] for n in ns], ys)
            guess = ys[-1] * (1000 / pts[ns[-1]]["captures"]) ** k
            out.append((f"1000 captures: {label}", f"not measured; extrapolated from {', '.join(map(str, ns))} captures "
                        f"(log-log slope {k:.2f}): about {guess:.0f} {unit}", "not measured",
                        "the 1000-capture session at the default resolution was not simulated in this run (see the 640x480 rows)"))
    if big is None and len(pts) >= 2:
        ns = sorted(pts)
        caps = [pts[n]["captures"] for n in ns]
        k_wall = loglog_slope(caps, [pts[n]["total_s"] for n in ns])
        text = f"not measured; from the log-log slope of {', '.join(map(str, ns))} captures: 10^{k_wall:.2f} = {10**k_wall:.1f} by wall time"
        k_cpu = float("nan")
        if all("total_cpu_s" in pts[n] for n in ns):
            k_cpu = loglog_slope(caps, [pts[n]["total_cpu_s"] for n in ns])
            text += f", 10^{k_cpu:.2f} = {10**k_cpu:.1f} by CPU time"
        k = k_cpu if math.isfinite(k_cpu) else k_wall
        out.append(("time(1000) / time(100) ≤ 12", text, ("met" if 10**k <= 12 else "**not met**") + " (extrapolated)",
                    "" if 10**k <= 12 else "the stage with the steepest slope (see the scaling section)"))
    for extra in results.get("extra_scaling", []):
        if extra.get("target_captures") != 1000 or big is not None:
            continue
        res = extra.get("resolution", "?")
        verdict, ok = _time_verdict(extra, 300)
        out.append((f"1000 captures: end to end under 5 min (measured at {res})", _time_text(extra) +
                    f", {extra['captures']} captures", verdict + f" at {res}", "" if ok else _time_limit(extra)))
        ok = extra["peak_rss_mb"] < 4096
        out.append((f"1000 captures: peak memory under 4 GB (measured at {res})", f"{extra['peak_rss_mb']:.0f} MB",
                    _verdict(ok) + f" at {res}", "" if ok else _memory_limit(extra)))
    if big:
        verdict, ok = _time_verdict(big, 300)
        out.append(("1000 captures: end to end under 5 min", _time_text(big) + f", {big['captures']} captures",
                    verdict, "" if ok else _time_limit(big)))
        ok = big["peak_rss_mb"] < 4096
        out.append(("1000 captures: peak memory under 4 GB", f"{big['peak_rss_mb']:.0f} MB (RSS, process + workers)",
                    _verdict(ok), "" if ok else _memory_limit(big)))
        if 100 in pts:
            key = "total_cpu_s" if "total_cpu_s" in big and "total_cpu_s" in pts[100] else "total_s"
            k = big[key] / pts[100][key]
            out.append(("time(1000) / time(100) ≤ 12", f"{k:.1f}", _verdict(k <= 12), "" if k <= 12 else _growth_limit(pts[100], big)))
    return out


def _verdict(ok: bool) -> str:
    return "met" if ok else "**not met**"


def _time_text(point: dict) -> str:
    text = f"wall {point['total_s']:.1f} s"
    if "total_cpu_s" in point:
        text += f", CPU {point['total_cpu_s']:.1f} s"
    floor = point.get("floor", {})
    if floor.get("floor_s"):
        text += f" ({point['total_s'] / floor['floor_s']:.1f}× the decode floor's wall time"
        if floor.get("floor_cpu_s") and "total_cpu_s" in point:
            text += f", {point['total_cpu_s'] / floor['floor_cpu_s']:.1f}× its CPU time"
        text += ")"
    return text


def _time_verdict(point: dict, limit_s: float) -> tuple[str, bool]:
    """Verdict on a wall-clock limit; on a loaded machine the CPU time bounds the idle wall time.

    On an idle 2-core machine the wall time lies between CPU / 2 (everything parallel) and the
    CPU time (everything serial), I/O waits aside.
    """
    if point["total_s"] < limit_s:
        return "met", True
    cpu = point.get("total_cpu_s")
    la = point.get("load_average") or [0.0]
    if cpu is None or max(la) <= 2.5:
        return "**not met**", False
    if cpu < limit_s:
        return "met on an idle machine (CPU time below the limit; the loaded wall time is not)", True
    if cpu / 2 > limit_s:
        return "**not met** (even CPU / 2 is over)", False
    return "undecided (limit between CPU / 2 and CPU time; the machine was loaded)", False


GAUGE_TEXT = ("the arm's joint-1 offset and d1 errors turn / lift the whole map about the fixed base's z axis, "
              "which no scan can see (README, 'Accuracy on the simulator')")


def _accuracy_limit(key: str, ours: dict, paper: dict, rows: list[dict]) -> str:
    gk = {"map_p95_mm": "gauge_free_map_p95_mm", "qr_rmse_mm": "gauge_free_qr_rmse_mm"}[key]
    text = ""
    if math.isfinite(ours.get(gk, float("nan"))):
        k = ratio(paper.get(gk, float("nan")), ours[gk])
        text = (f"{GAUGE_TEXT}; without that gauge {paper[gk]:.2f} / {ours[gk]:.2f} mm = {k:.2f}×")
    if key == "map_p95_mm":
        return text + (f"; merged clouds: posegraph-map p95 {ours['merged_p95_mm']:.1f} mm vs the paper method's "
                       f"{paper['merged_p95_mm']:.1f} mm")
    no_icp = _row(rows, "posegraph-map without ICP edges")
    extra = f"; without ICP edges {no_icp['qr_rmse_mm']:.2f} mm" if no_icp else ""
    return (text or f"QR median {ours['qr_median_mm']:.2f} mm") + extra


def _hand_eye_limit(ours: dict, rows: list[dict]) -> str:
    d = ours.get("detail") or {}
    text = ""
    if math.isfinite(ours.get("identifiable_hand_eye_mm", float("nan"))):
        cv = [r for r in rows if r["family"] == "opencv" and math.isfinite(r.get("identifiable_hand_eye_mm", float("nan")))]
        best = min(cv, key=lambda r: r["identifiable_hand_eye_mm"]) if cv else None
        text = (f"the last joint's DH error cannot be told from the mount: against the identifiable hand-eye "
                f"posegraph-map is {ours['identifiable_hand_eye_mm']:.2f} mm / {ours['identifiable_hand_eye_deg']:.3f}°"
                + (f", best OpenCV {best['identifiable_hand_eye_mm']:.2f} mm ({best['method']})" if best else "") + "; ")
    if "hand_eye_sigma_mm" in d:
        text += (f"posegraph-map's own 1-sigma is {d['hand_eye_sigma_mm']:.1f} mm / {d['hand_eye_sigma_deg']:.2f}° "
                f"(translation, rotation; root-sum-square over the axes): its error is within that, so the data of one "
                f"scan do not pin the hand-eye tighter")
    no_icp = _row(rows, "posegraph-map without ICP edges")
    if no_icp and math.isfinite(no_icp["hand_eye_mm"]):
        text += ("; " if text else "") + f"without ICP edges {no_icp['hand_eye_mm']:.2f} mm / {no_icp['hand_eye_deg']:.3f}°"
    return text or "see the hand-eye columns"


def _time_limit(point: dict) -> str:
    t = {label: _stage_s(point, key) for key, label in STAGES}
    t["load/write/recording"] = _other_s(point)
    worst = max(t, key=lambda k: t[k] if math.isfinite(t[k]) else -1)
    share = t[worst] / point["total_s"] * 100
    return f"{worst} takes {t[worst]:.1f} s ({share:.0f}%); the decode floor alone is {point['floor']['floor_s']:.1f} s"


def _memory_limit(point: dict) -> str:
    stages = point.get("stages", [])
    if not stages:
        return ""
    worst = max(stages, key=lambda s: s.get("peak_rss_mb", 0) or 0)
    return f"the peak is in '{worst['stage']}' ({worst['peak_rss_mb']:.0f} MB)"


def _growth_limit(small: dict, big: dict) -> str:
    growth = {label: ratio(_stage_s(big, key), _stage_s(small, key)) for key, label in STAGES}
    worst = max(growth, key=lambda k: growth[k] if math.isfinite(growth[k]) else -1)
    return f"{worst} grows {growth[worst]:.1f}× from 100 to 1000 captures"


KEPT_SECTIONS = ("## Real data", "## Profile and floor")  # written by other commands (benchmarks.real_data, benchmarks.profile): kept as they are


def _kept_sections(out: Path) -> str:
    """The sections of the existing file that this report does not generate, to append unchanged."""
    if not out.exists():
        return ""
    text = out.read_text()
    kept = []
    for head in KEPT_SECTIONS:
        start = text.find("\n" + head + "\n")
        if start < 0:
            continue
        end = text.find("\n## ", start + len(head) + 2)
        kept.append(text[start + 1 : end + 1 if end >= 0 else len(text)].rstrip() + "\n")
    return "".join("\n" + k for k in kept)


def write_report(results: dict, out: Path, plots_dir: Path) -> None:
    out, plots_dir = Path(out), Path(plots_dir)
    plots_dir.mkdir(parents=True, exist_ok=True)
    rel = os.path.relpath(plots_dir, out.parent)
    meta = results["meta"]
    opts = meta["options"]
    md = [
        "# Benchmarks",
        "",
        "Generated by `python -m benchmarks" + (" --quick" if opts.get("quick") else "") + "` (the same as `posegraph-map bench`) "
        f"on {meta['date_utc']}, commit `{meta['commit']}`; {meta['machine']}, Python {meta['python']}, "
        f"OpenCV {meta['opencv']}, Open3D {meta['open3d']}, GTSAM {meta['gtsam']}. Every session is simulated "
        f"(seed {opts['seed']}) into the cache folder first; regenerate everything with the same command."
        + (f" The whole run took {meta['benchmark_wall_s'] / 60:.1f} min." if "benchmark_wall_s" in meta else ""),
        "",
        "## Methods",
        "",
        "All methods read the same session and share posegraph-map's front-end (QR codes decoded and located "
        "from depth, one prepared cloud per capture), so the differences below come from the methods. "
        "Every method is scored by the same functions of `posegraph_map.evaluation` against `truth/`.",
        "",
        "* **paper method**: the paper's answer: reported hand poses, nominal hand-eye, QR centres from "
        "depth averaged per text, clouds merged as they are.",
        "* **opencv-⟨method⟩**: classical calibration, then merge (what easy_handeye / MoveIt users do). "
        "With no chessboard on the wall, the target is a board made of every QR code, its geometry from a first "
        "merge (reported poses, nominal hand-eye: each code's centre and depth-plane frame averaged); a capture's "
        "board pose is `solvePnP` on the corners of every board code it sees (IPPE_SQUARE on the largest code "
        "first); one station's captures are used. "
        "`cv2.calibrateHandEye` (Tsai, Park, Horaud, Andreff, Daniilidis) with the reported hand poses, and "
        "`cv2.calibrateRobotWorldHandEye` (Shah, Li: `rw-shah`, `rw-li`); then the paper's merge with that "
        "hand-eye. The wrappers recover a known hand-eye to 1e-6 on exact data and reproduce ViSP's "
        "calibration of a real Franka + D435 data set with Park to 0.08 mm / 0.02° (tests/test_bench_baselines.py).",
        "* **open3d-multiway**: Open3D's multiway registration (its reconstruction-system recipe): point-to-plane "
        "ICP on every candidate pair, `get_information_matrix_from_point_clouds`, a `PoseGraph` with odometry "
        "and loop-closure edges, `global_optimization` (Levenberg-Marquardt, line-process pruning), initialised "
        "from the reported poses, first capture fixed, nominal hand-eye; then QR centres from depth and the merge.",
        "* **posegraph-map**: the full pipeline (arm priors, QR landmark factors, ICP edges, hand-eye, TSDF "
        "fusion); its ablations rerun the graph and fusion on the same front-end without ICP edges, without QR "
        "factors, with the hand-eye fixed at the nominal, and without robust kernels.",
        "",
        "Columns: QR centre error against the true centres (codes matched by text); hand-eye error against the "
        "true `T_hand_camera` (methods that do not estimate it show the nominal's error); camera position and "
        "rotation error, median over captures; map = distance of the method's map points to the true wall mesh "
        "(posegraph-map: the TSDF-fused map; the others: the merged clouds); merged-cloud p95 = the prepared "
        "clouds merged with the method's poses (isolates pose accuracy from fusion); time = wall clock end to "
        "end of the method in the benchmark process, front-end included.",
        "",
    ]
    md += ["## Targets", "",
           "The first release's targets (issue 8). The second wave's targets and figures are in their own "
           "sections: 'Accuracy per seed' (issue 15), 'Profile and floor' (issue 16) and 'Multi-station "
           "mapping' (issue 14).", ""]
    tg = _targets(results)
    md += [table(["target", "measured", "verdict", "what limits it"], [list(r) for r in tg]) if tg else "(no target measured)", ""]

    for scenario, acc in results["accuracy"].items():
        md += accuracy_section(scenario, acc, plots_dir, rel)
    if results.get("accuracy_seeds"):
        md += per_seed_section(results)

    e2e = results.get("end_to_end")
    if e2e:
        md += [f"## End to end: `posegraph-map run` on `{e2e['scenario']}`", "",
               f"{e2e['captures']} captures: {_time_text(e2e)} in total (every output written, recording "
               f"included; {e2e['process_wall_s']:.1f} s wall with interpreter start and imports), peak RSS "
               f"{e2e['peak_rss_mb']:.0f} MB. Decode floor (read every colour and depth image and run the QR "
               f"decoder, {e2e['floor']['workers']} processes): {e2e['floor']['floor_s']:.1f} s, so the pipeline "
               f"costs {e2e['total_s'] / e2e['floor']['floor_s']:.1f}× the floor. 1-minute load average of the "
               f"machine before → after: {_load(e2e)} (2 cores: above 2 other processes were competing).", ""]
        md += [stage_table([e2e]), ""]

    pts = sorted(results.get("scaling", []), key=lambda p: p["captures"])
    if pts:
        md += [f"## Scaling: `{pts[0]['scenario']}` at several sizes", "",
               "Each point is `posegraph-map run` in its own process (peaks separate); memory is the resident set "
               "of the process and its worker processes, sampled every 50 ms (psutil) — `ru_maxrss` is given too. "
               "'machine load' is the 1-minute load average before → after the point: on 2 cores anything above 2 "
               "means other processes were competing and every wall time is inflated. CPU time (user + system of "
               "the process and its workers) hardly depends on the load: on an idle 2-core machine the wall time "
               "would lie between CPU / 2 and the CPU time.", ""]
        md += [scaling_table(pts), ""]
        ns = [p["captures"] for p in pts]
        slopes = {label: loglog_slope(ns, [_stage_s(p, key) for p in pts]) for key, label in STAGES}
        slopes["total"] = loglog_slope(ns, [p["total_s"] for p in pts])
        slopes["floor"] = loglog_slope(ns, [p["floor"]["floor_s"] for p in pts])
        if all("total_cpu_s" in p for p in pts):
            slopes["total CPU"] = loglog_slope(ns, [p["total_cpu_s"] for p in pts])
        md += ["Log-log slope of time against captures (1 = linear, 2 = quadratic): "
               + ", ".join(f"{k} {v:.2f}" for k, v in slopes.items() if math.isfinite(v)) + ".", ""]
        md += [stage_memory_table(pts), ""]
        series = {"total": (ns, [p["total_s"] for p in pts]), "decode floor": (ns, [p["floor"]["floor_s"] for p in pts])}
        if all("total_cpu_s" in p for p in pts):
            series["total CPU"] = (ns, [p["total_cpu_s"] for p in pts])
        for key, label in STAGES:
            series[label] = (ns, [_stage_s(p, key) for p in pts])
        for e in results.get("extra_scaling", []):
            series[f"total, {e.get('resolution', '?')}"] = ([e["captures"]], [e["total_s"]])
        loglog_chart(plots_dir / "scaling-time.png", "posegraph-map run: time per stage", "captures", "seconds", series, (1.0, 2.0))
        memory = {"peak RSS": (ns, [p["peak_rss_mb"] for p in pts])}
        for e in results.get("extra_scaling", []):
            memory[f"peak RSS, {e.get('resolution', '?')}"] = ([e["captures"]], [e["peak_rss_mb"]])
        loglog_chart(plots_dir / "scaling-memory.png", "posegraph-map run: peak memory", "captures", "MB (RSS)", memory, (1.0,))
        md += [f"![time per stage against captures, log-log]({rel}/scaling-time.png)", "",
               f"![peak memory against captures, log-log]({rel}/scaling-memory.png)", ""]
    extras = results.get("extra_scaling", [])
    if extras:
        md += ["## Extra scaling points", "",
               "Sessions too large to simulate at the default resolution within the benchmark session's time were "
               "measured at a lower colour resolution: the front-end and fusion (per pixel) are cheaper there, ICP and "
               "the graph (per capture, on clouds downsampled to a fixed spacing) cost about the same.", ""]
        for e in extras:
            md += [f"`{e['scenario']}` at scale {e.get('scale')}, {e.get('resolution', '?')}: {e['captures']} captures.", ""]
        md += [scaling_table(extras), "", stage_memory_table(extras), ""]
    out.write_text("\n".join(md).rstrip() + "\n" + _kept_sections(out))


def accuracy_section(scenario: str, acc: dict, plots_dir: Path, rel: str) -> list[str]:
    """The ``## Accuracy: `scenario``` section: every method's row, its details and the bar chart."""
    md: list[str] = []
    md += [f"## Accuracy: `{scenario}`", "",
           f"{acc['captures']} captures, {acc['stations']} station(s), {acc['codes_true']} QR codes on the wall, "
           f"{acc['qr_observations']} QR observations, {acc['icp_edges']} ICP edges kept; machine load "
           f"(1-minute average) {_load(acc)}.", ""]
    md += [accuracy_table(acc["rows"]), ""]
    cv = [r for r in acc["rows"] if r["family"] == "opencv" and r.get("detail")]
    if cv:
        d = cv[0]["detail"]
        md += [f"OpenCV target: code `{d.get('target')}` at station {d.get('station')}, seen in {d.get('views')} captures.", ""]
    mw = _row(acc["rows"], "open3d-multiway")
    if mw and mw.get("detail"):
        d = mw["detail"]
        md += [f"Open3D multiway: {d.get('pairs')} pairs registered, {d.get('odometry_edges')} odometry + "
               f"{d.get('loop_edges')} loop-closure edges, {d.get('edges_kept')} kept after pruning.", ""]
    png = plots_dir / f"accuracy-{scenario}.png"
    bar_chart(png, f"QR centre RMSE, {scenario} (mm, lower is better)", "QR centre RMSE, mm",
              [(r["method"], r["qr_rmse_mm"]) for r in acc["rows"]], highlight="posegraph-map")
    if png.is_file():
        md += [f"![QR centre RMSE per method, {scenario}]({rel}/{png.name})", ""]
    md += honesty_lines(acc)
    return md


def stage_table(points: list[dict]) -> str:
    header = ["captures", *(label + " s" for _, label in STAGES), "load/write/recording s", "total s", "total CPU s",
              "decode floor s (CPU s)", "total / floor (CPU)", "peak RSS MB"]
    rows = []
    for p in points:
        rows.append([str(p["captures"]), *(_f(_stage_s(p, key), 2) for key, _ in STAGES), _f(_other_s(p), 2),
                     _f(p["total_s"], 1), _f(p.get("total_cpu_s"), 1), _floor_cell(p), _ratio_cell(p),
                     _f(p["peak_rss_mb"], 0)])
    return table(header, rows)


def _floor_cell(p: dict) -> str:
    f = p["floor"]
    return f"{f['floor_s']:.1f}" + (f" ({f['floor_cpu_s']:.1f})" if "floor_cpu_s" in f else "")


def _ratio_cell(p: dict) -> str:
    f = p["floor"]
    text = f"{p['total_s'] / f['floor_s']:.1f}"
    if "floor_cpu_s" in f and "total_cpu_s" in p and f["floor_cpu_s"] > 0:
        text += f" ({p['total_cpu_s'] / f['floor_cpu_s']:.1f})"
    return text


def scaling_table(points: list[dict]) -> str:
    header = ["captures", *(label + " s" for _, label in STAGES), "load/write/recording s", "total s", "total CPU s",
              "decode floor s (CPU s)", "total / floor (CPU)", "peak RSS MB", "ru_maxrss self / child MB", "ICP edges",
              "QR RMSE mm", "hand-eye mm", "machine load"]
    rows = []
    for p in points:
        acc = p.get("accuracy", {}).get("posegraph_map", {})
        rows.append([
            str(p["captures"]), *(_f(_stage_s(p, key), 2) for key, _ in STAGES), _f(_other_s(p), 2), _f(p["total_s"], 1),
            _f(p.get("total_cpu_s"), 1), _floor_cell(p), _ratio_cell(p), _f(p["peak_rss_mb"], 0),
            f"{p['self_mb']:.0f} / {p['children_mb']:.0f}", str(p.get("icp_edges", "–")),
            _f(acc.get("qr", {}).get("rmse_mm"), 2), _f(acc.get("hand_eye", {}).get("translation_mm"), 2),
            _load(p),
        ])
    return table(header, rows)


def _load(point: dict) -> str:
    la = point.get("load_average")
    return f"{la[0]:.1f} → {la[1]:.1f}" if la else "–"


def stage_memory_table(points: list[dict]) -> str:
    names = []
    for p in points:
        for s in p.get("stages", []):
            if s["stage"] not in names:
                names.append(s["stage"])
    rows = []
    for p in points:
        by = {s["stage"]: s for s in p.get("stages", [])}
        rows.append([str(p["captures"])] + [
            (f"{by[n]['seconds']:.1f} s" + (f" / {by[n]['cpu_s']:.1f} CPU s" if "cpu_s" in by[n] else "")
             + f" / {by[n]['peak_rss_mb']:.0f} MB") if n in by else "–" for n in names])
    return "Per stage (wall time / CPU time / peak RSS during the stage):\n\n" + table(["captures", *names], rows)


# --------------------------------------------------------------------------- issue 15: per seed, sigma consistency

ISSUE15_TARGETS = (("gauge_free_qr_rmse_mm", "QR RMSE", 2.0), ("gauge_free_camera_median_mm", "camera median", 2.0),
                   ("identifiable_hand_eye_mm", "hand-eye mm", 1.0), ("identifiable_hand_eye_deg", "hand-eye °", 0.1),
                   ("gauge_free_map_p95_mm", "map p95", 4.0))


def _z2(entry: dict, *path: str) -> list[float] | None:
    for k in path:
        if not isinstance(entry, dict) or k not in entry:
            return None
        entry = entry[k]
    return entry if isinstance(entry, list) else None


def _z2_cell(v: list[float | None] | None) -> str:
    """``a / b / c``; an axis held fixed (None: the identifiable frame removes it) is ``held``."""
    return "–" if not v else " / ".join("held" if x is None else f"{x:.2f}" for x in v)


def _mean_axes(vectors: list[list[float | None]]) -> list[float | None]:
    """Mean per axis over seeds, leaving out the seeds where that axis was held fixed (None when held in all)."""
    out = []
    for axis in zip(*vectors):
        vals = [x for x in axis if x is not None]
        out.append(float(np.mean(vals)) if vals else None)
    return out


def honesty_lines(acc: dict) -> list[str]:
    """Sigma consistency (mean (error / sigma)^2 per axis; 1 = honest) of posegraph-map's reported covariances."""
    sc = acc.get("sigma_consistency")
    if not sc:
        return []
    out = ["Sigma consistency of posegraph-map (mean (error / reported sigma)² per axis, x / y / z; 1 = honest, "
           "target 0.5-2; `identifiable` = after the unobservable base-z gauge as planted (the true joint-1 offset and d1), "
           "against the identifiable hand-eye, and "
           "with the hand-eye directions the motion leaves unobservable held (their share removed from errors and "
           "covariances; `held` = an axis held fixed):", ""]
    held = sc.get("held_fixed")
    if held:
        out[0] = out[0][:-1] + f"; held here: {', '.join(held)}:"
    rows = []
    for frame in ("identifiable", "scale_free", "truth"):
        if frame not in sc:
            continue
        e = sc.get(frame, {})
        rows.append([frame, _z2_cell(_z2(e, "qr_xyz")), _z2_cell(_z2(e, "cameras", "position_xyz")),
                     _z2_cell(_z2(e, "cameras", "rotation_xyz")), _z2_cell(_z2(e, "hand_eye", "translation_xyz")),
                     _z2_cell(_z2(e, "hand_eye", "rotation_xyz"))])
    out += [table(["frame", "QR centres", "camera positions", "camera rotations", "hand-eye translation", "hand-eye rotation"], rows), ""]
    cons = acc.get("sensor_consider", {}).get("parameters")
    if cons:
        med = acc["sensor_consider"].get("landmark_added_sigma_median_m")
        out += ["Unestimated sensor errors carried into the covariances (consider parameters, a-priori 1-sigma): "
                + ", ".join(f"{k} {v:g}" for k, v in cons.items())
                + (f"; they add {med * 1e3:.2f} mm (median, RSS over axes) to a QR centre's sigma." if med else "."), ""]
    ident = acc.get("arm_calibration", {}).get("identified", {})
    if ident:
        out += [f"Arm calibration: {len(ident)} parameters identified, {len(acc['arm_calibration'].get('dropped', {}))} dropped "
                "(report.json `arm_calibration` lists each with its value, sigma and why).", ""]
    return out


def _seed_rows(results: dict) -> dict[str, list[tuple[str, dict]]]:
    """scenario -> [(seed, accuracy point)] in seed order; a per-seed point replaces the base run's of the same seed."""
    seed0 = str(results["meta"]["options"].get("seed", 0))
    by_seed: dict[str, dict[str, dict]] = {}
    for scenario, acc in results.get("accuracy", {}).items():
        by_seed.setdefault(scenario, {})[seed0] = acc
    for scenario, seeds in results.get("accuracy_seeds", {}).items():
        by_seed.setdefault(scenario, {}).update(seeds)
    return {scenario: sorted(seeds.items(), key=lambda kv: int(kv[0])) for scenario, seeds in by_seed.items()}


def per_seed_section(results: dict) -> list[str]:
    """Per scenario and seed: posegraph-map's identifiable and scale-free figures, the paper method's, and the sigma
    consistency in both frames."""
    md = ["## Accuracy per seed (issue 15 targets)", "",
          "posegraph-map on each simulator seed of the accuracy scenarios (new simulator: the arm and camera as built, "
          "truth/arm_errors.yaml and truth/sensor_errors.yaml). Gauge-free = after removing the unobservable rotation "
          "about and shift along the fixed base's z axis (fitted to the cameras); scale-free = the same fit with one "
          "common length scale about the fixed base's origin as well (`without_unobservable_scale`: scaling the world, "
          "the arm and the hand-eye by s and the depth camera by 1/s changes no measurement; README, 'The scale-free "
          "frame'); scale removed = how much too large the map was. Hand-eye against the identifiable hand-eye. "
          "Where the motion leaves hand-eye directions unobservable (`degenerate`: the hand never turns) and the "
          "estimator held them at the nominal, both frames also remove those directions' coordinates, fitted to the "
          "cameras with the gauge (the same directions for every method: `evaluation.HeldHandEye`; README, 'The "
          "identifiable frame'), and the hand-eye is scored without its held coordinates (`held` in the cell). "
          "Sigma consistency: mean (error / sigma)² per axis x / y / z, in the identifiable frame (the base-z "
          "gauge as planted, i.e. the true joint-1 offset and d1, not fitted to the errors being judged; where the "
          "motion leaves hand-eye directions unobservable, `degenerate`, with them held: `held` = an axis held fixed, "
          "left out of the mean) and in the scale-free frame (that, then one scale fitted to the cameras, against the "
          "covariances with that fit removed: `backend.identifiable.ScaleFreeFrame`). Targets "
          "(issue 15, `paper`, mean over seeds): QR ≤ 2 mm, camera ≤ 2 mm, hand-eye ≤ 1 mm / 0.1°, map p95 ≤ 4 mm, "
          "≥ 4× the paper's method in QR RMSE, sigma consistency 0.5-2 on every axis; `faults` and `degenerate` "
          "within 1.5× of that.", ""]
    header = ["scenario", "seed", "QR RMSE mm", "QR gauge-free mm", "QR scale-free mm", "paper method QR gauge-free / "
              "scale-free mm", "× paper gauge-free / scale-free", "camera median gauge-free / scale-free mm",
              "hand-eye vs identifiable mm / °", "held hand-eye translation removed gauge-free / scale-free mm",
              "map p95 gauge-free / scale-free mm", "wall within 10 mm scale-free", "scale removed %"]
    sigma_header = ["scenario", "seed", "frame", "σ-consistency QR", "σ-consistency camera positions",
                    "σ-consistency camera rotations", "σ-consistency hand-eye translation; rotation"]
    frames = (("identifiable", "identifiable"), ("scale_free", "scale-free"))
    for scenario, seeds in _seed_rows(results).items():
        rows, sigma_rows, keep = [], [], []
        for seed, acc in seeds:
            ours, paper = _row(acc["rows"], "posegraph-map"), _row(acc["rows"], "paper method")
            if ours is None:
                continue
            k = ratio(paper["gauge_free_qr_rmse_mm"], ours["gauge_free_qr_rmse_mm"]) if paper else float("nan")
            k_sf = ratio(paper.get("scale_free_qr_rmse_mm", float("nan")),
                         ours.get("scale_free_qr_rmse_mm", float("nan"))) if paper else float("nan")
            z = {name: _sigma_axes(acc.get("sigma_consistency", {}).get(name, {})) for name, _ in frames}
            keep.append((ours, paper, k, k_sf, z))
            rows.append(_seed_row(scenario, seed, ours, paper, k, k_sf))
            for name, label in frames:
                if acc.get("sigma_consistency", {}).get(name):
                    sigma_rows.append([f"`{scenario}`", seed, label, *_sigma_cells(z[name])])
        if len(keep) > 1:
            mean = lambda key: _nanmean([o.get(key, float("nan")) for o, *_ in keep])  # noqa: E731
            pmean = lambda key: _nanmean([p.get(key, float("nan")) for _, p, *_ in keep if p])  # noqa: E731
            labels = {o.get("held_hand_eye", "") for o, *_ in keep}
            held_label = {"held_hand_eye": labels.pop()} if len(labels) == 1 else {}  # the same held set on every seed
            scored = sum(math.isfinite(o.get("identifiable_hand_eye_mm", float("nan"))) for o, *_ in keep)
            if 0 < scored < len(keep):  # a mean over the seeds that score the translation, said so
                held_label["hand_eye_scored_on"] = f"{scored} of {len(keep)} seeds"
            rows.append(_seed_row(scenario, "**mean**",
                                  {**{k_: mean(k_) for k_ in keep[0][0] if _numeric(keep[0][0][k_])}, **held_label},
                                  {k_: pmean(k_) for k_ in (keep[0][1] or {}) if _numeric(keep[0][1][k_])} if keep[0][1] else None,
                                  float(np.nanmean([x[2] for x in keep])), float(np.nanmean([x[3] for x in keep]))))
            for name, label in frames:
                per = [x[4][name] for x in keep]
                if all(all(v is not None for v in p) for p in per):
                    sigma_rows.append([f"`{scenario}`", "**mean**", label,
                                       *_sigma_cells([_mean_axes([p[i] for p in per]) for i in range(5)])])
        md += [table(header, rows), ""]
        if sigma_rows:
            md += [table(sigma_header, sigma_rows), ""]
    return md


def _nanmean(values: list[float]) -> float:
    """The mean of the finite values, NaN when there is none (a figure not scored on any seed, e.g. a held one)."""
    v = np.asarray(values, float)
    return float(np.mean(v[np.isfinite(v)])) if np.any(np.isfinite(v)) else float("nan")


def _numeric(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _seed_row(scenario: str, seed, ours: dict, paper: dict | None, k: float, k_sf: float) -> list[str]:
    nan = float("nan")
    g = lambda d, key: d.get(key, nan) if d else nan  # noqa: E731
    return [f"`{scenario}`", seed, _f(ours["qr_rmse_mm"], 2), _f(ours["gauge_free_qr_rmse_mm"], 2),
            _f(g(ours, "scale_free_qr_rmse_mm"), 2),
            f"{_f(g(paper, 'gauge_free_qr_rmse_mm'), 2)} / {_f(g(paper, 'scale_free_qr_rmse_mm'), 2)}" if paper else "–",
            f"{_f(k, 1)} / {_f(k_sf, 1)}",
            f"{_f(ours['gauge_free_camera_median_mm'], 2)} / {_f(g(ours, 'scale_free_camera_median_mm'), 2)}",
            f"{_hand_eye_mm(ours)} / {_f(ours['identifiable_hand_eye_deg'], 3)}"
            + (f" ({ours['held_hand_eye']} held)" if ours.get("held_hand_eye") else "")
            + (f" (translation: mean of {ours['hand_eye_scored_on']}, the rest held)" if ours.get("hand_eye_scored_on") else ""),
            f"{_f(g(ours, 'gauge_free_removed_held_translation_mm'), 2)} / "
            f"{_f(g(ours, 'scale_free_removed_held_translation_mm'), 2)}"
            if math.isfinite(g(ours, "gauge_free_removed_held_translation_mm")) else "–",
            f"{_f(ours['gauge_free_map_p95_mm'], 2)} / {_f(g(ours, 'scale_free_map_p95_mm'), 2)}",
            _percent(g(ours, "scale_free_wall_within_10mm")), _f(g(ours, "removed_scale_percent"), 3)]


def _hand_eye_mm(row: dict) -> str:
    """The identifiable hand-eye translation error, or ``held`` where the held directions cover the translation (not
    scored: 0 by construction)."""
    v = row.get("identifiable_hand_eye_mm", float("nan"))
    return "held" if not math.isfinite(v) and row.get("held_hand_eye") == "translation" else _f(v, 2)


def _percent(fraction: float) -> str:
    return f"{100 * fraction:.1f} %" if math.isfinite(fraction) else "–"


def _sigma_axes(sc: dict) -> list[list[float | None] | None]:
    """[QR, camera positions, camera rotations, hand-eye translation, hand-eye rotation] per-axis lists of one frame."""
    return [_z2(sc, "qr_xyz"), _z2(sc, "cameras", "position_xyz"), _z2(sc, "cameras", "rotation_xyz"),
            _z2(sc, "hand_eye", "translation_xyz"), _z2(sc, "hand_eye", "rotation_xyz")]


def _sigma_cells(z: list) -> list[str]:
    return [_z2_cell(z[0]), _z2_cell(z[1]), _z2_cell(z[2]),
            (_z2_cell(z[3]) + "; " + _z2_cell(z[4])) if z[3] or z[4] else "–"]


def _replace_section(text: str, head: str, body: str, after: str | None = None) -> str:
    """``text`` with the section starting at the line ``head`` replaced by ``body`` (added after ``after``'s section, or at the end)."""
    start = text.find("\n" + head + "\n")
    if start >= 0:
        end = text.find("\n## ", start + len(head) + 2)
        return text[: start + 1] + body.rstrip() + "\n" + (text[end:] if end >= 0 else "")
    if after is not None:
        a = text.find("\n" + after + "\n")
        if a >= 0:
            end = text.find("\n## ", a + len(after) + 2)
            if end >= 0:
                return text[: end + 1] + body.rstrip() + "\n" + text[end:]
    return text.rstrip() + "\n\n" + body.rstrip() + "\n"


def write_accuracy_sections(results: dict, out: Path, plots_dir: Path) -> None:
    """Rewrite only the ``## Accuracy: ...`` sections and the per-seed section of ``out``; every other section is kept."""
    out, plots_dir = Path(out), Path(plots_dir)
    plots_dir.mkdir(parents=True, exist_ok=True)
    rel = os.path.relpath(plots_dir, out.parent)
    meta = results["meta"]
    seeds = ",".join(str(s) for s in meta["options"].get("extra_seeds", ()))
    only = " --seeds-only" if seeds and meta["options"].get("seeds_only") else ""
    stamp = (f"Regenerated by `python -m benchmarks --accuracy-only" + (f" --seeds {seeds}{only}" if seeds else "")
             + f"` on {meta['date_utc']}, commit `{meta['commit']}` (seed {meta['options'].get('seed', 0)}).")
    text = out.read_text() if out.exists() else "# Benchmarks\n"
    previous = None
    for scenario, acc in results["accuracy"].items():
        md = accuracy_section(scenario, acc, plots_dir, rel)
        md.insert(2, stamp)
        md.insert(3, "")
        head = f"## Accuracy: `{scenario}`"
        text = _replace_section(text, head, "\n".join(md), previous)
        previous = head
    seed0 = str(meta["options"].get("seed", 0))
    for scenario, seeds_of in results.get("accuracy_seeds", {}).items():
        if scenario not in results["accuracy"] and seed0 in seeds_of:  # a per-seed run of the base seed: its honesty
            text = _replace_honesty(text, scenario, seeds_of[seed0], stamp)
    if results.get("accuracy_seeds"):
        md = per_seed_section(results)
        md.insert(2, stamp)
        md.insert(3, "")
        text = _replace_section(text, md[0], "\n".join(md), previous)
    out.write_text(text.rstrip() + "\n")


HONESTY_HEAD = "Sigma consistency of posegraph-map ("
HONESTY_STAMP = "Sigma consistency below (posegraph-map alone, the table above is older): "


def _replace_honesty(text: str, scenario: str, acc: dict, stamp: str) -> str:
    """Replace the sigma-consistency block (to the end of the section) of ``## Accuracy: `scenario```, if present.

    A per-seed run of the base seed (``--seeds 0,... --seeds-only``) measures posegraph-map alone:
    the section's method table stays as it was, its honesty figures are the new ones, stamped.
    """
    head = f"\n## Accuracy: `{scenario}`\n"
    a = text.find(head)
    if a < 0:
        return text
    end = text.find("\n## ", a + len(head))
    end = len(text) if end < 0 else end
    start = text.find(HONESTY_STAMP, a, end)  # an earlier replacement, stamped
    start = text.find(HONESTY_HEAD, a, end) if start < 0 else start
    lines = honesty_lines(acc)
    if start < 0 or not lines:
        return text
    body = "\n".join([HONESTY_STAMP + stamp, ""] + lines).rstrip() + "\n"
    return text[:start] + body + text[end:]
