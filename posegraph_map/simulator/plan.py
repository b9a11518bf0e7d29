"""Everything about a simulated scan except the pixels: wall, codes, stations, arm, poses.

``plan_scan(config, seed, scale)`` is deterministic for (config, seed, scale): every random
draw comes from a generator seeded by ``(seed, purpose)``. It decides the true and nominal
station poses, the true arm and hand-eye, where the codes are, and for every capture the
true camera pose, the true joints (IK with the true arm), the encoder reading and the
reported hand pose (FK of the encoder reading with the nominal arm). The true arm and
camera come from ``arm_truth`` and ``sensor_truth`` (or their ideal forms when
``config.ideal``); nothing here reads the estimator's models or calibration files.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from posegraph_map.datatypes import CameraIntrinsics
from posegraph_map.geometry import Rz, invert, make_T, matrix_from_rotvec
from posegraph_map.session import Station
from posegraph_map.simulator.arm_truth import TrueArm, as_built_arm, ideal_arm
from posegraph_map.simulator.config import ScenarioConfig
from posegraph_map.simulator.dh_chain import JACO2_NOMINAL, SHOULDER_HEIGHT_M, DHChain
from posegraph_map.simulator.robot import (
    SEED_CONFIGS_RAD,
    FastChain,
    frame_origins,
    perturbed_hand_eye,
    perturbed_station,
    solve_ik,
)
from posegraph_map.simulator.sensor_truth import STATED_HAND_EYE, TrueSensor, as_built_sensor, ideal_sensor, stated_camera
from posegraph_map.simulator.texture import PrintedCode, qr_modules
from posegraph_map.simulator.wall import WallModel, build_wall

log = logging.getLogger(__name__)

PARALLEL_PLAN_MIN_POSES = 200  # below this, starting worker processes costs more than it saves
PURPOSE = {"arm": 1, "hand_eye": 2, "stations": 3, "codes": 4, "far": 5, "near": 6, "ik": 7, "encoder": 8, "faults": 9, "texture": 10, "sensor": 11,
           "shared": 12}


def rng_for(seed: int, purpose: str, *index: int) -> np.random.Generator:
    return np.random.default_rng([int(seed), PURPOSE[purpose], *map(int, index)])


@dataclass
class CapturePlan:
    id: int
    station: int
    kind: str  # "far" or "near"
    target_code: int | None  # index into codes for near shots
    time_s: float
    T_world_camera: np.ndarray  # true
    q_link_rad: np.ndarray  # true joints (after gravity sag)
    q_encoder_rad: np.ndarray  # what the controller reports (q1..q6)
    T_base_hand_reported: np.ndarray  # FK_nominal(q_encoder), possibly corrupted (faults)
    T_base_hand_true: np.ndarray
    color_format: str = "png"  # png | jpg
    jpeg_quality: int = 90
    faults: list[str] = field(default_factory=list)


@dataclass
class ScanPlan:
    config: ScenarioConfig
    seed: int
    camera: CameraIntrinsics  # what session.yaml states
    wall: WallModel
    codes: list[PrintedCode]
    nominal_arm: DHChain  # what the controller's FK uses
    true_arm: DHChain  # the true geometry (arm_errors.geometry)
    arm_errors: TrueArm  # everything between link angles and encoder readings
    T_hand_camera_nominal: np.ndarray
    T_hand_camera_true: np.ndarray
    stations_nominal: dict[int, Station]
    stations_true: dict[int, Station]
    captures: list[CapturePlan]
    faults: dict
    dropped_poses: int = 0
    sensor: TrueSensor | None = None  # how images really form (None: exactly as stated)
    shared_codes: dict[int, tuple[int, int]] = field(default_factory=dict)  # code index -> the two stations that shoot it


# --------------------------------------------------------------------------- helpers


def look_at(camera_center: np.ndarray, target: np.ndarray, roll_rad: float = 0.0, up: np.ndarray = np.array([0.0, 0.0, 1.0])) -> np.ndarray:
    """T_world_camera (OpenCV: z forward, y down) looking at ``target``, image up ~ ``up``, then rolled."""
    z = target - camera_center
    z = z / np.linalg.norm(z)
    y = -up + np.dot(up, z) * z
    if np.linalg.norm(y) < 1e-6:
        y = np.cross(z, np.array([1.0, 0.0, 0.0]))
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    R = np.column_stack([x, y, z]) @ Rz(roll_rad)
    return make_T(R, camera_center)


def _rotate_towards(a: np.ndarray, b: np.ndarray, max_angle_rad: float) -> np.ndarray:
    """Unit vector a, turned towards unit vector b so the angle to b is at most max_angle."""
    ang = math.acos(float(np.clip(np.dot(a, b), -1, 1)))
    if ang <= max_angle_rad:
        return a
    axis = np.cross(b, a)
    n = np.linalg.norm(axis)
    if n < 1e-9:
        return b
    return matrix_from_rotvec(axis / n * max_angle_rad) @ b


def station_frame(wall: WallModel, u_m: float, distance_m: float) -> np.ndarray:
    """Nominal T_world_base of a station facing the wall point at u (x along the wall, y towards it, z up)."""
    p = wall.point([u_m], [0.0])[0]
    n = wall.normal([u_m])[0]
    t = wall.tangent([u_m])[0]
    origin = np.array([p[0], p[1], 0.0]) + distance_m * n
    R = np.column_stack([t, -n, [0.0, 0.0, 1.0]])
    return make_T(R, origin)


# --------------------------------------------------------------------------- codes


def place_codes(
    config: ScenarioConfig, wall: WallModel, stations_u: list[float], seed: int, reachable=None, shared=None,
    shared_out: dict | None = None,
) -> list[PrintedCode]:
    """Explicit codes, then random ones near a station (``reachable(station, code)`` vets each), then planted duplicates.

    With ``shared(station, code)`` (a near shot from that station reaches the code), each pair of
    adjacent stations also gets ``random_codes.shared_per_pair`` codes in the band around their
    midpoint that both can shoot; ``shared_out`` receives {code index: (station a, station b)}.
    """
    rng = rng_for(seed, "codes")
    shared_out = {} if shared_out is None else shared_out
    specs = [(c.size_mm * 1e-3, c.u_m, c.v_m, c.text) for c in config.codes]
    placed: list[tuple[float, float, float]] = []  # u, v, half extent with quiet zone
    codes: list[PrintedCode] = []

    def half(size_m: float, n_modules: int) -> float:
        return 0.5 * size_m * (1 + 8 / n_modules)

    def text_for(index: int, size_m: float) -> str:
        return f"WRS-{index:03d}-{size_m * 1e3:.0f}mm"

    for k, (size, u, v, text) in enumerate(specs):
        text = text or text_for(k, size)
        mods = qr_modules(text)
        codes.append(PrintedCode(text, size, u, v, mods))
        placed.append((u, v, half(size, mods.shape[0])))
    rc = config.random_codes
    reach_v = (SHOULDER_HEIGHT_M - 0.35 - wall.bottom_z_m, SHOULDER_HEIGHT_M + 0.55 - wall.bottom_z_m)
    for j in range(rc.count):
        k = len(codes)
        size = rc.sizes_mm[j % len(rc.sizes_mm)] * 1e-3
        text = text_for(k, size)
        mods = qr_modules(text)
        h = half(size, mods.shape[0])
        for _attempt in range(500):
            station = int(rng.integers(len(stations_u)))
            u = stations_u[station] + rng.uniform(-0.55, 0.55)
            v = rng.uniform(max(reach_v[0], h + 0.02), min(reach_v[1], wall.height_m - h - 0.02))
            if not (h + 0.02 < u < wall.length_m - h - 0.02):
                continue
            if not all(abs(u - pu) > h + ph + rc.min_gap_m or abs(v - pv) > h + ph + rc.min_gap_m for pu, pv, ph in placed):
                continue
            if reachable is None or reachable(station, PrintedCode(text, size, float(u), float(v), mods)):
                break
        else:
            log.warning("could not place random code %d without overlap; skipped", j)
            continue
        codes.append(PrintedCode(text, size, float(u), float(v), mods))
        placed.append((float(u), float(v), h))
    if shared is not None:
        rng_sh = rng_for(seed, "shared")
        for a in range(len(stations_u) - 1):
            mid = 0.5 * (stations_u[a] + stations_u[a + 1])
            for j in range(rc.shared_per_pair):
                k = len(codes)
                first = rc.shared_sizes_mm[(a * rc.shared_per_pair + j) % len(rc.shared_sizes_mm)]
                # a code too small to be shot from both stations is replaced by the next larger size
                sizes = [first] + (sorted(s for s in set(rc.shared_sizes_mm) if s > first) if rc.shared_grow_size else [])
                lo, hi = reach_v
                if rc.shared_spread_heights:  # the j-th code in the j-th height slice of the arm's reach
                    lo, hi = reach_v[0] + (reach_v[1] - reach_v[0]) * np.array([j, j + 1]) / rc.shared_per_pair
                code = None
                for size_mm in sizes:
                    size = size_mm * 1e-3
                    text = text_for(k, size)
                    mods = qr_modules(text)
                    h = half(size, mods.shape[0])
                    for _attempt in range(200 if len(sizes) == 1 else 80):
                        u = mid + rng_sh.uniform(-rc.shared_band_m, rc.shared_band_m)
                        v = rng_sh.uniform(max(lo, h + 0.02), min(hi, wall.height_m - h - 0.02))
                        if not all(abs(u - pu) > h + ph + rc.min_gap_m or abs(v - pv) > h + ph + rc.min_gap_m for pu, pv, ph in placed):
                            continue
                        candidate = PrintedCode(text, size, float(u), float(v), mods)
                        if shared(a, candidate) and shared(a + 1, candidate):
                            code = candidate
                            break
                    if code is not None:
                        break
                if code is None:
                    log.warning("could not place shared code %d between stations %d and %d; skipped", j, a, a + 1)
                    continue
                shared_out[len(codes)] = (a, a + 1)
                codes.append(code)
                placed.append((float(u), float(v), h))
    # Planted duplicates: the last codes take the text of earlier ones (different places).
    for j in range(min(config.faults.duplicate_texts, len(codes) // 2)):
        src, dst = codes[j], codes[-1 - j]
        codes[-1 - j] = PrintedCode(src.text, dst.size_m, dst.u_center_m, dst.v_center_m, src.modules)
    return codes


# --------------------------------------------------------------------------- poses


class _Solver:
    """IK against the true arm in the true base frame of one station, with collision checks."""

    def __init__(self, plan: ScanPlan, station: int, seed: int):
        self.plan = plan
        self.chain = FastChain(plan.true_arm)
        self.T_world_base = plan.stations_true[station].T_world_base
        self.T_base_world = invert(self.T_world_base)
        self.X_inv = invert(plan.T_hand_camera_true)
        self.rng = rng_for(seed, "ik", station)
        self.last: np.ndarray | None = None
        self.reach = plan.config.robot.reach_m

    def _accept(self, q: np.ndarray) -> bool:
        Ts, _ = frame_origins(self.plan.true_arm, q)
        pts = np.array([(self.T_world_base @ T)[:3, 3] for T in Ts[2:]])
        if np.any(pts[:, 2] < self.plan.wall.bottom_z_m + 0.08):  # above the floor
            return False
        return bool(np.all(self.plan.wall.signed_distance_xy(pts) > 0.02))  # in front of the wall

    def solve(self, T_world_camera: np.ndarray) -> np.ndarray | None:
        T_base_hand = self.T_base_world @ T_world_camera @ self.X_inv
        p = T_base_hand[:3, 3] - np.array([0.0, 0.0, SHOULDER_HEIGHT_M])
        if np.linalg.norm(p) > self.reach:
            return None
        seeds = ([self.last] if self.last is not None else []) + [np.array(s) for s in SEED_CONFIGS_RAD]
        seeds += [self.rng.uniform([0, 1.0, 0.5, 0, 0, 0], [2 * math.pi, 5.3, 5.8, 2 * math.pi, 2 * math.pi, 2 * math.pi]) for _ in range(6)]
        q = solve_ik(self.chain, T_base_hand, seeds, accept=self._accept)
        if q is not None:
            self.last = q
        return q


def _far_targets(plan: ScanPlan, station: int, n: int, u_range: tuple[float, float]) -> list[tuple[float, float]]:
    wall = plan.wall
    lo, hi = u_range
    v_lo, v_hi = 0.12 * wall.height_m, 0.88 * wall.height_m
    aspect = max((hi - lo) / max(v_hi - v_lo, 1e-6), 0.2)
    nu = max(1, int(round(math.sqrt(n * aspect))))
    nv = max(1, int(math.ceil(n / nu)))
    grid = []
    for iu in range(nu):
        vs = range(nv) if iu % 2 == 0 else range(nv - 1, -1, -1)  # serpentine
        for iv in vs:
            u = lo + (hi - lo) * (iu + 0.5) / nu
            v = v_lo + (v_hi - v_lo) * (iv + 0.5) / nv if nv > 1 else 0.5 * (v_lo + v_hi)
            grid.append((u, v))
    pick = np.unique(np.round(np.linspace(0, len(grid) - 1, n)).astype(int)) if n < len(grid) else np.arange(len(grid))
    return [grid[i] for i in pick]


def _camera_pose_far(plan: ScanPlan, station: int, u: float, v: float, rng: np.random.Generator, attempt: int) -> np.ndarray:
    cc = plan.config.captures
    wall = plan.wall
    p = wall.point([u], [v])[0] + rng.normal(0, 0.03, 3) * np.array([1, 1, 1])
    n = wall.normal([u])[0]
    shoulder = (plan.stations_true[station].T_world_base @ np.array([0.0, 0.0, SHOULDER_HEIGHT_M + 0.25, 1.0]))[:3]
    d = shoulder - p
    d /= np.linalg.norm(d)
    d = _rotate_towards(d, n, math.radians(cc.far_max_obliquity_deg))
    lo, hi = cc.far_standoff_m
    standoff = rng.uniform(lo, hi) if attempt == 0 else lo + (hi - lo) * rng.uniform(0, 0.5 / attempt)
    roll = 0.0 if cc.fixed_orientation else rng.uniform(-1, 1) * math.radians(cc.roll_deg) / (1 + attempt)
    return look_at(p + standoff * d, p, roll)


def _camera_pose_near(plan: ScanPlan, code: PrintedCode, rng: np.random.Generator, attempt: int) -> np.ndarray:
    cc = plan.config.captures
    wall = plan.wall
    p = wall.point([code.u_center_m], [code.v_center_m])[0]
    n = wall.normal([code.u_center_m])[0]
    tilt = math.radians(rng.uniform(*cc.tilt_deg)) * (0.7**attempt)
    azimuth = rng.uniform(0, 2 * math.pi)
    t = wall.tangent([code.u_center_m])[0]
    axis = math.cos(azimuth) * t + math.sin(azimuth) * np.array([0.0, 0.0, 1.0])
    d = matrix_from_rotvec(axis * tilt) @ n
    ppm = rng.uniform(*cc.near_px_per_module)
    f = plan.camera.fx
    standoff = f * code.module_m * math.cos(tilt) / ppm
    fit = f * 2 * code.half_extent_m / (0.8 * min(plan.camera.width, plan.camera.height))
    standoff = float(np.clip(max(standoff, fit), *cc.near_standoff_m))
    roll = rng.uniform(-1, 1) * math.radians(cc.roll_deg)
    return look_at(p + standoff * d, p, roll)


def _camera_pose_near_towards(plan: ScanPlan, code: PrintedCode, station: int, rng: np.random.Generator, attempt: int) -> np.ndarray:
    """A near shot of a code in a shared band, the camera leaning towards ``station`` (so its arm reaches)."""
    cc = plan.config.captures
    wall = plan.wall
    p = wall.point([code.u_center_m], [code.v_center_m])[0]
    n = wall.normal([code.u_center_m])[0]
    shoulder = (plan.stations_true[station].T_world_base @ np.array([0.0, 0.0, SHOULDER_HEIGHT_M, 1.0]))[:3]
    d = shoulder - p
    d /= np.linalg.norm(d)
    tilt = math.radians(rng.uniform(*cc.tilt_deg)) + math.radians(5.0) * attempt
    d = _rotate_towards(d, n, min(tilt, math.radians(cc.far_max_obliquity_deg)))
    cos_tilt = float(np.clip(d @ n, 0.2, 1.0))
    ppm = rng.uniform(*cc.near_px_per_module)
    standoff = plan.camera.fx * code.module_m * cos_tilt / ppm
    fit = plan.camera.fx * 2 * code.half_extent_m / (0.8 * min(plan.camera.width, plan.camera.height))
    standoff = float(np.clip(max(standoff, fit), *cc.near_standoff_m)) * (0.9**attempt)
    standoff = max(standoff, cc.near_standoff_m[0])
    roll = rng.uniform(-1, 1) * math.radians(cc.roll_deg) / (1 + attempt)
    return look_at(p + standoff * d, p, roll)


def _fixed_orientation_pose(plan: ScanPlan, station: int, T_world_camera: np.ndarray) -> np.ndarray:
    """Same camera position, the station's one fixed orientation (looking along base +y, image up = +z)."""
    T_wb = plan.stations_true[station].T_world_base
    R = T_wb[:3, :3] @ np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])  # columns: x=+x, y=-z, z=+y of base
    return make_T(R, T_world_camera[:3, 3])


