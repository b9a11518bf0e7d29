"""Scenario configuration: one pydantic model per concern, units in every field name.

A scenario YAML under ``datasets/`` is a ``ScenarioConfig``; every field has a default so
a scenario file only states what differs. Frames: the world is the start zone (station 0's
base, z up); the wall runs along the world +x axis at ``robot.wall_distance_m`` in front
of station 0 (+y), its normal pointing back towards the robot (-y).
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from posegraph_map.errors import InputError

DATASETS_DIR = Path(__file__).resolve().parents[2] / "datasets"


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class WallSection(_Model):
    """One piece of the wall's footprint, walked along the wall (increasing arc length u)."""

    kind: Literal["flat", "arc"] = Field(description="'flat' panel or 'arc' (a cylinder section)")
    length_m: float = Field(1.0, gt=0, description="flat: panel length along the wall, metres")
    radius_m: float = Field(1.5, gt=0.2, description="arc: cylinder radius, metres")
    angle_deg: float = Field(45.0, gt=0, le=180, description="arc: angle the arc turns through, degrees")
    bend: Literal["concave", "convex"] = Field(
        "concave", description="arc: 'concave' curves towards the robot (inside of a cylinder), 'convex' away"
    )


class PaintConfig(_Model):
    """Low-texture paint: faint large-scale shading, fine grain, panel seams, nothing else."""

    rgb: tuple[float, float, float] = Field((0.80, 0.78, 0.74), description="paint albedo per channel, 0..1")
    shading_amplitude: float = Field(0.04, ge=0, le=0.3, description="relative amplitude of the large-scale shading")
    shading_scale_m: float = Field(0.4, gt=0, description="cell size of the large-scale shading, metres")
    grain_amplitude: float = Field(0.025, ge=0, le=0.3, description="relative amplitude of the fine grain")
    grain_cell_m: float = Field(0.0007, gt=0, description="cell size of the fine grain, metres")
    seam_width_m: float = Field(0.003, ge=0, description="width of a panel seam, metres")
    seam_darkening: float = Field(0.15, ge=0, le=1, description="relative darkening inside a seam")
    panel_width_m: float = Field(1.2, gt=0, description="distance between vertical panel seams along the wall, metres")


class WallConfig(_Model):
    """The wall: a vertical extrusion of a footprint made of flat panels and arcs."""

    sections: list[WallSection] = Field(description="footprint pieces in order along the wall")
    height_m: float = Field(2.0, gt=0, le=2.5, description="wall height, metres (the task: targets below 2.5 m)")
    bottom_z_m: float = Field(-0.5, description="height of the wall's bottom edge (the floor) in the world frame, metres")
    chord_m: float = Field(0.01, gt=0, description="tessellation step along arcs, metres")
    mesh_cell_m: float = Field(0.05, gt=0, description="largest triangle leg along flat panels and up the wall, metres (no slivers)")
    paint: PaintConfig = Field(default_factory=PaintConfig, description="surface texture")


class CodeSpec(_Model):
    """One QR code placed explicitly in wall coordinates."""

    size_mm: float = Field(ge=5, le=200, description="printed side length without the quiet zone, millimetres")
    u_m: float = Field(description="centre's arc length along the wall from its start, metres")
    v_m: float = Field(description="centre's height above the wall's bottom edge, metres")
    text: str | None = Field(None, description="encoded text; default 'WRS-<index>-<size>mm'")


class RandomCodes(_Model):
    """QR codes placed at random inside the arm's reach of some station."""

    count: int = Field(0, ge=0, description="number of codes")
    sizes_mm: list[float] = Field([15, 30, 60, 100, 140], description="sizes to cycle through, millimetres")
    min_gap_m: float = Field(0.03, ge=0, description="minimum clear gap between quiet zones, metres")
    shared_per_pair: int = Field(
        0, ge=0, description="extra codes placed in the band each pair of adjacent stations shares (around the midpoint "
        "between them), reachable and shot near from BOTH stations; 0 = none"
    )
    shared_sizes_mm: list[float] = Field([30, 50, 20], description="sizes of the shared-band codes to cycle through, millimetres")
    shared_band_m: float = Field(0.25, gt=0, description="half width of the shared band around the midpoint between stations, metres")
    shared_spread_heights: bool = Field(
        False, description="place the j-th shared code of a pair in the j-th of shared_per_pair equal height slices of the "
        "arm's reach (codes far apart fix the roll between the stations, as the scan-plan advice asks); false = any height"
    )
    shared_grow_size: bool = Field(
        False, description="when a shared code of its size cannot be shot near from both stations, try the next larger of "
        "shared_sizes_mm (a careful operator prints a bigger code) before skipping it"
    )


