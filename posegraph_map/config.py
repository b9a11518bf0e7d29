"""The whole pipeline's configuration: one pydantic root with a section per stage.

Defaults live in the section models; a YAML file (``--config FILE``) and dotted command-line
overrides (``--set backend.hand_eye_sigma_translation_m=0.01``) change them; the resolved
config is written next to every output as ``OUT/config.yaml``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from posegraph_map.backend.config import BackendConfig, FusionConfig
from posegraph_map.backend.stations import StationPairsConfig
from posegraph_map.boards.config import BoardConfig
from posegraph_map.clouds.config import CloudConfig
from posegraph_map.errors import InputError
from posegraph_map.qr.config import QRConfig


class ArmPriorConfig(BaseModel):
    """How the arm's hand pose becomes a prior on each camera pose."""

    model_config = ConfigDict(extra="forbid")

    source: Literal["auto", "reported", "fk"] = Field(
        "reported",
        description="Hand pose used as the prior: 'reported' (x, y, z, rx, ry, rz columns), 'fk' (forward kinematics "
        "of q1..q6 with calib/'s DH table), 'auto' (fk when joint columns exist, else reported).",
    )
    sigma_translation_m: float = Field(
        0.006, gt=0, description="1-sigma per axis of the reported hand position, metres (JACO2: ~5 mm accuracy)."
    )
    sigma_rotation_rad: float = Field(
        0.006, gt=0, description="1-sigma per axis of the reported hand orientation, radians (~0.35 deg)."
    )
    sigma_joint_rad: float = Field(
        0.004, gt=0, description="1-sigma of each joint angle (encoder + model error) for the 'fk' source, radians."
    )
    fk_mismatch_translation_m: float = Field(
        0.02, gt=0, description="A reported hand pose this far (metres) from FK of its own joints is flagged and replaced by FK."
    )
    fk_mismatch_rotation_rad: float = Field(
        0.035, gt=0, description="A reported hand pose rotated this much (radians, ~2 deg) from FK of its joints is flagged."
    )
    fk_mismatch_majority: float = Field(
        0.5, gt=0, le=1, description="When more than this fraction of captures fail the FK check, the arm model is taken "
        "to be wrong for this session instead: reported poses are used, no FK checks, no self-calibration."
    )
    self_calibrate: Literal["auto", "on", "off"] = Field(
        "auto",
        description="Estimate the arm's systematic errors inside the graph: one arm-model variable (the DH "
        "parameters and gravity-sag compliances the scan identifies, chosen from the singular values of the "
        "identification Jacobian) shared by every arm prior: 'auto' = when the session has joint columns q1..q6.",
    )
    calibration_sag: bool = Field(
        True, description="Include the gravity-sag compliances of joints 1-5 as candidates of the self-calibration (needs link masses in the arm model)."
    )
    calibration_min_singular_value: float = Field(
        2.0, gt=0, description="A combination of arm parameters is identified only when its singular value (prior-"
        "scaled, whitened by the re-estimated arm noise, station and hand-eye directions removed) reaches this: the "
        "data then shrink its sigma below 1/sqrt(1 + s^2) (0.45) of the prior's (arm_model.py)."
    )
    calibration_max_posterior_ratio: float = Field(
        0.5, gt=0, le=1, description="A parameter whose posterior sigma in the graph stays above this fraction of its "
        "prior sigma is dropped and the graph re-solved (the other data, not only the arm's geometry, decide)."
    )
    calibration_sigma_offset_rad: float = Field(
        0.01, gt=0, description="Prior 1-sigma of each joint-offset and twist (alpha) correction, radians (~0.6 deg)."
    )
    calibration_sigma_length_m: float = Field(
        0.005, gt=0, description="Prior 1-sigma of each link-length correction, metres."
    )
    calibration_sigma_compliance_rad_per_nm: float = Field(
        0.002, gt=0, description="Prior 1-sigma of each gravity-sag compliance (joints 2, 3), radians per N m "
        "(0.002 is ~1.9 deg of sag on joint 2 at the stretched JACO2's ~17 N m).",
    )


class OutputConfig(BaseModel):
    """What the run writes besides the spec's tables."""

    model_config = ConfigDict(extra="forbid")

    recording: bool = Field(True, description="Write OUT/recording.rrd (the rerun recording).")
    wall_map: bool = Field(True, description="Write OUT/wall_map.png (the unrolled wall with every QR code).")
    mesh: bool = Field(False, description="Also write OUT/mesh.ply (the TSDF surface mesh).")
    display_points: int = Field(200_000, ge=1000, description="Points at most in each map shown in the recording.")
    evaluate_truth: bool = Field(True, description="When SESSION/truth/ exists, report accuracy against it (never used to solve).")


