"""The embedded default source: MetaDrive (0.4.3) in no-render mode, cameras from our own rig.

Collection: one episode per procedural map seed, driven by MetaDrive's deterministic IDM policy
among IDM traffic (the ego's IDM passes slower traffic by changing lanes unless
``expert_lane_change`` is false; the traffic's always may). Map seeds ``start_seed ..
start_seed + train_maps - 1`` are the train split, the next ``val_maps`` seeds are val, so no map
is in both splits. The simulator steps at 10 Hz (physics 0.02 s x decision_repeat 5); every ``dt``
seconds is a keyframe, where the ego pose, the traffic boxes and the four camera views
(:mod:`lapla.data.camera_rig`) are recorded.
Frames are then cut from the keyframe sequence: keyframe k becomes a frame when its P history
poses, H history camera frames and F future poses all exist.

Filtering (counted in the extract report): an episode is cut at the first keyframe after a
collision of the ego with a vehicle or object (its earlier frames, whose futures end before the
contact, are kept); a frame whose future contains a step where the IDM ego is off the road (it
cuts some sharp corners) is dropped, since its trajectory is not one to imitate.

Recovery data (``recovery_share`` > 0, DART-style): in that share of the episodes, chosen by map
seed, :class:`NoisyIDM` adds bursts of a constant steering offset to the expert's action; a frame
whose future (keyframes 1..F) holds a noisy step is dropped, so every label is the expert's own
driving, including its corrections from the states the noise left it in (which the history and the
cameras show). MetaDrive's assets are not on PyPI and its first reset tries to download them: the
no-render path needs none, so the pull is disabled before the env is created.

The navigation command and the route come from MetaDrive's navigation route through
:mod:`lapla.data.route`: the waypoints the closed-loop harness would submit at that moment, turned
into the command and route points by the functions `lapla serve` applies.
"""

from __future__ import annotations

import collections
import functools
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from lapla.data import bev
from lapla.data.camera_rig import CameraRig, CameraSpec, GroundMap
from lapla.data.images import encode_png
from lapla.data.route import Route, command_from_points, route_anchor_point, route_points, route_waypoints
from lapla.data.schema import CATEGORY_VEHICLE, COMMANDS, Frame, Layout
from lapla.data.vqa import templated_vqa

SIM_STEP = 0.1  # seconds per env.step: physics_world_step_size 0.02 x decision_repeat 5
AGENT_RANGE = 75.0  # metres; agents further away are not recorded


@dataclass
class Keyframe:
    timestamp_us: int
    pose: np.ndarray  # world (x, y, heading)
    speed: float
    command: int
    route: np.ndarray  # (ROUTE_POINTS, 2) ego frame
    route_valid: bool
    off_road: bool
    noisy: bool  # a steering-noise burst acted since the previous keyframe
    lane_count: int
    traffic: np.ndarray  # world (K, 8): x, y, heading, length, width, vx, vy, category
    images: list[bytes]


@functools.cache
def noisy_idm_policy(lane_change: bool = True):
    """The ego's policy class: MetaDrive's IDM expert (which, with ``lane_change`` false, keeps its
    lane: ``extract.metadrive.expert_lane_change``)."""
    from metadrive.policy.idm_policy import IDMPolicy

    class NoisyIDM(IDMPolicy):
        """MetaDrive's IDM expert, plus ``steer_offset`` on its steering while that is non-zero."""

        steer_offset = 0.0

        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            self.enable_lane_change = self.enable_lane_change and lane_change

        def act(self, *args, **kwargs):
            action = super().act(*args, **kwargs)
            if self.steer_offset:
                action = [float(np.clip(action[0] + self.steer_offset, -1.0, 1.0)), float(action[1])]
                self.action_info["action"] = action
            return action

    return NoisyIDM


