"""The recording interface the pipeline logs through, and the recorder that records nothing.

The algorithm never logs anything: the pipeline hands numpy arrays to a ``Recorder``
after each stage. ``RerunRecorder`` (in ``rerun_recorder``, the one module that imports
rerun) writes them to a rerun recording; ``NullRecorder`` drops them, for tests and for
``--no-recording`` runs. ``sinks.make_recorder`` picks one from a mode string.

Conventions: poses are 4x4 float64 ``T_world_x`` (``p_world = T_world_x @ p_x``), points
are Nx3 metres in the world frame (z up), pixels are on OpenCV's pixel-centre convention
at the *full* camera resolution (the recorder rescales them when it downsamples images).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Literal, Protocol, Sequence, runtime_checkable

import numpy as np

if TYPE_CHECKING:
    from posegraph_map.datatypes import CameraIntrinsics

RecorderMode = Literal["save", "spawn", "connect", "serve", "none"]
"""Where a recording goes: ``save`` a .rrd file, ``spawn`` a local viewer, ``connect`` to a
running viewer at a gRPC URL, ``serve`` a web viewer from this process, ``none`` nowhere."""

QRQuad = tuple[str, np.ndarray]
"""A decoded code in one image: its text and its 4x2 corners in pixels."""


@runtime_checkable
class Recorder(Protocol):
    """What the pipeline may record. Every method takes numpy arrays and returns nothing."""

    def log_setup(
        self, session_name: str, intrinsics: CameraIntrinsics, stations: dict[int, np.ndarray]
    ) -> None:
        """Once, first: world axes (z up), camera intrinsics, ``T_world_base`` of each station."""

    def log_capture(
        self,
        capture_id: int,
        T_world_camera: np.ndarray,
        T_world_hand: np.ndarray,
        color_rgb: np.ndarray,
        depth_u16: np.ndarray | None,
        depth_scale: float,
        qr_quads: Sequence[QRQuad],
    ) -> None:
        """One capture on the ``capture`` timeline: its poses, images and decoded QR quads."""

    def log_landmarks(
        self,
        texts: Sequence[str],
        p_world: np.ndarray,
        cov_world: np.ndarray,
        truth_p_world: np.ndarray | None = None,
    ) -> None:
        """QR landmark estimates (Nx3) with their 3x3 covariances (Nx3x3, m^2), truth beside."""

    def log_map(self, name: str, points_world: np.ndarray, colors_rgb: np.ndarray) -> None:
        """A fused coloured cloud, e.g. ``before`` (reported poses) and ``after`` (refined)."""

    def log_edges(
        self,
        kind: str,
        segments: Sequence[tuple[np.ndarray, np.ndarray]] | np.ndarray,
        residual_whitened: np.ndarray,
        outlier_mask: np.ndarray,
    ) -> None:
        """Constraints drawn as 3D segments (Nx2x3), coloured by whitened residual."""

    def log_optimizer(
        self, cost_per_iteration: Sequence[float], residuals_by_type: dict[str, Sequence[float]] | None = None
    ) -> None:
        """Optimizer cost (and per-factor-type residuals) per iteration, on the ``iteration`` timeline."""

    def log_summary(self, markdown: str) -> None:
        """The run summary as a markdown text panel."""

    def close(self) -> None:
        """Flush and finish; the recorder is unusable afterwards."""


class NullRecorder:
    """A recorder that records nothing (every call is accepted and ignored)."""

    def log_setup(self, session_name, intrinsics, stations) -> None:
        pass

    def log_capture(
        self, capture_id, T_world_camera, T_world_hand, color_rgb, depth_u16, depth_scale, qr_quads
    ) -> None:
        pass

    def log_landmarks(self, texts, p_world, cov_world, truth_p_world=None) -> None:
        pass

    def log_map(self, name, points_world, colors_rgb) -> None:
        pass

    def log_edges(self, kind, segments, residual_whitened, outlier_mask) -> None:
        pass

    def log_optimizer(self, cost_per_iteration, residuals_by_type=None) -> None:
        pass

    def log_summary(self, markdown) -> None:
        pass

    def close(self) -> None:
        pass
