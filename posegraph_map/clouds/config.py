"""Configuration of the cloud front-end: preparation, candidate pairs, ICP, information.

Every length is in metres, every angle in radians; the unit is in the field name.
Defaults live here and only here.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class PrepareConfig(_Section):
    """How a depth image becomes a small cloud with normals."""

    min_range_m: float = Field(0.2, gt=0, description="Depth below this (metres, along the optical axis) is dropped.")
    max_range_m: float = Field(3.0, gt=0, description="Depth above this (metres) is dropped: D435 noise grows as Z^2.")
    stride_px: int = Field(1, ge=1, description="Back-project every stride-th pixel in u and v (1 = all).")
    downsample: Literal["image-blocks", "voxel"] = Field(
        "image-blocks",
        description="'image-blocks': centroid of each block of pixels about voxel_size_m wide at the median depth "
        "(no split of one surface patch across voxel layers, which biases 3D-voxel centroids by about the depth "
        "noise); 'voxel': centroid per 3D voxel.",
    )
    voxel_size_m: float = Field(0.01, gt=0, description="Spacing (metres) of the downsampled points.")
    block_depth_gate_m: float = Field(
        0.03, gt=0, description="In a pixel block, pixels farther than this (metres) from the block's mean depth are "
        "left out of its centroid (depth edges)."
    )
    normal_neighbours: int = Field(30, ge=5, description="Neighbours (count) used to fit each point's normal.")
    normal_radius_m: float = Field(
        0.06, gt=0, description="Neighbours farther than this (metres) are ignored in the normal fit."
    )
    max_points: int = Field(
        6000, ge=100, description="Cap on points kept per capture (seeded random subset beyond it), for memory."
    )
    keep_colors: bool = Field(True, description="Keep the mean RGB of each voxel when a colour image is given.")
    seed: int = Field(0, description="Seed of the random subset when a capture has more than max_points.")


class PairsConfig(_Section):
    """Which capture pairs get an ICP attempt."""

    typical_depth_m: float = Field(
        0.8, gt=0, description="Viewing depth (metres) assumed for a capture whose median depth is not given."
    )
    footprint_samples: int = Field(
        12, ge=3, description="Footprint samples per image side (count); samples = this squared."
    )
    min_overlap: float = Field(0.2, ge=0, le=1, description="Pairs predicted to overlap less than this fraction are dropped.")
    min_sequential_overlap: float = Field(
        0.05, ge=0, le=1, description="Capture-order neighbours are kept above this (lower) predicted overlap."
    )
    max_neighbours: int = Field(
        6, ge=1, description="Each capture proposes at most this many partners (best overlap first): edges grow as N."
    )
    max_partners: int | None = Field(
        4, ge=1, description="After the proposals, each capture keeps at most this many ICP partners (count): first a "
        "spanning forest of the proposed pairs by predicted overlap (so every capture the proposals connect stays "
        "connected), then the remaining pairs by overlap while both captures have fewer partners. Pairs grow as N "
        "with a smaller constant; views of one wall patch from many captures add little the graph does not have. "
        "None = every proposed pair.",
    )
    depth_tolerance: float = Field(
        0.5, gt=0, description="A footprint sample counts as seen by the other camera when its depth there is within "
        "this fraction of that camera's viewing depth."
    )
    max_view_angle_rad: float = Field(
        1.2, gt=0, description="Cameras whose optical axes differ by more than this (radians) are not paired."
    )


class RegistrationConfig(_Section):
    """Point-to-plane ICP from the arm-prior guess."""

    method: Literal["gauss-newton", "open3d"] = Field(
        "gauss-newton",
        description="'gauss-newton': this package's degeneracy-aware point-to-plane solver (moves only along "
        "constrained directions); 'open3d': Open3D's point-to-plane ICP (slides along flat walls).",
    )
    parallel: Literal["process", "thread"] = Field(
        "process",
        description="How register_pairs uses its workers: forked processes (clouds shared copy-on-write) or "
        "threads (scipy's KD-tree query releases the GIL, numpy on 2000x6 arrays mostly does not).",
    )
    max_iterations: int = Field(30, ge=1, description="Gauss-Newton iterations (count) at most.")
    max_source_points: int = Field(
        2000, ge=50, description="The iterations use at most this many source points (a fixed-seed subset); the "
        "final correspondences and the information use all of them."
    )
    gate_shrink_iterations: int = Field(
        5, ge=1, description="Iterations (count) over which the correspondence gate shrinks from start to end."
    )
    max_correspondence_start_m: float = Field(
        0.05, gt=0, description="Correspondence gate (metres) of the first iteration: covers the arm prior's error."
    )
    max_correspondence_end_m: float = Field(
        0.015, gt=0, description="Correspondence gate (metres) the schedule shrinks to; also the inlier gate."
    )
    max_normal_angle_rad: float = Field(
        0.6, gt=0, description="Correspondences whose normals differ by more than this (radians) are dropped."
    )
    huber_m: float = Field(0.004, gt=0, description="Huber threshold (metres) of the point-to-plane residual.")
    convergence_rotation_rad: float = Field(1e-5, gt=0, description="Stop when a step rotates less than this (radians)...")
    convergence_translation_m: float = Field(1e-5, gt=0, description="...and translates less than this (metres).")
    min_fitness: float = Field(
        0.15, ge=0, le=1, description="Reject an edge when fewer than this fraction of source points find a partner."
    )
    max_inlier_rmse_m: float = Field(0.01, gt=0, description="Reject an edge whose inlier point-to-plane RMSE exceeds this (metres).")
    min_overlap: float = Field(
        0.15, ge=0, le=1, description="Reject an edge whose measured overlap (inliers / smaller cloud) is below this."
    )
    min_inliers: int = Field(200, ge=6, description="Reject an edge with fewer inlier correspondences (count).")
    max_correction_translation_m: float = Field(
        0.10, gt=0, description="Reject an edge that moved farther than this (metres) from the arm-prior guess."
    )
    max_correction_rotation_rad: float = Field(
        0.15, gt=0, description="Reject an edge that turned more than this (radians) from the arm-prior guess."
    )


class InformationConfig(_Section):
    """How honest 6x6 information matrices are built."""

    rank_threshold: float = Field(
        3e-3, gt=0, lt=1, description="Eigen-directions of the scaled information below this fraction of the largest "
        "eigenvalue are treated as unconstrained (zero information)."
    )
    normal_noise_floor_factor: float = Field(
        10.0, ge=0, description="A direction must also exceed this many times the eigenvalue fraction that normal "
        "noise alone fakes (mean squared angle between matched normals / 4); 0 = off. Noisy normals make "
        "a flat wall look weakly curved, and such weak directions are biased."
    )
    characteristic_length_m: float | None = Field(
        None, gt=0, description="Length (metres) that makes rotation comparable to translation before the "
        "eigen-decomposition; None = the RMS radius of the matched source points."
    )
    noise_correlation_length_m: float = Field(
        0.02, ge=0, description="Depth noise is spatially correlated over about this length (metres); the information "
        "is divided by the number of points in such a disc (the effective-sample factor)."
    )
    min_residual_sigma_m: float = Field(
        0.0005, gt=0, description="Floor (metres) on the measured point-to-plane residual sigma."
    )


class CloudConfig(_Section):
    """Root configuration of posegraph_map.clouds (nested sections, kiss-icp style)."""

    prepare: PrepareConfig = Field(default_factory=PrepareConfig, description="Depth image to cloud.")
    pairs: PairsConfig = Field(default_factory=PairsConfig, description="Candidate pairs.")
    registration: RegistrationConfig = Field(default_factory=RegistrationConfig, description="ICP.")
    information: InformationConfig = Field(default_factory=InformationConfig, description="Edge information.")