# --------------------------------------------------------------------------- main


def plan_scan(config: ScenarioConfig, seed: int = 0, scale: float = 1.0, workers: int = 1) -> ScanPlan:
    """Plan the whole scan; ``workers`` > 1 plans stations in parallel (same result)."""
    camera = stated_camera(config.imaging.resolution)
    first_u = config.stations[0].u_m
    wall = build_wall(config.wall, first_u, config.robot.wall_distance_m)
    stations_u = [s.u_m for s in config.stations]

    nominal = JACO2_NOMINAL
    if config.ideal:
        arm = ideal_arm(nominal, config.robot, rng_for(seed, "arm"))
        sensor = ideal_sensor(camera)
    else:
        arm = as_built_arm(nominal, config.arm_truth, config.robot.encoder_noise_deg, rng_for(seed, "arm"))
        sensor = as_built_sensor(camera, config.sensor_truth, rng_for(seed, "sensor"))
    X_nom = STATED_HAND_EYE.copy()
    X_true = perturbed_hand_eye(X_nom, config.robot, rng_for(seed, "hand_eye"))

    rng_st = rng_for(seed, "stations")
    st_nom: dict[int, Station] = {}
    st_true: dict[int, Station] = {}
    for sid, spec in enumerate(config.stations):
        T_nom = station_frame(wall, spec.u_m, config.robot.wall_distance_m)
        if sid == 0:
            T_nom = np.eye(4)  # the start zone defines the world
            st_nom[sid] = Station(sid, T_nom, 0.0, 0.0)
            st_true[sid] = Station(sid, T_nom, 0.0, 0.0)
            continue
        st_nom[sid] = Station(sid, T_nom, config.robot.station_sigma_translation_m, config.robot.station_sigma_rotation_rad)
        st_true[sid] = Station(sid, perturbed_station(T_nom, config.robot, rng_st), 0.0, 0.0)

    plan = ScanPlan(config, seed, camera, wall, [], nominal, arm.geometry, arm, X_nom, X_true, st_nom, st_true, [], {}, sensor=sensor)
    solvers: dict[int, _Solver] = {}

    def reachable(station: int, code: PrintedCode) -> bool:
        """A frontal near shot of the code at its decoding distance is reachable from the station."""
        solver = solvers.setdefault(station, _Solver(plan, station, seed + 7919))
        p = wall.point([code.u_center_m], [code.v_center_m])[0]
        n = wall.normal([code.u_center_m])[0]
        lo, hi = config.captures.near_standoff_m
        standoff = float(np.clip(camera.fx * code.module_m / np.mean(config.captures.near_px_per_module), lo, hi))
        return any(solver.solve(look_at(p + standoff * n, p, r)) is not None for r in (0.0, 0.5, -0.5))

    def shared(station: int, code: PrintedCode) -> bool:
        """A near shot of a shared-band code, leaning towards the station, is reachable from it."""
        solver = solvers.setdefault(station, _Solver(plan, station, seed + 7919))
        rng = rng_for(seed, "shared", station, int(code.u_center_m * 1e4))
        return any(solver.solve(_camera_pose_near_towards(plan, code, station, rng, attempt)) is not None for attempt in range(3))

    plan.codes = place_codes(config, wall, stations_u, seed, reachable, shared if config.random_codes.shared_per_pair else None,
                             plan.shared_codes)
    _plan_captures(plan, stations_u, scale, workers)
    _plant_faults(plan)
    return plan