def route_polyline(env, spacing: float = 1.0) -> np.ndarray:
    """World (N, 2) points along the navigation route: per road of the route, the lane with the
    ego's start lane index (clipped to the road's lane count), sampled every ``spacing`` metres."""
    nav = env.agent.navigation
    graph = env.current_map.road_network.graph
    index = env.agent.lane_index[2]
    pts = []
    for a, b in zip(nav.checkpoints[:-1], nav.checkpoints[1:]):
        lanes = graph[a][b]
        lane = lanes[min(index, len(lanes) - 1)]
        s = np.linspace(0.0, lane.length, max(2, int(lane.length / spacing) + 1))
        pts.extend(lane.position(si, 0.0) for si in s)
    return np.asarray(pts, np.float64)[:, :2]


def route_at(route: Route, s: float, pose, anchor=None) -> tuple[int, np.ndarray, bool]:
    """(command id, route points, valid) at progress ``s`` and world ``pose``: what `lapla serve`
    derives from the waypoints the closed-loop harness submits there."""
    points, ok = route_points(route_waypoints(route, s, pose, anchor=anchor))
    return COMMANDS.index(command_from_points(points, ok) or "straight"), points, ok


class SteeringNoise:
    """Bursts of a constant steering offset (see the module docstring), seeded per episode."""

    def __init__(self, params, seed: int, step_s: float):
        self.rng = np.random.default_rng([seed, 7])
        self.on = self.rng.random() < params.recovery_share
        self.p_start = params.noise_rate_hz * step_s
        self.params, self.step_s, self.left, self.offset = params, step_s, 0, 0.0

    def next(self) -> float:
        if not self.on:
            return 0.0
        if self.left <= 0 and self.rng.random() < self.p_start:
            lo, hi = self.params.noise_burst_s
            self.left = max(1, round(self.rng.uniform(lo, hi) / self.step_s))
            self.offset = float(self.rng.choice([-1.0, 1.0]) * self.rng.uniform(0.3, 1.0) * self.params.noise_steer)
        if self.left <= 0:
            return 0.0
        self.left -= 1
        return self.offset


# The closed-loop scenario generator's map mix (lapla.closed_loop.scenarios): turns, intersections,
# T-junctions, roundabouts, ramps and merges, with the interesting block first (the ~20 s of a
# scenario cover the first two or three blocks). With map_kinds: scenario_pool, the training and
# validation maps are drawn from it too (map seed start_seed + i drives MAP_POOL[i mod 20]).
MAP_POOL = (
    "CS",
    "CX",
    "XC",
    "XS",
    "TC",
    "TS",
    "OC",
    "OS",
    "CO",
    "SO",
    "XO",
    "OX",
    "CT",
    "rC",
    "yC",
    "SXC",
    "CCX",
    "TX",
    "OT",
    "SC",
)


def map_of(params, seed: int) -> int | str:
    """The MetaDrive ``map`` config of map seed ``seed``: a block count (map_kinds random) or the
    block string of the scenario pool."""
    if params.map_kinds == "scenario_pool":
        return MAP_POOL[(seed - params.start_seed) % len(MAP_POOL)]
    return params.map_blocks


