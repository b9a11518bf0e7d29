"""The benchmark end to end: simulate, measure in subprocesses, write BENCHMARKS.md and plots.

``run_accuracy(session_dir)`` runs every method side by side in one process on one session
(posegraph-map's front-end shared by all) and scores them with ``metrics.evaluate``;
``run_benchmark(options)`` does that per scenario in a fresh subprocess, adds the scaling
points (``point.py run`` and ``point.py floor``, one subprocess each), and writes the report.
"""

from __future__ import annotations

import json
import logging
import math
import os
import platform
import subprocess
import sys
import time
import dataclasses
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from benchmarks.sessions import capture_count, ensure_session
from posegraph_map.stages.report import graph_sigma_consistency, json_default

log = logging.getLogger(__name__)

REPO = Path(__file__).resolve().parents[1]
DEFAULT_CACHE = Path(os.environ.get("POSEGRAPH_BENCH_CACHE", "/tmp/posegraph-map-bench"))


@dataclass
class BenchOptions:
    """What one benchmark run covers (``quick`` trims it to a few minutes)."""

    out: Path = REPO / "BENCHMARKS.md"
    plots_dir: Path = REPO / "docs" / "benchmarks"
    cache: Path = DEFAULT_CACHE
    quick: bool = False
    seed: int = 0
    workers: int = 2
    accuracy_scenarios: tuple[str, ...] = ("paper", "faults", "degenerate")
    scenario_scale: float = 1.0
    scenario_overrides: dict = field(default_factory=dict)
    end_to_end_scenario: str | None = "paper"
    scaling_scenario: str = "paper"
    scaling_captures: tuple[int, ...] = (25, 100, 400, 1000)
    scaling_overrides: dict = field(default_factory=dict)
    # extra scaling points at another colour resolution, e.g. ((1000, "640x480"),): cheaper to simulate
    extra_scaling: tuple[tuple[int, str], ...] = ()
    methods: tuple[str, ...] | None = None  # None = every method
    ablations: tuple[str, ...] | None = None  # None = every ablation
    # per scenario, which ablations run (a scenario not listed runs ``ablations``): each planted
    # difficulty gets the ablation that it tests
    scenario_ablations: dict = field(default_factory=lambda: {"faults": ("no-robust",), "degenerate": ("fixed-hand-eye",)})
    in_process: bool = False  # run accuracy in this process (tests); scaling always in subprocesses
    # only the accuracy sections (and the per-seed section) of BENCHMARKS.md are rewritten; the rest is kept
    accuracy_only: bool = False
    # further simulator seeds of each accuracy scenario, posegraph-map and the paper's method only (per-seed section)
    extra_seeds: tuple[int, ...] = ()
    seeds_only: bool = False  # only the extra seeds (the base seed's full accuracy points are run by another process)
    timeout_s: float = 3600.0

    @classmethod
    def quick_options(cls, **kw) -> "BenchOptions":
        return cls(quick=True, accuracy_scenarios=("paper",), scaling_captures=(25, 100), **kw)


# --------------------------------------------------------------------------- accuracy, one process


