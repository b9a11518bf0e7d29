"""The pipeline: session -> front-ends -> factor graph -> fusion -> relocation -> outputs.

``refine(session, config)`` is the algorithm end to end, a table of contents of the stages in
``posegraph_map.stages`` (each its own module, typed inputs and outputs); it writes nothing
(a Recorder may be passed to watch it). ``run(session_dir, out_dir, config)`` reads, times,
evaluates and writes every output of the spec atomically (a temporary folder beside OUT,
then a rename). ``calibrate`` is the graph alone, writing the hand-eye YAML.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from posegraph_map.atomic import atomic_folder
from posegraph_map.config import PipelineConfig
from posegraph_map.datatypes import IcpEdge
from posegraph_map.progress import Progress
from posegraph_map.session import Session, load_session, load_truth, write_hand_eye_yaml
from posegraph_map.stages.arm_priors import ArmPriors, arm_priors, check_arm_options
from posegraph_map.stages.flags import capture_flags, undecoded_views
from posegraph_map.stages.front_end import CaptureFrontEnd, FrontEnd, empty_depth_captures, run_front_end
from posegraph_map.stages.fusion import FusedMap, fuse_captures
from posegraph_map.stages.graph import solve_graph
from posegraph_map.stages.icp_edges import icp_edges
from posegraph_map.stages.outputs import check_out_dir, record_results, write_outputs, write_wall_map
from posegraph_map.stages.relocation import Relocation, relocate_codes
from posegraph_map.stages.report import build_report, json_default
from posegraph_map.timing import timed

__all__ = ["CaptureFrontEnd", "RunResult", "calibrate", "refine", "run"]


@dataclass
class RunResult:
    """Everything ``refine`` computed; ``report`` (report.json) is filled by ``run``."""

    session: Session
    config: PipelineConfig  # as given: decisions taken during the run are in arm_priors
    graph: object  # backend.GraphResult, with the landmarks after relocation
    front_end: FrontEnd
    edges: list[IcpEdge]
    map_points: np.ndarray  # Nx3 metres, world
    map_colors: np.ndarray  # Nx3 uint8
    arm_priors: ArmPriors  # the hand-pose priors the graph was given
    arm_calibration: dict | None  # the arm self-calibration's corrections, None when not run
    relocated_codes: dict[str, int]  # landmark key -> other views it was re-placed from
    capture_flags: dict[int, list[str]]  # capture id -> what is wrong with it
    icp_pairs_tried: int
    timings: dict[str, float]
    warnings: list[str]
    report: dict = field(default_factory=dict)
    station_links: object | None = None  # backend.stations.StationLinks: pair factors, determination, advice


def refine(
    session: Session, config: PipelineConfig | None = None, *, front_end: FrontEnd | None = None,
    progress: Progress | None = None, recorder=None, fuse_map: bool = True, executor=None,
    prefetch: tuple[str, ...] | None = None,
) -> RunResult:
    """Refine a loaded session end to end; returns the result and writes nothing.

    ``front_end`` reuses a front-end computed earlier (same images, same QR and cloud
    config); ``recorder`` (a ``viz.recorder.Recorder``) watches the captures stream by during
    fusion; ``fuse_map=False`` stops after the graph (hand-eye calibration only); ``executor``
    (``posegraph_map.executors``: local processes by default, or Ray) runs the per-capture
    front-end, the per-pair ICP, the station submaps and pair registrations of the graph stage and the image
    reading of fusion; the result does not depend on it.
    ``prefetch`` names the modules to import while the front-end's workers run (default: those of
    the graph and fusion, and rerun's when recording: ``posegraph_map.prefetch``; ``()``: none).
    """
    from posegraph_map.prefetch import import_all, later_stage_modules
    from posegraph_map.viz.recorder import NullRecorder

    cfg = config or PipelineConfig()
    progress = progress or Progress()
    recorder = NullRecorder() if recorder is None else recorder
    if prefetch is None:
        prefetch = later_stage_modules(recording=not isinstance(recorder, NullRecorder), evaluation=False)
    timings: dict[str, float] = {}
    check_arm_options(session, cfg)  # say so before the long front-end
    with timed(timings, "front_end_s"):
        alongside = (lambda: import_all(prefetch)) if prefetch else None
        front = run_front_end(session, cfg, progress, executor, alongside) if front_end is None else front_end
    empty = empty_depth_captures(session, front)
    priors = arm_priors(session, cfg)
    with timed(timings, "icp_s"):
        icp = icp_edges(session, front, priors, cfg, progress, executor)
    with timed(timings, "graph_s"):
        solved = solve_graph(session, front, priors, icp.edges, cfg, progress, executor)
    undecoded = undecoded_views(session, solved.graph, solved.observations, cfg.expected_px_per_module)
    flags = capture_flags(priors, empty, solved.graph.warnings, undecoded)
    fused, relocation = FusedMap(), Relocation(solved.graph.landmarks)
    if fuse_map:
        with timed(timings, "fusion_s"):
            fused = fuse_captures(session, front, solved.graph, cfg, recorder, progress, executor)
        relocation = relocate_codes(session, front, solved.graph, solved.observations, icp, fused.points, cfg)
    return RunResult(
        session=session, config=cfg, graph=_with_landmarks(solved.graph, relocation.landmarks), front_end=front,
        edges=icp.edges, map_points=fused.points, map_colors=fused.colors, arm_priors=priors,
        arm_calibration=solved.arm_calibration, relocated_codes=relocation.relocated, capture_flags=flags.flags,
        icp_pairs_tried=icp.pairs_tried, timings=timings, warnings=flags.warnings, station_links=solved.station_links,
    )


def _with_landmarks(graph, landmarks: list):
    import dataclasses

    return dataclasses.replace(graph, landmarks=landmarks)


def run(
    session_dir: str | Path,
    out: str | Path,
    config: PipelineConfig | None = None,
    progress: Progress | None = None,
    recorder_mode: str = "save",
    recorder_url: str | None = None,
    overwrite: bool = False,
    executor=None,
) -> RunResult:
    """``posegraph-map run``: refine and write every output of the spec into OUT (``executor``: see ``refine``)."""
    from posegraph_map.prefetch import later_stage_modules
    from posegraph_map.viz.sinks import DeferredRecorder, make_recorder
    from posegraph_map.viz.summary import summary_markdown

    cfg = config or PipelineConfig()
    out = Path(out)
    t_all = time.perf_counter()
    load: dict[str, float] = {}
    with timed(load, "load_s"):
        session = load_session(session_dir)
        truth = load_truth(session_dir) if cfg.output.evaluate_truth else None
    check_out_dir(out, overwrite)
    with atomic_folder(out, replace=True) as tmp:
        mode = recorder_mode if cfg.output.recording else "none"
        if mode == "save":  # made when fusion first logs (rerun's import beside the front-end: posegraph_map.prefetch)
            recorder = DeferredRecorder(lambda: make_recorder("save", tmp / "recording.rrd"))
        else:  # a live viewer's errors (a bad --connect URL) before the long front-end
            recorder = make_recorder(mode, tmp / "recording.rrd", recorder_url)
        prefetch = later_stage_modules(recording=mode != "none", evaluation=truth is not None)
        result = refine(session, cfg, progress=progress, recorder=recorder, executor=executor, prefetch=prefetch)
        timings = result.timings
        timings.update(load)
        with timed(timings, "write_s"):
            write_outputs(result, tmp)
        recording: dict[str, float] = {}
        with timed(recording, "results"):
            record_results(result, recorder, truth)
        if cfg.output.wall_map:
            with timed(timings, "wall_map_s"):
                write_wall_map(result, tmp / "wall_map.png")
        timings["recording_s"] = recording["results"]
        timings["total_s"] = time.perf_counter() - t_all
        report = build_report(result, truth)
        with timed(recording, "summary"):
            recorder.log_summary(summary_markdown(report))
            recorder.close()
        timings["recording_s"] += recording["summary"]  # known only now: the summary is in the recording
        report["timings_s"]["recording_s"] = timings["recording_s"]
        (tmp / "report.json").write_text(json.dumps(report, indent=2, default=json_default))
        result.report = report
    return result


def calibrate(session_dir: str | Path, out_file: str | Path, config: PipelineConfig | None = None, progress: Progress | None = None) -> RunResult:
    """``posegraph-map calibrate``: the same graph, no fusion; writes only the hand-eye YAML."""
    session = load_session(session_dir)
    result = refine(session, config, progress=progress, fuse_map=False)
    out_file = Path(out_file)
    out_file.parent.mkdir(parents=True, exist_ok=True)
    write_hand_eye_yaml(
        out_file, result.graph.T_hand_camera, result.graph.cov_hand_eye,
        comment=f"T_hand_camera refined by posegraph-map calibrate from {Path(session_dir).name};\n"
        "covariance: 6x6, rotation first (rad^2, m^2), tangent space of this estimate.",
    )
    return result