class StationSpec(_Model):
    """A crawler stop in front of the wall."""

    u_m: float = Field(description="arc length along the wall of the point the base faces, metres")


class RobotConfig(_Model):
    """Crawler placement errors, the ideal world's JACO2 arm errors, encoder noise and the hand-eye error."""

    wall_distance_m: float = Field(0.55, gt=0.2, description="base origin to the wall along its normal, metres")
    station_error_translation_m: float = Field(0.03, ge=0, description="1-sigma true-vs-nominal station offset per axis (x, y), metres")
    station_error_rotation_deg: float = Field(1.5, ge=0, description="1-sigma true-vs-nominal station yaw, degrees (tilts are a third of it)")
    station_sigma_translation_m: float = Field(0.05, ge=0, description="sigma_translation written to session.yaml for stations > 0, metres")
    station_sigma_rotation_rad: float = Field(0.035, ge=0, description="sigma_rotation written to session.yaml for stations > 0, radians")
    link_length_error_mm: tuple[float, float] = Field((1.0, 3.0), description="ideal world: range of |true - nominal| of the non-zero DH a/d, millimetres")
    joint_offset_error_deg: tuple[float, float] = Field((0.1, 0.3), description="ideal world: range of |true - nominal| joint offsets, degrees")
    sag_at_full_torque_deg: tuple[float, float] = Field(
        (0.4, 0.3), description="ideal world: gravity deflection of joints 2 and 3 with the arm stretched horizontally, degrees"
    )
    encoder_noise_deg: float = Field(0.01, ge=0, description="1-sigma white noise on each reported joint angle, degrees")
    hand_eye_error_translation_mm: float = Field(6.0, ge=0, description="length of the true-vs-nominal hand-eye offset, millimetres")
    hand_eye_error_rotation_deg: float = Field(1.0, ge=0, description="angle of the true-vs-nominal hand-eye rotation, degrees")
    reach_m: float = Field(0.9, gt=0, description="shoulder-to-hand distance beyond which a pose is not attempted, metres")


class ArmTruthConfig(_Model):
    """The simulated arm as built (not --ideal): errors drawn per seed, outside the estimator's model.

    Every DH parameter of every joint is perturbed, the zero-nominal ones and the twists
    included; each error's size is uniform in the range, its sign random.
    """

    dh_length_error_mm: tuple[float, float] = Field((0.75, 2.25), description="range of |true - nominal| of every DH a and d, millimetres (mean 1.5)")
    dh_angle_error_deg: tuple[float, float] = Field(
        (0.075, 0.225), description="range of |true - nominal| of every DH twist alpha and joint offset, degrees (mean 0.15)"
    )
    mass_scale: tuple[float, float] = Field((0.9, 1.1), description="each link mass of the simulator's own mass table is scaled by a factor in this range")
    compliance_deg_per_nm: tuple[float, float] = Field((0.015, 0.03), description="range of the joint 1-3 compliance, degrees per N m of gravity torque")
    wrist_compliance_deg_per_nm: tuple[float, float] = Field((0.03, 0.06), description="range of the joint 4-5 compliance, degrees per N m")
    backlash_deg: tuple[float, float] = Field((0.01, 0.03), description="range of each joint's backlash (full width; the link lags the encoder by half of it in the direction of the last move), degrees")
    periodic_error_deg: tuple[float, float] = Field(
        (0.005, 0.015), description="range of the amplitude of the harmonic drive's once- and twice-per-turn transmission error, degrees"
    )
    encoder_eccentricity_deg: tuple[float, float] = Field((0.005, 0.015), description="range of the amplitude of the once-per-turn encoder eccentricity error, degrees")
    floor_tilt_deg: tuple[float, float] = Field(
        (0.2, 0.6), description="range of the angle between gravity and the world's -z (the start zone's floor is not level), degrees"
    )


