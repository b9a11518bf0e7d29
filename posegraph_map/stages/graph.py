"""Stage 4, the factor graph: arm, station and hand-eye priors, QR landmarks, ICP edges.

With trusted joints and ``arm.self_calibrate`` not off, the arm priors share one arm-model
variable (``arm_priors.self_calibrate_arm``, ``arm_model.py``). With several stations and
``stations.enabled``, the capture edges across stations are left out, and after the
calibration each station's captures become a submap; overlapping submaps are registered and
the graph is solved once more, with the same arm model, with one factor per station pair
(``backend.stations``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from posegraph_map.config import PipelineConfig
from posegraph_map.datatypes import IcpEdge, QRObservation
from posegraph_map.progress import Progress
from posegraph_map.session import Session
from posegraph_map.stages.arm_priors import ArmPriors, self_calibrate_arm
from posegraph_map.stages.front_end import FrontEnd


@dataclass(frozen=True)
class SolvedGraph:
    """The refined graph, the QR observations it was given, and the arm self-calibration (or None)."""

    graph: object  # backend.GraphResult
    observations: list[QRObservation]
    arm_calibration: dict | None
    station_links: object | None = None  # backend.stations.StationLinks (several stations only)


def solve_graph(
    session: Session, front: FrontEnd, priors: ArmPriors, edges: list[IcpEdge], config: PipelineConfig, progress: Progress,
    executor=None,
) -> SolvedGraph:
    """Refine every pose, the hand-eye and the QR landmarks (``backend.graph.refine_graph``); ``executor``
    (``posegraph_map.executors``, default ``config.workers`` forked processes, or this process beside a running Ray
    driver: ``executors.default_local_executor``) builds the station submaps and
    registers the station pairs, each an independent task (the result does not depend on it)."""
    from posegraph_map.backend.graph import CaptureInput, refine_graph

    stations = list(session.stations.values())
    observations = [o for fe in front.values() for o in fe.observations] if config.use_qr_factors else []

    multi = config.stations.enabled and len(stations) > 1
    station_of = {c.id: c.station for c in session.captures}
    if multi:  # one factor per station pair replaces the capture edges across stations
        edges = [e for e in edges if station_of.get(e.i) == station_of.get(e.j)]
    station_edges: list = []
    last_call: dict = {}
    # the solves before the station pairs exist serve the within-station poses and the pairs' starting estimate:
    # there a shared code keeps one landmark (with no pair factor beside them the codes are all that joins the
    # stations, and a start far off moves the submap registration); the final solve places it per station
    backend = {"config": config.backend.model_copy(update={"shared_code_station_sigma_m": 0.0}) if multi else config.backend}

    def solve(T_base_hand: dict[int, np.ndarray], arm_model=None, variance_scales=None, covariances: bool = True):
        last_call.update(T_base_hand=dict(T_base_hand), arm_model=arm_model, variance_scales=variance_scales)
        captures = [CaptureInput(c.id, c.station, T_base_hand[c.id], priors.cov_hand[c.id]) for c in session.captures]
        return refine_graph(captures, stations, session.T_hand_camera, observations, edges, backend["config"],
                            arm_model=arm_model, variance_scales=variance_scales, station_edges=station_edges,
                            covariances=covariances)

    links = None
    with progress.stage("factor graph", total=None):
        calibration = None
        if priors.fk_trusted and config.arm.self_calibrate != "off":
            # with several stations the calibrated graph is solved again (with the station pairs): its
            # covariances would be thrown away
            graph, calibration = self_calibrate_arm(session, None, priors.cov_hand, config, solve, covariances=not multi)
        if calibration is None:
            graph = solve(priors.T_base_hand, covariances=not multi)
        if multi:
            # submaps from the self-calibrated within-station poses (an uncalibrated arm bends them by mm)
            from posegraph_map.backend.stations import determine_pairs, link_stations

            from posegraph_map.backend.depth_scale import sensor_world_poses

            clouds = {cid: fe.cloud for cid, fe in front.items() if fe.cloud is not None}
            # the raw clouds fit the poses of the world the depth camera sees (depth_scale.py; metric when not estimated)
            from posegraph_map.executors import default_local_executor

            links = link_stations(clouds, sensor_world_poses(graph.T_world_camera, graph.depth_scale),
                                  sensor_world_poses(graph.T_world_base, graph.depth_scale), station_of, config.stations,
                                  executor or default_local_executor(config.workers))
            station_edges.extend(links.edges)
            backend["config"] = config.backend
            # always solved again: with the station pairs, with the shared codes placed per station, and with the
            # covariances the solves above skipped
            graph = solve(**last_call)
            determine_pairs(links, graph.T_world_base, graph.landmarks, station_of, config.stations)
    return SolvedGraph(graph, observations, calibration, links)