def make_env(params, num_scenarios: int, map_config: int | str | None = None):
    """A no-render MetaDrive env with IDM ego (:class:`NoisyIDM`) and IDM traffic on ``map_config``
    (default ``params.map_blocks``); the asset download is disabled."""
    from metadrive.engine.base_engine import BaseEngine
    from metadrive.envs import MetaDriveEnv

    BaseEngine.try_pull_asset = lambda self: None  # the no-render path needs no assets
    return MetaDriveEnv(
        dict(
            use_render=False,
            agent_policy=noisy_idm_policy(params.expert_lane_change),
            start_seed=params.start_seed,
            num_scenarios=num_scenarios,
            traffic_density=params.traffic_density,
            map=params.map_blocks if map_config is None else map_config,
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
    """Drive one episode; returns its keyframes (cut at a collision), the map's road polygons and
    episode facts."""
    stride = round(dt / SIM_STEP)
    if abs(stride * SIM_STEP - dt) > 1e-6:
        raise ValueError(f"extract.layout.dt = {dt}: MetaDrive needs a multiple of {SIM_STEP} s")
    env.reset(seed=seed)
    policy = env.engine.get_policy(env.agent.id)
    noise = SteeringNoise(params, seed, SIM_STEP)
    ground, polygons = ground_map(env, params.lane_line_width)
    graph = env.current_map.road_network.graph
    route = Route(route_polyline(env))
    keyframes: list[Keyframe] = []
    crashed = False
    off_road_since_last = noisy_since_last = False
    s_route = None
    steps = int(params.episode_seconds / SIM_STEP)
    info = {}
    for step in range(steps + 1):
        ego = env.agent
        x, y = ego.position
        s_route, _ = route.project((x, y), s_route)
        if step % stride == 0:
            if crashed:  # the episode is cut at its first collision
                break
            pose = np.array([x, y, ego.heading_theta], np.float64)
            traffic = traffic_boxes(env)
            near = np.hypot(traffic[:, 0] - x, traffic[:, 1] - y) < AGENT_RANGE
            traffic = traffic[near]
            labels = rig.render(ground, tuple(pose), traffic[:, [0, 1, 2, 3, 4, 8]])
            images = [encode_png(rgb) for rgb in rig.colorize(labels)]
            start, end, _ = ego.lane_index
            command, points, valid = route_at(route, s_route, pose, route_anchor_point(ego, params.route_anchor))
            keyframes.append(
                Keyframe(
                    timestamp_us=round(step * SIM_STEP * 1e6),
                    pose=pose,
                    speed=float(ego.speed),
                    command=command,
                    route=points,
                    route_valid=valid,
                    off_road=off_road_since_last,
                    noisy=noisy_since_last,
                    lane_count=len(graph.get(start, {}).get(end, [])) or 1,
                    traffic=traffic[:, :8],
                    images=images,
                )
            )
            off_road_since_last = noisy_since_last = False
        if step == steps:
            break
        policy.steer_offset = noise.next()
        noisy_since_last |= policy.steer_offset != 0.0
        _, _, terminated, truncated, info = env.step([0.0, 0.0])
        off_road_since_last |= bool(info["out_of_road"])
        crashed |= bool(info["crash_vehicle"] or info["crash_object"] or info["crash_building"])
        if terminated or truncated:
            break
    return (
        keyframes,
        polygons,
        {"crashed": crashed, "arrived": bool(info.get("arrive_dest", False)), "recovery": noise.on},
    )


def frames_from_keyframes(
    keys: list[Keyframe], polygons, layout: Layout, scene_id: str, split: str, counts: collections.Counter
) -> Iterator[Frame]:
    """Cut frames from one episode's keyframes (see the module docstring)."""
    p, h, f = layout.history_steps, layout.history_frames, layout.future_steps
    g, res = layout.grid_size, layout.grid_resolution
    for k in range(max(p, h), len(keys) - f):
        window = keys[k - p : k + f + 1]
        if any(key.off_road for key in window[p + 1 :]):
            counts["ego_off_road_future"] += 1
            continue
        if any(key.noisy for key in window[p + 1 :]):
            counts["steering_noise_future"] += 1
            continue
        now = keys[k]
        poses = np.stack([key.pose for key in window])
        ego = bev.to_ego_frame(poses, now.pose)
        agents = [_agents_in_ego_frame(keys[k + j].traffic, now.pose) for j in range(f + 1)]
        near = [poly for poly in polygons if np.min(np.hypot(*(poly - now.pose[:2]).T)) < 100.0]
        drivable = bev.rasterize_polygons(
            [bev.to_ego_frame(np.c_[poly, np.zeros(len(poly))], now.pose)[:, :2] for poly in near], g, res
        )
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
            route=now.route,
            route_valid=now.route_valid,
        )


def _agents_in_ego_frame(traffic: np.ndarray, origin: np.ndarray) -> np.ndarray:
    out = traffic.astype(np.float64).copy()
    out[:, :3] = bev.to_ego_frame(traffic[:, :3], origin)
    c, s = np.cos(origin[2]), np.sin(origin[2])
    out[:, 5], out[:, 6] = c * traffic[:, 5] + s * traffic[:, 6], -s * traffic[:, 5] + c * traffic[:, 6]
    return out.astype(np.float32)


def _episode(job: tuple[int, str], params, layout: Layout, cameras: list[CameraSpec], num_scenarios: int):
    """One map seed -> (frames, trajectory row or None, counts); the env is made once per process."""
    global _ENV, _RIG
    seed, split = job
    if _ENV is not None and _ENV.config["map"] != map_of(params, seed):  # one engine per process: close it first
        _close_env()
    if _ENV is None:
        _ENV = make_env(params, num_scenarios=num_scenarios, map_config=map_of(params, seed))
        _RIG = CameraRig(cameras)
    counts: collections.Counter = collections.Counter()
    keys, polygons, facts = run_episode(_ENV, seed, params, _RIG, layout.dt)
    counts["episodes"] += 1
    counts["episodes_recovery"] += int(facts["recovery"])
    counts["episodes_cut_crash"] += int(facts["crashed"])
    scene_id = f"map{seed}"
    if len(keys) < 2:
        return [], None, counts
    trajectory = {
        "trajectory_id": f"metadrive/{scene_id}",
        "source": "metadrive",
        "split": split,
        "kind": "driving",
        "dt": float(layout.dt),
        "poses": np.stack([key.pose for key in keys]).astype(np.float32).tolist(),
    }
    frames = list(frames_from_keyframes(keys, polygons, layout, scene_id, split, counts))
    return frames, trajectory, counts


_ENV = _RIG = None


def _close_env() -> None:
    global _ENV, _RIG
    if _ENV is not None:
        _ENV.close()
    _ENV = _RIG = None


def collect(
    params, layout: Layout, cameras: list[CameraSpec], counts: collections.Counter, trajectories: list[dict]
) -> Iterator[Frame]:
    """Yield every frame of the train and val map seeds in map order; append each episode's ego
    trajectory (keyframe poses) to ``trajectories``; count drops in ``counts``. With
    ``params.workers > 1`` the maps run in that many processes (each with its own env), merged
    in map order (the output depends on ``workers``: see :func:`collect`'s body)."""
    seeds = [(params.start_seed + i, "train") for i in range(params.train_maps)]
    seeds += [(params.start_seed + params.train_maps + i, "val") for i in range(params.val_maps)]
    work = functools.partial(_episode, params=params, layout=layout, cameras=cameras, num_scenarios=len(seeds))
    if params.workers > 1 and len(seeds) > 1:
        # worker w drives maps w, w + W, ... in order in one env (MetaDrive's physics carries state
        # across the episodes of an env, so the assignment is fixed by ``workers``); merged in map order
        import multiprocessing as mp

        n = min(params.workers, len(seeds))
        with mp.get_context("spawn").Pool(n, initializer=_worker_init) as pool:
            chunks = pool.map(functools.partial(_episodes, work=work), [seeds[w::n] for w in range(n)])
        results = [chunks[i % n][i // n] for i in range(len(seeds))]
    else:
        results = map(work, seeds)
    try:
        for frames, trajectory, c in tqdm(results, total=len(seeds), desc="metadrive maps", unit="map"):
            counts.update(c)
            if trajectory is not None:
                trajectories.append(trajectory)
            yield from frames
    finally:
        _close_env()


def _episodes(jobs, work):
    try:
        return [work(job) for job in jobs]
    finally:
        _close_env()


def _worker_init() -> None:
    import os

    os.environ.setdefault("OMP_NUM_THREADS", "1")