class SensorTruthConfig(_Model):
    """The simulated D435 as built (not --ideal): what it really is against what session.yaml states."""

    focal_error_percent: tuple[float, float] = Field((0.3, 0.5), description="range of |true / stated - 1| of fx and fy (each its own draw), percent")
    principal_point_error_px: tuple[float, float] = Field((1.0, 3.0), description="range of |true - stated| of cx and cy, pixels")
    radial_k1: tuple[float, float] = Field((0.005, 0.015), description="range of |k1| of the true (rendered, never stated) radial distortion")
    radial_k2: tuple[float, float] = Field((0.0, 0.005), description="range of |k2| of the true radial distortion")
    depth_scale_error_percent: tuple[float, float] = Field((0.2, 0.5), description="range of |true / stated - 1| of the metres per depth unit, percent")
    misregistration_mm: tuple[float, float] = Field((0.5, 1.0), description="range of the offset of the frame the registered depth is seen from, millimetres")
    misregistration_deg: tuple[float, float] = Field((0.08, 0.12), description="range of the rotation of that frame against the colour camera, degrees")


class CaptureConfig(_Model):
    """How the arm moves the camera: a far sweep per station and near shots per code."""

    far_per_station: int = Field(12, ge=0, description="far-sweep captures per station (before --scale)")
    far_standoff_m: tuple[float, float] = Field((0.6, 1.0), description="camera-to-wall distance of far captures, metres")
    far_max_obliquity_deg: float = Field(40.0, ge=0, lt=80, description="largest angle between the view ray and the wall normal, degrees")
    far_overlap_m: float = Field(
        0.0, ge=0, description="how far (metres along the wall) each station's far sweep reaches into its neighbours' "
        "share of the wall, so that adjacent stations see common codes; 0 = each station sweeps its own share"
    )
    near_per_code: int = Field(1, ge=0, description="near captures per QR code (before --scale)")
    near_px_per_module: tuple[float, float] = Field((3.2, 4.2), description="target pixels per QR module of near captures")
    near_standoff_m: tuple[float, float] = Field((0.09, 0.45), description="clamp of the near camera-to-code distance, metres")
    tilt_deg: tuple[float, float] = Field((10.0, 35.0), description="range of |tilt| of the view direction away from the wall normal, degrees")
    roll_deg: float = Field(40.0, ge=0, le=180, description="camera roll about its optical axis is uniform in +-this, degrees")
    fixed_orientation: bool = Field(
        False, description="every capture keeps the same hand orientation (pure translation: hand-eye rotation not observable)"
    )
    seconds_per_capture: float = Field(4.0, gt=0, description="time between captures, seconds")
    seconds_per_station_move: float = Field(30.0, gt=0, description="time to drive to the next station, seconds")


class ImagingConfig(_Model):
    """The D435-like colour and depth image formation."""

    resolution: Literal["640x480", "1280x720", "1920x1080"] = Field("1280x720", description="colour resolution (the D435 factory intrinsics in simulator/sensor_truth.py)")
    depth_mode: Literal["848x480", "1280x720"] = Field(
        "848x480", description="depth stream whose noise and minimum range are modelled (f 427.3 px / 0.17 m, or 644.9 px / 0.25 m)"
    )
    max_depth_m: float = Field(3.0, gt=0, description="depth beyond this is invalid (0), metres")
    subpixel: float = Field(0.08, gt=0, description="stereo subpixel accuracy of the depth RMS model, pixels")
    baseline_m: float = Field(0.050, gt=0, description="stereo baseline, metres")
    correlated_fraction: float = Field(0.85, ge=0, le=1, description="share of the depth noise variance that is spatially correlated")
    correlation_px: float = Field(24.0, gt=1, description="correlation length of the depth noise, colour pixels")
    dropout_fraction: float = Field(0.01, ge=0, lt=0.5, description="fraction of depth pixels randomly invalid (in small blobs)")
    blur_sigma_px: tuple[float, float] = Field((0.5, 1.0), description="range of the Gaussian optical blur sigma, pixels")
    gain: tuple[float, float] = Field((0.8, 1.15), description="range of the exposure/gain factor")
    shot_noise: float = Field(0.6, ge=0, description="shot noise: variance in DN^2 per DN of signal")
    read_noise_dn: float = Field(1.5, ge=0, description="read noise 1-sigma, DN")
    supersample: int = Field(3, ge=1, le=6, description="subpixel rays per axis where QR codes are in view (anti-aliasing)")
    jpeg_fraction: float = Field(0.3, ge=0, le=1, description="fraction of colour images written as JPEG (the rest PNG)")
    jpeg_quality: tuple[int, int] = Field((85, 95), description="JPEG quality range")


