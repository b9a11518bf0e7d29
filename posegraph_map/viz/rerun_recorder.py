"""The rerun recorder: the one module that imports rerun.

Entity tree (world frame is z up, ``RIGHT_HAND_Z_UP``; every transform is logged as
``ParentFromChild``, i.e. ``T_parent_child`` maps child coordinates into the parent's):

    world                              ViewCoordinates RIGHT_HAND_Z_UP (static)
    world/stations/<id>                Transform3D T_world_base + axes (static)
    world/camera                       Transform3D T_world_camera      (timeline 'capture')
    world/camera/image                 Pinhole (static, display resolution) + colour Image
    world/camera/image/depth           DepthImage (same display resolution)
    world/camera/image/qr              LineStrips2D: decoded QR quads with their text
    world/hand                         Transform3D T_world_hand + axes (timeline 'capture')
    world/camera_path                  LineStrips3D: camera centres so far (timeline 'capture')
    world/landmarks/estimate           Points3D labelled with the code text (static)
    world/landmarks/sigma3             Ellipsoids3D: 3-sigma covariance ellipsoids (static)
    world/landmarks/truth, .../error   Points3D and estimate-to-truth segments (static)
    world/map/<name>                   Points3D, e.g. 'before' / 'after' (static)
    world/edges/<kind>/inliers|outliers LineStrips3D coloured by whitened residual (static)
    stats/codes_per_capture            Scalars (timeline 'capture')
    optimizer/log10_cost               Scalars (timeline 'iteration') and a static BarChart
    optimizer/residuals/<type>         Scalars (timeline 'iteration')
    summary                            TextDocument, markdown (static)

Images are downsampled for display (``image_scale``, default 0.5) with the pinhole scaled
to match, colour is JPEG-compressed, depth raw 16-bit: 25 captures of 1280x720 make a recording
of about 15 MB. The stream is a ``RecordingStream`` object, never rerun's global
one, so several recorders can live in one process (tests do this).
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from posegraph_map.datatypes import CameraIntrinsics
from posegraph_map.geometry import quat_xyzw_from_matrix
from posegraph_map.viz.recorder import QRQuad, RecorderMode

log = logging.getLogger(__name__)

MAX_MAP_POINTS = 200_000
MAX_PATH_POINTS = 5_000
QR_COLOR = (255, 0, 255)
OUTLIER_COLOR = (255, 0, 255)
TRUTH_COLOR = (40, 200, 40)
ESTIMATE_COLOR = (255, 140, 0)
HAND_AXIS_LENGTH_M = 0.05
STATION_AXIS_LENGTH_M = 0.2
IMAGE_PLANE_DISTANCE_M = 0.08
DEPTH_RANGE_M = (0.2, 3.0)  # D435 working range: the depth colormap spans it
MAP_POINT_RADIUS_M = 0.005  # about the spacing of a 5 mm fused map: the wall looks solid from afar


def build_blueprint() -> rrb.Blueprint:
    """The viewer layout: 3D scene (refined / reported tabs), camera, plots, summary."""
    scene_refined = rrb.Spatial3DView(
        name="3D (refined)", origin="/world", contents=["/world/**", "- /world/map/before"]
    )
    scene_reported = rrb.Spatial3DView(
        name="3D (reported poses)", origin="/world", contents=["/world/**", "- /world/map/after"]
    )
    camera = rrb.Spatial2DView(
        name="Camera", origin="/world/camera/image", contents=["$origin/**", "- /world/camera/image/depth"]
    )
    summary = rrb.TextDocumentView(name="Summary", origin="/summary")
    cost = rrb.BarChartView(name="Cost per iteration (log10)", origin="/optimizer/cost_bars")
    per_capture = rrb.TimeSeriesView(name="Codes per capture", origin="/stats")
    per_iteration = rrb.TimeSeriesView(name="Optimizer (iteration timeline)", origin="/optimizer")
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Tabs(scene_refined, scene_reported, name="3D"),
            rrb.Vertical(camera, rrb.Tabs(summary, cost, per_capture, per_iteration, name="Run"), row_shares=[1, 1]),
            column_shares=[3, 2],
        ),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline="capture", state="collapsed"),
    )


def residual_colors(residual_whitened: np.ndarray) -> np.ndarray:
    """Nx3 uint8: green at 0 sigma, yellow at 1.5, red from 3 sigma on."""
    r = np.clip(np.abs(np.asarray(residual_whitened, dtype=float)) / 3.0, 0.0, 1.0)
    red = np.clip(2.0 * r, 0.0, 1.0)
    green = np.clip(2.0 * (1.0 - r), 0.0, 1.0)
    return (np.stack([red, green, np.zeros_like(r)], axis=1) * 255).astype(np.uint8)


def covariance_ellipsoids(cov_world: np.ndarray, n_sigma: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """Nx3x3 covariances -> (Nx3 half sizes at n_sigma, Nx4 quaternions xyzw of the axes)."""
    cov = np.asarray(cov_world, dtype=float).reshape(-1, 3, 3)
    eigval, eigvec = np.linalg.eigh(0.5 * (cov + np.transpose(cov, (0, 2, 1))))
    flip = np.linalg.det(eigvec) < 0  # eigh may return a reflection: make it a rotation
    eigvec[flip, :, 2] *= -1.0
    half = n_sigma * np.sqrt(np.clip(eigval, 0.0, None))
    quats = np.array([quat_xyzw_from_matrix(R) for R in eigvec]).reshape(-1, 4)
    return half, quats


class RerunRecorder:
    """``Recorder`` backed by a rerun ``RecordingStream`` (see the module docstring)."""

    def __init__(
        self,
        mode: RecorderMode = "save",
        path: Path | None = None,
        url: str | None = None,
        application_id: str = "posegraph-map",
        image_scale: float = 0.5,
        jpeg_quality: int = 80,
        max_map_points: int = MAX_MAP_POINTS,
        seed: int = 0,
        serve_bind_ip: str = "127.0.0.1",
    ):
        if not 0 < image_scale <= 1:
            raise ValueError(f"image_scale must be in (0, 1], got {image_scale}")
        self.image_scale = image_scale
        self.jpeg_quality = jpeg_quality
        self.max_map_points = max_map_points
        self._rng = np.random.default_rng(seed)
        self._camera_path: list[np.ndarray] = []
        self._display: CameraIntrinsics | None = None
        self._closed = False
        self.path = path
        self.serve_bind_ip = serve_bind_ip  # 'serve' mode: "0.0.0.0" to let other machines connect
        self.rec = rr.RecordingStream(application_id)
        self._connect(mode, path, url)

    def _connect(self, mode: RecorderMode, path: Path | None, url: str | None) -> None:
        """Attach the sinks, as rerun's own ``_script_helpers.script_setup`` does."""
        blueprint = build_blueprint()
        sinks: list = []
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(str(path)))
        if mode == "save":
            self.rec.set_sinks(*sinks, default_blueprint=blueprint)
        elif mode == "spawn":
            beside_python = Path(sys.executable).with_name("rerun")  # the venv's viewer, even off PATH
            rr.spawn(connect=False, executable_path=str(beside_python) if beside_python.exists() else None)
            self.rec.set_sinks(rr.GrpcSink(), *sinks, default_blueprint=blueprint)
        elif mode == "connect":
            self.rec.set_sinks(rr.GrpcSink(url), *sinks, default_blueprint=blueprint)
        elif mode == "serve":
            server = rr.GrpcServerSink(bind_ip=self.serve_bind_ip)
            self.rec.set_sinks(server, *sinks, default_blueprint=blueprint)
            rr.serve_web_viewer(open_browser=False, connect_to=server.uri)
            log.info("rerun gRPC server at %s; web viewer on http://127.0.0.1:9090", server.uri)
        else:
            raise ValueError(f"unknown recorder mode {mode!r}")
        log.info("rerun recording: mode %s, file %s", mode, path)

    # -- setup ---------------------------------------------------------------------------

    def log_setup(self, session_name: str, intrinsics: CameraIntrinsics, stations: dict[int, np.ndarray]) -> None:
        rec = self.rec
        rec.send_recording_name(session_name)
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        for station_id, T_world_base in stations.items():
            entity = f"world/stations/{station_id}"
            rec.log(entity, _transform(T_world_base), rr.TransformAxes3D(STATION_AXIS_LENGTH_M), static=True)
            rec.log(f"{entity}/label", rr.Points3D([[0.0, 0.0, 0.0]], labels=[f"station {station_id}"]), static=True)
        width = max(1, round(intrinsics.width * self.image_scale))
        height = max(1, round(intrinsics.height * self.image_scale))
        self._display = intrinsics.scaled(width, height)
        d = self._display
        # rerun puts pixel (0, 0)'s corner at 0 (its centre at 0.5); OpenCV puts its centre at 0.
        rec.log(
            "world/camera/image",
            rr.Pinhole(
                focal_length=[d.fx, d.fy],
                principal_point=[d.cx + 0.5, d.cy + 0.5],
                resolution=[d.width, d.height],
                camera_xyz=rr.ViewCoordinates.RDF,
                image_plane_distance=IMAGE_PLANE_DISTANCE_M,
            ),
            static=True,
        )
        rec.log("world/hand", rr.TransformAxes3D(HAND_AXIS_LENGTH_M), static=True)

    # -- per capture ---------------------------------------------------------------------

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
        if self._display is None:
            raise RuntimeError("log_setup must be called before log_capture")
        rec, d = self.rec, self._display
        rec.set_time("capture", sequence=int(capture_id))
        rec.log("world/camera", _transform(T_world_camera))
        rec.log("world/hand", _transform(T_world_hand))
        self._camera_path.append(np.asarray(T_world_camera, dtype=float)[:3, 3].copy())
        rec.log("world/camera_path", rr.LineStrips3D([np.array(self._camera_path[-MAX_PATH_POINTS:])], radii=0.002))

        color_small = cv2.resize(np.ascontiguousarray(color_rgb), (d.width, d.height), interpolation=cv2.INTER_AREA)
        ok, jpeg = cv2.imencode(".jpg", color_small[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
        if ok:
            rec.log("world/camera/image", rr.EncodedImage(contents=jpeg.tobytes(), media_type="image/jpeg"))
        if depth_u16 is not None:
            # Raw, not PNG: encoding noisy depth costs ~25 ms a frame, more than everything else.
            depth_small = cv2.resize(
                np.ascontiguousarray(depth_u16, dtype=np.uint16), (d.width, d.height), interpolation=cv2.INTER_NEAREST
            )
            rec.log(
                "world/camera/image/depth",
                rr.DepthImage(
                    depth_small,
                    meter=1.0 / float(depth_scale),
                    depth_range=(DEPTH_RANGE_M[0] / depth_scale, DEPTH_RANGE_M[1] / depth_scale),  # stable colours
                ),
            )
        sx, sy = d.width / color_rgb.shape[1], d.height / color_rgb.shape[0]
        strips, labels = [], []
        for text, corners_px in qr_quads:
            c = np.asarray(corners_px, dtype=float).reshape(4, 2)
            c_rr = np.stack([(c[:, 0] + 0.5) * sx, (c[:, 1] + 0.5) * sy], axis=1)  # OpenCV -> rerun pixels
            strips.append(np.vstack([c_rr, c_rr[:1]]))
            labels.append(text)
        rec.log("world/camera/image/qr", rr.LineStrips2D(strips, labels=labels, colors=QR_COLOR, radii=1.0))
        rec.log("stats/codes_per_capture", rr.Scalars(float(len(qr_quads))))

    # -- results -------------------------------------------------------------------------

    def log_landmarks(
        self,
        texts: Sequence[str],
        p_world: np.ndarray,
        cov_world: np.ndarray,
        truth_p_world: np.ndarray | None = None,
    ) -> None:
        rec = self.rec
        p = np.asarray(p_world, dtype=float).reshape(-1, 3)
        labels = [str(t) for t in texts]
        rec.log(
            "world/landmarks/estimate",
            rr.Points3D(p, labels=labels, colors=ESTIMATE_COLOR, radii=0.004),
            static=True,
        )
        half, quats = covariance_ellipsoids(cov_world)
        rec.log(
            "world/landmarks/sigma3",
            rr.Ellipsoids3D(
                centers=p,
                half_sizes=half,
                quaternions=[rr.Quaternion(xyzw=q) for q in quats],
                colors=ESTIMATE_COLOR,
            ),
            static=True,
        )
        if truth_p_world is not None:
            truth = np.asarray(truth_p_world, dtype=float).reshape(-1, 3)
            matched = np.all(np.isfinite(truth), axis=1) & np.all(np.isfinite(p), axis=1)  # NaN row = no truth
            rec.log(
                "world/landmarks/truth",
                rr.Points3D(truth[matched], colors=TRUTH_COLOR, radii=0.003),
                rr.AnyValues(error_mm=1000.0 * np.linalg.norm(p[matched] - truth[matched], axis=1)),
                static=True,
            )
            rec.log(
                "world/landmarks/error",
                rr.LineStrips3D(np.stack([p[matched], truth[matched]], axis=1), colors=TRUTH_COLOR, radii=0.001),
                static=True,
            )

    def log_map(self, name: str, points_world: np.ndarray, colors_rgb: np.ndarray) -> None:
        points = np.asarray(points_world, dtype=np.float32).reshape(-1, 3)
        colors = np.asarray(colors_rgb).reshape(-1, 3)
        if colors.dtype != np.uint8:  # open3d gives floats in [0, 1]
            colors = (np.clip(colors, 0.0, 1.0) * 255).astype(np.uint8)
        if len(points) > self.max_map_points:
            keep = np.sort(self._rng.choice(len(points), self.max_map_points, replace=False))
            points, colors = points[keep], colors[keep]
        self.rec.log(f"world/map/{name}", rr.Points3D(points, colors=colors, radii=MAP_POINT_RADIUS_M), static=True)

    def log_edges(
        self,
        kind: str,
        segments: Sequence[tuple[np.ndarray, np.ndarray]] | np.ndarray,
        residual_whitened: np.ndarray,
        outlier_mask: np.ndarray,
    ) -> None:
        seg = np.asarray(segments, dtype=float).reshape(-1, 2, 3)
        res = np.asarray(residual_whitened, dtype=float).reshape(-1)
        out = np.asarray(outlier_mask, dtype=bool).reshape(-1)
        if not len(seg) == len(res) == len(out):
            raise ValueError(f"log_edges({kind!r}): {len(seg)} segments, {len(res)} residuals, {len(out)} flags")
        labels_out = [f"{r:.1f} sigma" for r in res[out]]
        self.rec.log(
            f"world/edges/{kind}/inliers",
            rr.LineStrips3D(seg[~out], colors=residual_colors(res[~out]), radii=0.001),
            static=True,
        )
        self.rec.log(
            f"world/edges/{kind}/outliers",
            rr.LineStrips3D(seg[out], colors=OUTLIER_COLOR, radii=0.003, labels=labels_out),
            static=True,
        )

    def log_optimizer(
        self, cost_per_iteration: Sequence[float], residuals_by_type: dict[str, Sequence[float]] | None = None
    ) -> None:
        rec = self.rec
        cost = np.asarray(cost_per_iteration, dtype=float)
        log10_cost = np.log10(np.maximum(cost, 1e-300))
        if len(cost):
            rec.send_columns(
                "optimizer/log10_cost",
                indexes=[rr.TimeColumn("iteration", sequence=np.arange(len(cost)))],
                columns=rr.Scalars.columns(scalars=log10_cost),
            )
            # A bar chart is static, so it shows whichever timeline the viewer is on.
            rec.log("optimizer/cost_bars", rr.BarChart(log10_cost), static=True)
        for kind, values in (residuals_by_type or {}).items():
            v = np.asarray(values, dtype=float)
            if len(v):
                rec.send_columns(
                    f"optimizer/residuals/{kind}",
                    indexes=[rr.TimeColumn("iteration", sequence=np.arange(len(v)))],
                    columns=rr.Scalars.columns(scalars=v),
                )

    def log_summary(self, markdown: str) -> None:
        self.rec.log("summary", rr.TextDocument(markdown, media_type=rr.MediaType.MARKDOWN), static=True)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self.rec.flush()
        self.rec.disconnect()


def _transform(T_parent_child: np.ndarray) -> rr.Transform3D:
    T = np.asarray(T_parent_child, dtype=float)
    return rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3], relation=rr.TransformRelation.ParentFromChild)
