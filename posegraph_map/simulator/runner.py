"""``simulate(scenario, out, seed, scale)``: plan a scan, render it, write a session with truth/.

The output is written into a temporary folder beside OUT and renamed at the end, so a
reader never sees half a session. Captures are rendered by a pool of worker processes
(each with its own RaycastingScene) that write their images themselves; every capture's
noise comes from its own generator seeded by (seed, capture id), so the bytes do not
depend on the number of workers.
"""

from __future__ import annotations

import csv
import io
import logging
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from posegraph_map.atomic import atomic_folder
from posegraph_map.errors import InputError
from posegraph_map.geometry import T_from_xyz_euler, euler_from_matrix, pose_error
from posegraph_map.session import Capture, QRTruth, Session, Truth, pose_to_yaml, write_session, write_truth
from posegraph_map.simulator.config import ScenarioConfig, load_scenario
from posegraph_map.simulator.dh_chain import DHChain
from posegraph_map.simulator.plan import ScanPlan, plan_scan
from posegraph_map.simulator.render import Renderer, RenderJob, depth_to_points
from posegraph_map.simulator.texture import WallTexture
from posegraph_map.simulator.wall import write_wall_ply

log = logging.getLogger(__name__)

ORIENTATION = "kinova-euler-xyz"
ARM_MODEL = "kinova-j2n6s300"


@dataclass
class SimulationSummary:
    """What was simulated, with the truth a test needs (also on disk under truth/)."""

    out: Path
    scenario: str
    seed: int
    scale: float
    layout: str
    captures: int
    far_captures: int
    near_captures: int
    stations: int
    code_sizes_mm: list[float]
    dropped_poses: int
    elapsed_s: float
    wall_area_m2: float
    hand_error_translation_m: np.ndarray  # per capture, reported vs true T_base_hand (faults excluded)
    hand_error_rotation_rad: np.ndarray
    q_true_rad: dict[int, np.ndarray]  # true link angles per capture
    q_reported_rad: dict[int, np.ndarray]
    true_arm: DHChain
    nominal_arm: DHChain
    T_hand_camera_true: np.ndarray
    T_world_base_true: dict[int, np.ndarray]
    T_world_camera_true: dict[int, np.ndarray]
    capture_station: dict[int, int]
    faults: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        t = self.hand_error_translation_m
        r = np.degrees(self.hand_error_rotation_rad)
        return {
            "scenario": self.scenario, "seed": self.seed, "scale": self.scale, "layout": self.layout,
            "captures": self.captures, "far_captures": self.far_captures, "near_captures": self.near_captures,
            "stations": self.stations, "codes": len(self.code_sizes_mm),
            "codes_by_size_mm": {f"{s:g}": self.code_sizes_mm.count(s) for s in sorted(set(self.code_sizes_mm))},
            "dropped_poses": self.dropped_poses, "elapsed_s": round(self.elapsed_s, 2), "wall_area_m2": round(self.wall_area_m2, 2),
            "hand_error_mm": {"median": float(np.median(t) * 1e3), "max": float(np.max(t) * 1e3)} if len(t) else {},
            "hand_error_deg": {"median": float(np.median(r)), "max": float(np.max(r))} if len(r) else {},
            "faults": self.faults,
        }


# --------------------------------------------------------------------------- workers

class RenderWorker:
    """Renders a capture and writes its files; built once per worker process (the renderer and where to write)."""

    def __init__(self, payload: dict):
        self.renderer = Renderer(payload["wall"], payload["texture"], payload["sensor"], payload["imaging"])
        self.root = Path(payload["root"])
        self.layout = payload["layout"]

    def __call__(self, task: tuple[RenderJob, dict]) -> dict:
        import cv2

        job, files = task
        root = self.root
        rgb, depth, _ = self.renderer.render(job)
        if self.layout == "pcd":
            from posegraph_map.importers.pcd import write_organized_pcd

            pts = depth_to_points(depth, self.renderer.camera).astype(np.float32)
            write_organized_pcd(root / files["pcd"], pts, rgb, binary=True)
            (root / files["pose"]).write_text(files["pose_text"])
        else:
            bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
            if files["color"].endswith(".jpg"):
                ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(files["jpeg_quality"])])
            else:
                ok, buf = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, 3])
            if not ok:
                raise OSError(f"could not encode {files['color']}")
            (root / files["color"]).write_bytes(buf.tobytes())
            ok, buf = cv2.imencode(".png", depth, [cv2.IMWRITE_PNG_COMPRESSION, 3])
            if not ok:
                raise OSError(f"could not encode {files['depth']}")
            (root / files["depth"]).write_bytes(buf.tobytes())
        return {"id": job.capture_id, "valid_depth": float(np.count_nonzero(depth)) / depth.size}


# --------------------------------------------------------------------------- public API