def run_accuracy(session_dir: Path, workers: int = 2, methods: tuple[str, ...] | None = None,
                 ablations: tuple[str, ...] | None = None) -> dict:
    """Every method on one session, side by side; rows of ``metrics.evaluate``."""
    from benchmarks import baselines as bl
    from benchmarks.metrics import evaluate
    from benchmarks.opencv_handeye import ALL_METHODS
    from posegraph_map import evaluation as ev
    from posegraph_map.config import PipelineConfig
    from posegraph_map.pipeline import refine
    from posegraph_map.session import load_session, load_truth

    session = load_session(session_dir)
    truth = load_truth(session_dir)
    if truth is None:
        raise FileNotFoundError(f"{session_dir}/truth/ is missing: the benchmark needs a simulated session")
    cfg = PipelineConfig(workers=workers)
    t = time.perf_counter()
    full = refine(session, cfg)
    total_s = time.perf_counter() - t
    front_s = float(full.timings.get("front_end_s", 0.0))
    T_base_hand = full.arm_priors.T_base_hand  # the priors the graph was given
    outcomes = [bl.posegraph_outcome(full, "posegraph-map", "posegraph-map", total_s), bl.paper_method_outcome(full, front_s)]
    want = set(methods) if methods is not None else None

    def wanted(name: str) -> bool:
        return want is None or name in want

    cv_methods = tuple(m for m in ALL_METHODS if wanted(f"opencv-{m}"))
    if cv_methods:
        outcomes += bl.opencv_outcomes(full, T_base_hand, front_s, methods=cv_methods)
    if wanted("open3d-multiway"):
        outcomes.append(bl.multiway_outcome(full, front_s))
    for ab in ablations if ablations is not None else tuple(bl.ABLATIONS):
        outcomes.append(bl.ablation_outcome(full, ab, front_s))
    g = full.graph
    # the hand-eye directions the motion cannot determine, as the full graph reports them: one frame for every row
    held = ev.HeldHandEye.from_graph(g)
    rows = [evaluate(o, truth, session, held) for o in outcomes]
    ours_codes = outcomes[0].codes
    honesty = graph_sigma_consistency(session, truth, ours_codes, g)  # as report.json scores it
    calib = full.arm_calibration or {}
    return {
        "sigma_consistency": honesty,
        "arm_calibration": {"identified": calib.get("identified", {}), "dropped": calib.get("dropped", {}),
                            "variance_scales": calib.get("variance_scales", {})},
        "sensor_consider": {k: v for k, v in g.sensor_consider.items() if k != "hand_eye_added"},
        "camera_model": _camera_model_estimate(g.camera_model),  # as report.json's camera_model
        "session": str(session_dir), "name": session.name, "captures": len(session.captures),
        "stations": len(session.stations), "codes_true": len(truth.qr_codes),
        "qr_observations": sum(len(fe.observations) for fe in full.front_end.values()),
        "icp_edges": len(full.edges), "refine_timings_s": {k: float(v) for k, v in full.timings.items() if k.endswith("_s")},
        "warnings": list(full.warnings), "rows": rows,
    }


def _camera_model_estimate(cm: dict) -> dict | None:
    """Value, posterior and prior sigma of each camera-model parameter (report.json's camera_model without its flag)."""
    if not cm:
        return None
    import numpy as np

    sig = np.sqrt(np.clip(np.diag(cm["cov"]), 0, None))
    return {n: {"value": float(v), "sigma": float(s_), "prior_sigma": float(p)}
            for n, v, s_, p in zip(cm["names"], cm["values"], sig, cm["prior_sigma"])}


# --------------------------------------------------------------------------- subprocesses


def _subprocess(args: list[str], json_path: Path, timeout_s: float) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    load_before = os.getloadavg()[0]
    t = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", *args, "--json", str(json_path)], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=timeout_s)
    wall = time.perf_counter() - t
    if proc.returncode != 0:
        tail = "\n".join(proc.stderr.strip().splitlines()[-15:])
        raise RuntimeError(f"{' '.join(args)} failed (exit {proc.returncode}):\n{tail}")
    data = json.loads(json_path.read_text())
    data["process_wall_s"] = wall
    # other processes on the machine slow every figure down: keep the 1-minute load average
    data["load_average"] = [load_before, os.getloadavg()[0]]
    return data


def accuracy_point(session_dir: Path, json_path: Path, opts: BenchOptions, scenario: str = "") -> dict:
    ablations = opts.scenario_ablations.get(scenario, opts.ablations)
    if opts.in_process:
        return run_accuracy(session_dir, opts.workers, opts.methods, ablations)
    args = ["benchmarks.point", "accuracy", str(session_dir), "--workers", str(opts.workers)]
    if opts.methods is not None:
        args += ["--methods", ",".join(opts.methods)]
    if ablations is not None:
        args += ["--ablations", ",".join(ablations) or ","]
    return _subprocess(args, json_path, opts.timeout_s)