def _assign_codes(plan: ScanPlan, stations_u: list[float]) -> list[list[int]]:
    order = [[] for _ in stations_u]
    for k, code in enumerate(plan.codes):
        if k in plan.shared_codes:  # shot from both stations of its band
            for s in plan.shared_codes[k]:
                order[s].append(k)
            continue
        s = int(np.argmin([abs(code.u_center_m - su) for su in stations_u]))
        order[s].append(k)
    return order


def _plan_station(plan: ScanPlan, sid: int, code_ids: list[int], n_far: int, n_near: int, u_range: tuple[float, float]):
    """Camera poses and true joints of one station: (list of (kind, code index, T_world_camera, q_link), dropped count).

    Depends only on (plan, seed, station), so stations can be planned in parallel.
    """
    cc = plan.config.captures
    solver = _Solver(plan, sid, plan.seed)
    poses: list[tuple[str, int | None, np.ndarray, np.ndarray]] = []
    dropped = 0
    rng_far = rng_for(plan.seed, "far", sid)
    for u, v in _far_targets(plan, sid, n_far, u_range):
        for attempt in range(4):
            C = _camera_pose_far(plan, sid, u, v, rng_far, attempt)
            if cc.fixed_orientation:
                C = _fixed_orientation_pose(plan, sid, C)
            q = solver.solve(C)
            if q is not None:
                poses.append(("far", None, C, q))
                break
        else:
            dropped += 1
    for ci in code_ids:
        shared = ci in plan.shared_codes
        # a shared code's shots replay the draws its placement checked (so the first one is reachable)
        code = plan.codes[ci]
        rng_near = rng_for(plan.seed, "shared", sid, int(code.u_center_m * 1e4)) if shared else rng_for(plan.seed, "near", ci)
        for _shot in range(n_near):
            for attempt in range(8):
                if shared:
                    C = _camera_pose_near_towards(plan, plan.codes[ci], sid, rng_near, attempt)
                else:
                    C = _camera_pose_near(plan, plan.codes[ci], rng_near, attempt)
                if cc.fixed_orientation:
                    C = _fixed_orientation_pose(plan, sid, C)
                q = solver.solve(C)
                if q is not None:
                    poses.append(("near", ci, C, q))
                    break
            else:
                dropped += 1
                log.info("near shot of code %s unreachable from station %d", plan.codes[ci].text, sid)
    return poses, dropped


