"""Typed sections of ``params.yaml``, one per stage, validated before any compute.

Every model forbids unknown keys. :func:`load_section` turns a validation failure into a
:class:`ParamsError` whose message names each bad key by its full path and the bad value, e.g.
``extract.metadrive.traffic_density = 1.5: Input should be less than or equal to 1``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

PARAMS_FILE = "params.yaml"


class ParamsError(ValueError):
    """params.yaml is missing, malformed, or a value is invalid."""


class Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


NonNegInt = Annotated[int, Field(ge=0)]
PosInt = Annotated[int, Field(ge=1)]


class BaseParams(Section):
    """Settings every stage shares."""

    seed: NonNegInt = 0
    device: Literal["cpu", "cuda", "npu", "auto"] = "cpu"
    tracking_uri: str = "sqlite:///mlflow.db"  # MLFLOW_TRACKING_URI, when set, wins
    experiment: str = Field("lapla", min_length=1)
    data_dir: str = "data"
    reports_dir: str = "reports"


class CameraParams(Section):
    """One pinhole camera of the rig, placed in the ego frame (x forward, y left, z up)."""

    name: str = Field(min_length=1)
    fov_deg: float = Field(gt=10, lt=170)
    x: float = Field(ge=-5, le=5)
    y: float = Field(ge=-5, le=5)
    z: float = Field(gt=0, le=5)
    yaw_deg: float = Field(ge=-180, le=180)
    pitch_deg: float = Field(0.0, ge=-45, le=45)


class LayoutParams(Section):
    """Time and image shape of every frame (see lapla.data.schema)."""

    history_frames: int = Field(1, ge=0, le=8)  # camera frames before the current one (H)
    history_steps: int = Field(4, ge=1, le=20)  # past ego poses (P)
    future_steps: int = Field(6, ge=1, le=20)  # future waypoints (F)
    dt: float = Field(0.5, gt=0, le=2)  # seconds between steps
    image_width: int = Field(128, ge=16, le=1920)
    image_height: int = Field(128, ge=16, le=1080)


class MetaDriveParams(Section):
    """The embedded simulator: seeded procedural maps with IDM traffic, no rendering."""

    train_maps: PosInt = 12
    val_maps: PosInt = 3
    start_seed: NonNegInt = 1000
    episode_seconds: float = Field(30.0, ge=5, le=600)
    map_blocks: int = Field(4, ge=1, le=12)
    traffic_density: float = Field(0.15, ge=0, le=1)
    lane_line_width: float = Field(0.15, gt=0, le=1)


class NuScenesParams(Section):
    """A local nuScenes root (never downloaded)."""

    dataroot: str | None = None
    version: Literal["v1.0-trainval", "v1.0-mini", "v1.0-test"] = "v1.0-trainval"
    vqa_json: str | None = None  # DriveLM-format JSON, optional


class BicycleParams(Section):
    """Kinematic-bicycle rollouts for the prior's trajectory corpus."""

    trajectories: NonNegInt = 4000
    steps: int = Field(40, ge=8, le=1000)  # poses per trajectory, at extract.layout.dt
    wheelbase: float = Field(2.8, gt=0.5, le=10)
    max_speed: float = Field(20.0, gt=0, le=60)
    max_accel: float = Field(3.0, gt=0, le=15)
    max_steer_deg: float = Field(30.0, gt=0, lt=80)
    val_share: float = Field(0.1, ge=0, lt=1)


class ExtractParams(Section):
    """The extract stage: a source of driving frames plus the trajectory corpus."""

    source: Literal["metadrive", "nuscenes"] = "metadrive"
    output: str = "data/extract"
    layout: LayoutParams = LayoutParams()
    cameras: list[CameraParams] = Field(min_length=1)
    metadrive: MetaDriveParams = MetaDriveParams()
    nuscenes: NuScenesParams = NuScenesParams()
    bicycle: BicycleParams = BicycleParams()
    shard_frames: int = Field(256, ge=1, le=100_000)
    max_rejected_share: float = Field(0.05, ge=0, le=1)
    grid_views: int = Field(4, ge=1, le=64)  # frames in the report's PNG grid

    @model_validator(mode="after")
    def _check(self) -> ExtractParams:
        names = [c.name for c in self.cameras]
        if len(set(names)) != len(names):
            raise ValueError(f"camera names must be unique, got {names}")
        if self.source == "nuscenes" and not self.nuscenes.dataroot:
            raise ValueError("source is 'nuscenes' but nuscenes.dataroot is not set")
        return self


SECTIONS: dict[str, type[Section]] = {"base": BaseParams, "extract": ExtractParams}


def read_params(path: str | Path = PARAMS_FILE) -> dict:
    path = Path(path)
    if not path.is_file():
        raise ParamsError(f"{path} does not exist")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise ParamsError(f"{path} is not valid YAML: {e}") from None
    if not isinstance(data, dict):
        raise ParamsError(f"{path} must be a mapping of sections, got {type(data).__name__}")
    return data


def validate_section(name: str, raw) -> Section:
    """Validate one section's raw mapping; errors name ``name.key.path = value``."""
    model = SECTIONS[name]
    if raw is None:
        raw = {}
    if not isinstance(raw, dict):
        raise ParamsError(f"{name} = {raw!r}: the section must be a mapping")
    try:
        return model.model_validate(raw)
    except ValidationError as e:
        lines = []
        for err in e.errors():
            key = ".".join([name, *(str(p) for p in err["loc"])])
            if err["type"] == "extra_forbidden":
                lines.append(f"{key}: unknown key (value {err['input']!r})")
            elif err["type"] == "missing":
                lines.append(f"{key}: required key is missing")
            elif not err["loc"]:
                lines.append(f"{key}: {err['msg']}")
            else:
                lines.append(f"{key} = {err['input']!r}: {err['msg']}")
        raise ParamsError("invalid params:\n  " + "\n  ".join(lines)) from None


def load_section(name: str, path: str | Path = PARAMS_FILE) -> Section:
    data = read_params(path)
    if name not in data:
        raise ParamsError(f"{path} has no '{name}' section")
    return validate_section(name, data[name])