class CacheConfig(BaseModel):
    """The front-end cache: per-capture QR and cloud results kept between runs (``posegraph_map.front_end_cache``)."""

    model_config = ConfigDict(extra="forbid")

    enabled: bool = Field(True, description="Read and write the front-end cache (the command line's --no-cache turns it off).")
    folder: Path | None = Field(
        None, description="Cache root; None = $XDG_CACHE_HOME/posegraph-map, or ~/.cache/posegraph-map (entries go in front-end/)."
    )
    max_size_mb: float = Field(
        2048.0, gt=0, description="Size cap of the front-end entries, megabytes; after a run the least recently used go first."
    )


class PipelineConfig(BaseModel):
    """Every setting of ``posegraph-map run``."""

    model_config = ConfigDict(extra="forbid")

    workers: int = Field(
        2, ge=1, description="Local processes (executor local) for the per-capture front-end, the ICP pairs, the station submaps "
        "and station-pair registrations, and the two methods' scores of report.json's accuracy (the machine has 2 cores)."
    )
    use_qr_factors: bool = Field(True, description="Add QR landmark factors (ablation switch).")
    use_icp_edges: bool = Field(True, description="Add ICP edges between overlapping captures (ablation switch).")
    expected_px_per_module: float = Field(
        4.0, gt=0, description="A refined code whose modules span this many pixels (or more) in a capture is expected "
        "to decode there; a capture that decodes none of its expected codes is flagged."
    )
    bearing_other_views: int = Field(
        6, ge=0, description="A code decoded only in captures that no ICP edge holds (near shots without depth) is "
        "looked for, undecoded, in up to this many nearest captures with depth and re-placed from them (count; 0 = off)."
    )
    bearing_relocation_gate_m: float = Field(
        0.015, gt=0, description="Largest move (metres) of such a code by its other views, which share its station: "
        "three times the arm's relative error; the other views must agree within a third of it."
    )
    bearing_radius_m: float = Field(
        0.004, gt=0, description="Map points within this distance (metres) of a bearing-only code's ray give its range."
    )
    arm: ArmPriorConfig = Field(default_factory=ArmPriorConfig)
    qr: QRConfig = Field(default_factory=QRConfig)
    clouds: CloudConfig = Field(default_factory=CloudConfig)
    backend: BackendConfig = Field(default_factory=BackendConfig)
    stations: StationPairsConfig = Field(default_factory=StationPairsConfig)
    fusion: FusionConfig = Field(default_factory=FusionConfig)
    output: OutputConfig = Field(default_factory=OutputConfig)
    cache: CacheConfig = Field(default_factory=CacheConfig)
    boards: BoardConfig = Field(default_factory=BoardConfig)


def _set_dotted(data: dict, dotted: str, value: Any, source: str) -> None:
    keys = dotted.split(".")
    node = data
    for k in keys[:-1]:
        node = node.setdefault(k, {})
        if not isinstance(node, dict):
            raise InputError(None, f"cannot set '{dotted}': '{k}' is not a section", source)
    node[keys[-1]] = value


def load_config(path: str | Path | None = None, overrides: list[str] | None = None) -> PipelineConfig:
    """Defaults, then the YAML file, then ``key.sub=value`` overrides (values read as YAML)."""
    data: dict = {}
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise InputError(path, "config file is missing")
        try:
            loaded = yaml.safe_load(path.read_text()) or {}
        except yaml.YAMLError as err:
            raise InputError(path, f"is not valid YAML ({err})") from err
        if not isinstance(loaded, dict):
            raise InputError(path, "must be a mapping of sections")
        data = loaded
    for item in overrides or []:
        if "=" not in item:
            raise InputError(None, f"override {item!r} must look like section.key=value", "--set")
        key, raw = item.split("=", 1)
        _set_dotted(data, key.strip(), yaml.safe_load(raw), "--set")
    try:
        return PipelineConfig.model_validate(data)
    except ValidationError as err:
        first = err.errors()[0]
        where = ".".join(str(p) for p in first["loc"])
        raise InputError(path if path is not None else None, f"{first['msg']}", f"config key '{where}'") from err


def config_yaml(config: PipelineConfig) -> str:
    return yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False)