def _plan_captures(plan: ScanPlan, stations_u: list[float], scale: float, workers: int = 1) -> None:
    cfg = plan.config
    cc = cfg.captures
    n_far = int(math.ceil(cc.far_per_station * scale)) if cc.far_per_station else 0
    n_near = int(math.ceil(cc.near_per_code * scale)) if cc.near_per_code else 0
    code_sets = _assign_codes(plan, stations_u)
    bounds = [0.0] + [0.5 * (a + b) for a, b in zip(stations_u[:-1], stations_u[1:])] + [plan.wall.length_m]
    ov = cc.far_overlap_m
    args = [
        (plan, sid, code_sets[sid], n_far, n_near, (max(0.0, bounds[sid] - ov), min(plan.wall.length_m, bounds[sid + 1] + ov)))
        for sid in range(len(stations_u))
    ]
    n_poses = n_far * len(args) + n_near * len(plan.codes)
    if workers > 1 and len(args) > 1 and n_poses >= PARALLEL_PLAN_MIN_POSES:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(min(workers, len(args))) as pool:
            per_station = pool.starmap(_plan_station, args)
    else:
        per_station = [_plan_station(*a) for a in args]
    time_s = 0.0
    rng_enc = rng_for(plan.seed, "encoder")
    rng_img = rng_for(plan.seed, "faults", 1)
    for sid, (poses, dropped) in enumerate(per_station):
        plan.dropped_poses += dropped
        if sid > 0:
            time_s += cc.seconds_per_station_move
        gravity = _gravity_in_base(plan, sid)
        q_prev = np.array(SEED_CONFIGS_RAD[0])  # every station starts from the Kinova home pose
        direction = np.ones(6)
        for kind, ci, _C, q_link in poses:
            cid = len(plan.captures)
            T_bh_true = plan.true_arm.forward(q_link)
            T_wc = plan.stations_true[sid].T_world_base @ T_bh_true @ plan.T_hand_camera_true
            direction = _move_direction(q_prev, q_link, direction)
            q_prev = q_link
            q_enc = plan.arm_errors.encoder_reading(q_link, direction, gravity, rng_enc)
            T_rep = plan.nominal_arm.forward(q_enc)
            use_jpeg = rng_img.uniform() < cfg.imaging.jpeg_fraction
            quality = int(rng_img.integers(cfg.imaging.jpeg_quality[0], cfg.imaging.jpeg_quality[1] + 1))
            plan.captures.append(
                CapturePlan(cid, sid, kind, ci, time_s, T_wc, q_link, q_enc, T_rep, T_bh_true, "jpg" if use_jpeg else "png", quality)
            )
            time_s += cc.seconds_per_capture
    log.info("planned %d captures (%d poses unreachable, dropped)", len(plan.captures), plan.dropped_poses)