def run_point(session_dir: Path, json_path: Path, opts: BenchOptions) -> dict:
    return _subprocess(["benchmarks.point", "run", str(session_dir), "--workers", str(opts.workers)], json_path, opts.timeout_s)


def floor_point(session_dir: Path, json_path: Path, opts: BenchOptions) -> dict:
    return _subprocess(["benchmarks.point", "floor", str(session_dir), "--workers", str(opts.workers)], json_path, opts.timeout_s)


# --------------------------------------------------------------------------- scaling sessions


def planned_captures(config, scale: float) -> int:
    """Captures the simulator plans at ``scale`` before dropping unreachable poses.

    Per station ``ceil(far_per_station * scale)`` far shots, per code ``ceil(near_per_code * scale)``
    near shots (``posegraph_map.simulator.plan``); counted, not planned (planning solves IK).
    """
    cc = config.captures
    n_codes = len(config.codes) + config.random_codes.count
    far = math.ceil(cc.far_per_station * scale) if cc.far_per_station else 0
    near = math.ceil(cc.near_per_code * scale) if cc.near_per_code else 0
    return len(config.stations) * far + n_codes * near


def scale_for_captures(scenario: str, captures: int, overrides: dict | None = None) -> float:
    """The smallest simulator scale (to 0.01) planning at least ``captures`` captures."""
    from posegraph_map.simulator.config import load_scenario

    config = load_scenario(scenario).with_overrides(**overrides) if overrides else load_scenario(scenario)
    if planned_captures(config, 1.0) == 0:
        raise RuntimeError(f"scenario {scenario!r} plans no capture")
    if abs(planned_captures(config, 1.0) - captures) <= 0.1 * captures:
        return 1.0  # the scenario as shipped (shares its session with the accuracy runs)
    lo, hi = 0, 1
    while planned_captures(config, hi / 100) < captures:
        lo, hi = hi, hi * 2
    while hi - lo > 1:  # integer hundredths: monotone count, bisect
        mid = (lo + hi) // 2
        if planned_captures(config, mid / 100) < captures:
            lo = mid
        else:
            hi = mid
    return hi / 100


# --------------------------------------------------------------------------- the whole benchmark


