"""The lapla driving-frame schema (version 1), shared by every data source.

One *frame* is one planning moment. Everything geometric is in the **canonical ego frame of the
current step**: x forward, y left, metres, heading in radians (counter-clockwise, 0 = forward).

=================  =========================================  =====================================
column             type (Arrow)                               meaning
=================  =========================================  =====================================
sample_id          string                                     unique id, ``<source>/<scene>/<step>``
source             string                                     ``metadrive`` | ``nuscenes``
scene_id           string                                     map seed or nuScenes scene name
split              string                                     ``train`` | ``val``
timestamp_us       int64                                      time of the current step
images             list<binary> (len (H+1)*C)                 encoded PNG/JPEG, time-major: oldest
                                                              frame first, cameras in schema order
ego_history        fixed_size_list<float32, (P+1)*3>          poses at steps -P..0 (x, y, heading);
                                                              the last row is (0, 0, 0)
history_valid      fixed_size_list<bool, P+1>                 whether each past pose exists
ego_future         fixed_size_list<float32, F*3>              poses at steps 1..F
future_valid       fixed_size_list<bool, F>                   whether each future pose exists
speed              float32                                    m/s at step 0
acceleration       float32                                    m/s^2 at step 0 (longitudinal)
command            int8                                       0 left, 1 straight, 2 right
agents             list<list<fixed_size_list<float32, 8>>>    per step 0..F, boxes of other agents:
                                                              x, y, heading, length, width, vx, vy,
                                                              category (0 vehicle, 1 pedestrian,
                                                              2 other)
occupancy          binary                                     packbits of bool (F, 2, G, G): per
                                                              future step, channel 0 vehicles,
                                                              channel 1 pedestrians
drivable           binary                                     packbits of bool (G, G) at step 0
drivable_valid     bool                                       false when the source has no map
vqa                list<struct<question, answer: string>>     templated question/answer pairs
route              fixed_size_list<float32, R*2>              the route ahead, R points every 5 m
                                                              from 5 m (lapla.data.route), ego frame
route_valid        bool                                       false when the source has no route
=================  =========================================  =====================================

The command and the route are computed by :mod:`lapla.data.route` from the route waypoints a
simulator submits, the same functions `lapla serve` applies (nuScenes: its official command from
the future, no route). H = ``history_frames`` camera frames before the current one, C = number of cameras, P =
``history_steps``, F = ``future_steps``, all spaced ``dt`` seconds apart (0.5 s = 2 Hz by default,
as nuScenes keyframes). G = 200 cells of 0.5 m covering [-50, 50) m.

BEV grid layout (the UniAD layout, see :mod:`lapla.data.bev`): row ``r`` covers forward distance
``x`` in ``[-50 + 0.5 r, -50 + 0.5 (r+1))`` (the row grows forward: row 0 is 50 m behind);
column ``c`` covers the rightward distance ``-y`` in ``[-50 + 0.5 c, -50 + 0.5 (c+1))``.

Shard files carry the dataset-level facts (schema version, camera rig, H, P, F, dt, G) in the
Parquet key-value metadata under ``lapla``, as JSON.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa

from lapla.data.route import ROUTE_POINTS

SCHEMA_VERSION = 2  # 2: the route columns
GRID_SIZE = 200
GRID_RESOLUTION = 0.5
AGENT_FIELDS = ("x", "y", "heading", "length", "width", "vx", "vy", "category")
COMMANDS = ("left", "straight", "right")
CATEGORY_VEHICLE, CATEGORY_PEDESTRIAN, CATEGORY_OTHER = 0, 1, 2
ROUTE_ANCHORS = ("ego", "lane")  # where a frame's route starts (lapla.data.route.route_waypoints)


@dataclass(frozen=True)
class Layout:
    """Dataset-level shape facts, stored with every shard."""

    cameras: tuple[str, ...]
    history_frames: int
    history_steps: int
    future_steps: int
    dt: float
    image_width: int
    image_height: int
    grid_size: int = GRID_SIZE
    grid_resolution: float = GRID_RESOLUTION
    rig: dict = field(default_factory=dict, hash=False, compare=False)
    # where the frames' route starts (lapla.data.route.route_waypoints): "lane", the centre of the
    # ego's lane, or "ego", the ego itself (the default, written only when not "ego", so datasets
    # made before the field existed read back unchanged); the closed-loop harness submits its
    # route the same way to a planner trained on them
    route_anchor: str = "ego"

    def __post_init__(self):
        if self.route_anchor not in ROUTE_ANCHORS:
            raise ValueError(f"layout route_anchor {self.route_anchor!r}: must be one of {ROUTE_ANCHORS}")

    def to_json(self) -> str:
        extra = {} if self.route_anchor == "ego" else {"route_anchor": self.route_anchor}
        return json.dumps(
            {
                "schema_version": SCHEMA_VERSION,
                "cameras": list(self.cameras),
                "history_frames": self.history_frames,
                "history_steps": self.history_steps,
                "future_steps": self.future_steps,
                "dt": self.dt,
                "image_width": self.image_width,
                "image_height": self.image_height,
                "grid_size": self.grid_size,
                "grid_resolution": self.grid_resolution,
                "rig": self.rig,
                **extra,
            },
            sort_keys=True,
        )

    @classmethod
    def from_json(cls, text: str | bytes) -> Layout:
        d = json.loads(text)
        version = d.pop("schema_version")
        if version != SCHEMA_VERSION:
            raise ValueError(f"dataset schema version {version} is not supported (this code reads {SCHEMA_VERSION})")
        d["cameras"] = tuple(d["cameras"])
        return cls(**d)

    def arrow_schema(self) -> pa.Schema:
        p, f = self.history_steps + 1, self.future_steps
        agent = pa.list_(pa.float32(), len(AGENT_FIELDS))
        fields = [
            ("sample_id", pa.string()),
            ("source", pa.string()),
            ("scene_id", pa.string()),
            ("split", pa.string()),
            ("timestamp_us", pa.int64()),
            ("images", pa.list_(pa.binary())),
            ("ego_history", pa.list_(pa.float32(), p * 3)),
            ("history_valid", pa.list_(pa.bool_(), p)),
            ("ego_future", pa.list_(pa.float32(), f * 3)),
            ("future_valid", pa.list_(pa.bool_(), f)),
            ("speed", pa.float32()),
            ("acceleration", pa.float32()),
            ("command", pa.int8()),
            ("agents", pa.list_(pa.list_(agent))),
            ("occupancy", pa.binary()),
            ("drivable", pa.binary()),
            ("drivable_valid", pa.bool_()),
            ("vqa", pa.list_(pa.struct([("question", pa.string()), ("answer", pa.string())]))),
            ("route", pa.list_(pa.float32(), ROUTE_POINTS * 2)),
            ("route_valid", pa.bool_()),
        ]
        return pa.schema(fields, metadata={"lapla": self.to_json()})


@dataclass
class Frame:
    """One planning moment, in memory. See the module docstring for every field."""

    sample_id: str
    source: str
    scene_id: str
    split: str
    timestamp_us: int
    images: list[bytes]
    ego_history: np.ndarray  # (P+1, 3) float32
    history_valid: np.ndarray  # (P+1,) bool
    ego_future: np.ndarray  # (F, 3) float32
    future_valid: np.ndarray  # (F,) bool
    speed: float
    acceleration: float
    command: int
    agents: list[np.ndarray]  # F+1 arrays of (K_t, 8) float32
    occupancy: np.ndarray  # (F, 2, G, G) bool
    drivable: np.ndarray  # (G, G) bool
    drivable_valid: bool
    vqa: list[tuple[str, str]]
    route: np.ndarray = field(default_factory=lambda: np.zeros((ROUTE_POINTS, 2), np.float32))  # (R, 2)
    route_valid: bool = False

    def to_row(self, layout: Layout) -> dict:
        """Encode for Arrow, checking every shape against the layout."""
        g, p, f = layout.grid_size, layout.history_steps + 1, layout.future_steps
        n_images = (layout.history_frames + 1) * len(layout.cameras)
        _check(self, "images", len(self.images), n_images)
        _check(self, "ego_history", self.ego_history.shape, (p, 3))
        _check(self, "history_valid", self.history_valid.shape, (p,))
        _check(self, "ego_future", self.ego_future.shape, (f, 3))
        _check(self, "future_valid", self.future_valid.shape, (f,))
        _check(self, "agents", len(self.agents), f + 1)
        for t, boxes in enumerate(self.agents):
            if np.ndim(boxes) != 2 or np.shape(boxes)[1] != len(AGENT_FIELDS):
                raise ValueError(
                    f"{self.sample_id}: agents[{t}] has shape {np.shape(boxes)}, the layout needs "
                    f"(K, {len(AGENT_FIELDS)}) boxes {AGENT_FIELDS}"
                )
        _check(self, "occupancy", self.occupancy.shape, (f, 2, g, g))
        _check(self, "drivable", self.drivable.shape, (g, g))
        _check(self, "route", np.shape(self.route), (ROUTE_POINTS, 2))
        if self.split not in ("train", "val"):
            raise ValueError(f"{self.sample_id}: split must be 'train' or 'val', got {self.split!r}")
        if self.command not in (0, 1, 2):
            raise ValueError(f"{self.sample_id}: command must be 0, 1 or 2, got {self.command!r}")
        return {
            "sample_id": self.sample_id,
            "source": self.source,
            "scene_id": self.scene_id,
            "split": self.split,
            "timestamp_us": int(self.timestamp_us),
            "images": list(self.images),
            "ego_history": np.asarray(self.ego_history, np.float32).ravel().tolist(),
            "history_valid": np.asarray(self.history_valid, bool).tolist(),
            "ego_future": np.asarray(self.ego_future, np.float32).ravel().tolist(),
            "future_valid": np.asarray(self.future_valid, bool).tolist(),
            "speed": float(self.speed),
            "acceleration": float(self.acceleration),
            "command": int(self.command),
            "agents": [np.asarray(a, np.float32).reshape(-1, len(AGENT_FIELDS)).tolist() for a in self.agents],
            "occupancy": np.packbits(np.asarray(self.occupancy, bool).ravel()).tobytes(),
            "drivable": np.packbits(np.asarray(self.drivable, bool).ravel()).tobytes(),
            "drivable_valid": bool(self.drivable_valid),
            "vqa": [{"question": q, "answer": a} for q, a in self.vqa],
            "route": np.asarray(self.route, np.float32).ravel().tolist(),
            "route_valid": bool(self.route_valid),
        }

    @classmethod
    def from_row(cls, row: dict, layout: Layout) -> Frame:
        g, p, f = layout.grid_size, layout.history_steps + 1, layout.future_steps
        occ_bits = np.frombuffer(row["occupancy"], np.uint8)
        drv_bits = np.frombuffer(row["drivable"], np.uint8)
        return cls(
            sample_id=row["sample_id"],
            source=row["source"],
            scene_id=row["scene_id"],
            split=row["split"],
            timestamp_us=row["timestamp_us"],
            images=list(row["images"]),
            ego_history=np.asarray(row["ego_history"], np.float32).reshape(p, 3),
            history_valid=np.asarray(row["history_valid"], bool),
            ego_future=np.asarray(row["ego_future"], np.float32).reshape(f, 3),
            future_valid=np.asarray(row["future_valid"], bool),
            speed=row["speed"],
            acceleration=row["acceleration"],
            command=row["command"],
            agents=[np.asarray(a, np.float32).reshape(-1, len(AGENT_FIELDS)) for a in row["agents"]],
            occupancy=np.unpackbits(occ_bits, count=f * 2 * g * g).astype(bool).reshape(f, 2, g, g),
            drivable=np.unpackbits(drv_bits, count=g * g).astype(bool).reshape(g, g),
            drivable_valid=row["drivable_valid"],
            vqa=[(qa["question"], qa["answer"]) for qa in row["vqa"]],
            route=np.asarray(row["route"], np.float32).reshape(ROUTE_POINTS, 2),
            route_valid=bool(row["route_valid"]),
        )


def _check(frame: Frame, name: str, got, want) -> None:
    if tuple(np.atleast_1d(got)) != tuple(np.atleast_1d(want)):
        raise ValueError(f"{frame.sample_id}: {name} has shape {got}, the layout needs {want}")


# The trajectory corpus for the prior: one row per trajectory, poses in any world frame.
TRAJECTORY_SCHEMA = pa.schema(
    [
        ("trajectory_id", pa.string()),
        ("source", pa.string()),
        ("split", pa.string()),
        ("kind", pa.string()),  # driving | straight | turn | lane_change | stop | spiral | ...
        ("dt", pa.float32()),
        ("poses", pa.list_(pa.list_(pa.float32(), 3))),  # (N, 3): x, y, heading
    ],
    metadata={"lapla": json.dumps({"schema_version": SCHEMA_VERSION, "kind": "trajectories"})},
)
