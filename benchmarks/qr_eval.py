"""Check the QR front-end against a simulated session's truth (``truth/``): decode rate by code
size, 3D error and covariance honesty by distance and viewing angle, time per capture.

    python -m benchmarks.qr_eval SESSION [--config JSON]

Prints markdown tables. Reads the session and its truth; writes nothing.
"""

from __future__ import annotations

import argparse
import json
import time
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from posegraph_map.qr.config import QRConfig
from posegraph_map.qr.detect import detect_codes


@dataclass
class Seen:
    """One code that truth says is in view of one capture, and what the front-end made of it."""

    text: str
    size_m: float
    distance_m: float
    angle_deg: float
    module_px: float
    decoder: str | None = None
    error_camera_m: np.ndarray | None = None
    chi2: np.ndarray | None = None  # per camera axis
    sigma_m: np.ndarray | None = None
    normal_error_deg: float | None = None
    size_error: float | None = None  # relative
    bearing_only: bool = False


@dataclass
class Evaluation:
    seen: list[Seen] = field(default_factory=list)
    wrong_texts: list[tuple[int, str]] = field(default_factory=list)
    cpu_s: list[float] = field(default_factory=list)
    wall_s: list[float] = field(default_factory=list)
    stage_s: dict[str, list[float]] = field(default_factory=lambda: defaultdict(list))


def evaluate_session(root: str | Path, config: QRConfig | None = None) -> Evaluation:
    """Run ``detect_codes`` on every capture and compare with ``truth/`` (cameras, QR codes)."""
    from posegraph_map.session import load_session, read_cameras_csv, read_qr_truth

    root = Path(root)
    session = load_session(root)
    K = session.camera
    T_world_camera = read_cameras_csv(root / "truth" / "cameras.csv")
    codes = {c.text: c for c in read_qr_truth(root / "truth" / "qr_codes.csv")}
    ev = Evaluation()
    for capture in session.captures:
        color, depth = session.read_color(capture), session.read_depth(capture)
        t0, c0 = time.perf_counter(), time.process_time()
        result = detect_codes(color, K, depth if depth.any() else None, capture.id, config)
        ev.wall_s.append(time.perf_counter() - t0)
        ev.cpu_s.append(time.process_time() - c0)
        for key, value in result.timings.items():
            ev.stage_s[key].append(value)
        found = {o.text: o for o in result.observations}
        ev.wrong_texts += [(capture.id, t) for t in found if t not in codes]
        T_camera_world = np.linalg.inv(T_world_camera[capture.id])
        for text, code in codes.items():
            p = T_camera_world[:3, :3] @ code.center_world + T_camera_world[:3, 3]
            n = T_camera_world[:3, :3] @ code.normal_world
            if p[2] <= 0.05 or n @ -p <= 0:
                continue
            uv = K.project(p)[0]
            half = code.size_m / 2 * K.fx / p[2]
            if not (half <= uv[0] < K.width - half and half <= uv[1] < K.height - half):
                continue
            angle = float(np.degrees(np.arccos(np.clip(n @ -p / np.linalg.norm(p), -1, 1))))
            seen = Seen(text, code.size_m, float(p[2]), angle, code.size_m / 21 * K.fx / p[2])
            obs = found.get(text)
            if obs is not None:
                seen.decoder = obs.decoder
                seen.bearing_only = obs.p_camera is None
                if obs.p_camera is not None:
                    e = obs.p_camera - p
                    seen.error_camera_m = e
                    seen.sigma_m = np.sqrt(np.diag(obs.cov_p_camera))
                    seen.chi2 = e**2 / np.diag(obs.cov_p_camera)
                    seen.normal_error_deg = float(np.degrees(np.arccos(np.clip(obs.normal_camera @ n, -1, 1))))
                    seen.size_error = obs.size_m / code.size_m - 1.0
            ev.seen.append(seen)
    return ev


