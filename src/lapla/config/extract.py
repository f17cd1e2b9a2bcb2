"""The `extract` stage's params: a source of driving frames plus the trajectory corpus."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from lapla.config import KeyValueError, NonNegInt, PosInt, Section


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
    # which maps the episodes drive: random (MetaDrive's procedural maps of map_blocks blocks, drawn
    # from its own block mix) | scenario_pool (map seed i drives the block string MAP_POOL[i mod 20]
    # of the closed-loop scenario generator: the same kinds of map, other seeds)
    map_kinds: Literal["random", "scenario_pool"] = "random"
    traffic_density: float = Field(0.15, ge=0, le=1)
    lane_line_width: float = Field(0.15, gt=0, le=1)
    # recovery data (DART-style): in this share of the episodes (chosen by map seed) the expert's
    # steering gets bursts of a constant offset; frames whose future holds a burst are dropped, so
    # the labels are the expert's corrections from the displaced states
    recovery_share: float = Field(0.0, ge=0, le=1)
    noise_steer: float = Field(0.3, ge=0, le=1)  # the largest offset, of the normalised steering [-1, 1]
    noise_rate_hz: float = Field(0.1, ge=0, le=10)  # bursts started per second (outside a burst)
    noise_burst_s: tuple[float, float] = (0.5, 1.5)  # a burst's duration, uniform in this range
    # where the route the frames are labelled with starts: the ego itself (it then hides how far
    # the ego is off its lane) or the centre of the ego's lane (a map route, as AlpaSim's); the
    # dataset's layout records it and the closed-loop harness submits its route the same way
    route_anchor: Literal["ego", "lane"] = "ego"
    # MetaDrive's IDM expert changes lanes to pass slower traffic (its default, true); false: it keeps
    # the lane it starts in, so every label follows the route's lane (a lane change the inputs cannot
    # foretell otherwise teaches the planner to drift halfway into the next lane)
    expert_lane_change: bool = True
    workers: int = Field(1, ge=1, le=64)  # processes over the maps (merged in map order: same output)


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


class Params(Section):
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
    def _check(self) -> Params:
        names = [c.name for c in self.cameras]
        if len(set(names)) != len(names):
            raise KeyValueError("cameras", names, "camera names must be unique")
        if self.source == "nuscenes" and not self.nuscenes.dataroot:
            raise KeyValueError(
                "nuscenes.dataroot", self.nuscenes.dataroot, "source is 'nuscenes' but nuscenes.dataroot is not set"
            )
        return self
