"""Stage 3, ICP edges between overlapping captures (pairs predicted from the arm-prior poses)."""

from __future__ import annotations

from dataclasses import dataclass, field

from posegraph_map.config import PipelineConfig
from posegraph_map.datatypes import IcpEdge
from posegraph_map.geometry import compose_T_world_camera
from posegraph_map.progress import Progress
from posegraph_map.session import Session
from posegraph_map.stages.arm_priors import ArmPriors
from posegraph_map.stages.front_end import FrontEnd


@dataclass(frozen=True)
class IcpEdges:
    """The edges kept and how many candidate pairs were registered."""

    edges: list[IcpEdge] = field(default_factory=list)
    pairs_tried: int = 0

    @property
    def held_captures(self) -> set[int]:
        """Captures with at least one edge (their pose is held by more than the arm)."""
        return {e.i for e in self.edges} | {e.j for e in self.edges}


def icp_edges(
    session: Session, front: FrontEnd, priors: ArmPriors, config: PipelineConfig, progress: Progress, executor=None,
) -> IcpEdges:
    """Register the candidate pairs (on ``executor``, default local processes); none when ``config.use_icp_edges`` is off.

    With several stations and ``stations.enabled`` only pairs within a station are registered.
    """
    from posegraph_map.clouds.pairs import candidate_pairs
    from posegraph_map.clouds.registration import register_pairs

    if not config.use_icp_edges:
        return IcpEdges()
    clouds = {cid: fe.cloud for cid, fe in front.items() if fe.cloud is not None}
    poses = {  # ICP starts from the arm prior (FK where the reported pose contradicts the joints)
        c.id: compose_T_world_camera(session.stations[c.station].T_world_base, priors.T_base_hand[c.id], session.T_hand_camera)
        for c in session.captures if c.id in clouds
    }
    depths = {cid: clouds[cid].median_depth_m for cid in clouds}
    groups = None
    if config.stations.enabled and len(session.stations) > 1:
        # the graph joins stations by one factor per station pair (stages/graph.py drops the
        # capture edges across stations): registering those pairs would be work thrown away
        groups = {c.id: c.station for c in session.captures}
    pairs = candidate_pairs(poses, session.camera, config.clouds, median_depth_m=depths, groups=groups)
    with progress.stage("ICP edges", total=len(pairs)) as advance:
        done_before = [0]

        def on_progress(done: int, total: int) -> None:
            advance(done - done_before[0])
            done_before[0] = done

        edges = register_pairs(clouds, pairs, poses, config.clouds, workers=config.workers, progress=on_progress,
                               executor=executor)
    return IcpEdges(edges, len(pairs))
