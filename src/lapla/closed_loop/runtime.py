"""The closed-loop runtime: MetaDrive + our camera rig + the AlpaSim-style calls to a planner server.

One scenario (:func:`run_scenario`):

1. A no-render MetaDrive env on the scenario's map (block string or count, map seed, traffic
   density), IDM traffic, MetaDrive's own physics at 10 Hz (0.02 s x 5). The ego's policy is
   :class:`HandoverPolicy`: MetaDrive's IDM expert until the runtime hands it an action.
2. Every 0.1 s step the runtime reads the ego state and every traffic box, and scores the step
   (:mod:`lapla.closed_loop.metrics`: contact from the boxes, off-road, progress on the route).
3. With a planner (a :class:`PlannerLink` over a :class:`lapla.serve.client.DriverClient`), as
   AlpaSim's runtime does: at each replanning step (``replan_hz``) it submits the camera frames
   of the planner's rig, the ego poses since the last call (scenario-local frame = MetaDrive's
   world frame, time-ordered, with the rig-frame velocity, acceleration and yaw rate), the route
   (waypoints ahead along the navigation route, rig frame), then calls ``drive``. The views are
   rendered only when the planner will read them: at the replanning steps and ``H x dt`` (0.5 s)
   before each, which at the default 2 Hz is the previous replanning step (rendering all four
   views every 0.1 s would only add frames the server never picks).
4. The IDM expert drives the first ``warmup_s`` seconds (the scenario file's; the server needs
   frames at t and t - 0.5 s and 2 s of egomotion) and keeps driving until the first ready plan;
   from then on the :class:`~lapla.closed_loop.controller.Controller` tracks the latest plan at
   every step. Without a planner the IDM expert drives the whole scenario (the reference row).

Timing (the planner's FPS): a replan's end-to-end time covers the RPCs the runtime makes for it
(its frames, egomotion, route and ``drive``); planner FPS = 1 / the mean over ready drives.
``drive`` latencies (gRPC round trip) and the server's planner time (``plan_s``) are kept per
call so that the report can give p50/p99 and the share of gRPC + serving overhead.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from dataclasses import dataclass, field

import numpy as np

from lapla.closed_loop import metrics
from lapla.closed_loop.controller import Controller, Gains
from lapla.data.route import HARNESS_AHEAD_M, route_anchor_point, route_waypoints
from lapla.data.sources.metadrive import route_polyline

SIM_HZ = 10
SIM_DT = 1.0 / SIM_HZ
AGENT_RANGE_M = 75.0  # traffic further away is neither drawn nor scored


@dataclass(frozen=True)
class RuntimeSettings:
    warmup_s: float = 2.0
    replan_hz: float = 2.0
    gains: Gains = Gains()
    route_ahead_m: tuple[float, ...] = HARNESS_AHEAD_M  # route waypoints sent to the server (lapla.data.route)
    gif: bool = False
    gif_every: int = 2  # a GIF frame every this many steps
    lane_line_width: float = 0.15
    ready_grace_s: float = 2.0  # a planner not ready this long after the warm-up is an error

    def __post_init__(self):
        every = SIM_HZ / self.replan_hz
        if self.replan_hz <= 0 or abs(every - round(every)) > 1e-6:
            raise ValueError(f"replan_hz = {self.replan_hz}: must divide the simulator's {SIM_HZ} Hz")

    @property
    def replan_every(self) -> int:
        return round(SIM_HZ / self.replan_hz)


@dataclass
class Rollout:
    scenario_id: str
    summary: dict
    steps: dict
    timing: dict
    frames: list = field(default_factory=list)  # top-down RGB frames (settings.gif)


@functools.cache
def _handover_policy():
    from metadrive.policy.idm_policy import IDMPolicy

    class HandoverPolicy(IDMPolicy):
        """MetaDrive's IDM expert until ``override`` holds an action ([steering, throttle]); IDM
        still runs every step so that its lane bookkeeping stays current."""

        override = None

        def act(self, *args, **kwargs):
            action = super().act(*args, **kwargs)
            if self.override is not None:
                action = [float(self.override[0]), float(self.override[1])]
                self.action_info["action"] = action
            return action

    return HandoverPolicy


def make_env(scenario, steps: int):
    from metadrive.engine.base_engine import BaseEngine
    from metadrive.envs import MetaDriveEnv

    BaseEngine.try_pull_asset = lambda self: None  # the no-render path needs no assets
    return MetaDriveEnv(
        dict(
            use_render=False,
            agent_policy=_handover_policy(),
            start_seed=scenario.map_seed,
            num_scenarios=1,
            traffic_density=scenario.traffic_density,
            map=scenario.map,
            horizon=steps + 10,
            out_of_road_done=False,
            crash_vehicle_done=False,
            crash_object_done=False,
            crash_human_done=False,
            log_level=50,
        )
    )


def traffic_boxes(env) -> np.ndarray:
    from lapla.data.sources.metadrive import traffic_boxes as boxes

    return boxes(env)  # (K, 9): x, y, heading, length, width, vx, vy, category, height


def planner_layout(planner_dir):
    """The dataset layout stored in a planner artifact's config.json (its cameras and rig)."""
    import json
    from pathlib import Path

    from lapla.data.schema import Layout

    return Layout.from_json(json.dumps(json.loads((Path(planner_dir) / "config.json").read_text())["layout"]))