def simulate(
    scenario: ScenarioConfig | str | Path,
    out: str | Path,
    seed: int = 0,
    scale: float = 1.0,
    layout: str = "session",
    resolution: str | None = None,
    workers: int | None = None,
    progress=None,
    ideal: bool | None = None,
) -> SimulationSummary:
    """Simulate ``scenario`` (a ScenarioConfig, a name under datasets/ or a YAML path) into ``out``.

    ``scale`` multiplies the number of far and near captures; ``layout`` is ``session``
    (the session format) or ``pcd`` (the seed paper's folder of organized PCDs and pose
    files); ``resolution`` overrides the scenario's colour resolution; ``workers`` is the
    number of processes that plan stations and render captures (default: up to 2; the
    output is the same for any number). Workers are spawned, so a script that calls this
    with workers > 1 needs the usual ``if __name__ == "__main__":`` guard. ``progress(done, total)``
    is called after each capture. ``ideal`` (default: the scenario's ``ideal``) simulates
    the old world whose arm errs only in the estimator's own parameters and whose camera is
    exactly as stated, for tests of the machinery.
    """
    t0 = time.perf_counter()
    config = scenario if isinstance(scenario, ScenarioConfig) else load_scenario(scenario)
    if resolution is not None:
        config = config.with_overrides(**{"imaging.resolution": resolution})
    if ideal is not None:
        config = config.with_overrides(ideal=bool(ideal))
    if layout not in ("session", "pcd"):
        raise InputError(None, f"unknown layout {layout!r} (use 'session' or 'pcd')", "--layout")
    if scale <= 0 or not math.isfinite(scale):
        raise InputError(None, f"scale must be a positive number, got {scale}", "--scale")
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise InputError(out, "already exists and is not empty; refusing to write a session into it")
    with atomic_folder(out) as tmp:
        if workers is None:
            workers = min(2, os.cpu_count() or 1)
        plan = plan_scan(config, seed=seed, scale=scale, workers=workers)
        if not plan.captures:
            raise InputError(None, f"scenario {config.name!r}: no reachable camera pose, nothing to render")
        _render_all(plan, tmp, layout, workers, progress)
        _write_metadata(plan, tmp, layout, scale)
    return _summary(plan, out, layout, scale, time.perf_counter() - t0)


def _texture(plan: ScanPlan) -> WallTexture:
    paint = plan.config.wall.paint
    wall = plan.wall
    seams = list(np.arange(paint.panel_width_m, wall.length_m, paint.panel_width_m))
    seams += [float(u) for u in wall.section_ends_u_m[:-1]]
    return WallTexture(paint, wall.length_m, wall.height_m, np.unique(np.round(seams, 6)), plan.codes, plan.seed)


def _stem(cid: int) -> str:
    return f"{cid:06d}"


def _pose_text(T_base_hand: np.ndarray) -> str:
    angles = euler_from_matrix(T_base_hand[:3, :3], ORIENTATION)
    return " ".join(repr(float(v)) for v in (*T_base_hand[:3, 3], *angles)) + "\n"


def _tasks(plan: ScanPlan, layout: str):
    for c in plan.captures:
        job = RenderJob(c.id, c.T_world_camera, plan.seed, tuple(c.faults), plan.config.faults.motion_blur_px)
        if layout == "pcd":
            files = {"pcd": f"scan_{_stem(c.id)}.pcd", "pose": f"scan_{_stem(c.id)}.txt", "pose_text": _pose_text(c.T_base_hand_reported)}
        else:
            files = {"color": f"color/{_stem(c.id)}.{c.color_format}", "depth": f"depth/{_stem(c.id)}.png", "jpeg_quality": c.jpeg_quality}
        yield job, files


def _render_all(plan: ScanPlan, root: Path, layout: str, workers: int | None, progress) -> None:
    if layout == "session":
        (root / "color").mkdir()
        (root / "depth").mkdir()
    payload = {"wall": plan.wall, "texture": _texture(plan), "sensor": plan.sensor, "imaging": plan.config.imaging,
               "root": str(root), "layout": layout}
    n = len(plan.captures)
    if n < 8:
        workers = 1  # starting processes costs more than rendering a handful of images
    done = 0
    if workers <= 1:
        render = RenderWorker(payload)
        for task in _tasks(plan, layout):
            render(task)
            done += 1
            if progress:
                progress(done, n)
        return
    from posegraph_map.workers import WorkerPool

    # spawned (fresh processes: no forked open3d state), each building its own RenderWorker from the payload
    with WorkerPool(workers, RenderWorker, (payload,), start_method="spawn") as pool:
        for _ in pool.imap(_tasks(plan, layout), chunksize=1):
            done += 1
            if progress:
                progress(done, n)