class FaultsConfig(_Model):
    """Planted faults (listed in truth/faults.yaml) that the pipeline should flag."""

    duplicate_texts: int = Field(0, ge=0, description="number of codes that repeat another code's text at another place")
    empty_depth: int = Field(0, ge=0, description="captures whose depth image is all zeros")
    corrupted_pose: int = Field(0, ge=0, description="captures whose reported hand pose is corrupted")
    corrupted_translation_m: float = Field(0.05, ge=0, description="translation added to a corrupted hand pose, metres")
    corrupted_rotation_deg: float = Field(5.0, ge=0, description="rotation added to a corrupted hand pose, degrees")
    motion_blur: int = Field(0, ge=0, description="captures with a motion-blurred colour image")
    motion_blur_px: float = Field(15.0, gt=0, description="length of the motion blur streak, pixels")


class ScenarioConfig(_Model):
    """A complete simulated scan: wall, codes, stations, arm, imaging, faults."""

    name: str = Field(description="scenario name, written to session.yaml")
    description: str = Field("", description="one sentence on what the scenario is for")
    wall: WallConfig = Field(description="the wall's footprint, height and paint")
    codes: list[CodeSpec] = Field(default_factory=list, description="explicitly placed QR codes")
    random_codes: RandomCodes = Field(default_factory=RandomCodes, description="additional randomly placed QR codes")
    stations: list[StationSpec] = Field(description="crawler stops; the first is the start zone (exactly known)")
    robot: RobotConfig = Field(default_factory=RobotConfig, description="station, arm and hand-eye errors")
    captures: CaptureConfig = Field(default_factory=CaptureConfig, description="far sweep and near shots")
    imaging: ImagingConfig = Field(default_factory=ImagingConfig, description="colour and depth image formation")
    faults: FaultsConfig = Field(default_factory=FaultsConfig, description="planted faults (none by default)")
    ideal: bool = Field(
        False, description="the old, ideal world for tests of the machinery: the arm errs only in the parameters the "
        "estimator models (robot.link_length_error_mm, robot.joint_offset_error_deg, robot.sag_at_full_torque_deg), "
        "the camera is exactly what session.yaml states; arm_truth and sensor_truth are ignored"
    )
    arm_truth: ArmTruthConfig = Field(default_factory=ArmTruthConfig, description="the arm as built (unless ideal)")
    sensor_truth: SensorTruthConfig = Field(default_factory=SensorTruthConfig, description="the camera as built (unless ideal)")

    @model_validator(mode="after")
    def _check(self) -> "ScenarioConfig":
        if not self.stations:
            raise ValueError("at least one station is needed")
        if not self.codes and self.random_codes.count == 0:
            raise ValueError("no QR codes: give 'codes' or 'random_codes.count'")
        return self

    def with_overrides(self, **changes) -> "ScenarioConfig":
        """A copy with top-level or dotted sub-fields replaced, e.g. ``{'imaging.resolution': '640x480'}``."""
        data = self.model_dump()
        for key, value in changes.items():
            node = data
            parts = key.split(".")
            for p in parts[:-1]:
                node = node[p]
            node[parts[-1]] = value
        return ScenarioConfig.model_validate(data)


def scenario_path(name_or_path: str | Path) -> Path:
    """``paper`` -> datasets/paper.yaml; an existing path is returned as is."""
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml") or p.exists():
        return p
    return DATASETS_DIR / f"{name_or_path}.yaml"


def list_scenarios() -> list[str]:
    return sorted(p.stem for p in DATASETS_DIR.glob("*.yaml"))


def load_scenario(name_or_path: str | Path) -> ScenarioConfig:
    """Read and validate a scenario YAML (a name under datasets/ or a path)."""
    path = scenario_path(name_or_path)
    if not path.is_file():
        known = ", ".join(list_scenarios()) or "none"
        raise InputError(path, f"no such scenario (shipped: {known})")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as err:
        raise InputError(path, f"is not valid YAML ({err})") from err
    try:
        return ScenarioConfig.model_validate(data)
    except ValidationError as err:
        first = err.errors()[0]
        where = ".".join(str(p) for p in first["loc"])
        raise InputError(path, f"{first['msg']} ({len(err.errors())} problem(s) in total)", where or None) from err
