"""The embedded default source: MetaDrive (0.4.3) in no-render mode, cameras from our own rig.

Collection: one episode per procedural map seed, driven by MetaDrive's deterministic IDM policy
among IDM traffic. Map seeds ``start_seed .. start_seed + train_maps - 1`` are the train split,
the next ``val_maps`` seeds are val, so no map is in both splits. The simulator steps at 10 Hz
(physics 0.02 s x decision_repeat 5); every ``dt`` seconds is a keyframe, where the ego pose,
the traffic boxes and the four camera views (:mod:`lapla.data.camera_rig`) are recorded.
Frames are then cut from the keyframe sequence: keyframe k becomes a frame when its P history
poses, H history camera frames and F future poses all exist.

Filtering (counted in the extract report): an episode in which the ego collides with a vehicle
or object is dropped whole; a frame whose window (history..future) contains a step where the
IDM ego is off the road (it cuts some sharp corners) is dropped, since its trajectory is not one
to imitate. MetaDrive's assets are not on PyPI and its first reset tries to download them: the
no-render path needs none, so the pull is disabled before the env is created.

The navigation command comes from the route: MetaDrive's navigation module compares the lane
of the next route checkpoint with the current one ('left' / 'forward' / 'right').
"""

from __future__ import annotations

import collections
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from lapla.data import bev
from lapla.data.camera_rig import CameraRig, CameraSpec, GroundMap
from lapla.data.images import encode_png
from lapla.data.schema import CATEGORY_VEHICLE, Frame, Layout
from lapla.data.vqa import templated_vqa

SIM_STEP = 0.1  # seconds per env.step: physics_world_step_size 0.02 x decision_repeat 5
NAV_COMMANDS = {"left": 0, "forward": 1, "right": 2}
AGENT_RANGE = 75.0  # metres; agents further away are not recorded


@dataclass
class Keyframe:
    timestamp_us: int
    pose: np.ndarray  # world (x, y, heading)
    speed: float
    command: int
    off_road: bool
    lane_count: int
    traffic: np.ndarray  # world (K, 8): x, y, heading, length, width, vx, vy, category
    images: list[bytes]


def make_env(params, num_scenarios: int):
    """A no-render MetaDrive env with IDM ego and traffic; the asset download is disabled."""
    from metadrive.engine.base_engine import BaseEngine
    from metadrive.envs import MetaDriveEnv
    from metadrive.policy.idm_policy import IDMPolicy

    BaseEngine.try_pull_asset = lambda self: None  # the no-render path needs no assets
    return MetaDriveEnv(
        dict(
            use_render=False,
            agent_policy=IDMPolicy,
            start_seed=params.start_seed,
            num_scenarios=num_scenarios,
            traffic_density=params.traffic_density,
            map=params.map_blocks,
            horizon=int(params.episode_seconds / SIM_STEP) + 10,
            out_of_road_done=False,
            crash_vehicle_done=False,
            crash_object_done=False,
            log_level=50,
        )
    )


def ground_map(env, line_width: float) -> tuple[GroundMap, list[np.ndarray]]:
    """The static scene of the current map: lane polygons (road) and lane edges (lines)."""
    lanes = env.current_map.road_network.get_all_lanes()
    polygons = [np.asarray(lane.polygon, np.float64)[:, :2] for lane in lanes]
    lines = []
    for lane in lanes:
        s = np.linspace(0.0, lane.length, max(2, int(lane.length / 2.0) + 1))
        for side in (-0.5, 0.5):
            lines.append(np.array([lane.position(si, side * lane.width) for si in s], np.float64))
    return GroundMap(polygons, lines, line_width=line_width), polygons


def traffic_boxes(env) -> np.ndarray:
    """World-frame boxes of every traffic vehicle (the ego excluded)."""
    ego = env.agent
    rows = []
    for obj in env.engine.traffic_manager.spawned_objects.values():
        if obj is ego:
            continue
        x, y = obj.position
        vx, vy = obj.velocity
        rows.append((x, y, obj.heading_theta, obj.LENGTH, obj.WIDTH, vx, vy, CATEGORY_VEHICLE, obj.HEIGHT))
    return np.asarray(rows, np.float64).reshape(-1, 9)