def _write_metadata(plan: ScanPlan, root: Path, layout: str, scale: float) -> None:
    captures = []
    for c in plan.captures:
        T = c.T_base_hand_reported
        angles = euler_from_matrix(T[:3, :3], ORIENTATION)
        captures.append(
            Capture(
                id=c.id, station=c.station, time_s=c.time_s, color=f"color/{_stem(c.id)}.{c.color_format}", depth=f"depth/{_stem(c.id)}.png",
                hand_xyz_m=T[:3, 3].copy(), hand_angles_rad=angles, T_base_hand=T_from_xyz_euler(T[:3, 3], angles, ORIENTATION),
                joints_rad=c.q_encoder_rad.copy(),
            )
        )
    if layout == "session":
        session = Session(
            root=root, name=plan.config.name, camera=plan.camera, arm_model=ARM_MODEL, orientation=ORIENTATION,
            T_hand_camera=plan.T_hand_camera_nominal, stations=plan.stations_nominal, captures=captures,
        )
        write_session(session, root)
    else:
        data = {"stations": [{"id": st.id, **pose_to_yaml(st.T_world_base), "sigma_translation": st.sigma_translation_m,
                              "sigma_rotation": st.sigma_rotation_rad} for st in plan.stations_nominal.values()],
                "capture_stations": {f"scan_{_stem(c.id)}": c.station for c in plan.captures}}
        (root / "stations.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    truth = Truth(
        T_hand_camera=plan.T_hand_camera_true,
        stations=plan.stations_true,
        T_world_camera={c.id: c.T_world_camera for c in plan.captures},
        qr_codes=[
            QRTruth(code.text, code.size_m, plan.wall.point([code.u_center_m], [code.v_center_m])[0], plan.wall.normal([code.u_center_m])[0])
            for code in plan.codes
        ],
        wall_ply=root / "truth" / "wall.ply",
    )
    write_truth(root, truth)
    write_wall_ply(plan.wall, root / "truth" / "wall.ply")
    _write_extras(plan, root / "truth", scale)


def _write_extras(plan: ScanPlan, folder: Path, scale: float) -> None:
    """Optional truth files: true joints and arm, planted arm and sensor errors, faults, the resolved scenario."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["id", "station", "kind", "target", "q1", "q2", "q3", "q4", "q5", "q6"])
    for c in plan.captures:
        target = plan.codes[c.target_code].text if c.target_code is not None else ""
        w.writerow([c.id, c.station, c.kind, target, *(repr(float(v)) for v in c.q_link_rad)])
    (folder / "joints.csv").write_text(buf.getvalue())
    arm = {
        "format": "posegraph-map/arm-dh@1", "model": plan.true_arm.name, "joint_units": "radians",
        "joints": plan.true_arm.as_rows(),
    }
    head = "# True DH parameters of the simulated arm (schema posegraph-map/arm-dh@1); joints.csv holds the true link angles.\n"
    (folder / "arm_true.yaml").write_text(head + yaml.safe_dump(arm, sort_keys=False))
    head = ("# What the simulated arm plants between true link angles (joints.csv) and encoder readings (captures.csv q1..q6):\n"
            "# q_enc = q_link - compliance * tau_gravity / sign + backlash / 2 * sign(last move) - periodic(q) + eccentricity(q) + noise.\n")
    (folder / "arm_errors.yaml").write_text(head + yaml.safe_dump(plan.arm_errors.describe(), sort_keys=False))
    (folder / "sensor_errors.yaml").write_text("# The simulated camera as built against session.yaml's camera.\n"
                                               + yaml.safe_dump(plan.sensor.describe(), sort_keys=False))
    codes_uv = {"codes": [{"text": c.text, "size_m": c.size_m, "u_m": c.u_center_m, "v_m": c.v_center_m, "modules": int(c.modules.shape[0])}
                          for c in plan.codes]}
    (folder / "codes_uv.yaml").write_text(yaml.safe_dump(codes_uv, sort_keys=False))
    (folder / "faults.yaml").write_text(yaml.safe_dump(plan.faults or {}, sort_keys=False))
    resolved = {"seed": plan.seed, "scale": scale, "scenario": plan.config.model_dump(mode="json")}
    (folder / "scenario.yaml").write_text(yaml.safe_dump(resolved, sort_keys=False))


def _summary(plan: ScanPlan, out: Path, layout: str, scale: float, elapsed: float) -> SimulationSummary:
    errs = [pose_error(c.T_base_hand_reported, c.T_base_hand_true) for c in plan.captures if "corrupted_pose" not in c.faults]
    return SimulationSummary(
        out=out, scenario=plan.config.name, seed=plan.seed, scale=scale, layout=layout, captures=len(plan.captures),
        far_captures=sum(c.kind == "far" for c in plan.captures), near_captures=sum(c.kind == "near" for c in plan.captures),
        stations=len(plan.stations_true), code_sizes_mm=[round(c.size_m * 1e3, 3) for c in plan.codes],
        dropped_poses=plan.dropped_poses, elapsed_s=elapsed, wall_area_m2=plan.wall.area_m2,
        hand_error_translation_m=np.array([e[0] for e in errs]), hand_error_rotation_rad=np.array([e[1] for e in errs]),
        q_true_rad={c.id: c.q_link_rad for c in plan.captures}, q_reported_rad={c.id: c.q_encoder_rad for c in plan.captures},
        true_arm=plan.true_arm, nominal_arm=plan.nominal_arm, T_hand_camera_true=plan.T_hand_camera_true,
        T_world_base_true={s: st.T_world_base for s, st in plan.stations_true.items()},
        T_world_camera_true={c.id: c.T_world_camera for c in plan.captures},
        capture_station={c.id: c.station for c in plan.captures}, faults=plan.faults,
    )