def harness_camera_ids(layout) -> dict[str, str]:
    """{planner view: the harness camera id}: the harness names its cameras as a simulator does
    (``metadrive_<view>``), and the server maps them to the planner's views with ``--camera-map``,
    the code path an AlpaSim rollout takes (lapla.serve.cameras)."""
    return {role: f"metadrive_{role.lower()}" for role in layout.cameras}


def camera_map_arg(layout) -> str:
    """The ``lapla serve --camera-map`` value for the harness's cameras."""
    return ",".join(f"{role}={cam}" for role, cam in harness_camera_ids(layout).items())


class PlannerLink:
    """What the runtime needs to drive through a planner server: the client, the rollout's
    cameras (the planner's rig, from its artifact, under the harness's own camera ids) and a rig
    that renders them."""

    def __init__(self, client, planner_dir):
        from lapla.data.camera_rig import CameraRig, CameraSpec
        from lapla.serve.client import cameras_from_layout

        self.layout = planner_layout(planner_dir)
        rig = self.layout.rig if isinstance(self.layout.rig, dict) else {}
        missing = [c for c in self.layout.cameras if not isinstance(rig.get(c), dict) or "fov_deg" not in rig[c]]
        if missing:
            raise ValueError(
                f"{planner_dir}: the planner's layout does not describe cameras {missing}, so the "
                "closed loop cannot render them (a planner trained on the embedded simulator's rig has them)"
            )
        specs = [
            CameraSpec(
                name=c,
                width=int(rig[c]["width"]),
                height=int(rig[c]["height"]),
                fov_deg=float(rig[c]["fov_deg"]),
                x=float(rig[c]["x"]),
                y=float(rig[c]["y"]),
                z=float(rig[c]["z"]),
                yaw_deg=float(rig[c]["yaw_deg"]),
                pitch_deg=float(rig[c]["pitch_deg"]),
            )
            for c in self.layout.cameras
        ]
        ids = harness_camera_ids(self.layout)
        self.client, self.rig = client, CameraRig(specs)
        self.names = [ids[c] for c in self.layout.cameras]
        self.cameras = [dataclasses.replace(c, logical_id=ids[c.logical_id]) for c in cameras_from_layout(self.layout)]
        self.frame_offset_steps = round(self.layout.dt * SIM_HZ)
        if abs(self.frame_offset_steps * SIM_DT - self.layout.dt) > 1e-6:
            raise ValueError(f"the planner's dt {self.layout.dt} s is not a multiple of the simulator's {SIM_DT} s")


def _rig_frame(vec_world, yaw):
    c, s = np.cos(yaw), np.sin(yaw)
    return c * vec_world[0] + s * vec_world[1], -s * vec_world[0] + c * vec_world[1]


STEP_KEYS = ("t", "x", "y", "yaw", "speed", "progress", "on_route", "contact", "offroad")