def _error_row(label: str, rows: list[Seen]) -> str:
    e = np.array([np.linalg.norm(r.error_camera_m) for r in rows]) * 1000
    chi2 = np.array([r.chi2 for r in rows]).mean(axis=0)
    sigma = np.median(np.array([r.sigma_m for r in rows]), axis=0) * 1000
    normal = np.array([r.normal_error_deg for r in rows])
    size = np.abs([r.size_error for r in rows]) * 100
    return (
        f"| {label} | {len(rows)} | {np.median(e):.2f} | {np.percentile(e, 90):.2f} | "
        f"{', '.join(f'{s:.2f}' for s in sigma)} | {', '.join(f'{c:.2f}' for c in chi2)} | "
        f"{np.median(normal):.2f} / {normal.max():.2f} | {np.median(size):.2f} / {size.max():.2f} |"
    )


def report(ev: Evaluation) -> str:
    """Markdown tables of an evaluation."""
    out = [f"wrong texts: {len(ev.wrong_texts)}", "", "| code size mm | in view | decoded | rate | module px |", "|---|---|---|---|---|"]
    by_size: dict[float, list[Seen]] = defaultdict(list)
    for s in ev.seen:
        by_size[s.size_m].append(s)
    for size in sorted(by_size):
        rows = by_size[size]
        ok = sum(r.decoder is not None for r in rows)
        mods = [r.module_px for r in rows]
        out.append(f"| {size * 1000:.0f} | {len(rows)} | {ok} | {ok / len(rows):.0%} | {min(mods):.1f}-{max(mods):.1f} |")
    out += ["", "| module px | in view | decoded |", "|---|---|---|"]
    for lo, hi in ((0, 1.5), (1.5, 2.0), (2.0, 2.6), (2.6, 3.5), (3.5, 5.0), (5.0, 1e9)):
        rows = [s for s in ev.seen if lo <= s.module_px < hi]
        if rows:
            out.append(f"| {lo}-{hi if hi < 1e9 else 'up'} | {len(rows)} | {sum(r.decoder is not None for r in rows)} |")
    paths = Counter(s.decoder for s in ev.seen if s.decoder)
    located = [s for s in ev.seen if s.error_camera_m is not None]
    bearing = sum(s.bearing_only for s in ev.seen)
    out += ["", f"decoder paths: {dict(paths)}; located {len(located)}, bearing-only {bearing}", ""]
    head = ("| {} | n | median err mm | p90 err mm | median sigma mm (x, y, z) | mean chi2 (x, y, z) | "
            "normal err deg (median / max) | size err % (median / max) |")
    sep = "|---|---|---|---|---|---|---|---|"
    out += [head.format("distance m"), sep]
    for lo, hi in ((0, 0.3), (0.3, 0.5), (0.5, 0.8), (0.8, 1.2), (1.2, 9.0)):
        rows = [s for s in located if lo <= s.distance_m < hi]
        if rows:
            out.append(_error_row(f"{lo}-{hi}", rows))
    if located:
        out.append(_error_row("all", located))
    out += ["", head.format("angle deg"), sep]
    for lo, hi in ((0, 15), (15, 30), (30, 45), (45, 90)):
        rows = [s for s in located if lo <= s.angle_deg < hi]
        if rows:
            out.append(_error_row(f"{lo}-{hi}", rows))
    stages = {k: round(float(np.median(v)) * 1000, 1) for k, v in ev.stage_s.items()}
    out += [
        "",
        f"time per capture: CPU median {np.median(ev.cpu_s) * 1000:.0f} ms, wall median {np.median(ev.wall_s) * 1000:.0f} ms",
        f"stage wall medians (ms): {stages}",
    ]
    return "\n".join(out)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("session", type=Path)
    parser.add_argument("--config", default="{}", help="QRConfig overrides as JSON, e.g. '{\"locate\": {\"surface\": \"plane\"}}'")
    args = parser.parse_args(argv)
    config = QRConfig.model_validate(json.loads(args.config))
    print(report(evaluate_session(args.session, config)))  # noqa: T201 (a script's output)


if __name__ == "__main__":
    main()
