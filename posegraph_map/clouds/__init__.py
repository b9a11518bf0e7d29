"""Cloud front-end: prepared clouds, candidate pairs, degeneracy-aware ICP edges.

Typical use::

    from posegraph_map.clouds import CloudConfig, prepare_cloud, candidate_pairs, register_pairs

    cfg = CloudConfig()
    clouds = {i: prepare_cloud(depth[i], intrinsics, color[i], cfg) for i in ids}
    pairs = candidate_pairs(T_world_camera, intrinsics, cfg, {i: c.median_depth_m for i, c in clouds.items()})
    edges = register_pairs(clouds, pairs, T_world_camera, cfg, workers=2)
"""

from posegraph_map.clouds.config import (
    CloudConfig,
    InformationConfig,
    PairsConfig,
    PrepareConfig,
    RegistrationConfig,
)
from posegraph_map.clouds.information import edge_information, point_to_plane_jacobians, truncate_information
from posegraph_map.clouds.pairs import candidate_pairs, predicted_overlap
from posegraph_map.clouds.prepare import CloudCache, PreparedCloud, backproject, prepare_cloud
from posegraph_map.clouds.registration import PairResult, register_all, register_pair, register_pairs

__all__ = [
    "CloudCache",
    "CloudConfig",
    "InformationConfig",
    "PairResult",
    "PairsConfig",
    "PreparedCloud",
    "PrepareConfig",
    "RegistrationConfig",
    "backproject",
    "candidate_pairs",
    "edge_information",
    "point_to_plane_jacobians",
    "predicted_overlap",
    "prepare_cloud",
    "register_all",
    "register_pair",
    "register_pairs",
    "truncate_information",
]