class ScenarioRun:
    """One scenario being driven: its env, maps, per-step record, timing and (with a planner)
    the session on the server. :func:`run_scenario` calls the methods in the order of a step."""

    def __init__(self, scenario, settings: RuntimeSettings, link: PlannerLink | None, session_id, warmup_s: float):
        self.scenario, self.settings, self.link = scenario, settings, link
        self.uuid = session_id or scenario.id
        self.n_steps = int(round(scenario.duration_s * SIM_HZ))
        self.warmup_s, self.warmup_steps = warmup_s, int(round(warmup_s * SIM_HZ))
        self.every = settings.replan_every
        self.timing = {"drive_s": [], "plan_s": [], "replan_s": [], "render_s": 0.0, "sim_s": 0.0, "score_s": 0.0}
        self.steps = {k: [] for k in STEP_KEYS}
        self.frames = []
        self.controller = Controller(settings.gains, SIM_DT)
        self.s_prev, self.last_sent, self.pending_s = 0.0, -1, 0.0
        self.plan_xy, self.cand_xy, self.handover_t, self.command = None, [], None, ""
        self.ended = "time"

    def open(self, env) -> None:
        """Reset the env on the scenario's seed; the drivable area and route it is scored on, the
        ground map the cameras and GIF draw, the steps the cameras render at, the session."""
        from lapla.data.sources.metadrive import ground_map

        t0 = time.perf_counter()
        settings, link = self.settings, self.link
        self.env = env
        env.reset(seed=self.scenario.map_seed)
        self.policy = env.engine.get_policy(env.agent.id)
        self.ground, polygons = ground_map(env, settings.lane_line_width) if (link or settings.gif) else (None, None)
        if polygons is None:
            polygons = [
                np.asarray(lane.polygon, np.float64)[:, :2] for lane in env.current_map.road_network.get_all_lanes()
            ]
        self.drivable = metrics.Drivable(polygons)
        self.route = metrics.Route(route_polyline(env))
        self.timing["reset_s"] = time.perf_counter() - t0
        self.topdown = None
        if settings.gif:
            from lapla.closed_loop.gif import TopDown

            self.topdown = TopDown()
        self.frame_steps = set()
        if link is not None:  # the replanning steps, and the history frames before each
            for k in range(self.warmup_steps - self.warmup_steps % self.every, self.n_steps + 1, self.every):
                self.frame_steps.update(k - j * link.frame_offset_steps for j in range(link.layout.history_frames + 1))
            link.client.start_session(
                self.uuid, random_seed=self.scenario.seed, scene_id=self.scenario.id, cameras=link.cameras
            )
        ego = env.agent
        self.length, self.width = float(ego.LENGTH), float(ego.WIDTH)
        self.prev_speed, self.prev_yaw = float(ego.speed), float(ego.heading_theta)

    def score(self, k: int) -> tuple[float, float, float, float, np.ndarray]:
        """Record step k's ego state and score it (contact, off-road, progress); returns the ego's
        x, y, yaw, speed and the traffic boxes within AGENT_RANGE_M."""
        ts = time.perf_counter()
        ego, steps = self.env.agent, self.steps
        x, y = (float(v) for v in ego.position)
        yaw, speed = float(ego.heading_theta), float(ego.speed)
        traffic = traffic_boxes(self.env)
        traffic = traffic[np.hypot(traffic[:, 0] - x, traffic[:, 1] - y) < AGENT_RANGE_M]
        self.s_prev, dist = self.route.project((x, y), self.s_prev)
        steps["t"].append(k * SIM_DT)
        steps["x"].append(x), steps["y"].append(y), steps["yaw"].append(yaw), steps["speed"].append(speed)
        steps["progress"].append(self.s_prev), steps["on_route"].append(dist < metrics.ROUTE_CORRIDOR_M)
        steps["contact"].append(metrics.contact((x, y, yaw, self.length, self.width), traffic[:, :5]))
        steps["offroad"].append(self.drivable.off_road(x, y, yaw, self.length, self.width))
        self.timing["score_s"] += time.perf_counter() - ts
        return x, y, yaw, speed, traffic

    def submit_frames(self, k: int, pose: tuple[float, float, float], traffic: np.ndarray) -> None:
        """Render the planner's cameras at step k and submit them."""
        from lapla.data.images import encode_png

        link = self.link
        tr = time.perf_counter()
        labels = link.rig.render(self.ground, pose, traffic[:, [0, 1, 2, 3, 4, 8]])
        images = {n: encode_png(rgb) for n, rgb in zip(link.names, link.rig.colorize(labels))}
        tc = time.perf_counter()
        self.timing["render_s"] += tc - tr
        link.client.submit_images(self.uuid, images, frame_start_us=k * 100_000, frame_end_us=k * 100_000)
        self.pending_s += time.perf_counter() - tc

    def replan(self, k: int, x: float, y: float, yaw: float, speed: float) -> None:
        """Submit the egomotion since the last call and the route ahead, call ``drive``, and hand
        a ready plan to the controller (AlpaSim's order of calls)."""
        c, steps, t_us = self.link.client, self.steps, k * 100_000
        tc = time.perf_counter()
        ego = self.env.agent
        yaw_rate = float(metrics.wrap(yaw - self.prev_yaw)) * SIM_HZ
        vx, vy = _rig_frame(ego.velocity, yaw)
        poses = [
            (round(steps["t"][i] * 1e6), steps["x"][i], steps["y"][i], 0.0, steps["yaw"][i])
            for i in range(max(0, self.last_sent), k + 1)
        ]
        c.submit_egomotion(
            self.uuid,
            poses=poses,
            linear_velocity=(vx, vy, 0.0),
            linear_acceleration=((speed - self.prev_speed) * SIM_HZ, speed * yaw_rate, 0.0),
            angular_velocity=(0.0, 0.0, yaw_rate),
        )
        self.last_sent = k
        anchor = route_anchor_point(ego, self.link.layout.route_anchor)
        waypoints = route_waypoints(self.route, self.s_prev, (x, y, yaw), self.settings.route_ahead_m, anchor)
        c.submit_route(self.uuid, waypoints_rig=waypoints, timestamp_us=t_us)
        r = c.drive(self.uuid, time_now_us=t_us, time_query_us=t_us)
        e2e = self.pending_s + time.perf_counter() - tc
        self.pending_s = 0.0
        if len(r.poses) >= 2:
            self.controller.set_plan(r.poses)
            self.plan_xy, self.cand_xy, self.command = r.poses[:, 1:3], [cd[:, 1:3] for cd in r.candidates], r.command
            self.handover_t = k * SIM_DT if self.handover_t is None else self.handover_t
            self.timing["drive_s"].append(r.latency_s), self.timing["plan_s"].append(r.plan_s)
            self.timing["replan_s"].append(e2e)
        elif self.handover_t is None and k * SIM_DT > self.warmup_s + self.settings.ready_grace_s:
            raise RuntimeError(
                f"{self.scenario.id}: the planner server is still not ready {k * SIM_DT:.1f} s into the scenario: "
                f"{r.reason}"
            )

    def draw(self, k: int, pose: tuple[float, float, float], speed: float, traffic: np.ndarray) -> None:
        self.frames.append(
            self.topdown.draw(
                self.ground,
                (*pose, self.length, self.width),
                traffic,
                self.route.points,
                self.plan_xy,
                self.cand_xy,
                f"{self.scenario.id} t={k * SIM_DT:4.1f}s v={speed:4.1f}m/s {self.command}",
                self.steps["contact"][-1],
                self.steps["offroad"][-1],
            )
        )

    def step_sim(self) -> None:
        """One 0.1 s simulator step; the ego's policy (IDM, or the handover of the plan) acts."""
        tsim = time.perf_counter()
        _, _, terminated, _, info = self.env.step([0.0, 0.0])
        self.timing["sim_s"] += time.perf_counter() - tsim
        if terminated:  # MetaDrive ends an episode at the destination or on hitting a building
            self.ended = (
                "destination" if info.get("arrive_dest") else "building" if info.get("crash_building") else "ended"
            )

    def rollout(self) -> Rollout:
        summary = metrics.summarize(self.steps, self.scenario.route_m, self.warmup_steps, SIM_DT)
        summary["ended"] = self.ended
        summary["handover_t"] = self.handover_t
        summary["drives"] = len(self.timing["drive_s"])
        return Rollout(self.scenario.id, summary, self.steps, self.timing, self.frames)