def _gravity_in_base(plan: ScanPlan, station: int) -> np.ndarray:
    """Gravity (m/s^2) in the station's TRUE base frame (the ideal world: an upright base)."""
    if plan.config.ideal:
        return np.array([0.0, 0.0, -9.81])
    return plan.stations_true[station].T_world_base[:3, :3].T @ plan.arm_errors.gravity_world


def _move_direction(q_from: np.ndarray, q_to: np.ndarray, previous: np.ndarray) -> np.ndarray:
    """Sign of each joint's move (the shorter way round); a joint that does not move keeps its last direction."""
    dq = (np.asarray(q_to) - np.asarray(q_from) + math.pi) % (2 * math.pi) - math.pi
    return np.where(np.abs(dq) > 1e-9, np.sign(dq), previous)


def _plant_faults(plan: ScanPlan) -> None:
    fc = plan.config.faults
    rng = rng_for(plan.seed, "faults")
    faults: dict = {}
    dup = {}
    for code in plan.codes:
        dup.setdefault(code.text, []).append(code)
    dups = [
        {"text": t, "centres_world": [plan.wall.point([c.u_center_m], [c.v_center_m])[0].round(6).tolist() for c in cs]}
        for t, cs in dup.items() if len(cs) > 1
    ]
    if dups:
        faults["duplicate_texts"] = dups
    far = [c.id for c in plan.captures if c.kind == "far"]
    near = [c.id for c in plan.captures if c.kind == "near"]
    used: set[int] = set()

    def pick(pool: list[int], count: int) -> list[int]:
        free = [i for i in pool if i not in used and i != 0]
        chosen = sorted(int(i) for i in rng.choice(free, size=min(count, len(free)), replace=False)) if free and count else []
        used.update(chosen)
        return chosen

    ids = pick(far, fc.empty_depth)
    for i in ids:
        plan.captures[i].faults.append("empty_depth")
    if ids:
        faults["empty_depth"] = ids
    ids = pick(far + near, fc.corrupted_pose)
    entries = []
    for i in ids:
        c = plan.captures[i]
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        delta = make_T(matrix_from_rotvec(axis * math.radians(fc.corrupted_rotation_deg)), direction * fc.corrupted_translation_m)
        c.T_base_hand_reported = c.T_base_hand_reported @ delta
        c.faults.append("corrupted_pose")
        entries.append({"id": i, "translation_m": fc.corrupted_translation_m, "rotation_deg": fc.corrupted_rotation_deg,
                        "note": "x..rz corrupted; q1..q6 are the true encoder reading"})
    if entries:
        faults["corrupted_pose"] = entries
    ids = pick(near or far, fc.motion_blur)
    entries = []
    for i in ids:
        plan.captures[i].faults.append("motion_blur")
        entries.append({"id": i, "length_px": fc.motion_blur_px})
    if entries:
        faults["motion_blur"] = entries
    plan.faults = faults