def run_episode(env, seed: int, params, rig: CameraRig, dt: float) -> tuple[list[Keyframe], list[np.ndarray], dict]:
    """Drive one episode; returns its keyframes, the map's road polygons and episode facts."""
    stride = round(dt / SIM_STEP)
    if abs(stride * SIM_STEP - dt) > 1e-6:
        raise ValueError(f"extract.layout.dt = {dt}: MetaDrive needs a multiple of {SIM_STEP} s")
    env.reset(seed=seed)
    ground, polygons = ground_map(env, params.lane_line_width)
    graph = env.current_map.road_network.graph
    keyframes: list[Keyframe] = []
    crashed = False
    off_road_since_last = False
    steps = int(params.episode_seconds / SIM_STEP)
    info = {}
    for step in range(steps + 1):
        if step % stride == 0:
            ego = env.agent
            x, y = ego.position
            pose = np.array([x, y, ego.heading_theta], np.float64)
            traffic = traffic_boxes(env)
            near = np.hypot(traffic[:, 0] - x, traffic[:, 1] - y) < AGENT_RANGE
            traffic = traffic[near]
            labels = rig.render(ground, tuple(pose), traffic[:, [0, 1, 2, 3, 4, 8]])
            images = [encode_png(rgb) for rgb in rig.colorize(labels)]
            start, end, _ = ego.lane_index
            keyframes.append(
                Keyframe(
                    timestamp_us=round(step * SIM_STEP * 1e6),
                    pose=pose,
                    speed=float(ego.speed),
                    command=NAV_COMMANDS.get(info.get("navigation_command", "forward"), 1),
                    off_road=off_road_since_last,
                    lane_count=len(graph.get(start, {}).get(end, [])) or 1,
                    traffic=traffic[:, :8],
                    images=images,
                )
            )
            off_road_since_last = False
        if step == steps:
            break
        _, _, terminated, truncated, info = env.step([0.0, 0.0])
        off_road_since_last |= bool(info["out_of_road"])
        crashed |= bool(info["crash_vehicle"] or info["crash_object"] or info["crash_building"])
        if terminated or truncated:
            break
    return keyframes, polygons, {"crashed": crashed, "arrived": bool(info.get("arrive_dest", False))}


def frames_from_keyframes(keys: list[Keyframe], polygons, layout: Layout, scene_id: str, split: str,
                          counts: collections.Counter) -> Iterator[Frame]:
    """Cut frames from one episode's keyframes (see the module docstring)."""
    p, h, f = layout.history_steps, layout.history_frames, layout.future_steps
    g, res = layout.grid_size, layout.grid_resolution
    for k in range(max(p, h), len(keys) - f):
        window = keys[k - p : k + f + 1]
        if any(key.off_road for key in window[1:]):
            counts["ego_off_road_window"] += 1
            continue
        now = keys[k]
        poses = np.stack([key.pose for key in window])
        ego = bev.to_ego_frame(poses, now.pose)
        agents = [_agents_in_ego_frame(keys[k + j].traffic, now.pose) for j in range(f + 1)]
        near = [poly for poly in polygons if np.min(np.hypot(*(poly - now.pose[:2]).T)) < 100.0]
        drivable = bev.rasterize_polygons([bev.to_ego_frame(np.c_[poly, np.zeros(len(poly))], now.pose)[:, :2] for poly in near], g, res)
        speed_prev = keys[k - 1].speed
        images = [img for key in keys[k - h : k + 1] for img in key.images]
        yield Frame(
            sample_id=f"metadrive/{scene_id}/{k:04d}",
            source="metadrive",
            scene_id=scene_id,
            split=split,
            timestamp_us=now.timestamp_us,
            images=images,
            ego_history=ego[: p + 1].astype(np.float32),
            history_valid=np.ones(p + 1, bool),
            ego_future=ego[p + 1 :].astype(np.float32),
            future_valid=np.ones(f, bool),
            speed=now.speed,
            acceleration=(now.speed - speed_prev) / layout.dt,
            command=now.command,
            agents=agents,
            occupancy=bev.occupancy_from_agents(agents[1:], g, res),
            drivable=drivable,
            drivable_valid=True,
            vqa=templated_vqa(agents[0], now.command, now.speed, now.lane_count),
        )


def _agents_in_ego_frame(traffic: np.ndarray, origin: np.ndarray) -> np.ndarray:
    out = traffic.astype(np.float64).copy()
    out[:, :3] = bev.to_ego_frame(traffic[:, :3], origin)
    c, s = np.cos(origin[2]), np.sin(origin[2])
    out[:, 5], out[:, 6] = c * traffic[:, 5] + s * traffic[:, 6], -s * traffic[:, 5] + c * traffic[:, 6]
    return out.astype(np.float32)


def collect(params, layout: Layout, cameras: list[CameraSpec], counts: collections.Counter,
            trajectories: list[dict]) -> Iterator[Frame]:
    """Yield every frame of the train and val map seeds; append each kept episode's ego
    trajectory (keyframe poses) to ``trajectories``; count drops in ``counts``."""
    seeds = [(params.start_seed + i, "train") for i in range(params.train_maps)]
    seeds += [(params.start_seed + params.train_maps + i, "val") for i in range(params.val_maps)]
    rig = CameraRig(cameras)
    env = make_env(params, num_scenarios=len(seeds))
    try:
        for seed, split in tqdm(seeds, desc="metadrive maps", unit="map"):
            keys, polygons, facts = run_episode(env, seed, params, rig, layout.dt)
            counts["episodes"] += 1
            if facts["crashed"]:
                counts["episodes_dropped_crash"] += 1
                continue
            scene_id = f"map{seed}"
            trajectories.append(
                {
                    "trajectory_id": f"metadrive/{scene_id}",
                    "source": "metadrive",
                    "split": split,
                    "kind": "driving",
                    "dt": float(layout.dt),
                    "poses": np.stack([key.pose for key in keys]).astype(np.float32).tolist(),
                }
            )
            yield from frames_from_keyframes(keys, polygons, layout, scene_id, split, counts)
    finally:
        env.close()