def _say(msg: str) -> None:
    log.info(msg)
    print(f"[bench {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def run_benchmark(opts: BenchOptions) -> dict:
    """Simulate, measure, and write BENCHMARKS.md and the plots; returns every figure."""
    from benchmarks.report import write_report

    work = Path(opts.cache) / ("results-quick" if opts.quick else "results-accuracy" if opts.accuracy_only else "results")
    work.mkdir(parents=True, exist_ok=True)
    results: dict = {"meta": _meta(opts), "accuracy": {}, "end_to_end": None, "scaling": []}
    t_all = time.perf_counter()
    for scenario in () if opts.seeds_only else opts.accuracy_scenarios:
        _say(f"simulating {scenario}")
        folder = ensure_session(scenario, opts.cache, opts.seed, opts.scenario_scale, opts.scenario_overrides)
        _say(f"accuracy on {scenario} ({capture_count(folder)} captures)")
        results["accuracy"][scenario] = accuracy_point(folder, work / f"accuracy-{scenario}.json", opts, scenario)
        (work / "results.json").write_text(json.dumps(results, indent=2, default=json_default))
    for scenario in opts.accuracy_scenarios:
        for seed in opts.extra_seeds:
            if seed == opts.seed and not opts.seeds_only:  # the base seed ran above with every method
                continue
            _say(f"simulating {scenario} seed {seed}")
            folder = ensure_session(scenario, opts.cache, seed, opts.scenario_scale, opts.scenario_overrides)
            _say(f"accuracy on {scenario} seed {seed} ({capture_count(folder)} captures)")
            point = accuracy_point(folder, work / f"accuracy-{scenario}-s{seed}.json",
                                   dataclasses.replace(opts, methods=(), scenario_ablations={}, ablations=()), scenario)
            results.setdefault("accuracy_seeds", {}).setdefault(scenario, {})[str(seed)] = point
            (work / "results.json").write_text(json.dumps(results, indent=2, default=json_default))
    if opts.accuracy_only:
        from benchmarks.report import write_accuracy_sections

        results["meta"]["benchmark_wall_s"] = time.perf_counter() - t_all
        (work / "results.json").write_text(json.dumps(results, indent=2, default=json_default))
        write_accuracy_sections(results, opts.out, opts.plots_dir)
        _say(f"rewrote the accuracy sections of {opts.out}")
        return results
    if opts.end_to_end_scenario:
        folder = ensure_session(opts.end_to_end_scenario, opts.cache, opts.seed, opts.scenario_scale, opts.scenario_overrides)
        _say(f"end to end on {opts.end_to_end_scenario}")
        e2e = run_point(folder, work / "e2e-run.json", opts)
        e2e["floor"] = floor_point(folder, work / "e2e-floor.json", opts)
        e2e["scenario"] = opts.end_to_end_scenario
        results["end_to_end"] = e2e
    for n in opts.scaling_captures:
        scale = scale_for_captures(opts.scaling_scenario, n, opts.scaling_overrides)
        _say(f"simulating {opts.scaling_scenario} at scale {scale} (~{n} captures)")
        folder = ensure_session(opts.scaling_scenario, opts.cache, opts.seed, scale, opts.scaling_overrides)
        _say(f"scaling point {n}: {capture_count(folder)} captures")
        point = run_point(folder, work / f"scaling-{n}-run.json", opts)
        point["floor"] = floor_point(folder, work / f"scaling-{n}-floor.json", opts)
        point.update(target_captures=n, scale=scale, scenario=opts.scaling_scenario)
        results["scaling"].append(point)
        (work / "results.json").write_text(json.dumps(results, indent=2, default=json_default))
    for n, resolution in opts.extra_scaling:
        overrides = {**opts.scaling_overrides, "imaging.resolution": resolution}
        scale = scale_for_captures(opts.scaling_scenario, n, overrides)
        _say(f"simulating {opts.scaling_scenario} at scale {scale}, {resolution} (~{n} captures)")
        folder = ensure_session(opts.scaling_scenario, opts.cache, opts.seed, scale, overrides)
        _say(f"extra scaling point {n} at {resolution}: {capture_count(folder)} captures")
        point = run_point(folder, work / f"extra-{n}-{resolution}-run.json", opts)
        point["floor"] = floor_point(folder, work / f"extra-{n}-{resolution}-floor.json", opts)
        point.update(target_captures=n, scale=scale, scenario=opts.scaling_scenario, resolution=resolution)
        results.setdefault("extra_scaling", []).append(point)
        (work / "results.json").write_text(json.dumps(results, indent=2, default=json_default))
    results["meta"]["benchmark_wall_s"] = time.perf_counter() - t_all
    (work / "results.json").write_text(json.dumps(results, indent=2, default=json_default))
    write_report(results, opts.out, opts.plots_dir)
    _say(f"wrote {opts.out} and plots in {opts.plots_dir}")
    return results


def _meta(opts: BenchOptions) -> dict:
    import cv2
    import open3d

    from importlib.metadata import PackageNotFoundError, version

    try:
        gtsam_version = version("gtsam")
    except PackageNotFoundError:  # pragma: no cover
        gtsam_version = "missing"
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True).stdout.strip()
    return {
        "date_utc": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "commit": commit or "?",
        "python": platform.python_version(),
        "machine": f"{platform.machine()}, {os.cpu_count()} cores",
        "opencv": cv2.__version__, "open3d": open3d.__version__, "gtsam": gtsam_version,
        "options": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(opts).items()},
    }