def run_scenario(
    scenario,
    settings: RuntimeSettings,
    link: PlannerLink | None = None,
    session_id: str | None = None,
    warmup_s: float | None = None,
) -> Rollout:
    """Drive one scenario (the IDM expert when ``link`` is None) and score it."""
    run = ScenarioRun(scenario, settings, link, session_id, settings.warmup_s if warmup_s is None else warmup_s)
    t0 = time.perf_counter()
    env = make_env(scenario, run.n_steps)
    run.timing["env_s"] = time.perf_counter() - t0  # creating and closing the MetaDrive env
    try:
        run.open(env)
        for k in range(run.n_steps + 1):
            x, y, yaw, speed, traffic = run.score(k)
            if k == run.n_steps or run.ended != "time":
                break
            if link is not None:
                if k in run.frame_steps:
                    run.submit_frames(k, (x, y, yaw), traffic)
                if k % run.every == 0 and k >= run.warmup_steps:
                    run.replan(k, x, y, yaw, speed)
                plan = run.controller.plan is not None
                run.policy.override = run.controller.act(k * 100_000, (x, y, yaw), speed) if plan else None
            if run.topdown is not None and k % settings.gif_every == 0:
                run.draw(k, (x, y, yaw), speed, traffic)
            run.prev_speed, run.prev_yaw = speed, yaw
            run.step_sim()
        if link is not None:
            link.client.close_session(run.uuid)
    finally:
        t0 = time.perf_counter()
        env.close()
        run.timing["env_s"] += time.perf_counter() - t0
    return run.rollout()
